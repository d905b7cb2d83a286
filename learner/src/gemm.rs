//! The learner's matrix products `C (+)= A B`, written for its shapes: B and C row-major, A by
//! strides (so `dZ^T` needs no copy), k, m and n from 1 to a few thousand.
//!
//! Why not a BLAS-style library: at PPO's shapes (64 x 64 weights, minibatches of 64) a general
//! kernel spends a third of its time packing panels and filling padded tiles; here B rows are
//! read in place, A elements are broadcast straight from memory, and a 6 x 16 (f32) or 6 x 8
//! (f64) tile of C lives in registers across the whole k loop.
//!
//! Every element of C is one fused multiply-add chain over `p = 0..k` in order (`k` split into
//! blocks of [`KC`], each block's sum added to C), so the result does not depend on the CPU:
//! with AVX2 + FMA the same code is compiled for those units; without them `mul_add` is the
//! correctly rounded libm `fma` (slow, identical bits).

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
    if m == 0 || n == 0 {
        return;
    }
    // The kernel reads through raw pointers; these bounds keep every access in range.
    if k > 0 {
        assert!(a.len() > (m - 1) * rsa + (k - 1) * csa, "gemm: A too short");
        assert!(b.len() >= (k - 1) * rsb + n, "gemm: B too short");
    }
    assert!(c.len() >= (m - 1) * rsc + n, "gemm: C too short");
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU has AVX2 and FMA (checked); bounds asserted above.
        unsafe { gemm_avx2(m, k, n, a, rsa, csa, b, rsb, c, rsc, accumulate) };
        return;
    }
    // SAFETY: bounds asserted above.
    unsafe { gemm_impl(m, k, n, a, rsa, csa, b, rsb, c, rsc, accumulate) };
}

/// Whether the AVX2 + FMA builds of the learner's kernels may run.
#[cfg(target_arch = "x86_64")]
#[inline]
pub fn has_avx2_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_avx2<T: Scalar>(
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
    // SAFETY: forwarded from `gemm`.
    unsafe { gemm_impl(m, k, n, a, rsa, csa, b, rsb, c, rsc, accumulate) }
}

/// The portable loop nest of [`gemm`] (also the AVX2 build's body).
///
/// # Safety
/// The bounds asserted in [`gemm`] must hold.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_impl<T: Scalar>(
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
    let (a, b, c) = (a.as_ptr(), b.as_ptr(), c.as_mut_ptr());
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                // SAFETY: row i of C has n elements in range.
                unsafe { std::ptr::write_bytes(c.add(i * rsc), 0, n) };
            }
        }
        return;
    }
    // f32 has 8 lanes per AVX register, f64 4: a tile row is two registers either way.
    let nr = if size_of::<T>() == 4 { 16 } else { 8 };
    let mut p0 = 0;
    while p0 < k {
        let kc = KC.min(k - p0);
        let acc = accumulate || p0 > 0;
        let mut i0 = 0;
        while i0 < m {
            let mc = MC.min(m - i0);
            let mut j = 0;
            while j < n {
                let w = n - j;
                // SAFETY (all tiles): rows i0..i0+mc, columns j..j+width, k range p0..p0+kc are
                // inside the asserted extents of A, B and C.
                let (bp, cp) = unsafe { (b.add(p0 * rsb + j), c.add(i0 * rsc + j)) };
                let ap = unsafe { a.add(i0 * rsa + p0 * csa) };
                let width = if w >= nr {
                    if nr == 16 {
                        unsafe { rows::<T, 16, 16>(mc, kc, ap, rsa, csa, bp, rsb, cp, rsc, acc) };
                    } else {
                        unsafe { rows::<T, 8, 8>(mc, kc, ap, rsa, csa, bp, rsb, cp, rsc, acc) };
                    }
                    nr
                } else if w >= 8 {
                    unsafe { rows::<T, 8, 8>(mc, kc, ap, rsa, csa, bp, rsb, cp, rsc, acc) };
                    8
                } else {
                    // The last 1 to 7 columns (n = 27 or 1 at these shapes): 4-wide registers,
                    // zero-padded past the last column.
                    let (x, y) = (mc, kc);
                    unsafe {
                        match w {
                            1 => rows::<T, 4, 1>(x, y, ap, rsa, csa, bp, rsb, cp, rsc, acc),
                            2 => rows::<T, 4, 2>(x, y, ap, rsa, csa, bp, rsb, cp, rsc, acc),
                            3 => rows::<T, 4, 3>(x, y, ap, rsa, csa, bp, rsb, cp, rsc, acc),
                            _ => rows::<T, 4, 4>(x, y, ap, rsa, csa, bp, rsb, cp, rsc, acc),
                        }
                    }
                    w.min(4)
                };
                j += width;
            }
            i0 += mc;
        }
        p0 += kc;
    }
}

/// An `mc x W` strip of C (`W <= NR`), in tiles of [`MR`] rows and the rest.
///
/// # Safety
/// As [`tile`], for all `mc` rows.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn rows<T: Scalar, const NR: usize, const W: usize>(
    mc: usize,
    k: usize,
    a: *const T,
    rsa: usize,
    csa: usize,
    b: *const T,
    rsb: usize,
    c: *mut T,
    rsc: usize,
    acc: bool,
) {
    let mut i = 0;
    // SAFETY (all): forwarded, rows i..i+MR (or the remainder) are within mc.
    unsafe {
        while i + MR <= mc {
            tile::<T, MR, NR, W>(k, a.add(i * rsa), rsa, csa, b, rsb, c.add(i * rsc), rsc, acc);
            i += MR;
        }
        let (a, c) = (a.add(i * rsa), c.add(i * rsc));
        match mc - i {
            0 => {}
            1 => tile::<T, 1, NR, W>(k, a, rsa, csa, b, rsb, c, rsc, acc),
            2 => tile::<T, 2, NR, W>(k, a, rsa, csa, b, rsb, c, rsc, acc),
            3 => tile::<T, 3, NR, W>(k, a, rsa, csa, b, rsb, c, rsc, acc),
            4 => tile::<T, 4, NR, W>(k, a, rsa, csa, b, rsb, c, rsc, acc),
            _ => tile::<T, 5, NR, W>(k, a, rsa, csa, b, rsb, c, rsc, acc),
        }
    }
}

/// One `R x W` tile (`W <= NR`): `C[r][j] (+)= sum_p A[r][p] B[p][j]`, the sums held
/// in NR-wide registers (zero-padded past `width`).
///
/// # Safety
/// `a[r * rsa + p * csa]`, `b[p * rsb + j]`, `c[r * rsc + j]` must be valid for `r < R`,
/// `p < k`, `j < W`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tile<T: Scalar, const R: usize, const NR: usize, const W: usize>(
    k: usize,
    a: *const T,
    rsa: usize,
    csa: usize,
    b: *const T,
    rsb: usize,
    c: *mut T,
    rsc: usize,
    acc: bool,
) {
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
            // SAFETY: r < R, j < NR.
            unsafe {
                let cp = c.add(r * rsc + j);
                *cp = if acc { *cp + v } else { v };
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

    /// The AVX2 build and the portable build give the same bits.
    #[test]
    fn simd_and_portable_builds_agree_bit_for_bit() {
        let (m, k, n) = (70, 300, 27);
        let a: Vec<f32> = data(m * k, 4).iter().map(|&x| x as f32).collect();
        let b: Vec<f32> = data(k * n, 5).iter().map(|&x| x as f32).collect();
        let mut fast = vec![0.5f32; m * n];
        let mut portable = fast.clone();
        gemm(m, k, n, &a, k, 1, &b, n, &mut fast, n, true);
        // SAFETY: the extents match the asserts in `gemm`.
        unsafe { gemm_impl(m, k, n, &a, k, 1, &b, n, &mut portable, n, true) };
        assert!(fast.iter().zip(&portable).all(|(x, y)| x.to_bits() == y.to_bits()));
    }
}
