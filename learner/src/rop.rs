//! Exact Hessian-vector products of a loss linear in the log-probabilities,
//! `L(theta) = sum_i w_i log pi(a_i | s_i)` with fixed weights `w` (MAML's inner loss, `w = -A / n`),
//! by Pearlmutter's R-operator: `H v = d/dr grad L(theta + r v)` at `r = 0`, carried through the
//! same forward and backward passes as the gradient ([`crate::nn`]), one tangent per quantity
//! (written `R(x)`). It reads the primal quantities the last forward and backward pass left on
//! the tape, so with them at hand it costs about two gradient passes of arithmetic and has no step
//! size: exact to rounding in f32 as in f64.
//!
//! Per layer `Z = A W^T + b`, `A' = tanh(Z)`:
//! forward `R(Z) = R(A) W^T + A V^T + v_b`, `R(A') = (1 - A'^2) R(Z)` (`R(A) = 0` for the input);
//! backward `R(dW) = R(dZ)^T A + dZ^T R(A)`, `R(db) = colsum R(dZ)`, `R(dA) = R(dZ) W + dZ V`,
//! `R(dZ_below) = R(dA) (1 - A^2) - 2 dA A R(A)`, where `V`, `v_b` are the direction's parts.

use metahrl_core::policy::Head;

use crate::gemm::{gemm, gemm_bias};
use crate::nn::{PolicySpec, PolicyTape, simd_dispatch, transpose};
use crate::scalar::Scalar;

/// Tangent buffers, reused across calls.
#[derive(Debug, Clone, Default)]
pub struct RopScratch<T> {
    /// `r_out[l]`: the tangent of layer `l`'s output (after tanh if hidden), `n x n_out`.
    r_out: Vec<Vec<T>>,
    rdz: Vec<T>,
    rda: Vec<T>,
    wt: Vec<T>,
}

/// `H v` (added to `hv`) of `sum_i w[i] log pi(a_i | s_i)` at `theta`, where `tape` holds the
/// forward ([`crate::nn::policy_log_prob`]) and backward ([`crate::nn::policy_backward`], with
/// `d_logp = w` and no entropy term) passes at `theta`.
pub fn policy_log_prob_hvp<T: Scalar>(
    spec: &PolicySpec,
    theta: &[T],
    tape: &PolicyTape<T>,
    w: &[T],
    v: &[T],
    s: &mut RopScratch<T>,
    hv: &mut [T],
) {
    simd_dispatch!(
        fn hvp_simd<T>(
            spec: &PolicySpec,
            theta: &[T],
            tape: &PolicyTape<T>,
            w: &[T],
            v: &[T],
            s: &mut RopScratch<T>,
            hv: &mut [T],
        ) -> () {
            hvp_impl(spec, theta, tape, w, v, s, hv)
        }
    )
}

#[inline(always)]
fn hvp_impl<T: Scalar>(
    spec: &PolicySpec,
    theta: &[T],
    tape: &PolicyTape<T>,
    w: &[T],
    v: &[T],
    s: &mut RopScratch<T>,
    hv: &mut [T],
) {
    let shape = &spec.shape;
    let mlp = &tape.mlp;
    let n = mlp.n;
    let n_mlp = shape.n_params();
    let layers: Vec<_> = shape.layers().collect();
    let n_layers = layers.len();
    debug_assert_eq!(mlp.dz.len(), n_layers, "the tape must hold a backward pass");

    // Forward tangent.
    s.r_out.resize_with(n_layers, Vec::new);
    for (i, l) in layers.iter().enumerate() {
        let (below, here) = s.r_out.split_at_mut(i);
        let rz = &mut here[0];
        // Every element is overwritten by the first product.
        rz.resize(n * l.n_out, T::ZERO);
        let vb = &v[l.b..l.b + l.n_out];
        transpose(&v[l.w..l.w + l.n_in * l.n_out], l.n_out, l.n_in, &mut s.wt);
        gemm_bias(n, l.n_in, l.n_out, &mlp.acts[i], l.n_in, 1, &s.wt, l.n_out, vb, rz, l.n_out);
        if i > 0 {
            transpose(&theta[l.w..l.w + l.n_in * l.n_out], l.n_out, l.n_in, &mut s.wt);
            gemm(n, l.n_in, l.n_out, &below[i - 1], l.n_in, 1, &s.wt, l.n_out, rz, l.n_out, true);
        }
        if i + 1 < n_layers {
            for (r, &y) in rz.iter_mut().zip(&mlp.acts[i + 1]) {
                *r *= T::ONE - y * y;
            }
        }
    }

    // The head: R(d loss / d output) into `rdz`, and the log-std block of `H v`.
    let r_mean = &s.r_out[n_layers - 1];
    s.rdz.clear();
    match spec.head {
        Head::Gaussian { act_dim } => {
            let log_std = &theta[n_mlp..n_mlp + act_dim];
            let v_ls = &v[n_mlp..n_mlp + act_dim];
            let inv_std: Vec<T> = log_std.iter().map(|&ls| (-ls).exp()).collect();
            let hv_ls = &mut hv[n_mlp..n_mlp + act_dim];
            let two = T::from_f64(2.0);
            for ((zs, rm), &wi) in tape.aux.chunks_exact(act_dim).zip(r_mean.chunks_exact(act_dim)).zip(w) {
                for d in 0..act_dim {
                    // z = (a - mean) / std: R(z) = -R(mean) / std - z R(log_std).
                    let (z, is, vl) = (zs[d], inv_std[d], v_ls[d]);
                    let rz = -rm[d] * is - z * vl;
                    // d/d mean = w z / std; d/d log_std = w (z^2 - 1).
                    s.rdz.push(wi * is * (rz - z * vl));
                    hv_ls[d] += wi * two * z * rz;
                }
            }
        }
        Head::Categorical { n: k } => {
            // d/d logit_j = w (1[j = a] - p_j): R = -w R(p_j), R(p_j) = p_j (R(l_j) - sum p R(l)).
            for ((probs, rl), &wi) in tape.aux.chunks_exact(k).zip(r_mean.chunks_exact(k)).zip(w) {
                let mean_rl = probs.iter().zip(rl).fold(T::ZERO, |acc, (&p, &r)| acc + p * r);
                for (&p, &r) in probs.iter().zip(rl) {
                    s.rdz.push(-wi * p * (r - mean_rl));
                }
            }
        }
    }

    // Backward tangent.
    for (i, l) in layers.iter().enumerate().rev() {
        let a = &mlp.acts[i];
        let gw = &mut hv[l.w..l.w + l.n_in * l.n_out];
        gemm(l.n_out, n, l.n_in, &s.rdz, 1, l.n_out, a, l.n_in, gw, l.n_in, true);
        if i > 0 {
            gemm(l.n_out, n, l.n_in, &mlp.dz[i], 1, l.n_out, &s.r_out[i - 1], l.n_in, gw, l.n_in, true);
        }
        let gb = &mut hv[l.b..l.b + l.n_out];
        for row in s.rdz.chunks_exact(l.n_out) {
            for (g, &d) in gb.iter_mut().zip(row) {
                *g += d;
            }
        }
        if i == 0 {
            break;
        }
        // Overwritten by the first product (accumulate = false).
        s.rda.resize(n * l.n_in, T::ZERO);
        gemm(n, l.n_out, l.n_in, &s.rdz, l.n_out, 1, &theta[l.w..], l.n_in, &mut s.rda, l.n_in, false);
        gemm(n, l.n_out, l.n_in, &mlp.dz[i], l.n_out, 1, &v[l.w..], l.n_in, &mut s.rda, l.n_in, true);
        let two = T::from_f64(2.0);
        s.rdz.clear();
        s.rdz.extend(
            s.rda
                .iter()
                .zip(a)
                .zip(&mlp.da[i])
                .zip(&s.r_out[i - 1])
                .map(|(((&rda, &y), &da), &ry)| rda * (T::ONE - y * y) - two * da * y * ry),
        );
    }
}
