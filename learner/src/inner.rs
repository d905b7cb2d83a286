//! MAML's inner step rules: how far one adaptation step moves the policy.
//!
//! Every rule steps along the inner policy gradient `g = grad L_in(theta)` (the paper's
//! vanilla policy gradient, `L_in = -mean(log pi(a|s) A)`); they differ in the step size, and
//! each is a function of psi that the second-order meta-gradient differentiates exactly
//! (`maml.rs`, checked against finite differences of the whole objective):
//!
//! - [`InnerRule::Vanilla`]: `theta' = theta - alpha g`, alpha fixed (Finn et al. 2017, "Model-
//!   Agnostic Meta-Learning for Fast Adaptation of Deep Networks"; the paper's rule).
//! - [`InnerRule::KlNormalized`]: `theta' = theta - a(theta) g`, with `a` chosen so that the
//!   adapted policy is exactly `kl_target` from the one before the step:
//!   `mean_s KL(pi_theta(.|s) || pi_theta'(.|s)) = kl_target` over the inner batch's states, the
//!   closed-form KL of the two diagonal Gaussians (not its quadratic Fisher approximation, which
//!   underestimates a step that changes the log-std). Found by a safeguarded Newton search on
//!   `sqrt(KL(a))`, which is nearly linear in `a`; a step that cannot reach the target within
//!   `max_lr` is taken at `max_lr`. Why: the inner step's KL at a fixed alpha varies fivefold with
//!   the sample size (most of the gradient at small K is noise), so a fixed alpha is either
//!   timid at large K or wild at small K; a KL-bounded step is what TRPO-MAML (Finn et al. 2017,
//!   the RL experiments: TRPO in the outer loop) and ProMP (Rothfuss et al. 2019, "ProMP:
//!   Proximal Meta-Policy Search", which bounds the KL between pre- and post-update policies)
//!   control; here it is the inner step itself that is bounded, as a trust-region step of the
//!   size TRPO would take along `g`. Its derivative by the implicit function theorem: with `K1`,
//!   `K2` the gradients of the KL in its first and second argument, `c = (g . v) / (g . K2)`,
//!   the vector-Jacobian product of the step is `v - a H (v - c K2) - c (K1 + K2)`.
//! - [`InnerRule::MetaSgd`]: `theta' = theta - alpha (.) g`, `alpha` a vector of per-parameter
//!   step sizes meta-learned with the initialisation by the same outer optimiser (Li et al. 2017,
//!   "Meta-SGD: Learning to Learn Quickly for Few-Shot Learning"). They start at the job's inner
//!   learning rate (Li et al. draw them at random; a constant start makes the first iteration the
//!   vanilla rule's) and are unconstrained, as there.
//!
//! Several inner steps (`budget.inner_steps`) compose with every rule: each step is the rule's
//! step from the parameters the previous one left, on its own fresh samples.

use metahrl_core::policy::Head;
use serde::{Deserialize, Serialize};

use crate::error::{LearnerError, Result};
use crate::nn::{MlpTape, PolicySpec, mlp_backward, mlp_forward};
use crate::scalar::{Scalar, axpy};

/// The inner step rule of a job (`hyperparameters.maml.inner_rule`, and the meta-test's
/// `hyperparameters.meta_test.inner_rule`). Written as `{"rule": "kl_normalized", "kl_target":
/// 0.01}`; left out, the paper's vanilla step.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "rule", rename_all = "snake_case", deny_unknown_fields)]
pub enum InnerRule {
    /// The paper's policy-gradient step at the fixed learning rate.
    #[default]
    Vanilla,
    /// The step scaled so the adapted policy is `kl_target` (nats, mean over the inner batch's
    /// states) from the one before it, at most `max_lr` times the gradient.
    KlNormalized {
        kl_target: f64,
        #[serde(default = "default_max_lr")]
        max_lr: f64,
    },
    /// Per-parameter learned step sizes, starting at the inner learning rate.
    MetaSgd,
}

/// A cap no sensible step reaches (the vanilla rule's alpha is 0.1 for the inner step), there
/// so that a gradient too small to reach the target never asks for an unbounded step.
fn default_max_lr() -> f64 {
    10.0
}

impl InnerRule {
    pub fn is_vanilla(&self) -> bool {
        *self == InnerRule::Vanilla
    }

    /// The rule's own values; fields are named as under the section (`inner_rule.kl_target`).
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, reason: &str| Err(LearnerError::Config { field, reason: reason.into() });
        if let InnerRule::KlNormalized { kl_target, max_lr } = *self {
            if !(kl_target.is_finite() && kl_target > 0.0) {
                return bad("inner_rule.kl_target", "must be finite and positive (nats)");
            }
            if !(max_lr.is_finite() && max_lr > 0.0) {
                return bad("inner_rule.max_lr", "must be finite and positive");
            }
        }
        Ok(())
    }

    /// Refuses a rule the policy's head cannot take: the KL is that of Gaussians.
    pub fn check_head(&self, head: Head) -> Result<()> {
        match (self, head) {
            (InnerRule::KlNormalized { .. }, Head::Categorical { .. }) => Err(LearnerError::Config {
                field: "inner_rule",
                reason: "kl_normalized needs a Gaussian policy".into(),
            }),
            _ => Ok(()),
        }
    }
}

/// One chain's step rule with its values at hand.
#[derive(Debug, Clone, Copy)]
pub enum Step<'a, T> {
    /// Fixed learning rate.
    Vanilla(f64),
    KlNormalized {
        kl_target: f64,
        max_lr: f64,
    },
    /// Per-parameter learning rates, one per policy parameter.
    MetaSgd(&'a [T]),
}

/// What a step took, for the meta-gradient and the metrics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Taken {
    /// Vanilla or Meta-SGD: the rates are the rule's.
    Fixed,
    /// The KL rule's learning rate; `capped`: the target was not reached within `max_lr`, so
    /// the rate is the constant `max_lr`.
    Kl { lr: f64, capped: bool },
}

/// Buffers of the KL computations.
#[derive(Debug, Clone, Default)]
pub struct KlScratch<T> {
    from: MlpTape<T>,
    to: MlpTape<T>,
    d_from: Vec<T>,
    d_to: Vec<T>,
    moved: Vec<T>,
    grad: Vec<T>,
}

/// `mean_s KL(pi_from(.|s) || pi_to(.|s))` over the `n` normalised observations `obs`, for a
/// Gaussian policy (closed form per state:
/// `sum_d l2 - l1 + (e^{2 l1} + (m1 - m2)^2) / (2 e^{2 l2}) - 1/2`). With `grads`, adds its
/// gradient in `from` to the first and in `to` to the second (either may be `None`).
#[allow(clippy::too_many_arguments)]
pub fn gaussian_kl<T: Scalar>(
    spec: &PolicySpec,
    from: &[T],
    to: &[T],
    obs: &[T],
    n: usize,
    s: &mut KlScratch<T>,
    g_from: Option<&mut [T]>,
    g_to: Option<&mut [T]>,
) -> f64 {
    let Head::Gaussian { act_dim } = spec.head else {
        unreachable!("InnerRule::check_head refuses the KL rule for a categorical head")
    };
    let n_mlp = spec.shape.n_params();
    let m1 = mlp_forward(&spec.shape, &from[..n_mlp], obs, n, &mut s.from);
    let m2 = mlp_forward(&spec.shape, &to[..n_mlp], obs, n, &mut s.to);
    let (l1, l2) = (&from[n_mlp..n_mlp + act_dim], &to[n_mlp..n_mlp + act_dim]);
    let inv_n = T::from_f64(1.0 / n.max(1) as f64);
    let half = T::from_f64(0.5);
    let var1: Vec<T> = l1.iter().map(|&l| (l + l).exp()).collect();
    let inv_var2: Vec<T> = l2.iter().map(|&l| (-(l + l)).exp()).collect();
    s.d_from.clear();
    s.d_to.clear();
    let mut kl = 0.0;
    let mut g_l1 = vec![T::ZERO; act_dim];
    let mut g_l2 = vec![T::ZERO; act_dim];
    for (r1, r2) in m1.chunks_exact(act_dim).zip(m2.chunks_exact(act_dim)) {
        for d in 0..act_dim {
            let diff = r1[d] - r2[d];
            let ratio = (var1[d] + diff * diff) * inv_var2[d];
            kl += (l2[d] - l1[d] + half * ratio - half).to_f64();
            let dm = diff * inv_var2[d] * inv_n;
            s.d_from.push(dm);
            s.d_to.push(-dm);
            g_l1[d] += (var1[d] * inv_var2[d] - T::ONE) * inv_n;
            g_l2[d] += (T::ONE - ratio) * inv_n;
        }
    }
    if let Some(g) = g_from {
        mlp_backward(&spec.shape, &from[..n_mlp], &mut s.from, &s.d_from, &mut g[..n_mlp]);
        axpy(T::ONE, &g_l1, &mut g[n_mlp..n_mlp + act_dim]);
    }
    if let Some(g) = g_to {
        mlp_backward(&spec.shape, &to[..n_mlp], &mut s.to, &s.d_to, &mut g[..n_mlp]);
        axpy(T::ONE, &g_l2, &mut g[n_mlp..n_mlp + act_dim]);
    }
    kl / n.max(1) as f64
}

/// The KL rule's learning rate at `theta` along the inner gradient `g`: the `a` in `(0, max_lr]`
/// with `KL(theta, theta - a g) = kl_target` on the batch's states, to rounding.
///
/// Newton's method on `f(a) = sqrt(KL(a)) - sqrt(kl_target)` (KL grows as `a^2` near 0, so its
/// square root is nearly linear and Newton lands in a few steps), kept inside the bracket of
/// the last points below and above the target, bisecting when a Newton step leaves it. The
/// first guess treats the Fisher as the identity. `KL'(a) = -K2 . g`.
#[allow(clippy::too_many_arguments)]
pub fn kl_normalized_lr<T: Scalar>(
    spec: &PolicySpec,
    theta: &[T],
    g: &[T],
    obs: &[T],
    n: usize,
    kl_target: f64,
    max_lr: f64,
    s: &mut KlScratch<T>,
) -> Taken {
    let gnorm = g.iter().map(|x| x.to_f64() * x.to_f64()).sum::<f64>().sqrt();
    if gnorm == 0.0 || !gnorm.is_finite() {
        // No direction: every rate gives the same (zero) step, and no rate reaches the target.
        return Taken::Kl { lr: max_lr, capped: true };
    }
    let root_target = kl_target.sqrt();
    let tol = 64.0 * T::EPSILON.to_f64();
    let eval = |a: f64, s: &mut KlScratch<T>| -> (f64, f64) {
        let mut moved = std::mem::take(&mut s.moved);
        moved.clear();
        moved.extend_from_slice(theta);
        axpy(T::from_f64(-a), g, &mut moved);
        let mut grad = std::mem::take(&mut s.grad);
        grad.clear();
        grad.resize(theta.len(), T::ZERO);
        let kl = gaussian_kl(spec, theta, &moved, obs, n, s, None, Some(&mut grad));
        let slope = -grad.iter().zip(g).map(|(&k, &gi)| k.to_f64() * gi.to_f64()).sum::<f64>();
        (s.moved, s.grad) = (moved, grad);
        (kl, slope)
    };
    let (mut lo, mut hi, mut hi_known) = (0.0f64, max_lr, false);
    let mut a = ((2.0 * kl_target).sqrt() / gnorm).clamp(f64::MIN_POSITIVE, max_lr);
    for _ in 0..100 {
        let (kl, slope) = eval(a, s);
        let f = if kl.is_finite() { kl.max(0.0).sqrt() - root_target } else { f64::INFINITY };
        if f.abs() <= tol * root_target {
            return Taken::Kl { lr: a, capped: false };
        }
        if f < 0.0 {
            if a >= max_lr {
                return Taken::Kl { lr: max_lr, capped: true };
            }
            lo = a;
        } else {
            hi = a;
            hi_known = true;
        }
        // d sqrt(KL) / da = KL' / (2 sqrt(KL)).
        let newton = if kl > 0.0 && slope > 0.0 && f.is_finite() { a - f * 2.0 * kl.sqrt() / slope } else { f64::NAN };
        a = if newton > lo && newton < hi {
            newton
        } else if hi_known {
            0.5 * (lo + hi)
        } else {
            (2.0 * a).min(max_lr)
        };
        if hi_known && hi - lo <= 4.0 * T::EPSILON.to_f64() * hi {
            break;
        }
    }
    // The bracket shrank to rounding without |f| under the tolerance (f32 sums): the rate is a
    // root to the precision the type can say.
    Taken::Kl { lr: a, capped: false }
}
