//! The learner's matrix products `C (+)= A B`, written for its shapes: B and C row-major, A by
//! strides (so `dZ^T` needs no copy), k, m and n from 1 to a few thousand.
//!
//! Why not a BLAS-style library: at PPO's shapes (64 x 64 weights, minibatches of 64) a general
//! kernel spends a third of its time packing panels and filling padded tiles; here B rows are
//! read in place, A elements are broadcast straight from memory, and a 6 x 16 (f32) or 6 x 8
//! (f64) tile of C lives in registers across the whole k loop.
//!
//! Every element of C is one fused multiply-add chain over `p = 0..k` in order (`k` split into
//! blocks of `KC`, each block's sum added to C), so the result does not depend on the CPU:
//! with AVX-512 an intrinsics kernel runs the same chains 16 (f32) or 8 (f64) lanes wide, tiles
//! of up to 4 registers per row with the last one masked (so a width of 27 or 8 needs no
//! narrower tiles); with AVX2 + FMA the portable code is compiled for those units; without
//! them `mul_add` is the correctly rounded libm `fma` (slow). All three give identical bits
//! (tested), so a checkpoint does not depend on the machine that wrote it.

use crate::scalar::Scalar;

/// Rows of C per register tile.
const MR: usize = 6;
/// k per block: a block of B (KC x 64 f32 = 64 KiB) stays in L2 while all row tiles use it.
const KC: usize = 256;
/// Rows of A per block (a multiple of MR): the A block (MC x KC) stays in L2 too.
const MC: usize = 96;

/// `C = A B` (`accumulate = false`) or `C += A B`. A is m x k at `a[i * rsa + p * csa]`, B is
/// k x n at `b[p * rsb + j]`, C is m x n at `c[i * rsc + j]`.
#[allow(clippy::too_many_arguments)]
pub fn gemm<T: Scalar>(
    m: usize,
    k: usize,
    n: usize,
    a: &[T],
    rsa: usize,
    csa: usize,
    b: &[T],
    rsb: usize,
    c: &mut [T],
    rsc: usize,
    accumulate: bool,
) {
    let init = if accumulate { Init::Keep } else { Init::Zero };
    gemm_with(m, k, n, a, rsa, csa, b, rsb, c, rsc, init);
}

/// `C = bias + A B` with the row `bias` (n long) added to every row of C: the same bits as
/// filling C with `bias` and accumulating, without writing C twice (a forward layer's `Z`).
#[allow(clippy::too_many_arguments)]
pub fn gemm_bias<T: Scalar>(
    m: usize,
    k: usize,
    n: usize,
    a: &[T],
    rsa: usize,
    csa: usize,
    b: &[T],
    rsb: usize,
    bias: &[T],
    c: &mut [T],
    rsc: usize,
) {
    assert!(bias.len() >= n, "gemm: bias too short");
    gemm_with(m, k, n, a, rsa, csa, b, rsb, c, rsc, Init::Row(bias.as_ptr()));
}

/// What C holds before the product is added to it.
#[derive(Clone, Copy)]
enum Init<T> {
    /// Zeros: C is overwritten.
    Zero,
    /// C's own contents.
    Keep,
    /// A row of n values (a bias), the same for every row of C.
    Row(*const T),
}

impl<T> Init<T> {
    /// The same initialisation for the strip of columns starting at `j`.
    ///
    /// # Safety
    /// For `Row`, `j` must be within the row.
    #[inline(always)]
    unsafe fn at(self, j: usize) -> Self {
        match self {
            // SAFETY: forwarded.
            Init::Row(r) => Init::Row(unsafe { r.add(j) }),
            other => other,
        }
    }

    /// The same initialisation, its row read as another type (the AVX-512 build's dispatch).
    #[cfg(target_arch = "x86_64")]
    fn cast<U>(self) -> Init<U> {
        match self {
            Init::Zero => Init::Zero,
            Init::Keep => Init::Keep,
            Init::Row(r) => Init::Row(r.cast()),
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn gemm_with<T: Scalar>(
    m: usize,
    k: usize,
    n: usize,
    a: &[T],
    rsa: usize,
    csa: usize,
    b: &[T],
    rsb: usize,
    c: &mut [T],
    rsc: usize,
    init: Init<T>,
) {
    if m == 0 || n == 0 {
        return;
    }
    // The kernel reads through raw pointers; these bounds keep every access in range.
    if k > 0 {
        assert!(a.len() > (m - 1) * rsa + (k - 1) * csa, "gemm: A too short");
        assert!(b.len() >= (k - 1) * rsb + n, "gemm: B too short");
    }
    assert!(c.len() >= (m - 1) * rsc + n, "gemm: C too short");
    let t = Mats { a: a.as_ptr(), rsa, csa, b: b.as_ptr(), rsb, c: c.as_mut_ptr(), rsc };
    #[cfg(target_arch = "x86_64")]
    if has_avx512() && avx512::supports::<T>() {
        // SAFETY: the CPU has AVX-512F (checked); bounds asserted above.
        unsafe { avx512::gemm(m, k, n, t, init) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU has AVX2 and FMA (checked); bounds asserted above.
        unsafe { gemm_avx2(m, k, n, t, init) };
        return;
    }
    // SAFETY: bounds asserted above.
    unsafe { gemm_impl(m, k, n, t, init) };
}

/// A product's operands as raw pointers and strides: A at `a[i * rsa + p * csa]`, B at
/// `b[p * rsb + j]`, C at `c[i * rsc + j]`.
#[derive(Clone, Copy)]
struct Mats<T> {
    a: *const T,
    rsa: usize,
    csa: usize,
    b: *const T,
    rsb: usize,
    c: *mut T,
    rsc: usize,
}

impl<T> Mats<T> {
    /// The views starting at row `i` of A and C, index `p` of the k range, column `j` of B and C.
    ///
    /// # Safety
    /// The offsets must stay within the extents asserted in [`gemm_with`].
    #[inline(always)]
    unsafe fn at(self, i: usize, p: usize, j: usize) -> Self {
        // SAFETY: forwarded.
        unsafe {
            Mats {
                a: self.a.add(i * self.rsa + p * self.csa),
                b: self.b.add(p * self.rsb + j),
                c: self.c.add(i * self.rsc + j),
                ..self
            }
        }
    }

    /// The same views, read as another type (the AVX-512 build's dispatch).
    #[cfg(target_arch = "x86_64")]
    fn cast<U>(self) -> Mats<U> {
        let Mats { a, rsa, csa, b, rsb, c, rsc } = self;
        Mats { a: a.cast(), rsa, csa, b: b.cast(), rsb, c: c.cast(), rsc }
    }
}

/// The loop nest every build shares: `k` in blocks of [`KC`] (each block's sums added to C, the
/// first block's to `init`), rows in blocks of [`MC`], and each row block in strips of columns.
/// `strip(mc, kc, w, views, init)` computes the strip at the views' origin, at most `w` columns
/// wide, and returns how many columns it took.
///
/// # Safety
/// The extents asserted in [`gemm_with`] must hold for `t`, and `strip` must stay within the
/// rows, k range and columns it is given.
#[inline(always)]
unsafe fn blocks<T: Scalar>(
    m: usize,
    k: usize,
    n: usize,
    t: Mats<T>,
    init: Init<T>,
    mut strip: impl FnMut(usize, usize, usize, Mats<T>, Init<T>) -> usize,
) {
    if k == 0 {
        // SAFETY: the extents of C and of the bias row were asserted.
        unsafe { fill(m, n, t.c, t.rsc, init) };
        return;
    }
    let mut p0 = 0;
    while p0 < k {
        let kc = KC.min(k - p0);
        let blk = if p0 > 0 { Init::Keep } else { init };
        let mut i0 = 0;
        while i0 < m {
            let mc = MC.min(m - i0);
            let mut j = 0;
            while j < n {
                // SAFETY: rows i0..i0+mc, k range p0..p0+kc and columns j..n are inside the
                // asserted extents (and the bias row's).
                let (views, init) = unsafe { (t.at(i0, p0, j), blk.at(j)) };
                j += strip(mc, kc, n - j, views, init);
            }
            i0 += mc;
        }
        p0 += kc;
    }
}

/// Whether the AVX2 + FMA builds of the learner's kernels may run.
#[cfg(target_arch = "x86_64")]
#[inline]
pub fn has_avx2_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// Whether the AVX-512 build of the learner's kernels may run (twice AVX2's lanes per FMA).
#[cfg(target_arch = "x86_64")]
#[inline]
pub fn has_avx512() -> bool {
    std::arch::is_x86_feature_detected!("avx512f") && has_avx2_fma()
}

// Each build passes `blocks` a closure written in its own function: a closure is compiled with
// the target features of the function it is written in, not of the one it is inlined into. With
// the closure inside an `#[inline(always)]` helper the AVX2 build got no FMA, and every
// `mul_add` in its tiles was a call into libm (about 70% of a meta-step's time on a CPU
// without AVX-512, where this build is the one that runs).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gemm_avx2<T: Scalar>(m: usize, k: usize, n: usize, t: Mats<T>, init: Init<T>) {
    // SAFETY: forwarded from `gemm`; `strip` stays within what `blocks` offers it.
    unsafe { blocks(m, k, n, t, init, |mc, kc, w, t, acc| strip(mc, kc, w, t, acc)) }
}

/// The portable build of [`gemm`]'s loop nest.
///
/// # Safety
/// The bounds asserted in [`gemm`] must hold.
unsafe fn gemm_impl<T: Scalar>(m: usize, k: usize, n: usize, t: Mats<T>, init: Init<T>) {
    // SAFETY: forwarded from `gemm`; `strip` stays within what `blocks` offers it.
    unsafe { blocks(m, k, n, t, init, |mc, kc, w, t, acc| strip(mc, kc, w, t, acc)) }
}

/// One strip of the portable and AVX2 builds: at most `w` columns at the views' origin, in
/// two-register tile rows (f32 has 8 lanes per AVX register, f64 4); returns the columns taken.
///
/// # Safety
/// As [`blocks`]' `strip`: the views are valid for `mc` rows, `kc` of k and `w` columns.
#[inline(always)]
unsafe fn strip<T: Scalar>(mc: usize, kc: usize, w: usize, t: Mats<T>, acc: Init<T>) -> usize {
    let nr = if size_of::<T>() == 4 { 16 } else { 8 };
    // SAFETY (all): each call takes at most the `w` columns offered.
    unsafe {
        if w >= nr {
            if nr == 16 {
                rows::<T, 16, 16>(mc, kc, t, acc);
            } else {
                rows::<T, 8, 8>(mc, kc, t, acc);
            }
            nr
        } else if w >= 8 {
            rows::<T, 8, 8>(mc, kc, t, acc);
            8
        } else {
            // The last 1 to 7 columns (n = 27 or 1 at these shapes): 4-wide registers,
            // zero-padded past the last column.
            match w {
                1 => rows::<T, 4, 1>(mc, kc, t, acc),
                2 => rows::<T, 4, 2>(mc, kc, t, acc),
                3 => rows::<T, 4, 3>(mc, kc, t, acc),
                _ => rows::<T, 4, 4>(mc, kc, t, acc),
            }
            w.min(4)
        }
    }
}

/// `C = init` for `k = 0`.
///
/// # Safety
/// C's `m` rows of `n` and a bias row of `n` must be in range.
unsafe fn fill<T: Scalar>(m: usize, n: usize, c: *mut T, rsc: usize, init: Init<T>) {
    for i in 0..m {
        // SAFETY: row i of C has n elements in range, as has the bias row.
        unsafe {
            match init {
                Init::Zero => std::ptr::write_bytes(c.add(i * rsc), 0, n),
                Init::Keep => {}
                Init::Row(bias) => std::ptr::copy_nonoverlapping(bias, c.add(i * rsc), n),
            }
        }
    }
}

/// An `mc x W` strip of C (`W <= NR`), in tiles of [`MR`] rows and the rest.
///
/// # Safety
/// As [`tile`], for all `mc` rows.
#[inline(always)]
unsafe fn rows<T: Scalar, const NR: usize, const W: usize>(mc: usize, k: usize, t: Mats<T>, acc: Init<T>) {
    let mut i = 0;
    // SAFETY (all): forwarded, rows i..i+MR (or the remainder) are within mc.
    unsafe {
        while i + MR <= mc {
            tile::<T, MR, NR, W>(k, t.at(i, 0, 0), acc);
            i += MR;
        }
        let t = t.at(i, 0, 0);
        match mc - i {
            0 => {}
            1 => tile::<T, 1, NR, W>(k, t, acc),
            2 => tile::<T, 2, NR, W>(k, t, acc),
            3 => tile::<T, 3, NR, W>(k, t, acc),
            4 => tile::<T, 4, NR, W>(k, t, acc),
            _ => tile::<T, 5, NR, W>(k, t, acc),
        }
    }
}

/// One `R x W` tile (`W <= NR`) at the views' origin: `C[r][j] (+)= sum_p A[r][p] B[p][j]`,
/// the sums held in NR-wide registers (zero-padded past `width`).
///
/// # Safety
/// `a[r * rsa + p * csa]`, `b[p * rsb + j]`, `c[r * rsc + j]` must be valid for `r < R`,
/// `p < k`, `j < W`.
#[inline(always)]
unsafe fn tile<T: Scalar, const R: usize, const NR: usize, const W: usize>(k: usize, t: Mats<T>, init: Init<T>) {
    let Mats { a, rsa, csa, b, rsb, c, rsc } = t;
    let mut s = [[T::ZERO; NR]; R];
    for p in 0..k {
        // SAFETY: p < k and j < W, per the contract.
        let bv: [T; NR] = if W == NR {
            unsafe { std::ptr::read_unaligned(b.add(p * rsb) as *const [T; NR]) }
        } else {
            let mut v = [T::ZERO; NR];
            for (j, v) in v.iter_mut().enumerate().take(W) {
                *v = unsafe { *b.add(p * rsb + j) };
            }
            v
        };
        for (r, s) in s.iter_mut().enumerate() {
            let av = unsafe { *a.add(r * rsa + p * csa) };
            for (s, &bj) in s.iter_mut().zip(&bv) {
                *s = av.mul_add(bj, *s);
            }
        }
    }
    for (r, s) in s.iter().enumerate() {
        for (j, &v) in s.iter().enumerate().take(W) {
            // SAFETY: r < R, j < W (and a bias row covers the strip).
            unsafe {
                let cp = c.add(r * rsc + j);
                *cp = match init {
                    Init::Zero => v,
                    Init::Keep => *cp + v,
                    Init::Row(bias) => *bias.add(j) + v,
                };
            }
        }
    }
}

/// The AVX-512 build: the same loop nest and the same per-element FMA chains as
/// [`gemm_impl`] (so the same bits), with tiles of up to 4 zmm registers per row of C and the
/// last register of a row masked, so that any width (27, 8, 1) runs in one strip.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::any::TypeId;
    use std::arch::x86_64::*;

    use super::{Init, Mats, blocks};
    use crate::scalar::Scalar;

    /// Whether this build has a kernel for `T` (f32 and f64, the crate's two [`Scalar`]s; any
    /// other takes the portable path).
    pub(super) fn supports<T: 'static>() -> bool {
        TypeId::of::<T>() == TypeId::of::<f32>() || TypeId::of::<T>() == TypeId::of::<f64>()
    }

    /// As [`super::gemm`], for the types [`supports`] names.
    ///
    /// # Safety
    /// The CPU has AVX-512F, `supports::<T>()`, and the bounds asserted in [`super::gemm`] hold.
    pub(super) unsafe fn gemm<T: Scalar>(m: usize, k: usize, n: usize, t: Mats<T>, init: Init<T>) {
        // SAFETY (both): T is the type named, so the casts are identities; forwarded contract.
        if TypeId::of::<T>() == TypeId::of::<f32>() {
            unsafe { F32::nest(m, k, n, t.cast(), init.cast()) }
        } else if TypeId::of::<T>() == TypeId::of::<f64>() {
            unsafe { F64::nest(m, k, n, t.cast(), init.cast()) }
        } else {
            unreachable!("callers check `supports::<T>()`")
        }
    }

    /// One zmm register's worth of a scalar type, and the operations the kernel needs.
    trait Lanes: Copy {
        type E: Scalar;
        type V: Copy;
        type M: Copy;
        const L: usize;
        /// The mask of the first `w` lanes (`w <= L`).
        fn mask(w: usize) -> Self::M;
        unsafe fn zero() -> Self::V;
        unsafe fn load(m: Self::M, p: *const Self::E) -> Self::V;
        unsafe fn splat(p: *const Self::E) -> Self::V;
        unsafe fn fma(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
        unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
        unsafe fn store(p: *mut Self::E, m: Self::M, v: Self::V);
    }

    #[derive(Clone, Copy)]
    struct F32;
    #[derive(Clone, Copy)]
    struct F64;

    /// `impl Lanes` for one type from its intrinsics.
    macro_rules! lanes {
        ($s:ident, $e:ty, $v:ty, $m:ty, $l:literal, $zero:ident, $load:ident, $splat:ident, $fma:ident, $add:ident, $store:ident) => {
            // SAFETY (all methods): called only from `avx512f` functions; masked loads and
            // stores touch only the masked-in lanes (masked-out lanes never fault), which the
            // callers keep in range.
            impl Lanes for $s {
                type E = $e;
                type V = $v;
                type M = $m;
                const L: usize = $l;
                #[inline(always)]
                fn mask(w: usize) -> $m {
                    ((1u32 << w) - 1) as $m
                }
                #[inline(always)]
                unsafe fn zero() -> $v {
                    unsafe { $zero() }
                }
                #[inline(always)]
                unsafe fn load(m: $m, p: *const $e) -> $v {
                    unsafe { $load(m, p) }
                }
                #[inline(always)]
                unsafe fn splat(p: *const $e) -> $v {
                    unsafe { $splat(*p) }
                }
                #[inline(always)]
                unsafe fn fma(a: $v, b: $v, c: $v) -> $v {
                    unsafe { $fma(a, b, c) }
                }
                #[inline(always)]
                unsafe fn add(a: $v, b: $v) -> $v {
                    unsafe { $add(a, b) }
                }
                #[inline(always)]
                unsafe fn store(p: *mut $e, m: $m, v: $v) {
                    unsafe { $store(p, m, v) }
                }
            }
        };
    }
    #[rustfmt::skip]
    lanes!(F32, f32, __m512, __mmask16, 16, _mm512_setzero_ps, _mm512_maskz_loadu_ps, _mm512_set1_ps,
        _mm512_fmadd_ps, _mm512_add_ps, _mm512_mask_storeu_ps);
    #[rustfmt::skip]
    lanes!(F64, f64, __m512d, __mmask8, 8, _mm512_setzero_pd, _mm512_maskz_loadu_pd, _mm512_set1_pd,
        _mm512_fmadd_pd, _mm512_add_pd, _mm512_mask_storeu_pd);

    trait Nest: Lanes {
        #[target_feature(enable = "avx512f")]
        unsafe fn nest(m: usize, k: usize, n: usize, t: Mats<Self::E>, init: Init<Self::E>) {
            let l = Self::L;
            // SAFETY (all strips): `blocks` hands each strip views within the asserted extents;
            // a strip takes at most 4 registers of the `w` columns it is offered.
            unsafe {
                blocks(m, k, n, t, init, |mc, kc, w, t, acc| {
                    // Up to 4 registers per row; the last one masked to the strip's width.
                    let width = w.min(4 * l);
                    let regs = width.div_ceil(l);
                    let tail = Self::mask(width - (regs - 1) * l);
                    // Rows per tile: about 24 accumulators, leaving registers for B.
                    match regs {
                        4 => rows::<Self, 4, 6>(mc, kc, t, acc, tail),
                        3 => rows::<Self, 3, 8>(mc, kc, t, acc, tail),
                        2 => rows::<Self, 2, 12>(mc, kc, t, acc, tail),
                        _ => rows::<Self, 1, 12>(mc, kc, t, acc, tail),
                    }
                    width
                })
            }
        }
    }
    impl Nest for F32 {}
    impl Nest for F64 {}

    /// An `mc`-row strip of `V` registers per row, in tiles of `R` rows and the rest.
    ///
    /// # Safety
    /// As [`tile`], for all `mc` rows.
    #[inline(always)]
    unsafe fn rows<S: Lanes, const V: usize, const R: usize>(
        mc: usize,
        k: usize,
        t: Mats<S::E>,
        acc: Init<S::E>,
        tail: S::M,
    ) {
        let mut i = 0;
        // SAFETY (all): forwarded; rows i..i+R (or the remainder) are within mc.
        unsafe {
            while i + R <= mc {
                tile::<S, V, R>(k, t, i, acc, tail);
                i += R;
            }
            macro_rules! rest {
                ($($r:literal)*) => {
                    match mc - i {
                        0 => {}
                        $($r => tile::<S, V, $r>(k, t, i, acc, tail),)*
                        _ => unreachable!("the remainder is below R <= 12"),
                    }
                };
            }
            rest!(1 2 3 4 5 6 7 8 9 10 11);
        }
    }

    /// Rows `i..i + R` of the strip: `C[r][j] (+)= sum_p A[r][p] B[p][j]`, one FMA chain per
    /// element in `p` order, held in registers across the k loop.
    ///
    /// # Safety
    /// The strip's A rows `i..i + R` over `k`, its B rows over `k` and its C rows must be in
    /// range for the strip's width (`V - 1` full registers and the `tail` lanes).
    #[inline(always)]
    unsafe fn tile<S: Lanes, const V: usize, const R: usize>(
        k: usize,
        t: Mats<S::E>,
        i: usize,
        init: Init<S::E>,
        tail: S::M,
    ) {
        let full = S::mask(S::L);
        let mask = |v: usize| if v + 1 == V { tail } else { full };
        // SAFETY (all): in range per the contract; the caller has AVX-512F.
        unsafe {
            let a = t.a.add(i * t.rsa);
            let c = t.c.add(i * t.rsc);
            let mut s = [[S::zero(); V]; R];
            for p in 0..k {
                let bp = t.b.add(p * t.rsb);
                let mut bv = [S::zero(); V];
                for (v, x) in bv.iter_mut().enumerate() {
                    *x = S::load(mask(v), bp.add(v * S::L));
                }
                for (r, s) in s.iter_mut().enumerate() {
                    let av = S::splat(a.add(r * t.rsa + p * t.csa));
                    for (s, &b) in s.iter_mut().zip(&bv) {
                        *s = S::fma(av, b, *s);
                    }
                }
            }
            for (r, s) in s.iter().enumerate() {
                for (v, &x) in s.iter().enumerate() {
                    let cp = c.add(r * t.rsc + v * S::L);
                    let out = match init {
                        Init::Zero => x,
                        Init::Keep => S::add(S::load(mask(v), cp), x),
                        Init::Row(bias) => S::add(S::load(mask(v), bias.add(v * S::L)), x),
                    };
                    S::store(cp, mask(v), out);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[allow(clippy::too_many_arguments)]
    fn naive(m: usize, k: usize, n: usize, a: &[f64], rsa: usize, csa: usize, b: &[f64], c: &mut [f64]) {
        for i in 0..m {
            for j in 0..n {
                let mut s = 0.0;
                for p in 0..k {
                    s += a[i * rsa + p * csa] * b[p * n + j];
                }
                c[i * n + j] += s;
            }
        }
    }

    /// Row-major A (k columns), B and C (n columns).
    fn views<T>(a: &[T], k: usize, b: &[T], n: usize, c: &mut [T]) -> Mats<T> {
        Mats { a: a.as_ptr(), rsa: k, csa: 1, b: b.as_ptr(), rsb: n, c: c.as_mut_ptr(), rsc: n }
    }

    fn data(len: usize, seed: u64) -> Vec<f64> {
        let mut rng = metahrl_core::rng::Rng::new(seed);
        (0..len).map(|_| rng.normal()).collect()
    }

    #[test]
    fn matches_naive_products_for_every_tile_shape() {
        for &(m, k, n) in &[(1, 1, 1), (7, 3, 27), (64, 64, 64), (13, 300, 9), (64, 600, 27), (100, 5, 1), (5, 0, 4)] {
            let b = data(k * n, 2);
            let c0 = data(m * n, 3);
            // A row-major and A transposed (as dZ^T is read).
            for (rsa, csa) in [(k, 1), (1, m)] {
                let a = data(m * k, 1);
                let mut want = c0.clone();
                naive(m, k, n, &a, rsa, csa, &b, &mut want);
                let mut got = c0.clone();
                gemm(m, k, n, &a, rsa, csa, &b, n, &mut got, n, true);
                let err = want.iter().zip(&got).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
                assert!(err < 1e-12, "{m}x{k}x{n} ({rsa},{csa}): {err}");
                let mut fresh = vec![f64::NAN; m * n];
                gemm(m, k, n, &a, rsa, csa, &b, n, &mut fresh, n, false);
                let mut want = vec![0.0; m * n];
                naive(m, k, n, &a, rsa, csa, &b, &mut want);
                let err = want.iter().zip(&fresh).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
                assert!(err < 1e-12, "overwrite {m}x{k}x{n}: {err}");
            }
        }
    }

    /// Every build (portable, AVX2, AVX-512, whichever the CPU has) gives the same bits, for
    /// every initialisation, at widths that exercise each register tile and mask, row
    /// remainders 1 to 11 and k over more than one block.
    #[test]
    fn every_build_agrees_bit_for_bit() {
        fn check<T: Scalar + PartialEq>(cast: fn(f64) -> T) {
            let shapes = [(70, 300, 27), (23, 64, 64), (13, 5, 1), (35, 520, 8), (9, 64, 70), (64, 4000, 16)];
            for &(m, k, n) in &shapes {
                let a: Vec<T> = data(m * k, 4).into_iter().map(cast).collect();
                let b: Vec<T> = data(k * n, 5).into_iter().map(cast).collect();
                let bias: Vec<T> = data(n, 6).into_iter().map(cast).collect();
                let c0: Vec<T> = data(m * n, 7).into_iter().map(cast).collect();
                for init in [Init::Zero, Init::Keep, Init::Row(bias.as_ptr())] {
                    let mut builds: Vec<Vec<T>> = Vec::new();
                    let mut portable = c0.clone();
                    // SAFETY (all): the extents match the asserts in `gemm`; each SIMD build
                    // runs only where the CPU has its features.
                    unsafe { gemm_impl(m, k, n, views(&a, k, &b, n, &mut portable), init) };
                    builds.push(portable);
                    #[cfg(target_arch = "x86_64")]
                    if has_avx2_fma() {
                        let mut c = c0.clone();
                        unsafe { gemm_avx2(m, k, n, views(&a, k, &b, n, &mut c), init) };
                        builds.push(c);
                    }
                    #[cfg(target_arch = "x86_64")]
                    if has_avx512() {
                        let mut c = c0.clone();
                        unsafe { avx512::gemm(m, k, n, views(&a, k, &b, n, &mut c), init) };
                        builds.push(c);
                    }
                    for (x, build) in builds.iter().enumerate().skip(1) {
                        assert!(
                            build.iter().zip(&builds[0]).all(|(x, y)| x == y),
                            "{m}x{k}x{n}: build {x} differs from the portable one"
                        );
                    }
                }
                // The bias row gives the bits of filling C with it and accumulating.
                let mut filled: Vec<T> = (0..m).flat_map(|_| bias.iter().copied()).collect();
                gemm(m, k, n, &a, k, 1, &b, n, &mut filled, n, true);
                let mut biased = c0.clone();
                gemm_bias(m, k, n, &a, k, 1, &b, n, &bias, &mut biased, n);
                assert!(filled.iter().zip(&biased).all(|(x, y)| x == y), "{m}x{k}x{n}: bias");
            }
        }
        check::<f32>(|x| x as f32);
        check::<f64>(|x| x);
    }

    #[test]
    fn bias_rows_match_naive_products() {
        let (m, k, n) = (17, 40, 27);
        let (a, b, bias) = (data(m * k, 1), data(k * n, 2), data(n, 3));
        let mut want: Vec<f64> = (0..m).flat_map(|_| bias.iter().copied()).collect();
        naive(m, k, n, &a, k, 1, &b, &mut want);
        let mut got = vec![f64::NAN; m * n];
        gemm_bias(m, k, n, &a, k, 1, &b, n, &bias, &mut got, n);
        let err = want.iter().zip(&got).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        assert!(err < 1e-12, "{err}");
        let mut empty = vec![f64::NAN; m * n];
        gemm_bias(m, 0, n, &a, k, 1, &b, n, &bias, &mut empty, n);
        assert!(empty.chunks_exact(n).all(|row| row == bias.as_slice()), "k = 0 leaves the bias");
    }
}
