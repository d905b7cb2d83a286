//! MAML for RL (Finn et al. 2017; the paper's Algorithm 1), and meta-test fine-tuning.
//!
//! Per meta-iteration: draw `meta_batch` env configs; for each, sample with psi, adapt
//! `theta_{j+1} = theta_j - alpha * grad L_in(theta_j)` (`inner_steps` times, fresh samples with
//! each `theta_j`), sample again with the adapted `theta_n`, then take `outer_steps` epochs of
//! Adam steps (each epoch over `outer_minibatches` shuffled groups of tasks, until the outer KL
//! stop) on the mean over a group of the PPO clipped surrogate of the post-adaptation samples,
//! as a function of psi THROUGH the adaptation:
//!
//! `d L_out(theta_n(psi)) / d psi = prod_j (I - alpha H_j) grad L_out(theta_n)`, evaluated from
//! the last step back, `H_j` the Hessian of the inner loss at `theta_j` (second order), or with
//! the `H_j` terms dropped (first order, FOMAML).
//!
//! Hessian-vector products: exact, by Pearlmutter's R-operator (`rop.rs`): the tangent of
//! the inner gradient along `v`, carried through the forward and backward passes the adaptation
//! step already made (their intermediates stay on the tape), so the product costs about two
//! gradient passes and has no step size. Central differences of the gradient along the unit
//! direction, `H v = |v| (g(theta + h u) - g(theta - h u)) / 2h`, remain as
//! [`HvpMethod::CentralDifferences`] and as the tests' oracle: they need f64 (in f32 the step
//! must be large and the product is approximate), the R-operator does not, which is what makes
//! an f32 meta-step exact. Both are checked against finite differences of the whole objective
//! (relative error < 1e-5 in f64).
//!
//! Inner loss: vanilla policy gradient `-mean(log pi(a|s) A)`; advantages from the per-task
//! baseline (by default the linear feature baseline: see [`crate::batch::linear_baseline`] for
//! why; [`crate::batch::Baseline`] for the others), normalised per task. The metrics
//! `adaptation/inner_kl` (how far the step moves the policy) and
//! `adaptation/baseline_explained_variance` (how well the baseline fits) say what the step did.
//! Meta-test uses exactly the inner step, at its own learning rate ([`meta_test`]).
//!
//! The step above is the paper's (the vanilla rule); [`crate::inner`] has the others (a
//! KL-normalised step, Meta-SGD's learned per-parameter rates), each differentiated exactly by
//! [`meta_gradient_rule`].

use std::sync::Arc;

use metahrl_core::policy::{Head, Mlp, MlpShape, ObsNormalizer, PolicyNet, RunningMeanStd};
use metahrl_core::rng::{Rng, derive_seed};
use metahrl_core::task::{PolicyBundle, RolloutLength};
use metahrl_core::trajectory::Trajectory;
use serde::{Deserialize, Serialize};

use crate::batch::{Baseline, Batch, baseline_advantages, baseline_fit, build_batch};
use crate::error::{LearnerError, Result, check_counts, check_finite, check_hidden, check_log_std, check_non_negative};
use crate::inner::{InnerRule, KlScratch, Step, Taken, gaussian_kl, kl_normalized_lr};
use crate::nn::{PolicySpec, PolicyTape, policy_backward, policy_log_prob, to_f32, to_scalar};
use crate::optim::{Adam, AdamConfig};
use crate::ppo::mean;
use crate::rop::{RopScratch, policy_log_prob_hvp};
use crate::sampler::{EnvDistribution, RolloutRequest, Sampler, stream};
use crate::scalar::{Scalar, axpy, norm};
use crate::{StopCheck, check_stop};

/// Which meta-gradient.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MamlOrder {
    /// Exact: through the adaptation, with Hessian-vector products (the paper).
    SecondOrder,
    /// FOMAML: the post-adaptation gradient applied to psi.
    FirstOrder,
}

/// How the second-order meta-gradient forms its Hessian-vector products.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HvpMethod {
    /// Exact (Pearlmutter's R-operator), any precision.
    ROperator,
    /// Central differences of the gradient with step `hvp_step` (f64 only to be accurate).
    CentralDifferences,
}

/// MAML hyperparameters; defaults from MAML-RL practice (Finn et al., ProMP, garage and
/// learn2learn use these magnitudes) and ProMP (Rothfuss et al. 2019) for the outer loop, as
/// measured in `docs/learning.md`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MamlConfig {
    /// Seeds the initialisation and every rollout (set from the job's seed).
    pub seed: u64,
    /// Hidden layers of the policy (the paper: 3 x 64), tanh.
    pub hidden: Vec<usize>,
    /// Env configurations per meta-iteration (the job's `budget.meta_batch`).
    pub meta_batch: usize,
    /// What each task samples before each inner step (K trajectories) and after adapting (K').
    pub inner_length: RolloutLength,
    pub outer_length: RolloutLength,
    /// Inner learning rate alpha (the job's `budget.inner_lr`); with Meta-SGD, the learned
    /// rates' start.
    pub inner_lr: f64,
    pub inner_steps: usize,
    /// How each inner step sizes itself ([`InnerRule`]); left out of the serialised form when
    /// it is the paper's vanilla step, so the jobs and checkpoints that never set it read as
    /// before.
    #[serde(skip_serializing_if = "InnerRule::is_vanilla")]
    pub inner_rule: InnerRule,
    /// Outer Adam: ProMP's lr 1e-3 (the spec's 5e-4 with 5 steps hardly moves psi: see
    /// `docs/learning.md`).
    pub outer_adam: AdamConfig,
    /// Outer epochs per meta-iteration over the same post-adaptation samples (ProMP: 5 steps).
    pub outer_steps: usize,
    /// Each outer epoch splits the meta-batch's tasks (shuffled) into this many groups (at
    /// most one per task) and takes one Adam step on each group's mean meta-gradient: more,
    /// cheaper, noisier steps, as PPO's minibatches. 1: one full-batch step per epoch
    /// (MAML-RL, ProMP).
    pub outer_minibatches: usize,
    /// Stop the outer steps once the mean over tasks of approx_kl (adapted policy against the
    /// one that sampled) exceeds this, measured before each step. None: never.
    pub outer_target_kl: Option<f64>,
    /// Clip of the outer PPO surrogate (ProMP: 0.3).
    pub clip_coef: f64,
    pub gamma: f64,
    /// GAE lambda over the baseline (MAML-RL and ProMP use 1: Monte-Carlo returns).
    pub gae_lambda: f64,
    /// The per-task baseline of the inner and outer advantages (MAML-RL: `linear_feature`).
    pub baseline: Baseline,
    pub normalize_adv: bool,
    pub order: MamlOrder,
    pub hvp: HvpMethod,
    /// Step of [`HvpMethod::CentralDifferences`]; None: `eps^(1/3)` of the type.
    pub hvp_step: Option<f64>,
    pub normalize_obs: bool,
    pub init_log_std: f64,
    /// psi's log-std parameters are kept inside [lo, hi] after every outer step.
    pub log_std_bounds: [f64; 2],
    pub policy_out_gain: f64,
    /// Threads for the per-task meta-gradients (summed in task order: results do not depend on
    /// the count).
    pub threads: usize,
}

impl Default for MamlConfig {
    fn default() -> Self {
        MamlConfig {
            seed: 0,
            hidden: vec![64, 64, 64],
            meta_batch: 20,
            inner_length: RolloutLength::Episodes(20),
            outer_length: RolloutLength::Episodes(20),
            inner_lr: 0.1,
            inner_steps: 1,
            inner_rule: InnerRule::Vanilla,
            outer_adam: AdamConfig { lr: 5e-4, ..AdamConfig::default() },
            outer_steps: 5,
            outer_minibatches: 1,
            outer_target_kl: None,
            clip_coef: 0.2,
            gamma: 0.995,
            gae_lambda: 1.0,
            baseline: Baseline::LinearFeature,
            normalize_adv: true,
            order: MamlOrder::SecondOrder,
            hvp: HvpMethod::ROperator,
            hvp_step: None,
            normalize_obs: true,
            init_log_std: 0.0,
            log_std_bounds: [-20.0, 2.0],
            policy_out_gain: 0.01,
            threads: 1,
        }
    }
}

impl MamlConfig {
    pub fn validate(&self) -> Result<()> {
        check_counts(&[
            ("meta_batch", self.meta_batch),
            ("outer_steps", self.outer_steps),
            ("outer_minibatches", self.outer_minibatches),
            ("threads", self.threads),
        ])?;
        check_hidden(&self.hidden)?;
        check_non_negative(&[
            ("inner_lr", self.inner_lr),
            ("gamma", self.gamma),
            ("gae_lambda", self.gae_lambda),
            ("clip_coef", self.clip_coef),
            ("outer_adam.lr", self.outer_adam.lr),
            ("policy_out_gain", self.policy_out_gain),
        ])?;
        let bad = |field: &'static str, reason: &str| Err(LearnerError::Config { field, reason: reason.into() });
        if let Some(h) = self.hvp_step
            && !(h.is_finite() && h > 0.0)
        {
            return bad("hvp_step", "must be finite and positive");
        }
        if let Some(kl) = self.outer_target_kl
            && !(kl.is_finite() && kl > 0.0)
        {
            return bad("outer_target_kl", "must be finite and positive (or null for no early stop)");
        }
        if self.gamma > 1.0 {
            return bad("gamma", "must be at most 1");
        }
        if self.gae_lambda > 1.0 {
            return bad("gae_lambda", "must be at most 1");
        }
        check_log_std(self.log_std_bounds, self.init_log_std)?;
        self.inner_rule.validate()?;
        self.outer_adam.validate().map_err(|e| match e {
            LearnerError::Config { field, reason } => LearnerError::Config {
                field: match field {
                    "adam.lr" => "outer_adam.lr",
                    "adam.beta1" => "outer_adam.beta1",
                    "adam.beta2" => "outer_adam.beta2",
                    _ => "outer_adam.eps",
                },
                reason,
            },
            e => e,
        })
    }
}

/// A batch and its advantages, in the learner's precision.
pub type BatchAdv<T> = (Batch<T>, Vec<T>);

/// One task's fixed data for the meta-gradient: the batch and advantages of every inner step,
/// and of the post-adaptation samples (whose recorded log-probs are PPO's old policy).
#[derive(Debug, Clone)]
pub struct TaskData<T> {
    pub inner: Vec<(Batch<T>, Vec<T>)>,
    pub outer: (Batch<T>, Vec<T>),
}

/// Reusable buffers.
#[derive(Debug, Clone, Default)]
pub struct Workspace<T> {
    tape: PolicyTape<T>,
    d_logp: Vec<T>,
    /// The forward and backward pass of each inner step, kept for the R-operator.
    inner: Vec<PolicyTape<T>>,
    rop: RopScratch<T>,
    kl: KlScratch<T>,
}

/// Inner loss `-mean(logp A)`; adds its gradient to `grad`.
pub fn pg_loss<T: Scalar>(
    spec: &PolicySpec,
    theta: &[T],
    b: &Batch<T>,
    adv: &[T],
    ws: &mut Workspace<T>,
    grad: &mut [T],
) -> f64 {
    pg_loss_on(spec, theta, b, adv, &mut ws.tape, &mut ws.d_logp, grad)
}

/// [`pg_loss`] on a given tape; `d_logp` is left holding the loss's weights `-A / n`.
fn pg_loss_on<T: Scalar>(
    spec: &PolicySpec,
    theta: &[T],
    b: &Batch<T>,
    adv: &[T],
    tape: &mut PolicyTape<T>,
    d_logp: &mut Vec<T>,
    grad: &mut [T],
) -> f64 {
    let (logp, _) = policy_log_prob(spec, theta, &b.obs, &b.actions, b.n, tape);
    let inv_n = T::from_f64(1.0 / b.n as f64);
    let loss = -logp.iter().zip(adv).map(|(&l, &a)| (l * a).to_f64()).sum::<f64>() / b.n as f64;
    d_logp.clear();
    d_logp.extend(adv.iter().map(|&a| -a * inv_n));
    policy_backward(spec, theta, tape, d_logp, T::ZERO, grad);
    loss
}

/// The outer loss (PPO clipped surrogate against the recorded log-probs); adds its gradient to
/// `grad`. Returns (loss, approx_kl, clip_frac).
pub fn surrogate_loss<T: Scalar>(
    spec: &PolicySpec,
    theta: &[T],
    b: &Batch<T>,
    adv: &[T],
    clip: f64,
    ws: &mut Workspace<T>,
    grad: &mut [T],
) -> (f64, f64, f64) {
    let (logp, _) = policy_log_prob(spec, theta, &b.obs, &b.actions, b.n, &mut ws.tape);
    let inv_n = T::from_f64(1.0 / b.n as f64);
    let (loss, kl, clipped) = crate::ppo::clipped_surrogate(logp, &b.old_log_probs, adv, clip, inv_n, &mut ws.d_logp);
    let d = std::mem::take(&mut ws.d_logp);
    policy_backward(spec, theta, &mut ws.tape, &d, T::ZERO, grad);
    ws.d_logp = d;
    let n = b.n as f64;
    (loss / n, kl / n, clipped as f64 / n)
}

/// [`crate::nn::sampled_kl`] of `theta` on `b`: read after an adaptation step, how far alpha
/// moved the policy.
pub fn sampled_kl<T: Scalar>(spec: &PolicySpec, theta: &[T], b: &Batch<T>, ws: &mut Workspace<T>) -> f64 {
    crate::nn::sampled_kl(spec, theta, &b.obs, &b.actions, &b.old_log_probs, &mut ws.tape)
}

/// One adaptation step `theta - lr * grad L_in(theta)` (also meta-test's update rule).
pub fn pg_step<T: Scalar>(
    spec: &PolicySpec,
    theta: &[T],
    b: &Batch<T>,
    adv: &[T],
    lr: f64,
    ws: &mut Workspace<T>,
) -> Vec<T> {
    let mut g = vec![T::ZERO; theta.len()];
    pg_loss(spec, theta, b, adv, ws, &mut g);
    let mut out = theta.to_vec();
    axpy(T::from_f64(-lr), &g, &mut out);
    out
}

/// One inner step from `theta` by `step`'s rule on batch `b` (also meta-test's update rule);
/// returns the new parameters and what the step took.
pub fn inner_step<T: Scalar>(
    spec: &PolicySpec,
    theta: &[T],
    b: &Batch<T>,
    adv: &[T],
    step: Step<'_, T>,
    ws: &mut Workspace<T>,
) -> (Vec<T>, Taken) {
    if let Step::Vanilla(lr) = step {
        return (pg_step(spec, theta, b, adv, lr, ws), Taken::Fixed);
    }
    let mut g = vec![T::ZERO; theta.len()];
    pg_loss(spec, theta, b, adv, ws, &mut g);
    apply_step(spec, theta, &g, b, step, &mut ws.kl)
}

/// `theta` moved along `-g` by the rule (`g` the inner gradient at `theta` on `b`).
fn apply_step<T: Scalar>(
    spec: &PolicySpec,
    theta: &[T],
    g: &[T],
    b: &Batch<T>,
    step: Step<'_, T>,
    kl: &mut KlScratch<T>,
) -> (Vec<T>, Taken) {
    let mut next = theta.to_vec();
    let taken = match step {
        Step::Vanilla(lr) => {
            axpy(T::from_f64(-lr), g, &mut next);
            Taken::Fixed
        }
        Step::MetaSgd(lrs) => {
            for ((x, &gi), &a) in next.iter_mut().zip(g).zip(lrs) {
                *x -= a * gi;
            }
            Taken::Fixed
        }
        Step::KlNormalized { kl_target, max_lr } => {
            let taken = kl_normalized_lr(spec, theta, g, &b.obs, b.n, kl_target, max_lr, kl);
            if let Taken::Kl { lr, .. } = taken {
                axpy(T::from_f64(-lr), g, &mut next);
            }
            taken
        }
    };
    (next, taken)
}

/// The chain `theta_0 = psi, theta_{j+1} = theta_j - alpha grad L_in_j(theta_j)`, all of it.
pub fn adapt<T: Scalar>(
    spec: &PolicySpec,
    psi: &[T],
    task: &TaskData<T>,
    alpha: f64,
    ws: &mut Workspace<T>,
) -> Vec<Vec<T>> {
    adapt_with(spec, psi, task, Step::Vanilla(alpha), ws)
}

/// [`adapt`] by any inner step rule.
pub fn adapt_with<T: Scalar>(
    spec: &PolicySpec,
    psi: &[T],
    task: &TaskData<T>,
    step: Step<'_, T>,
    ws: &mut Workspace<T>,
) -> Vec<Vec<T>> {
    let mut thetas = vec![psi.to_vec()];
    for (b, adv) in &task.inner {
        let (next, _) = inner_step(spec, thetas.last().expect("the chain starts with psi"), b, adv, step, ws);
        thetas.push(next);
    }
    thetas
}

/// `H v` of the inner loss at `theta` by central differences of its gradient (see module doc).
pub fn hvp<T: Scalar>(
    spec: &PolicySpec,
    theta: &[T],
    b: &Batch<T>,
    adv: &[T],
    v: &[T],
    step: f64,
    ws: &mut Workspace<T>,
) -> Vec<T> {
    let nv = norm(v);
    let mut out = vec![T::ZERO; v.len()];
    if nv == T::ZERO {
        return out;
    }
    let h = T::from_f64(step);
    let scale = h / nv;
    let mut plus = theta.to_vec();
    axpy(scale, v, &mut plus);
    let mut minus = theta.to_vec();
    axpy(-scale, v, &mut minus);
    let mut gm = vec![T::ZERO; v.len()];
    pg_loss(spec, &plus, b, adv, ws, &mut out);
    pg_loss(spec, &minus, b, adv, ws, &mut gm);
    let f = nv / (T::from_f64(2.0) * h);
    for (o, &m) in out.iter_mut().zip(&gm) {
        *o = (*o - m) * f;
    }
    out
}

/// `H v` of the inner loss at `theta`, exact (R-operator): one gradient pass for the primal
/// quantities, then the tangent pass. [`meta_gradient_with`] reuses the adaptation's pass instead.
pub fn hvp_exact<T: Scalar>(
    spec: &PolicySpec,
    theta: &[T],
    b: &Batch<T>,
    adv: &[T],
    v: &[T],
    ws: &mut Workspace<T>,
) -> Vec<T> {
    let mut g = vec![T::ZERO; theta.len()];
    pg_loss(spec, theta, b, adv, ws, &mut g);
    let mut out = vec![T::ZERO; v.len()];
    policy_log_prob_hvp(spec, theta, &ws.tape, &ws.d_logp, v, &mut ws.rop, &mut out);
    out
}

/// The whole meta-objective of one task, `L_out(theta_n(psi))`, for finite-difference checks.
pub fn meta_objective<T: Scalar>(spec: &PolicySpec, psi: &[T], task: &TaskData<T>, alpha: f64, clip: f64) -> f64 {
    meta_objective_with(spec, psi, task, Step::Vanilla(alpha), clip)
}

/// [`meta_objective`] by any inner step rule (with Meta-SGD, a function of the rates too).
pub fn meta_objective_with<T: Scalar>(
    spec: &PolicySpec,
    psi: &[T],
    task: &TaskData<T>,
    step: Step<'_, T>,
    clip: f64,
) -> f64 {
    let mut ws = Workspace::default();
    let thetas = adapt_with(spec, psi, task, step, &mut ws);
    let mut g = vec![T::ZERO; psi.len()];
    let theta_n = thetas.last().expect("the chain starts with psi");
    surrogate_loss(spec, theta_n, &task.outer.0, &task.outer.1, clip, &mut ws, &mut g).0
}

/// What one task's meta-gradient reports besides the gradient.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MetaGradStats {
    pub loss: f64,
    pub approx_kl: f64,
    pub clip_frac: f64,
}

/// `d L_out(theta_n(psi)) / d psi` for one task, with central-difference Hessian-vector
/// products of step `hvp_step` (the oracle; [`meta_gradient_with`] chooses).
#[allow(clippy::too_many_arguments)]
pub fn meta_gradient<T: Scalar>(
    spec: &PolicySpec,
    psi: &[T],
    task: &TaskData<T>,
    alpha: f64,
    clip: f64,
    order: MamlOrder,
    hvp_step: f64,
    ws: &mut Workspace<T>,
) -> (Vec<T>, MetaGradStats) {
    meta_gradient_with(spec, psi, task, alpha, clip, order, HvpMethod::CentralDifferences, hvp_step, ws)
}

/// `d L_out(theta_n(psi)) / d psi` for one task; `hvp_step` is read by central differences only.
#[allow(clippy::too_many_arguments)]
pub fn meta_gradient_with<T: Scalar>(
    spec: &PolicySpec,
    psi: &[T],
    task: &TaskData<T>,
    alpha: f64,
    clip: f64,
    order: MamlOrder,
    method: HvpMethod,
    hvp_step: f64,
    ws: &mut Workspace<T>,
) -> (Vec<T>, MetaGradStats) {
    let (g, _, stats) = meta_gradient_rule(spec, psi, task, Step::Vanilla(alpha), clip, order, method, hvp_step, ws);
    (g, stats)
}

/// `d L_out(theta_n(psi)) / d psi` for one task with any inner step rule, and (Meta-SGD) the
/// gradient in the per-parameter rates (empty for the other rules).
///
/// Backwards from `v = grad L_out(theta_n)`, one vector-Jacobian product per step, last first:
/// vanilla `v <- v - alpha H v`; Meta-SGD `grad_alpha -= g (.) v`, then
/// `v <- v - H (alpha (.) v)`; KL-normalised (see [`crate::inner`]) `v <- v - a H (v - c K2)
/// - c (K1 + K2)` with `c = (g . v) / (g . K2)`, or `v - a H v` where the rate was capped.
/// First order drops every `H` term and the KL rate's dependence on psi.
#[allow(clippy::too_many_arguments)]
pub fn meta_gradient_rule<T: Scalar>(
    spec: &PolicySpec,
    psi: &[T],
    task: &TaskData<T>,
    step: Step<'_, T>,
    clip: f64,
    order: MamlOrder,
    method: HvpMethod,
    hvp_step: f64,
    ws: &mut Workspace<T>,
) -> (Vec<T>, Vec<T>, MetaGradStats) {
    // The adaptation chain as [`adapt_with`] computes it, each step's tape kept for the
    // R-operator.
    let mut thetas = vec![psi.to_vec()];
    ws.inner.resize_with(task.inner.len(), PolicyTape::new);
    let mut weights = Vec::with_capacity(task.inner.len());
    let mut grads = Vec::with_capacity(task.inner.len());
    let mut taken = Vec::with_capacity(task.inner.len());
    for (j, (b, adv)) in task.inner.iter().enumerate() {
        let mut g = vec![T::ZERO; psi.len()];
        pg_loss_on(spec, &thetas[j], b, adv, &mut ws.inner[j], &mut ws.d_logp, &mut g);
        weights.push(ws.d_logp.clone());
        let (next, t) = apply_step(spec, &thetas[j], &g, b, step, &mut ws.kl);
        thetas.push(next);
        taken.push(t);
        grads.push(g);
    }
    let mut g = vec![T::ZERO; psi.len()];
    let theta_n = thetas.last().expect("the chain starts with psi");
    let (loss, approx_kl, clip_frac) = surrogate_loss(spec, theta_n, &task.outer.0, &task.outer.1, clip, ws, &mut g);
    let mut g_lrs = match step {
        Step::MetaSgd(lrs) => vec![T::ZERO; lrs.len()],
        _ => Vec::new(),
    };
    let second = order == MamlOrder::SecondOrder;
    for (j, (b, adv)) in task.inner.iter().enumerate().rev() {
        // H u of the inner loss at theta_j.
        let hvp_of = |u: &[T], ws: &mut Workspace<T>| -> Vec<T> {
            match method {
                HvpMethod::ROperator => {
                    let mut hv = vec![T::ZERO; u.len()];
                    policy_log_prob_hvp(spec, &thetas[j], &ws.inner[j], &weights[j], u, &mut ws.rop, &mut hv);
                    hv
                }
                HvpMethod::CentralDifferences => hvp(spec, &thetas[j], b, adv, u, hvp_step, ws),
            }
        };
        match (step, taken[j]) {
            (Step::Vanilla(alpha), _) => {
                if second {
                    let hv = hvp_of(&g, ws);
                    axpy(T::from_f64(-alpha), &hv, &mut g);
                }
            }
            (Step::MetaSgd(lrs), _) => {
                for ((d, &gj), &v) in g_lrs.iter_mut().zip(&grads[j]).zip(&g) {
                    *d -= gj * v;
                }
                if second {
                    let u: Vec<T> = lrs.iter().zip(&g).map(|(&a, &v)| a * v).collect();
                    let hv = hvp_of(&u, ws);
                    axpy(-T::ONE, &hv, &mut g);
                }
            }
            (Step::KlNormalized { .. }, Taken::Kl { lr, capped }) => {
                if !second {
                    continue;
                }
                if capped {
                    let hv = hvp_of(&g, ws);
                    axpy(T::from_f64(-lr), &hv, &mut g);
                    continue;
                }
                let (mut k1, mut k2) = (vec![T::ZERO; g.len()], vec![T::ZERO; g.len()]);
                gaussian_kl(spec, &thetas[j], &thetas[j + 1], &b.obs, b.n, &mut ws.kl, Some(&mut k1), Some(&mut k2));
                let dot = |x: &[T], y: &[T]| x.iter().zip(y).map(|(&a, &b)| a.to_f64() * b.to_f64()).sum::<f64>();
                let c = dot(&grads[j], &g) / dot(&grads[j], &k2);
                let mut u = g.clone();
                axpy(T::from_f64(-c), &k2, &mut u);
                let hu = hvp_of(&u, ws);
                axpy(T::from_f64(-lr), &hu, &mut g);
                axpy(T::from_f64(-c), &k1, &mut g);
                axpy(T::from_f64(-c), &k2, &mut g);
            }
            (Step::KlNormalized { .. }, Taken::Fixed) => unreachable!("the KL rule's steps record their rate"),
        }
    }
    (g, g_lrs, MetaGradStats { loss, approx_kl, clip_frac })
}

/// Per-iteration report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MamlMetrics {
    pub iteration: u64,
    /// Mean episode return before adaptation (the first inner samples) and after.
    pub pre_adaptation_return: Option<f64>,
    pub post_adaptation_return: Option<f64>,
    /// Mean over tasks of [`sampled_kl`] of the adapted theta' from psi on psi's own (first
    /// inner) samples: how far the inner step moves the policy.
    pub adaptation_kl: f64,
    /// Rules that size their steps: the mean over tasks of the first step's learning rate
    /// (KL-normalised), or the mean of the learned rates (Meta-SGD). None for the vanilla step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inner_lr: Option<f64>,
    /// KL-normalised rule: the mean over tasks of the closed-form KL of the first step (what
    /// the rule sets to its target). None otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inner_kl_exact: Option<f64>,
    /// Mean over tasks of the baseline's explained variance of the first inner samples'
    /// reward-to-go: how much of the return the inner step's advantages explain away.
    pub baseline_explained_variance: f64,
    /// Outer surrogate at the first outer step; KL and clip fraction at the last step taken
    /// (measured before it).
    pub outer_loss: f64,
    pub approx_kl: f64,
    pub clip_frac: f64,
    /// Outer steps taken (fewer than `outer_steps` after an outer target-KL stop).
    pub outer_steps: usize,
    /// Mean of psi's log-std after the iteration.
    pub log_std_mean: f64,
    pub samples: usize,
}

impl MamlMetrics {
    pub fn named(&self) -> Vec<(&'static str, f64)> {
        let mut v = vec![
            ("losses/outer", self.outer_loss),
            ("losses/approx_kl", self.approx_kl),
            ("losses/clip_frac", self.clip_frac),
            ("charts/outer_steps", self.outer_steps as f64),
            ("charts/log_std_mean", self.log_std_mean),
            ("charts/samples", self.samples as f64),
            ("adaptation/inner_kl", self.adaptation_kl),
            ("adaptation/baseline_explained_variance", self.baseline_explained_variance),
        ];
        if let Some(x) = self.inner_lr {
            v.push(("adaptation/inner_lr", x));
        }
        if let Some(x) = self.inner_kl_exact {
            v.push(("adaptation/inner_kl_exact", x));
        }
        if let Some(r) = self.pre_adaptation_return {
            v.push(("charts/pre_adaptation_return", r));
        }
        if let Some(r) = self.post_adaptation_return {
            v.push(("charts/post_adaptation_return", r));
            v.push(("charts/episodic_return", r));
        }
        v
    }
}

/// The weight a warm start's observation statistics enter with ([`Maml::warm_start`]): that
/// of a million observations (about a dozen meta-iterations of 10 tasks x 8 episodes x 1,000
/// steps), so MAML's own samples take over gradually rather than at once.
pub const WARM_START_OBS_COUNT: f64 = 1e6;

/// MAML's full state: psi, outer Adam, normaliser, iteration.
#[derive(Debug, Clone)]
pub struct Maml<T: Scalar> {
    pub cfg: MamlConfig,
    pub spec: PolicySpec,
    pub psi: Vec<T>,
    pub adam: Adam<T>,
    /// Meta-SGD's per-parameter inner learning rates, meta-learned with psi (empty under the
    /// other rules), and their own Adam state (the outer optimiser's settings).
    pub inner_lrs: Vec<T>,
    pub adam_lrs: Adam<T>,
    pub obs_rms: RunningMeanStd,
    pub iteration: u64,
}

/// The critic shipped with MAML's bundles: MAML uses the linear baseline, so actors get a
/// zero linear critic (values and bootstrap values 0, never read by MAML).
pub fn zero_critic(obs_dim: usize) -> Mlp {
    let shape = MlpShape::new(obs_dim, &[], 1);
    Mlp { params: vec![0.0; shape.n_params()], shape }
}

impl<T: Scalar> Maml<T> {
    pub fn new(cfg: MamlConfig, obs_dim: usize, head: Head) -> Result<Self> {
        cfg.validate()?;
        cfg.inner_rule.check_head(head)?;
        let out = match head {
            Head::Gaussian { act_dim } => act_dim,
            Head::Categorical { n } => n,
        };
        if obs_dim == 0 || out == 0 {
            return Err(LearnerError::Config { field: "obs_dim/head", reason: "dimensions must be positive".into() });
        }
        let spec = PolicySpec { shape: MlpShape::new(obs_dim, &cfg.hidden, out), head };
        let mut rng = Rng::derived(cfg.seed, &[stream::INIT]);
        let mut psi = spec.shape.init(&mut rng, cfg.policy_out_gain);
        if let Head::Gaussian { act_dim } = head {
            psi.extend(std::iter::repeat_n(cfg.init_log_std as f32, act_dim));
        }
        let n = psi.len();
        let n_lrs = if cfg.inner_rule == InnerRule::MetaSgd { n } else { 0 };
        Ok(Maml {
            inner_lrs: vec![T::from_f64(cfg.inner_lr); n_lrs],
            adam_lrs: Adam::new(n_lrs),
            cfg,
            spec,
            psi: to_scalar(&psi),
            adam: Adam::new(n),
            obs_rms: RunningMeanStd::new(obs_dim),
            iteration: 0,
        })
    }

    /// Warm start: psi becomes `init`'s policy (a pre-trained skill, say) and the observation
    /// statistics its normaliser's, before the first meta-iteration. An option a report must
    /// label: MAML from scratch is the paper's method. The bundle carries no sample count, so the
    /// statistics enter with the weight of `WARM_START_OBS_COUNT` observations.
    pub fn warm_start(&mut self, init: &PolicyBundle) -> Result<()> {
        let bad = |reason: String| Err(LearnerError::Config { field: "warm_start", reason });
        if self.iteration != 0 {
            return bad(format!("only before the first meta-iteration, not at {}", self.iteration));
        }
        if init.policy.shape != self.spec.shape || init.policy.head != self.spec.head {
            return bad(format!(
                "the policy is {:?} {:?}, this MAML's {:?} {:?}",
                init.policy.shape, init.policy.head, self.spec.shape, self.spec.head
            ));
        }
        if init.policy.params.len() != self.psi.len() {
            return bad(format!("{} parameters, expected {}", init.policy.params.len(), self.psi.len()));
        }
        self.psi = to_scalar(&init.policy.params);
        check_finite("warm-start parameters", &self.psi)?;
        crate::nn::clamp_log_std(&self.spec, &mut self.psi, self.cfg.log_std_bounds);
        let n = &init.normalizer;
        if self.cfg.normalize_obs && n.mean.len() == self.spec.obs_dim() && n.inv_std.len() == n.mean.len() {
            // The first bundle normalises as `init` did.
            self.obs_rms = RunningMeanStd::thawed(n, WARM_START_OBS_COUNT);
        }
        Ok(())
    }

    pub fn normalizer(&self) -> ObsNormalizer {
        if self.cfg.normalize_obs { self.obs_rms.frozen() } else { ObsNormalizer::identity(self.spec.obs_dim()) }
    }

    /// A bundle with the given parameters (psi or an adapted theta) and the current normaliser.
    pub fn bundle_with(&self, params: &[T]) -> PolicyBundle {
        PolicyBundle {
            version: self.iteration,
            policy: PolicyNet { shape: self.spec.shape.clone(), head: self.spec.head, params: to_f32(params) },
            critic: zero_critic(self.spec.obs_dim()),
            normalizer: self.normalizer(),
        }
    }

    /// The meta-learned initialisation as shipped to actors.
    pub fn bundle(&self) -> PolicyBundle {
        self.bundle_with(&self.psi)
    }

    /// The job's inner rule with its values.
    pub fn step_rule(&self) -> Step<'_, T> {
        match self.cfg.inner_rule {
            InnerRule::Vanilla => Step::Vanilla(self.cfg.inner_lr),
            InnerRule::KlNormalized { kl_target, max_lr } => Step::KlNormalized { kl_target, max_lr },
            InnerRule::MetaSgd => Step::MetaSgd(&self.inner_lrs),
        }
    }

    fn hvp_step(&self) -> f64 {
        self.cfg.hvp_step.unwrap_or_else(|| T::EPSILON.to_f64().cbrt())
    }

    /// A task's batch, its advantages and the baseline's explained variance.
    fn task_batch(&self, index: usize, norm: &ObsNormalizer, t: &Trajectory) -> Result<(BatchAdv<T>, f64)> {
        let b: Batch<T> = build_batch(&self.spec, norm, std::slice::from_ref(t)).map_err(|e| reindex(e, index))?;
        let (adv, ev) =
            baseline_fit(&b, self.cfg.baseline, self.cfg.gamma, self.cfg.gae_lambda, self.cfg.normalize_adv)?;
        Ok(((b, to_scalar_f64(&adv)), ev))
    }

    /// One meta-iteration: sample, adapt, sample, `outer_steps` meta-updates. All or nothing.
    pub fn step<S: Sampler>(&mut self, sampler: &mut S, envs: &impl EnvDistribution<S::Env>) -> Result<MamlMetrics> {
        self.step_or_stop(sampler, envs, &crate::never_stop)
    }

    /// [`Maml::step`], giving up (state unchanged) when `stop` says so: before each inner
    /// step's sampling, before the outer sampling and before each outer minibatch step (see
    /// [`crate::StopCheck`]).
    pub fn step_or_stop<S: Sampler>(
        &mut self,
        sampler: &mut S,
        envs: &impl EnvDistribution<S::Env>,
        stop: StopCheck<'_>,
    ) -> Result<MamlMetrics> {
        let (it, seed, m) = (self.iteration, self.cfg.seed, self.cfg.meta_batch);
        let norm = self.normalizer();
        let env_list: Vec<S::Env> =
            (0..m as u64).map(|i| envs.draw(derive_seed(seed, &[stream::MAML_ENV, it, i]))).collect();
        let mut ws = Workspace::default();
        let mut thetas: Vec<Vec<T>> = vec![self.psi.clone(); m];
        let mut tasks_inner: Vec<Vec<(Batch<T>, Vec<T>)>> = vec![Vec::new(); m];
        let mut pre_returns = Vec::new();
        let mut baseline_ev = 0.0;
        let mut seen: Vec<Trajectory> = Vec::new();
        let mut samples = 0;
        let mut first_lrs = Vec::with_capacity(m);
        for j in 0..self.cfg.inner_steps as u64 {
            check_stop(stop)?;
            let trajs = self.sample(sampler, &env_list, &thetas, stream::MAML_INNER, j, self.cfg.inner_length)?;
            for (i, t) in trajs.iter().enumerate() {
                let ((b, adv), ev) = self.task_batch(i, &norm, t)?;
                if j == 0 {
                    pre_returns.extend_from_slice(&b.episode_returns);
                    baseline_ev += ev / m as f64;
                }
                samples += b.n;
                let (next, taken) = inner_step(&self.spec, &thetas[i], &b, &adv, self.step_rule(), &mut ws);
                if let (0, Taken::Kl { lr, .. }) = (j, taken) {
                    first_lrs.push(lr);
                }
                thetas[i] = next;
                check_finite("adapted parameters", &thetas[i])?;
                tasks_inner[i].push((b, adv));
            }
            seen.extend(trajs);
        }
        check_stop(stop)?;
        let trajs = self.sample(sampler, &env_list, &thetas, stream::MAML_OUTER, 0, self.cfg.outer_length)?;
        let mut tasks = Vec::with_capacity(m);
        let mut post_returns = Vec::new();
        for (i, (t, inner)) in trajs.iter().zip(tasks_inner).enumerate() {
            let (outer, _) = self.task_batch(i, &norm, t)?;
            post_returns.extend_from_slice(&outer.0.episode_returns);
            samples += outer.0.n;
            tasks.push(TaskData { inner, outer });
        }
        seen.extend(trajs);
        let adaptation_kl = tasks
            .iter()
            .zip(&thetas)
            .map(|(t, theta)| sampled_kl(&self.spec, theta, &t.inner[0].0, &mut ws))
            .sum::<f64>()
            / m.max(1) as f64;
        // The rules that size their steps also say which size they took, and (KL) how far the
        // step went by the closed form the rule aims at: the sampled estimate above is noisy.
        let (inner_lr, inner_kl_exact) = match self.cfg.inner_rule {
            InnerRule::Vanilla => (None, None),
            InnerRule::MetaSgd => (mean(&self.inner_lrs.iter().map(|x| x.to_f64()).collect::<Vec<_>>()), None),
            InnerRule::KlNormalized { .. } => {
                let exact = tasks
                    .iter()
                    .zip(&thetas)
                    .map(|(t, theta)| {
                        let b = &t.inner[0].0;
                        let theta1 = if self.cfg.inner_steps == 1 {
                            theta.clone()
                        } else {
                            inner_step(&self.spec, &self.psi, b, &t.inner[0].1, self.step_rule(), &mut ws).0
                        };
                        gaussian_kl(&self.spec, &self.psi, &theta1, &b.obs, b.n, &mut ws.kl, None, None)
                    })
                    .sum::<f64>()
                    / m.max(1) as f64;
                (mean(&first_lrs), Some(exact))
            }
        };

        let (psi0, adam0) = (self.psi.clone(), self.adam.clone());
        let (lrs0, adam_lrs0) = (self.inner_lrs.clone(), self.adam_lrs.clone());
        let mut first_loss = 0.0;
        let mut last = MetaGradStats::default();
        let mut steps_taken = 0;
        let mut order: Vec<usize> = (0..tasks.len()).collect();
        let mut shuffle = Rng::derived(seed, &[stream::MAML_OUTER_SHUFFLE, it]);
        let group = tasks.len().div_ceil(self.cfg.outer_minibatches.min(tasks.len()).max(1));
        'epochs: for epoch in 0..self.cfg.outer_steps {
            if self.cfg.outer_minibatches > 1 {
                shuffle.shuffle(&mut order);
            }
            for ids in order.chunks(group) {
                // `outer_steps` x `outer_minibatches` meta-gradients may take minutes: a stop
                // is seen within one of them, and leaves psi, the rates and Adam as they were.
                if let Err(e) = check_stop(stop) {
                    (self.psi, self.adam, self.inner_lrs, self.adam_lrs) = (psi0, adam0, lrs0, adam_lrs0);
                    return Err(e);
                }
                let (g, g_lrs, stats) = match self.meta_grad_mean_full(&tasks, ids) {
                    Ok(v) => v,
                    Err(e) => {
                        (self.psi, self.adam, self.inner_lrs, self.adam_lrs) = (psi0, adam0, lrs0, adam_lrs0);
                        return Err(e);
                    }
                };
                if epoch == 0 && steps_taken == 0 {
                    first_loss = stats.loss;
                }
                last = stats;
                // The KL at psi_s is known only once its gradient is; a step past the limit
                // is not taken (PPO's rule).
                if let Some(limit) = self.cfg.outer_target_kl
                    && stats.approx_kl > limit
                {
                    break 'epochs;
                }
                self.adam.update(&self.cfg.outer_adam, &mut self.psi, &g);
                if !g_lrs.is_empty() {
                    self.adam_lrs.update(&self.cfg.outer_adam, &mut self.inner_lrs, &g_lrs);
                }
                crate::nn::clamp_log_std(&self.spec, &mut self.psi, self.cfg.log_std_bounds);
                steps_taken += 1;
            }
        }
        if let Err(e) = check_finite("meta parameters", &self.psi)
            .and_then(|()| check_finite("Meta-SGD inner learning rates", &self.inner_lrs))
        {
            (self.psi, self.adam, self.inner_lrs, self.adam_lrs) = (psi0, adam0, lrs0, adam_lrs0);
            return Err(e);
        }
        if self.cfg.normalize_obs {
            for t in &seen {
                self.obs_rms.update(&t.obs);
            }
        }
        let metrics = MamlMetrics {
            iteration: it,
            pre_adaptation_return: mean(&pre_returns),
            post_adaptation_return: mean(&post_returns),
            adaptation_kl,
            inner_lr,
            inner_kl_exact,
            baseline_explained_variance: baseline_ev,
            outer_loss: first_loss,
            approx_kl: last.approx_kl,
            clip_frac: last.clip_frac,
            outer_steps: steps_taken,
            log_std_mean: crate::nn::log_std_mean(&self.spec, &self.psi),
            samples,
        };
        self.iteration += 1;
        Ok(metrics)
    }

    fn sample<S: Sampler>(
        &self,
        sampler: &mut S,
        envs: &[S::Env],
        thetas: &[Vec<T>],
        stream_id: u64,
        j: u64,
        length: RolloutLength,
    ) -> Result<Vec<Trajectory>> {
        let requests: Vec<_> = envs
            .iter()
            .zip(thetas)
            .enumerate()
            .map(|(i, (env, theta))| RolloutRequest {
                env: env.clone(),
                policy: Arc::new(self.bundle_with(theta)),
                seed: derive_seed(self.cfg.seed, &[stream_id, self.iteration, i as u64, j]),
                length,
                deterministic: false,
            })
            .collect();
        let trajs = sampler.sample(&requests)?;
        if trajs.len() != requests.len() {
            return Err(LearnerError::SampleCount { expected: requests.len(), got: trajs.len() });
        }
        Ok(trajs)
    }

    /// The mean over tasks of the meta-gradients at the current psi, and the mean stats.
    /// Tasks are split over `threads` but always summed in task order.
    pub fn meta_grad_mean(&self, tasks: &[TaskData<T>]) -> Result<(Vec<T>, MetaGradStats)> {
        let all: Vec<usize> = (0..tasks.len()).collect();
        self.meta_grad_mean_of(tasks, &all)
    }

    /// [`Maml::meta_grad_mean`] over the tasks `ids` (summed in the order given).
    pub fn meta_grad_mean_of(&self, tasks: &[TaskData<T>], ids: &[usize]) -> Result<(Vec<T>, MetaGradStats)> {
        self.meta_grad_mean_full(tasks, ids).map(|(g, _, stats)| (g, stats))
    }

    /// [`Maml::meta_grad_mean_of`] with, under Meta-SGD, the mean gradient in the inner rates
    /// (empty otherwise).
    pub fn meta_grad_mean_full(&self, tasks: &[TaskData<T>], ids: &[usize]) -> Result<(Vec<T>, Vec<T>, MetaGradStats)> {
        let tasks: Vec<&TaskData<T>> = ids.iter().map(|&i| &tasks[i]).collect();
        let (step, clip, order, h) = (self.step_rule(), self.cfg.clip_coef, self.cfg.order, self.hvp_step());
        let method = self.cfg.hvp;
        let one = |task: &TaskData<T>, ws: &mut Workspace<T>| {
            meta_gradient_rule(&self.spec, &self.psi, task, step, clip, order, method, h, ws)
        };
        let per_task: Vec<(Vec<T>, Vec<T>, MetaGradStats)> = if self.cfg.threads <= 1 || tasks.len() <= 1 {
            let mut ws = Workspace::default();
            tasks.iter().map(|t| one(t, &mut ws)).collect()
        } else {
            let chunk = tasks.len().div_ceil(self.cfg.threads);
            std::thread::scope(|sc| {
                let handles: Vec<_> = tasks
                    .chunks(chunk)
                    .map(|c| {
                        sc.spawn(move || {
                            let mut ws = Workspace::default();
                            c.iter().map(|t| one(t, &mut ws)).collect::<Vec<_>>()
                        })
                    })
                    .collect();
                handles.into_iter().flat_map(|h| h.join().expect("a meta-gradient worker does not panic")).collect()
            })
        };
        let n = tasks.len().max(1) as f64;
        let mut g = vec![T::ZERO; self.psi.len()];
        let mut g_lrs = vec![T::ZERO; self.inner_lrs.len()];
        let mut stats = MetaGradStats::default();
        for (gi, gl, s) in &per_task {
            axpy(T::ONE, gi, &mut g);
            axpy(T::ONE, gl, &mut g_lrs);
            stats.loss += s.loss / n;
            stats.approx_kl += s.approx_kl / n;
            stats.clip_frac += s.clip_frac / n;
        }
        let inv = T::from_f64(1.0 / n);
        g.iter_mut().for_each(|x| *x *= inv);
        g_lrs.iter_mut().for_each(|x| *x *= inv);
        check_finite("meta-gradient", &g)?;
        check_finite("meta-gradient of the inner rates", &g_lrs)?;
        Ok((g, g_lrs, stats))
    }
}

fn reindex(e: LearnerError, index: usize) -> LearnerError {
    match e {
        LearnerError::Trajectory { source, .. } => LearnerError::Trajectory { index, source },
        LearnerError::Dimension { field, expected, got, .. } => LearnerError::Dimension { index, field, expected, got },
        LearnerError::BadAction { step, value, n, .. } => LearnerError::BadAction { index, step, value, n },
        e => e,
    }
}

fn to_scalar_f64<T: Scalar>(v: &[f64]) -> Vec<T> {
    v.iter().map(|&x| T::from_f64(x)).collect()
}

/// Meta-test settings (spec: 4 updates at lr 0.01), also the fine-tuning before the maze.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MetaTestConfig {
    /// Seeds the rollouts (set from the job's seed and the unit).
    pub seed: u64,
    /// Gradient updates (the job's `budget.meta_test_updates`; the paper: 4).
    pub updates: usize,
    /// Their step size (the job's `budget.meta_test_lr`; the paper: 0.01).
    pub lr: f64,
    /// How each update sizes its step ([`InnerRule`]; the paper's vanilla step at `lr` by
    /// default, left out of the serialised form then). `kl_normalized` ignores `lr`.
    /// `meta_sgd` is refused: the learned rates do not travel with a policy file.
    #[serde(skip_serializing_if = "InnerRule::is_vanilla")]
    pub inner_rule: InnerRule,
    /// Fresh samples for each update.
    pub length: RolloutLength,
    /// The evaluation after the last update (Table 1: 50 episodes).
    pub eval_length: RolloutLength,
    /// Also evaluate the parameters before each update on `eval_length` fresh episodes, so that
    /// every point of Figure 2 is a mean over as many episodes as the last one. Off: the points
    /// before the last are the means of the update batches (`length`: 2 episodes in the presets),
    /// noise by construction. The updates train on the same batches either way.
    pub eval_every_update: bool,
    /// Discount, GAE lambda and baseline of the update's advantages (as MAML's inner step).
    pub gamma: f64,
    pub gae_lambda: f64,
    pub baseline: Baseline,
    pub normalize_adv: bool,
}

impl MetaTestConfig {
    pub fn validate(&self) -> Result<()> {
        check_non_negative(&[("lr", self.lr), ("gamma", self.gamma), ("gae_lambda", self.gae_lambda)])?;
        self.inner_rule.validate()?;
        if self.inner_rule == InnerRule::MetaSgd {
            return Err(LearnerError::Config {
                field: "inner_rule",
                reason: "meta_sgd is not available at meta-test: the meta-learned rates are not stored with the \
                         policy file (use vanilla or kl_normalized)"
                    .into(),
            });
        }
        if self.gamma > 1.0 || self.gae_lambda > 1.0 {
            let field = if self.gamma > 1.0 { "gamma" } else { "gae_lambda" };
            return Err(LearnerError::Config { field, reason: "must be at most 1".into() });
        }
        Ok(())
    }
}

impl Default for MetaTestConfig {
    fn default() -> Self {
        MetaTestConfig {
            seed: 0,
            updates: 4,
            lr: 0.01,
            inner_rule: InnerRule::Vanilla,
            length: RolloutLength::Episodes(20),
            eval_length: RolloutLength::Episodes(50),
            eval_every_update: false,
            gamma: 0.995,
            gae_lambda: 1.0,
            baseline: Baseline::LinearFeature,
            normalize_adv: true,
        }
    }
}

/// Figure 2's curve for one initialisation and one env config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetaTestReport {
    /// `returns[u]`: mean episode return with the parameters after `u` updates, `u = 0..=k`
    /// (for `u < k` these are the samples that update `u + 1` trains on, or with
    /// `eval_every_update` an evaluation sample of their own; the last is the evaluation sample).
    pub returns: Vec<f64>,
    /// Per-episode returns of the final evaluation (for Table 1's mean and std).
    pub final_episode_returns: Vec<f64>,
    /// `step_kl[u]`: [`sampled_kl`] of the parameters after update `u + 1` from those that
    /// sampled its batch, on that batch.
    pub step_kl: Vec<f64>,
    /// `step_lr[u]`: the learning rate update `u + 1` took (`lr`, or the KL rule's).
    pub step_lr: Vec<f64>,
    /// `step_kl_exact[u]`: the closed-form mean KL of update `u + 1` over its batch's states
    /// (Gaussian policies; empty for a categorical one): what the KL rule sets to its target.
    pub step_kl_exact: Vec<f64>,
    /// The fine-tuned policy (same normaliser, frozen, and critic as `init`).
    pub policy: PolicyBundle,
}

/// [`meta_test_or_stop`] that never stops early.
pub fn meta_test<S: Sampler>(
    sampler: &mut S,
    env: &S::Env,
    init: &PolicyBundle,
    cfg: &MetaTestConfig,
) -> Result<MetaTestReport> {
    meta_test_or_stop(sampler, env, init, cfg, &crate::never_stop)
}

/// Fine-tunes `init` on `env`: `updates` times, sample fresh trajectories and take MAML's inner
/// step (`theta - lr grad(-mean(logp A))`, linear-baseline advantages) at `lr`, or by the
/// configured [`InnerRule`]; then evaluate.
/// The normaliser stays frozen. Computed in f64. Seeds: `(cfg.seed, META_TEST, u)`.
pub fn meta_test_or_stop<S: Sampler>(
    sampler: &mut S,
    env: &S::Env,
    init: &PolicyBundle,
    cfg: &MetaTestConfig,
    stop: StopCheck<'_>,
) -> Result<MetaTestReport> {
    cfg.validate()?;
    cfg.inner_rule.check_head(init.policy.head)?;
    let spec = PolicySpec { shape: init.policy.shape.clone(), head: init.policy.head };
    let step: Step<'_, f64> = match cfg.inner_rule {
        InnerRule::KlNormalized { kl_target, max_lr } => Step::KlNormalized { kl_target, max_lr },
        // validate() refuses Meta-SGD.
        InnerRule::Vanilla | InnerRule::MetaSgd => Step::Vanilla(cfg.lr),
    };
    let mut theta: Vec<f64> = to_scalar(&init.policy.params);
    let mut ws = Workspace::default();
    let mut returns = Vec::with_capacity(cfg.updates + 1);
    let mut step_kl = Vec::with_capacity(cfg.updates);
    let mut step_lr = Vec::with_capacity(cfg.updates);
    let mut step_kl_exact = Vec::with_capacity(cfg.updates);
    for u in 0..=cfg.updates {
        // Up to a thousand updates, each with its own episodes: a stop is seen before each.
        check_stop(stop)?;
        let bundle = Arc::new(PolicyBundle {
            policy: PolicyNet { params: to_f32(&theta), ..init.policy.clone() },
            ..init.clone()
        });
        let length = if u == cfg.updates { cfg.eval_length } else { cfg.length };
        let request = RolloutRequest {
            env: env.clone(),
            policy: bundle.clone(),
            seed: derive_seed(cfg.seed, &[stream::META_TEST, u as u64]),
            length,
            deterministic: false,
        };
        let trajs = sampler.sample(std::slice::from_ref(&request))?;
        if trajs.len() != 1 {
            return Err(LearnerError::SampleCount { expected: 1, got: trajs.len() });
        }
        let b: Batch<f64> = build_batch(&spec, &init.normalizer, &trajs)?;
        if cfg.eval_every_update && u < cfg.updates {
            // Seeds of their own: the update batches are those of the run without it.
            let eval = RolloutRequest {
                seed: derive_seed(cfg.seed, &[stream::META_TEST_EVAL, u as u64]),
                length: cfg.eval_length,
                ..request.clone()
            };
            let trajs = sampler.sample(std::slice::from_ref(&eval))?;
            if trajs.len() != 1 {
                return Err(LearnerError::SampleCount { expected: 1, got: trajs.len() });
            }
            let e: Batch<f64> = build_batch(&spec, &init.normalizer, &trajs)?;
            returns.push(mean(&e.episode_returns).unwrap_or(f64::NAN));
        } else {
            returns.push(mean(&b.episode_returns).unwrap_or(f64::NAN));
        }
        if u == cfg.updates {
            return Ok(MetaTestReport {
                returns,
                final_episode_returns: b.episode_returns,
                step_kl,
                step_lr,
                step_kl_exact,
                policy: (*bundle).clone(),
            });
        }
        let adv = baseline_advantages(&b, cfg.baseline, cfg.gamma, cfg.gae_lambda, cfg.normalize_adv)?;
        let (next, taken) = inner_step(&spec, &theta, &b, &adv, step, &mut ws);
        check_finite("fine-tuned parameters", &next)?;
        step_lr.push(match taken {
            Taken::Kl { lr, .. } => lr,
            Taken::Fixed => cfg.lr,
        });
        if let Head::Gaussian { .. } = spec.head {
            step_kl_exact.push(gaussian_kl(&spec, &theta, &next, &b.obs, b.n, &mut ws.kl, None, None));
        }
        theta = next;
        step_kl.push(sampled_kl(&spec, &theta, &b, &mut ws));
    }
    unreachable!("the loop returns at u == updates")
}
