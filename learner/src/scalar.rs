//! The floating-point type the learner computes in: `f32` for speed (PPO, the bench), `f64` for
//! gradient checks and for MAML's Hessian-vector products. One generic code path serves both.

use std::fmt::Debug;
use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

/// A real scalar: the arithmetic the networks and [`crate::gemm`]'s kernels need.
pub trait Scalar:
    Copy
    + Debug
    + Default
    + PartialOrd
    + Send
    + Sync
    + 'static
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
{
    const ZERO: Self;
    const ONE: Self;
    /// Machine epsilon.
    const EPSILON: Self;
    /// Safetensors dtype name, for checkpoints.
    const DTYPE: safetensors::Dtype;
    fn from_f64(x: f64) -> Self;
    fn from_f32(x: f32) -> Self;
    fn to_f64(self) -> f64;
    fn to_f32(self) -> f32;
    /// tanh; for f32 core's branch-free rational approximation, the very function actors run
    /// (so the learner differentiates what acts), for f64 [`tanh_f64`] (exact to rounding, so
    /// gradient checks see the true function).
    fn tanh(self) -> Self;
    /// `self * a + b` rounded once (hardware FMA where the code is compiled for it).
    fn mul_add(self, a: Self, b: Self) -> Self;
    fn exp(self) -> Self;
    fn ln(self) -> Self;
    fn sqrt(self) -> Self;
    fn abs(self) -> Self;
    fn is_finite(self) -> bool;
    fn max(self, o: Self) -> Self;
    fn min(self, o: Self) -> Self;
    fn to_le_bytes_vec(v: &[Self]) -> Vec<u8>;
    fn from_le_bytes_slice(b: &[u8]) -> Vec<Self>;
}

macro_rules! impl_scalar {
    ($t:ty, $dtype:expr, $tanh:expr) => {
        impl Scalar for $t {
            #[inline(always)]
            fn tanh(self) -> Self {
                $tanh(self)
            }
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            const EPSILON: Self = <$t>::EPSILON;
            const DTYPE: safetensors::Dtype = $dtype;
            #[inline(always)]
            fn from_f64(x: f64) -> Self {
                x as $t
            }
            #[inline(always)]
            fn from_f32(x: f32) -> Self {
                x as $t
            }
            #[inline(always)]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline(always)]
            fn to_f32(self) -> f32 {
                self as f32
            }
            #[inline(always)]
            fn mul_add(self, a: Self, b: Self) -> Self {
                <$t>::mul_add(self, a, b)
            }
            #[inline(always)]
            fn exp(self) -> Self {
                <$t>::exp(self)
            }
            #[inline(always)]
            fn ln(self) -> Self {
                <$t>::ln(self)
            }
            #[inline(always)]
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            #[inline(always)]
            fn abs(self) -> Self {
                <$t>::abs(self)
            }
            #[inline(always)]
            fn is_finite(self) -> bool {
                <$t>::is_finite(self)
            }
            #[inline(always)]
            fn max(self, o: Self) -> Self {
                <$t>::max(self, o)
            }
            #[inline(always)]
            fn min(self, o: Self) -> Self {
                <$t>::min(self, o)
            }
            fn to_le_bytes_vec(v: &[Self]) -> Vec<u8> {
                v.iter().flat_map(|x| x.to_le_bytes()).collect()
            }
            fn from_le_bytes_slice(b: &[u8]) -> Vec<Self> {
                const N: usize = std::mem::size_of::<$t>();
                b.chunks_exact(N)
                    .map(|c| <$t>::from_le_bytes(c.try_into().expect("chunks_exact yields N bytes")))
                    .collect()
            }
        }
    };
}

impl_scalar!(f32, safetensors::Dtype::F32, metahrl_core::policy::tanh);
impl_scalar!(f64, safetensors::Dtype::F64, tanh_f64);

/// tanh in f64 without a libm call per element (libm's tanh was a third of MAML's time):
/// `sign(x) (1 - 2 / (e^{2|x|} + 1))` with a branch-free exp. Absolute error below 1e-15
/// (tested against libm), so gradient checks still see a smooth, exact-to-rounding function.
#[inline(always)]
pub fn tanh_f64(x: f64) -> f64 {
    let a = x.abs().min(20.0);
    let t = 1.0 - 2.0 / (exp_f64(2.0 * a) + 1.0);
    t.copysign(x)
}

/// e^x for x in [0, 40]: x = n ln2 + r with |r| <= ln2 / 2, a degree-13 Taylor polynomial in
/// r (truncation < 1e-17 relative), and 2^n put into the exponent bits. Branch-free.
#[inline(always)]
fn exp_f64(x: f64) -> f64 {
    const LOG2E: f64 = std::f64::consts::LOG2_E;
    const LN2_HI: f64 = 6.931_471_803_691_238e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
    // Round to nearest by the 1.5 * 2^52 trick (vectorises, unlike f64::round).
    const SHIFTER: f64 = 6_755_399_441_055_744.0;
    let n = (x * LOG2E + SHIFTER) - SHIFTER;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = 1.0 / 6_227_020_800.0;
    for c in [
        1.0 / 479_001_600.0,
        1.0 / 39_916_800.0,
        1.0 / 3_628_800.0,
        1.0 / 362_880.0,
        1.0 / 40_320.0,
        1.0 / 5_040.0,
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ] {
        p = p * r + c;
    }
    f64::from_bits(p.to_bits().wrapping_add(((n as i64) << 52) as u64))
}

/// Dot product in the scalar type.
pub fn dot<T: Scalar>(a: &[T], b: &[T]) -> T {
    a.iter().zip(b).fold(T::ZERO, |s, (&x, &y)| s + x * y)
}

/// Euclidean norm.
pub fn norm<T: Scalar>(a: &[T]) -> T {
    dot(a, a).sqrt()
}

/// `y += alpha * x`.
pub fn axpy<T: Scalar>(alpha: T, x: &[T], y: &mut [T]) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y += alpha * x;
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn tanh_f64_matches_libm() {
        let mut worst = 0.0f64;
        for i in -400_000..=400_000 {
            let x = i as f64 * 5e-5;
            worst = worst.max((super::tanh_f64(x) - x.tanh()).abs());
        }
        assert!(worst < 1e-15, "max abs error {worst}");
        assert_eq!(super::tanh_f64(1e6), 1.0);
        assert_eq!(super::tanh_f64(-1e6), -1.0);
        assert_eq!(super::tanh_f64(0.0), 0.0);
    }
}
