//! Networks with backward passes over flat parameter vectors, batched as GEMMs.
//!
//! Layout is core's ([`metahrl_core::policy`]): per layer `W` (out x in, row-major) then `b`;
//! a Gaussian policy's `log_std` follows its MLP weights. Batches are row-major `n x dim`.
//! Forward: `Z = A W^T + b` (hidden layers tanh, output linear). Backward accumulates
//! `dW += dZ^T A`, `db += colsum dZ`, `dA = dZ W`, `dZ_prev = dA * (1 - A^2)`.

use metahrl_core::policy::{HALF_LN_2PI, Head, MlpShape, PolicyNet};

use crate::gemm::{gemm, gemm_bias};
use crate::scalar::Scalar;

/// Activations of one batched forward pass, kept for the backward pass (and the backward
/// pass's intermediates, kept for the R-operator of `rop.rs`); reused across calls so the
/// training loop allocates only when the batch grows.
#[derive(Debug, Clone, Default)]
pub struct MlpTape<T> {
    pub(crate) n: usize,
    /// `acts[0]` is the input, `acts[l + 1]` the output of layer `l` (after tanh if hidden).
    pub(crate) acts: Vec<Vec<T>>,
    /// `dz[l]`: d loss / d pre-activation of layer `l` (`n x n_out`), from the last backward.
    pub(crate) dz: Vec<Vec<T>>,
    /// `da[l]`, `l >= 1`: d loss / d input of layer `l` (`n x n_in`), before the tanh factor.
    pub(crate) da: Vec<Vec<T>>,
    /// One layer's `W^T` (`n_in x n_out`), so the forward product reads B by rows.
    wt: Vec<T>,
}

impl<T: Scalar> MlpTape<T> {
    pub fn new() -> Self {
        MlpTape { n: 0, acts: Vec::new(), dz: Vec::new(), da: Vec::new(), wt: Vec::new() }
    }

    /// The output of the last forward pass (`n x out`).
    pub fn output(&self) -> &[T] {
        self.acts.last().map(|v| v.as_slice()).unwrap_or(&[])
    }

    pub fn batch(&self) -> usize {
        self.n
    }
}

/// Runs `$body` compiled for AVX-512 or AVX2 + FMA where the CPU has them. Only the instruction
/// selection differs: Rust never contracts `a * b + c` on its own, and the one explicit FMA
/// ([`crate::gemm`]) is correctly rounded on every path, so the results are the same bits.
macro_rules! simd_dispatch {
    (fn $name:ident<$t:ident>($($arg:ident: $ty:ty),* $(,)?) -> $ret:ty $body:block) => {
        {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn $name<$t: Scalar>($($arg: $ty),*) -> $ret $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx2,fma")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn wide<$t: Scalar>($($arg: $ty),*) -> $ret $body
            #[cfg(target_arch = "x86_64")]
            if crate::gemm::has_avx512() {
                // SAFETY: the CPU has AVX-512F, AVX2 and FMA, checked just above.
                return unsafe { wide::<$t>($($arg),*) };
            }
            #[cfg(target_arch = "x86_64")]
            if crate::gemm::has_avx2_fma() {
                // SAFETY: the CPU has AVX2 and FMA, checked just above.
                return unsafe { $name::<$t>($($arg),*) };
            }
            $body
        }
    };
}
pub(crate) use simd_dispatch;

/// Batched forward pass: `input` is `n x shape.input()`; returns `n x shape.output()`.
pub fn mlp_forward<'t, T: Scalar>(
    shape: &MlpShape,
    params: &[T],
    input: &[T],
    n: usize,
    tape: &'t mut MlpTape<T>,
) -> &'t [T] {
    forward_dispatch(shape, params, input, n, tape);
    tape.output()
}

fn forward_dispatch<T: Scalar>(shape: &MlpShape, params: &[T], input: &[T], n: usize, tape: &mut MlpTape<T>) {
    simd_dispatch!(
        fn forward_simd<T>(shape: &MlpShape, params: &[T], input: &[T], n: usize, tape: &mut MlpTape<T>) -> () {
            forward_impl(shape, params, input, n, tape)
        }
    )
}

#[inline(always)]
fn forward_impl<T: Scalar>(shape: &MlpShape, params: &[T], input: &[T], n: usize, tape: &mut MlpTape<T>) {
    debug_assert_eq!(input.len(), n * shape.input());
    debug_assert!(params.len() >= shape.n_params());
    let n_layers = shape.sizes.len() - 1;
    tape.n = n;
    tape.acts.resize_with(n_layers + 1, Vec::new);
    tape.acts[0].clear();
    tape.acts[0].extend_from_slice(input);
    for (i, l) in shape.layers().enumerate() {
        let (head, tail) = tape.acts.split_at_mut(i + 1);
        let (x, z) = (&head[i], &mut tail[0]);
        // Every element is overwritten: resizing keeps a reused buffer's contents unzeroed.
        z.resize(n * l.n_out, T::ZERO);
        let b = &params[l.b..l.b + l.n_out];
        transpose(&params[l.w..l.w + l.n_in * l.n_out], l.n_out, l.n_in, &mut tape.wt);
        gemm_bias(n, l.n_in, l.n_out, x, l.n_in, 1, &tape.wt, l.n_out, b, z, l.n_out);
        if i + 1 < n_layers {
            z.iter_mut().for_each(|v| *v = v.tanh());
        }
    }
}

/// `out = W^T` for `W` rows x cols, row-major.
#[inline(always)]
pub(crate) fn transpose<T: Scalar>(w: &[T], rows: usize, cols: usize, out: &mut Vec<T>) {
    // Every element is overwritten; a reused buffer is not zeroed first. PPO transposes each
    // layer once per minibatch, so this loop is on its hot path: rows of W are read in order,
    // and blocks of 8 rows keep the scattered writes within a few cache lines.
    out.resize(rows * cols, T::ZERO);
    let w = &w[..rows * cols];
    for r0 in (0..rows).step_by(8) {
        let r1 = (r0 + 8).min(rows);
        for c in 0..cols {
            let dst = &mut out[c * rows + r0..c * rows + r1];
            for (d, r) in dst.iter_mut().zip(r0..r1) {
                *d = w[r * cols + c];
            }
        }
    }
}

/// Backward pass of the last [`mlp_forward`] on `tape`: `grad += d loss / d params` given
/// `d_out = d loss / d output` (`n x out`).
pub fn mlp_backward<T: Scalar>(shape: &MlpShape, params: &[T], tape: &mut MlpTape<T>, d_out: &[T], grad: &mut [T]) {
    simd_dispatch!(
        fn backward_simd<T>(shape: &MlpShape, params: &[T], tape: &mut MlpTape<T>, d_out: &[T], grad: &mut [T]) -> () {
            backward_impl(shape, params, tape, d_out, grad)
        }
    )
}

#[inline(always)]
fn backward_impl<T: Scalar>(shape: &MlpShape, params: &[T], tape: &mut MlpTape<T>, d_out: &[T], grad: &mut [T]) {
    let n = tape.n;
    debug_assert_eq!(d_out.len(), n * shape.output());
    let n_layers = shape.sizes.len() - 1;
    tape.dz.resize_with(n_layers, Vec::new);
    tape.da.resize_with(n_layers, Vec::new);
    tape.dz[n_layers - 1].clear();
    tape.dz[n_layers - 1].extend_from_slice(d_out);
    for (i, l) in shape.layers().enumerate().collect::<Vec<_>>().into_iter().rev() {
        let a = &tape.acts[i];
        let dz = &tape.dz[i];
        let gw = &mut grad[l.w..l.w + l.n_in * l.n_out];
        // dW += dZ^T A: A of the product is dZ read column-wise.
        gemm(l.n_out, n, l.n_in, dz, 1, l.n_out, a, l.n_in, gw, l.n_in, true);
        let gb = &mut grad[l.b..l.b + l.n_out];
        for row in dz.chunks_exact(l.n_out) {
            for (g, &d) in gb.iter_mut().zip(row) {
                *g += d;
            }
        }
        if i == 0 {
            break;
        }
        let w = &params[l.w..l.w + l.n_in * l.n_out];
        let da = &mut tape.da[i];
        // Overwritten by the product (accumulate = false).
        da.resize(n * l.n_in, T::ZERO);
        gemm(n, l.n_out, l.n_in, dz, l.n_out, 1, w, l.n_in, da, l.n_in, false);
        // Through tanh: the activation `a` is the tanh output of the layer below.
        let (dz_below, da) = (&mut tape.dz[i - 1], &tape.da[i]);
        dz_below.clear();
        dz_below.extend(da.iter().zip(a).map(|(&d, &y)| d * (T::ONE - y * y)));
    }
}

/// A policy network's structure (the weights are a separate flat vector).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PolicySpec {
    pub shape: MlpShape,
    pub head: Head,
}

impl PolicySpec {
    pub fn n_params(&self) -> usize {
        PolicyNet::n_params(&self.shape, self.head)
    }

    pub fn obs_dim(&self) -> usize {
        self.shape.input()
    }

    /// Floats per action in a trajectory: `act_dim` (Gaussian) or 1 (categorical index).
    pub fn action_width(&self) -> usize {
        match self.head {
            Head::Gaussian { act_dim } => act_dim,
            Head::Categorical { .. } => 1,
        }
    }
}

/// Forward state of a policy's log-probability computation.
#[derive(Debug, Clone, Default)]
pub struct PolicyTape<T> {
    pub mlp: MlpTape<T>,
    pub(crate) actions: Vec<T>,
    /// Gaussian: `z = (a - mean) / std`; categorical: softmax probabilities (`n x k`).
    pub(crate) aux: Vec<T>,
    /// Categorical: per-sample entropy.
    ent: Vec<T>,
    logp: Vec<T>,
    d_out: Vec<T>,
}

impl<T: Scalar> PolicyTape<T> {
    pub fn new() -> Self {
        PolicyTape {
            mlp: MlpTape::new(),
            actions: Vec::new(),
            aux: Vec::new(),
            ent: Vec::new(),
            logp: Vec::new(),
            d_out: Vec::new(),
        }
    }
}

/// How far `params` is from the policy that sampled `actions` at `obs`, on those samples: the
/// mean of `r - 1 - log r`, `r = pi(a|s) / pi_old(a|s)` with `old_log_probs` as recorded
/// (Schulman's low-variance estimator; PPO's `approx_kl`, MAML's `adaptation/inner_kl`).
pub fn sampled_kl<T: Scalar>(
    spec: &PolicySpec,
    params: &[T],
    obs: &[T],
    actions: &[T],
    old_log_probs: &[T],
    tape: &mut PolicyTape<T>,
) -> f64 {
    let n = old_log_probs.len();
    let (logp, _) = policy_log_prob(spec, params, obs, actions, n, tape);
    let sum: f64 = logp
        .iter()
        .zip(old_log_probs)
        .map(|(&lp, &old)| {
            let log_ratio = (lp - old).to_f64();
            log_ratio.exp() - 1.0 - log_ratio
        })
        .sum();
    sum / n.max(1) as f64
}

/// Log-probabilities of `actions` (`n x action_width`; categorical indices as floats, already
/// validated) at normalised observations `obs` (`n x obs_dim`). Returns the mean entropy too.
pub fn policy_log_prob<'t, T: Scalar>(
    spec: &PolicySpec,
    params: &[T],
    obs: &[T],
    actions: &[T],
    n: usize,
    tape: &'t mut PolicyTape<T>,
) -> (&'t [T], T) {
    let n_mlp = spec.shape.n_params();
    mlp_forward(&spec.shape, &params[..n_mlp], obs, n, &mut tape.mlp);
    let out = tape.mlp.output();
    tape.actions.clear();
    tape.actions.extend_from_slice(actions);
    tape.logp.clear();
    tape.aux.clear();
    tape.ent.clear();
    let half_ln_2pi = T::from_f64(HALF_LN_2PI);
    let entropy = match spec.head {
        Head::Gaussian { act_dim } => {
            let log_std = &params[n_mlp..n_mlp + act_dim];
            let inv_std: Vec<T> = log_std.iter().map(|&ls| (-ls).exp()).collect();
            let norm_const = log_std.iter().fold(T::ZERO, |s, &ls| s + ls + half_ln_2pi);
            for (mean, act) in out.chunks_exact(act_dim).zip(actions.chunks_exact(act_dim)) {
                let mut sq = T::ZERO;
                for ((&m, &a), &is) in mean.iter().zip(act).zip(&inv_std) {
                    let z = (a - m) * is;
                    tape.aux.push(z);
                    sq += z * z;
                }
                tape.logp.push(-(T::from_f64(0.5) * sq) - norm_const);
            }
            log_std.iter().fold(T::ZERO, |s, &ls| s + ls + T::from_f64(0.5) + half_ln_2pi)
        }
        Head::Categorical { n: k } => {
            let mut total = T::ZERO;
            for (logits, act) in out.chunks_exact(k).zip(actions) {
                let max = logits.iter().fold(logits[0], |m, &l| m.max(l));
                let lse = max + logits.iter().fold(T::ZERO, |s, &l| s + (l - max).exp()).ln();
                let mut h = T::ZERO;
                for &l in logits {
                    let lp = l - lse;
                    let p = lp.exp();
                    tape.aux.push(p);
                    h -= p * lp;
                }
                tape.ent.push(h);
                total += h;
                let a = act.to_f64() as usize;
                tape.logp.push(logits[a] - lse);
            }
            if n == 0 { T::ZERO } else { total / T::from_f64(n as f64) }
        }
    };
    (&tape.logp, entropy)
}

/// Backward pass of the last [`policy_log_prob`]: `grad += sum_i d_logp[i] * d logp_i / d params +
/// d_entropy * d (mean entropy) / d params`.
pub fn policy_backward<T: Scalar>(
    spec: &PolicySpec,
    params: &[T],
    tape: &mut PolicyTape<T>,
    d_logp: &[T],
    d_entropy: T,
    grad: &mut [T],
) {
    let n_mlp = spec.shape.n_params();
    let n = tape.mlp.batch();
    tape.d_out.clear();
    match spec.head {
        Head::Gaussian { act_dim } => {
            let log_std = &params[n_mlp..n_mlp + act_dim];
            let inv_std: Vec<T> = log_std.iter().map(|&ls| (-ls).exp()).collect();
            let g_ls = &mut grad[n_mlp..n_mlp + act_dim];
            for (zs, &dl) in tape.aux.chunks_exact(act_dim).zip(d_logp) {
                for (d, (&z, &is)) in zs.iter().zip(&inv_std).enumerate() {
                    // d logp / d mean = z / std; d logp / d log_std = z^2 - 1.
                    tape.d_out.push(dl * z * is);
                    g_ls[d] += dl * (z * z - T::ONE);
                }
            }
            for g in g_ls.iter_mut() {
                *g += d_entropy;
            }
        }
        Head::Categorical { n: k } => {
            let scale = if n == 0 { T::ZERO } else { d_entropy / T::from_f64(n as f64) };
            for (i, (probs, &dl)) in tape.aux.chunks_exact(k).zip(d_logp).enumerate() {
                let a = tape.actions[i].to_f64() as usize;
                let h = tape.ent[i];
                for (j, &p) in probs.iter().enumerate() {
                    let ind = if j == a { T::ONE } else { T::ZERO };
                    // d H / d logit_j = -p_j (log p_j + H); p_j > 0 always after softmax in
                    // f64/f32 unless it underflowed, where the term is 0.
                    let dh = if p > T::ZERO { -p * (p.ln() + h) } else { T::ZERO };
                    tape.d_out.push(dl * (ind - p) + scale * dh);
                }
            }
        }
    }
    let d_out = std::mem::take(&mut tape.d_out);
    mlp_backward(&spec.shape, &params[..n_mlp], &mut tape.mlp, &d_out, &mut grad[..n_mlp]);
    tape.d_out = d_out;
}

/// Converts f32 weights to the compute type.
/// Where a policy's state-independent log-std parameters sit in its flat vector (empty for a
/// categorical head): the last `act_dim` values.
pub fn log_std_range(spec: &PolicySpec, n_params: usize) -> std::ops::Range<usize> {
    match spec.head {
        Head::Gaussian { act_dim } => n_params - act_dim..n_params,
        Head::Categorical { .. } => 0..0,
    }
}

/// Keeps the log-std parameters inside `[lo, hi]`.
pub fn clamp_log_std<T: Scalar>(spec: &PolicySpec, params: &mut [T], [lo, hi]: [f64; 2]) {
    let r = log_std_range(spec, params.len());
    let (lo, hi) = (T::from_f64(lo), T::from_f64(hi));
    params[r].iter_mut().for_each(|x| *x = x.max(lo).min(hi));
}

/// The mean of the log-std parameters (0 for a categorical head).
pub fn log_std_mean<T: Scalar>(spec: &PolicySpec, params: &[T]) -> f64 {
    let r = log_std_range(spec, params.len());
    if r.is_empty() { 0.0 } else { params[r.clone()].iter().map(|x| x.to_f64()).sum::<f64>() / r.len() as f64 }
}

pub fn to_scalar<T: Scalar>(v: &[f32]) -> Vec<T> {
    v.iter().map(|&x| T::from_f32(x)).collect()
}

/// Converts compute-type weights to f32 (as shipped to actors).
pub fn to_f32<T: Scalar>(v: &[T]) -> Vec<f32> {
    v.iter().map(|&x| x.to_f32()).collect()
}
