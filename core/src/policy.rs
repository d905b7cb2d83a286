//! Networks as actors run them: an MLP layout over one flat weight vector, the forward pass,
//! the Gaussian (skills) and categorical (master) heads, and the observation normaliser.
//!
//! Weight format (shared with the learner and with checkpoints): for each layer in order, the
//! weight matrix `W` (out x in, row-major) then the bias `b` (out). A Gaussian policy's vector
//! is its MLP's followed by the state-independent `log_std` (one per action). Hidden layers use
//! tanh; the output layer is linear.
//!
//! The learner differentiates the same functions in its own (batched) code and checks itself
//! against [`Mlp::forward`] in tests; this module is the reference.

use serde::{Deserialize, Serialize};

use crate::rng::Rng;

/// Layer sizes of an MLP: input, hidden..., output.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct MlpShape {
    pub sizes: Vec<usize>,
}

/// One layer's place in the flat vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LayerSpan {
    pub n_in: usize,
    pub n_out: usize,
    /// Offset of `W` (n_out x n_in, row-major).
    pub w: usize,
    /// Offset of `b` (n_out).
    pub b: usize,
}

impl MlpShape {
    pub fn new(input: usize, hidden: &[usize], output: usize) -> Self {
        let mut sizes = Vec::with_capacity(hidden.len() + 2);
        sizes.push(input);
        sizes.extend_from_slice(hidden);
        sizes.push(output);
        MlpShape { sizes }
    }

    pub fn input(&self) -> usize {
        self.sizes[0]
    }

    pub fn output(&self) -> usize {
        *self.sizes.last().expect("an MlpShape always has input and output sizes")
    }

    /// The widest layer, for scratch buffers.
    pub fn max_width(&self) -> usize {
        self.sizes.iter().copied().max().unwrap_or(0)
    }

    pub fn layers(&self) -> impl Iterator<Item = LayerSpan> + '_ {
        let mut offset = 0;
        self.sizes.windows(2).map(move |w| {
            let (n_in, n_out) = (w[0], w[1]);
            let span = LayerSpan { n_in, n_out, w: offset, b: offset + n_in * n_out };
            offset += n_in * n_out + n_out;
            span
        })
    }

    pub fn n_params(&self) -> usize {
        self.sizes.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
    }

    /// Seeded initialisation: weights uniform with variance `gain^2 / fan_in` (gain 1 for hidden
    /// layers, `out_gain` for the last, small for policy means as in CleanRL); biases zero.
    pub fn init(&self, rng: &mut Rng, out_gain: f64) -> Vec<f32> {
        let mut params = vec![0.0f32; self.n_params()];
        let n_layers = self.sizes.len() - 1;
        for (i, l) in self.layers().enumerate() {
            let gain = if i + 1 == n_layers { out_gain } else { 1.0 };
            let bound = gain * (3.0 / l.n_in as f64).sqrt();
            for w in &mut params[l.w..l.w + l.n_in * l.n_out] {
                *w = rng.uniform(-bound, bound) as f32;
            }
        }
        params
    }
}

impl MlpShape {
    /// Orthogonal initialisation (Saxe et al.; what CleanRL's `layer_init` and SB3 use):
    /// each weight matrix has orthonormal rows or columns times `gain`, `hidden_gain` for the
    /// hidden layers (sqrt 2 in both libraries) and `out_gain` for the last; biases zero.
    /// The orthonormal basis comes from modified Gram-Schmidt on a seeded Gaussian matrix: a
    /// QR decomposition's Q up to column signs, without a linear-algebra dependency for 20
    /// lines, and the same bits on every machine.
    pub fn init_orthogonal(&self, rng: &mut Rng, hidden_gain: f64, out_gain: f64) -> Vec<f32> {
        let mut params = vec![0.0f32; self.n_params()];
        let n_layers = self.sizes.len() - 1;
        for (i, l) in self.layers().enumerate() {
            let gain = if i + 1 == n_layers { out_gain } else { hidden_gain };
            // Orthonormalise the `short` vectors of length `long` (rows if n_out <= n_in).
            let (short, long) = (l.n_out.min(l.n_in), l.n_out.max(l.n_in));
            let mut q: Vec<Vec<f64>> = Vec::with_capacity(short);
            while q.len() < short {
                let mut v: Vec<f64> = (0..long).map(|_| rng.normal()).collect();
                for u in &q {
                    let d: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
                    v.iter_mut().zip(u).for_each(|(a, b)| *a -= d * b);
                }
                let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
                // A draw (numerically) in the span of the previous ones is redrawn.
                if norm > 1e-6 {
                    q.push(v.into_iter().map(|a| a / norm).collect());
                }
            }
            let w = &mut params[l.w..l.w + l.n_in * l.n_out];
            for r in 0..l.n_out {
                for c in 0..l.n_in {
                    let x = if l.n_out <= l.n_in { q[r][c] } else { q[c][r] };
                    w[r * l.n_in + c] = (gain * x) as f32;
                }
            }
        }
        params
    }
}

/// Reusable activations for [`Mlp::forward`], so inference allocates nothing per step.
#[derive(Debug, Clone, Default)]
pub struct Scratch {
    a: Vec<f32>,
    b: Vec<f32>,
}

impl Scratch {
    pub fn for_shape(shape: &MlpShape) -> Self {
        Scratch { a: vec![0.0; shape.max_width()], b: vec![0.0; shape.max_width()] }
    }
}

/// An MLP: its shape and flat weights (f32, as shipped to actors).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Mlp {
    pub shape: MlpShape,
    pub params: Vec<f32>,
}

/// A weight vector that does not fit its shape.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WeightError {
    #[error("{what}: expected {expected} parameters, got {got}")]
    Length { what: &'static str, expected: usize, got: usize },
    #[error("{what}: parameter {index} is not finite")]
    NonFinite { what: &'static str, index: usize },
    #[error("{what}: {reason}")]
    Shape { what: &'static str, reason: String },
}

fn check_params(what: &'static str, params: &[f32], expected: usize) -> Result<(), WeightError> {
    if params.len() != expected {
        return Err(WeightError::Length { what, expected, got: params.len() });
    }
    if let Some(index) = params.iter().position(|p| !p.is_finite()) {
        return Err(WeightError::NonFinite { what, index });
    }
    Ok(())
}

fn check_shape(what: &'static str, shape: &MlpShape) -> Result<(), WeightError> {
    if shape.sizes.len() < 2 || shape.sizes.contains(&0) {
        return Err(WeightError::Shape { what, reason: format!("bad layer sizes {:?}", shape.sizes) });
    }
    Ok(())
}

impl Mlp {
    pub fn new(shape: MlpShape, params: Vec<f32>) -> Result<Self, WeightError> {
        check_shape("mlp", &shape)?;
        check_params("mlp", &params, shape.n_params())?;
        Ok(Mlp { shape, params })
    }

    /// `out = f(input)`; `input.len()` and `out.len()` must match the shape.
    pub fn forward(&self, input: &[f32], out: &mut [f32], scratch: &mut Scratch) {
        forward(&self.shape, &self.params, input, out, scratch);
    }
}

/// The MLP forward pass over a flat weight slice (see the module doc for the layout).
///
/// On x86-64 CPUs with AVX the same code runs compiled for AVX: wider registers, the same
/// operations in the same order (no fused multiply-add), so the results are identical bit for
/// bit on every machine.
pub fn forward(shape: &MlpShape, params: &[f32], input: &[f32], out: &mut [f32], scratch: &mut Scratch) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU supports AVX, checked just above.
        unsafe { forward_avx(shape, params, input, out, scratch) };
        return;
    }
    forward_impl(shape, params, input, out, scratch, matvec_portable);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn forward_avx(shape: &MlpShape, params: &[f32], input: &[f32], out: &mut [f32], scratch: &mut Scratch) {
    forward_impl(shape, params, input, out, scratch, |w, x, b, y| {
        // SAFETY: this function only runs on CPUs with AVX (see `forward`).
        unsafe { avx::matvec(w, x, b, y) }
    });
}

#[inline(always)]
fn forward_impl(
    shape: &MlpShape,
    params: &[f32],
    input: &[f32],
    out: &mut [f32],
    scratch: &mut Scratch,
    matvec: impl Fn(&[f32], &[f32], &[f32], &mut [f32]),
) {
    debug_assert_eq!(input.len(), shape.input());
    debug_assert_eq!(out.len(), shape.output());
    let width = shape.max_width();
    if scratch.a.len() < width {
        scratch.a.resize(width, 0.0);
        scratch.b.resize(width, 0.0);
    }
    let n_layers = shape.sizes.len() - 1;
    scratch.a[..input.len()].copy_from_slice(input);
    for (i, l) in shape.layers().enumerate() {
        let (src, dst) = (&scratch.a[..l.n_in], &mut scratch.b[..l.n_out]);
        let w = &params[l.w..l.w + l.n_in * l.n_out];
        let b = &params[l.b..l.b + l.n_out];
        matvec(w, src, b, dst);
        if i + 1 < n_layers {
            for d in dst.iter_mut() {
                *d = tanh(*d);
            }
        }
        std::mem::swap(&mut scratch.a, &mut scratch.b);
    }
    out.copy_from_slice(&scratch.a[..shape.output()]);
}

/// Partial sums per lane: enough independent additions for the CPU's SIMD registers.
const LANES: usize = 8;

/// Combines the lane sums in the fixed order the AVX path uses:
/// `((a0 + a4) + (a2 + a6)) + ((a1 + a5) + (a3 + a7))`.
#[inline(always)]
fn reduce_lanes(a: &[f32; LANES]) -> f32 {
    ((a[0] + a[4]) + (a[2] + a[6])) + ((a[1] + a[5]) + (a[3] + a[7]))
}

/// `sum(w[i] * x[i])` in a fixed order: lane k adds the terms i = k mod `LANES` of the
/// full chunks, in order; the lanes are combined by `reduce_lanes`; the tail is added last,
/// left to right. It differs from a strict left-to-right sum only by rounding, and it
/// vectorises where the sequential sum cannot (each addition would wait for the previous one).
#[inline(always)]
pub fn dot(w: &[f32], x: &[f32]) -> f32 {
    debug_assert_eq!(w.len(), x.len());
    let (wc, wt) = w.as_chunks::<LANES>();
    let (xc, xt) = x.as_chunks::<LANES>();
    let mut acc = [0.0f32; LANES];
    for (wc, xc) in wc.iter().zip(xc) {
        for k in 0..LANES {
            acc[k] += wc[k] * xc[k];
        }
    }
    let mut s = reduce_lanes(&acc);
    for (w, x) in wt.iter().zip(xt) {
        s += w * x;
    }
    s
}

/// `y = W x + b` with `W` row-major (`y.len()` rows of `x.len()`), each row by [`dot`].
fn matvec_portable(w: &[f32], x: &[f32], b: &[f32], y: &mut [f32]) {
    for ((row, &b), y) in w.chunks_exact(x.len()).zip(b).zip(y.iter_mut()) {
        *y = dot(row, x) + b;
    }
}

/// The same matrix-vector product with AVX registers, four rows at a time so that each chunk
/// of `x` is loaded once for four rows; the same operations per row as [`dot`] (multiply, then
/// add, per lane; no fused multiply-add), hence the same bits.
#[cfg(target_arch = "x86_64")]
mod avx {
    use std::arch::x86_64::*;

    use super::{LANES, reduce_lanes};

    #[inline]
    #[target_feature(enable = "avx")]
    fn lanes(v: __m256) -> [f32; LANES] {
        let mut a = [0.0f32; LANES];
        // SAFETY: `a` holds exactly 8 f32; unaligned stores are allowed.
        unsafe { _mm256_storeu_ps(a.as_mut_ptr(), v) };
        a
    }

    /// # Safety
    /// The CPU must support AVX; `w.len() == x.len() * y.len()`, `b.len() == y.len()`.
    #[target_feature(enable = "avx")]
    pub(super) unsafe fn matvec(w: &[f32], x: &[f32], b: &[f32], y: &mut [f32]) {
        let n = x.len();
        assert!(w.len() == n * y.len() && b.len() == y.len(), "matvec: inconsistent sizes");
        let full = n - n % LANES;
        let wp = w.as_ptr();
        let xp = x.as_ptr();
        let mut o = 0;
        let tail = |row: usize, mut s: f32| {
            for i in full..n {
                s += w[row * n + i] * x[i];
            }
            s
        };
        while o + 4 <= y.len() {
            let (mut a0, mut a1, mut a2, mut a3) =
                (_mm256_setzero_ps(), _mm256_setzero_ps(), _mm256_setzero_ps(), _mm256_setzero_ps());
            let mut c = 0;
            while c < full {
                // SAFETY: c + 8 <= full <= n, and rows o..o+4 lie inside `w` (asserted sizes).
                unsafe {
                    let xv = _mm256_loadu_ps(xp.add(c));
                    a0 = _mm256_add_ps(a0, _mm256_mul_ps(_mm256_loadu_ps(wp.add(o * n + c)), xv));
                    a1 = _mm256_add_ps(a1, _mm256_mul_ps(_mm256_loadu_ps(wp.add((o + 1) * n + c)), xv));
                    a2 = _mm256_add_ps(a2, _mm256_mul_ps(_mm256_loadu_ps(wp.add((o + 2) * n + c)), xv));
                    a3 = _mm256_add_ps(a3, _mm256_mul_ps(_mm256_loadu_ps(wp.add((o + 3) * n + c)), xv));
                }
                c += LANES;
            }
            for (k, a) in [a0, a1, a2, a3].into_iter().enumerate() {
                y[o + k] = tail(o + k, reduce_lanes(&lanes(a))) + b[o + k];
            }
            o += 4;
        }
        while o < y.len() {
            let mut a = _mm256_setzero_ps();
            let mut c = 0;
            while c < full {
                // SAFETY: as above, for the single row o.
                unsafe {
                    a = _mm256_add_ps(a, _mm256_mul_ps(_mm256_loadu_ps(wp.add(o * n + c)), _mm256_loadu_ps(xp.add(c))));
                }
                c += LANES;
            }
            y[o] = tail(o, reduce_lanes(&lanes(a))) + b[o];
            o += 1;
        }
    }
}

/// tanh as a branch-free rational function (odd degree-13 numerator over even degree-6
/// denominator, the minimax fit Eigen uses for `float`), so the activation loop vectorises.
/// Within a few ulp of `f32::tanh` (tested below); exactly +-1 beyond |x| = 7.9053.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    const A: [f32; 7] =
        [4.893_524_6e-3, 6.372_619_3e-4, 1.485_722_4e-5, 5.122_297e-8, -8.604_672e-11, 2.000_188e-13, -2.760_768_5e-16];
    const B: [f32; 4] = [4.893_525e-3, 2.268_434_6e-3, 1.185_347_1e-4, 1.198_258_4e-6];
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    // Plain multiply-adds: `mul_add` without a hardware FMA target is a libm call.
    let p = ((((((A[6] * x2 + A[5]) * x2 + A[4]) * x2 + A[3]) * x2 + A[2]) * x2 + A[1]) * x2 + A[0]) * x;
    let q = ((B[3] * x2 + B[2]) * x2 + B[1]) * x2 + B[0];
    p / q
}

/// The output head of a policy network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Head {
    /// Diagonal Gaussian with a state-independent log-std (skills).
    Gaussian { act_dim: usize },
    /// Softmax over `n` discrete choices (the master over the skills).
    Categorical { n: usize },
}

/// A policy network: MLP plus head. For [`Head::Gaussian`] the `log_std` follows the MLP
/// weights in the same flat vector (`params.len() == shape.n_params() + act_dim`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyNet {
    pub shape: MlpShape,
    pub head: Head,
    pub params: Vec<f32>,
}

impl PolicyNet {
    pub fn n_params(shape: &MlpShape, head: Head) -> usize {
        match head {
            Head::Gaussian { act_dim } => shape.n_params() + act_dim,
            Head::Categorical { .. } => shape.n_params(),
        }
    }

    pub fn new(shape: MlpShape, head: Head, params: Vec<f32>) -> Result<Self, WeightError> {
        check_shape("policy", &shape)?;
        let out = match head {
            Head::Gaussian { act_dim } => act_dim,
            Head::Categorical { n } => n,
        };
        if shape.output() != out {
            return Err(WeightError::Shape {
                what: "policy",
                reason: format!("head wants {out} outputs, mlp has {}", shape.output()),
            });
        }
        check_params("policy", &params, Self::n_params(&shape, head))?;
        Ok(PolicyNet { shape, head, params })
    }

    /// The action dimension (Gaussian) or number of choices (categorical).
    pub fn out_dim(&self) -> usize {
        self.shape.output()
    }

    /// The state-independent log-std of a Gaussian policy (empty for categorical).
    pub fn log_std(&self) -> &[f32] {
        &self.params[self.shape.n_params()..]
    }
}

/// Frozen observation normalisation as actors apply it: `clip((x - mean) * inv_std)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObsNormalizer {
    pub mean: Vec<f32>,
    pub inv_std: Vec<f32>,
    pub clip: f32,
}

impl ObsNormalizer {
    /// The identity normaliser (before any statistics exist).
    pub fn identity(dim: usize) -> Self {
        ObsNormalizer { mean: vec![0.0; dim], inv_std: vec![1.0; dim], clip: f32::INFINITY }
    }

    pub fn apply(&self, obs: &[f32], out: &mut [f32]) {
        for (((o, &x), &m), &s) in out.iter_mut().zip(obs).zip(&self.mean).zip(&self.inv_std) {
            *o = ((x - m) * s).clamp(-self.clip, self.clip);
        }
    }
}

/// Running mean and variance (Chan et al.'s parallel update), in f64. The learner owns one
/// per policy, updates it from each batch in task order, and ships [`RunningMeanStd::frozen`]
/// with the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    pub count: f64,
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
}

impl RunningMeanStd {
    pub const EPS: f64 = 1e-8;
    pub const CLIP: f32 = 10.0;

    pub fn new(dim: usize) -> Self {
        RunningMeanStd { count: 0.0, mean: vec![0.0; dim], var: vec![1.0; dim] }
    }

    /// Folds in a batch of observations, `batch.len() == n * dim`.
    pub fn update(&mut self, batch: &[f32]) {
        let dim = self.mean.len();
        if dim == 0 || batch.is_empty() {
            return;
        }
        let n = (batch.len() / dim) as f64;
        let mut b_mean = vec![0.0f64; dim];
        for row in batch.chunks_exact(dim) {
            for (m, &x) in b_mean.iter_mut().zip(row) {
                *m += x as f64;
            }
        }
        b_mean.iter_mut().for_each(|m| *m /= n);
        let mut b_var = vec![0.0f64; dim];
        for row in batch.chunks_exact(dim) {
            for ((v, &x), m) in b_var.iter_mut().zip(row).zip(&b_mean) {
                *v += (x as f64 - m).powi(2);
            }
        }
        b_var.iter_mut().for_each(|v| *v /= n);
        if self.count == 0.0 {
            self.mean = b_mean;
            self.var = b_var;
            self.count = n;
            return;
        }
        let total = self.count + n;
        for i in 0..dim {
            let delta = b_mean[i] - self.mean[i];
            let m2 = self.var[i] * self.count + b_var[i] * n + delta * delta * self.count * n / total;
            self.mean[i] += delta * n / total;
            self.var[i] = m2 / total;
        }
        self.count = total;
    }

    /// SB3's starting point for a statistic folded in one value at a time: mean 0, variance 1,
    /// weight 1e-4 (so the first values dominate without a zero variance at the start).
    pub fn prior(dim: usize) -> Self {
        RunningMeanStd { count: 1e-4, mean: vec![0.0; dim], var: vec![1.0; dim] }
    }

    /// Folds in one value of a one-dimensional statistic, in f64 (Chan's update with n = 1).
    pub fn update_one(&mut self, x: f64) {
        let total = self.count + 1.0;
        let delta = x - self.mean[0];
        self.var[0] = (self.var[0] * self.count + delta * delta * self.count / total) / total;
        self.mean[0] += delta / total;
        self.count = total;
    }

    /// Statistics that freeze to `n` again (the inverse of [`RunningMeanStd::frozen`]), weighted
    /// as `count` observations: a warm start's normaliser from a shipped policy, which carries
    /// no sample count of its own.
    pub fn thawed(n: &ObsNormalizer, count: f64) -> Self {
        RunningMeanStd {
            count,
            mean: n.mean.iter().map(|&m| f64::from(m)).collect(),
            var: n.inv_std.iter().map(|&s| (1.0 / (f64::from(s) * f64::from(s)) - Self::EPS).max(0.0)).collect(),
        }
    }

    /// The normaliser actors apply, frozen at the current statistics.
    pub fn frozen(&self) -> ObsNormalizer {
        if self.count == 0.0 {
            return ObsNormalizer::identity(self.mean.len());
        }
        ObsNormalizer {
            mean: self.mean.iter().map(|&m| m as f32).collect(),
            inv_std: self.var.iter().map(|&v| (1.0 / (v + Self::EPS).sqrt()) as f32).collect(),
            clip: Self::CLIP,
        }
    }
}

/// ln(2 pi) / 2, the Gaussian log-density constant per dimension.
pub const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

/// Log-density of `action` under N(mean, exp(log_std)^2), summed over dimensions, in f64.
pub fn gaussian_log_prob(mean: &[f32], log_std: &[f32], action: &[f32]) -> f64 {
    mean.iter()
        .zip(log_std)
        .zip(action)
        .map(|((&m, &ls), &a)| {
            let z = (a as f64 - m as f64) * (-(ls as f64)).exp();
            -0.5 * z * z - ls as f64 - HALF_LN_2PI
        })
        .sum()
}

/// Log-softmax of `logits` at `index`, in f64.
pub fn categorical_log_prob(logits: &[f32], index: usize) -> f64 {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
    let lse = max + logits.iter().map(|&l| (l as f64 - max).exp()).sum::<f64>().ln();
    logits[index] as f64 - lse
}

/// What one policy decision returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    pub log_prob: f32,
    pub value: f32,
}

/// A policy ready to act: weights, critic and normaliser, with scratch space. One per worker
/// thread; acting allocates nothing.
#[derive(Debug, Clone)]
pub struct Actor {
    pub policy: PolicyNet,
    pub critic: Mlp,
    pub normalizer: ObsNormalizer,
    scratch: Scratch,
    norm_obs: Vec<f32>,
    out: Vec<f32>,
    value: [f32; 1],
}

impl Actor {
    /// The one way a policy bundle (as trained, shipped and stored) becomes an acting policy.
    pub fn from_bundle(bundle: &crate::task::PolicyBundle) -> Result<Self, WeightError> {
        let p = &bundle.policy;
        let policy = PolicyNet::new(p.shape.clone(), p.head, p.params.clone())?;
        let critic = Mlp::new(bundle.critic.shape.clone(), bundle.critic.params.clone())?;
        Actor::new(policy, critic, bundle.normalizer.clone())
    }

    pub fn new(policy: PolicyNet, critic: Mlp, normalizer: ObsNormalizer) -> Result<Self, WeightError> {
        let dim = policy.shape.input();
        if critic.shape.input() != dim || critic.shape.output() != 1 {
            return Err(WeightError::Shape {
                what: "critic",
                reason: format!("expected {dim} inputs and 1 output, got {:?}", critic.shape.sizes),
            });
        }
        if normalizer.mean.len() != dim || normalizer.inv_std.len() != dim {
            return Err(WeightError::Shape { what: "normalizer", reason: format!("expected {dim} entries") });
        }
        let width = policy.shape.max_width().max(critic.shape.max_width());
        let out = vec![0.0; policy.out_dim()];
        Ok(Actor {
            policy,
            critic,
            normalizer,
            scratch: Scratch { a: vec![0.0; width], b: vec![0.0; width] },
            norm_obs: vec![0.0; dim],
            out,
            value: [0.0],
        })
    }

    /// The critic's value of a raw observation.
    pub fn value(&mut self, obs: &[f32]) -> f32 {
        self.normalizer.apply(obs, &mut self.norm_obs);
        forward(&self.critic.shape, &self.critic.params, &self.norm_obs, &mut self.value, &mut self.scratch);
        self.value[0]
    }

    /// Samples a Gaussian action into `action` (unclipped; clip when sending to the simulator).
    /// With `deterministic`, returns the mean. Draws exactly `act_dim` normals unless
    /// deterministic, so RNG consumption is a function of the call sequence alone.
    pub fn act_gaussian(&mut self, obs: &[f32], rng: &mut Rng, deterministic: bool, action: &mut [f32]) -> Decision {
        let log_prob = self.act_gaussian_no_value(obs, rng, deterministic, action);
        forward(&self.critic.shape, &self.critic.params, &self.norm_obs, &mut self.value, &mut self.scratch);
        Decision { log_prob, value: self.value[0] }
    }

    /// [`Actor::act_gaussian`] without the critic (frozen skills inside a maze rollout need no
    /// values): the same action and RNG draws; returns the log-probability.
    pub fn act_gaussian_no_value(
        &mut self,
        obs: &[f32],
        rng: &mut Rng,
        deterministic: bool,
        action: &mut [f32],
    ) -> f32 {
        debug_assert!(matches!(self.policy.head, Head::Gaussian { .. }));
        self.normalizer.apply(obs, &mut self.norm_obs);
        let n = self.policy.shape.n_params();
        forward(&self.policy.shape, &self.policy.params[..n], &self.norm_obs, &mut self.out, &mut self.scratch);
        let log_std = &self.policy.params[n..];
        for ((a, &m), &ls) in action.iter_mut().zip(&self.out).zip(log_std) {
            *a = if deterministic { m } else { m + ls.exp() * rng.normal() as f32 };
        }
        gaussian_log_prob(&self.out, log_std, action) as f32
    }

    /// Samples a categorical choice (one uniform draw), or the arg-max with `deterministic`.
    pub fn act_categorical(&mut self, obs: &[f32], rng: &mut Rng, deterministic: bool) -> (usize, Decision) {
        debug_assert!(matches!(self.policy.head, Head::Categorical { .. }));
        self.normalizer.apply(obs, &mut self.norm_obs);
        forward(&self.policy.shape, &self.policy.params, &self.norm_obs, &mut self.out, &mut self.scratch);
        let n = self.out.len();
        let choice = if deterministic {
            (0..n).fold(0, |best, i| if self.out[i] > self.out[best] { i } else { best })
        } else {
            let u = rng.next_f64();
            let mut acc = 0.0;
            let mut pick = n - 1;
            for i in 0..n {
                acc += categorical_log_prob(&self.out, i).exp();
                if u < acc {
                    pick = i;
                    break;
                }
            }
            pick
        };
        let log_prob = categorical_log_prob(&self.out, choice) as f32;
        forward(&self.critic.shape, &self.critic.params, &self.norm_obs, &mut self.value, &mut self.scratch);
        (choice, Decision { log_prob, value: self.value[0] })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_counts_and_offsets() {
        let s = MlpShape::new(27, &[64, 64, 64], 8);
        assert_eq!(s.n_params(), 27 * 64 + 64 + 2 * (64 * 64 + 64) + 64 * 8 + 8);
        let spans: Vec<LayerSpan> = s.layers().collect();
        assert_eq!(spans[0], LayerSpan { n_in: 27, n_out: 64, w: 0, b: 27 * 64 });
        assert_eq!(spans[1].w, 27 * 64 + 64);
    }

    #[test]
    fn forward_matches_hand_computation() {
        // 2 -> 2 (tanh) -> 1, hand-set weights.
        let shape = MlpShape::new(2, &[2], 1);
        let params = vec![1.0, 2.0, -1.0, 0.5, 0.1, -0.2, 3.0, -4.0, 0.25];
        let mlp = Mlp::new(shape.clone(), params).unwrap();
        let mut out = [0.0];
        mlp.forward(&[0.3, -0.7], &mut out, &mut Scratch::for_shape(&shape));
        let h0 = (0.3f32 * 1.0 + -0.7 * 2.0 + 0.1).tanh();
        let h1 = (-0.3f32 + -0.7 * 0.5 - 0.2).tanh();
        assert!((out[0] - (3.0 * h0 - 4.0 * h1 + 0.25)).abs() < 1e-6);
    }

    #[test]
    fn forward_is_dot_then_tanh_bit_for_bit() {
        // Whatever instruction set `forward` picks, it computes exactly this.
        let mut r = Rng::new(8);
        let shape = MlpShape::new(27, &[64, 64, 64], 8);
        let params = shape.init(&mut r, 1.0);
        let input: Vec<f32> = (0..27).map(|_| r.uniform(-2.0, 2.0) as f32).collect();
        let mut out = [0.0f32; 8];
        forward(&shape, &params, &input, &mut out, &mut Scratch::for_shape(&shape));
        let mut x = input.clone();
        let n_layers = shape.sizes.len() - 1;
        for (i, l) in shape.layers().enumerate() {
            let w = &params[l.w..l.w + l.n_in * l.n_out];
            x = (0..l.n_out)
                .map(|o| {
                    let s = dot(&w[o * l.n_in..(o + 1) * l.n_in], &x) + params[l.b + o];
                    if i + 1 < n_layers { tanh(s) } else { s }
                })
                .collect();
        }
        assert_eq!(out.map(f32::to_bits).to_vec(), x.iter().map(|v| v.to_bits()).collect::<Vec<_>>());
    }

    #[test]
    fn fast_tanh_tracks_std_tanh() {
        let mut worst = 0.0f32;
        for i in -200_000..=200_000 {
            let x = i as f32 * 5e-5;
            let (got, want) = (tanh(x), x.tanh());
            let err = (got - want).abs();
            assert!(err <= 4.0 * f32::EPSILON * want.abs().max(1e-3), "tanh({x}) = {got}, std {want}");
            worst = worst.max(err);
        }
        assert!(worst > 0.0, "the approximation is not std's tanh, so some rounding differs");
        for x in [8.0f32, 30.0, f32::MAX, f32::INFINITY] {
            assert_eq!((tanh(x), tanh(-x)), (1.0, -1.0));
        }
        assert_eq!(tanh(0.0), 0.0);
        assert!(tanh(f32::NAN).is_nan());
    }

    #[test]
    fn dot_matches_a_wide_sum() {
        let mut r = Rng::new(4);
        for n in 0..40 {
            let w: Vec<f32> = (0..n).map(|_| r.uniform(-1.0, 1.0) as f32).collect();
            let x: Vec<f32> = (0..n).map(|_| r.uniform(-1.0, 1.0) as f32).collect();
            let want: f64 = w.iter().zip(&x).map(|(&a, &b)| a as f64 * b as f64).sum();
            assert!((dot(&w, &x) as f64 - want).abs() < 1e-5, "n = {n}");
            // Every instruction set gives the same bits, for every row count (blocks of 4 and rest).
            for rows in (1..7).filter(|_| n > 0) {
                let w: Vec<f32> = (0..rows * n).map(|_| r.uniform(-1.0, 1.0) as f32).collect();
                let b: Vec<f32> = (0..rows).map(|_| r.uniform(-1.0, 1.0) as f32).collect();
                let mut want = vec![0.0f32; rows];
                matvec_portable(&w, &x, &b, &mut want);
                #[cfg(target_arch = "x86_64")]
                if std::arch::is_x86_feature_detected!("avx") {
                    let mut got = vec![0.0f32; rows];
                    // SAFETY: AVX support checked just above.
                    unsafe { avx::matvec(&w, &x, &b, &mut got) };
                    assert_eq!(got, want, "n = {n}, rows = {rows}");
                }
            }
        }
    }

    #[test]
    fn bad_weights_are_named() {
        let shape = MlpShape::new(2, &[2], 1);
        assert!(matches!(Mlp::new(shape.clone(), vec![0.0; 3]), Err(WeightError::Length { expected: 9, got: 3, .. })));
        let mut p = vec![0.0; 9];
        p[4] = f32::NAN;
        assert!(matches!(Mlp::new(shape, p), Err(WeightError::NonFinite { index: 4, .. })));
    }

    #[test]
    fn running_stats_match_two_pass() {
        let mut r = Rng::new(1);
        let data: Vec<f32> = (0..3 * 100).map(|_| r.uniform(-2.0, 5.0) as f32).collect();
        let mut rms = RunningMeanStd::new(3);
        rms.update(&data[..3 * 37]);
        rms.update(&data[3 * 37..]);
        for d in 0..3 {
            let xs: Vec<f64> = data.chunks(3).map(|c| c[d] as f64).collect();
            let mean = xs.iter().sum::<f64>() / 100.0;
            let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 100.0;
            assert!((rms.mean[d] - mean).abs() < 1e-9 && (rms.var[d] - var).abs() < 1e-9);
        }
    }

    #[test]
    fn categorical_sampling_follows_probabilities() {
        let shape = MlpShape::new(1, &[], 3);
        // Zero weights, biases are the logits.
        let policy =
            PolicyNet::new(shape.clone(), Head::Categorical { n: 3 }, vec![0.0, 0.0, 0.0, 0.0, 1.0, 2.0]).unwrap();
        let critic = Mlp::new(MlpShape::new(1, &[], 1), vec![0.0, 0.0]).unwrap();
        let mut actor = Actor::new(policy, critic, ObsNormalizer::identity(1)).unwrap();
        let mut rng = Rng::new(9);
        let mut counts = [0usize; 3];
        for _ in 0..30_000 {
            counts[actor.act_categorical(&[0.0], &mut rng, false).0] += 1;
        }
        let z = 1.0 + 1f64.exp() + 2f64.exp();
        for (i, c) in counts.iter().enumerate() {
            let p = (i as f64).exp() / z;
            assert!((*c as f64 / 30_000.0 - p).abs() < 0.01, "{counts:?}");
        }
    }
}

#[cfg(test)]
mod init_tests {
    use super::*;

    #[test]
    fn orthogonal_init_has_orthonormal_rows_or_columns_times_the_gain() {
        let shape = MlpShape::new(27, &[64, 64], 8);
        let p = shape.init_orthogonal(&mut Rng::new(3), 2f64.sqrt(), 0.01);
        let n_layers = shape.layers().count();
        for (i, l) in shape.layers().enumerate() {
            let gain = if i + 1 == n_layers { 0.01 } else { 2f64.sqrt() };
            let w = |r: usize, c: usize| f64::from(p[l.w + r * l.n_in + c]);
            // The shorter side's vectors are orthonormal (times the gain).
            let (short, long) = (l.n_out.min(l.n_in), l.n_out.max(l.n_in));
            let at = |a: usize, k: usize| if l.n_out <= l.n_in { w(a, k) } else { w(k, a) };
            for a in 0..short {
                for b in 0..short {
                    let dot: f64 = (0..long).map(|k| at(a, k) * at(b, k)).sum::<f64>() / (gain * gain);
                    let want = if a == b { 1.0 } else { 0.0 };
                    assert!((dot - want).abs() < 1e-5, "layer {i}: <{a},{b}> = {dot}");
                }
            }
            assert!(p[l.b..l.b + l.n_out].iter().all(|&b| b == 0.0));
        }
        assert_eq!(p, shape.init_orthogonal(&mut Rng::new(3), 2f64.sqrt(), 0.01), "seeded");
    }
}
