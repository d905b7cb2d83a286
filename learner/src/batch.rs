//! From trajectories to training arrays: validation, observation normalisation (with the frozen
//! normaliser the data was collected under), GAE, and the linear feature baseline of MAML-RL.

use metahrl_core::policy::{Head, ObsNormalizer};
use metahrl_core::trajectory::{EpisodeSummary, Trajectory};

use serde::{Deserialize, Serialize};

use crate::error::{LearnerError, Result, check_finite};
use crate::nn::PolicySpec;
use crate::scalar::Scalar;

/// Steps of several trajectories, concatenated in trajectory order.
#[derive(Debug, Clone, Default)]
pub struct Batch<T> {
    pub n: usize,
    pub obs_dim: usize,
    /// Normalised observations, `n x obs_dim` (what the networks see).
    pub obs: Vec<T>,
    /// `n x action_width` (categorical: the index as a float).
    pub actions: Vec<T>,
    pub old_log_probs: Vec<T>,
    pub rewards: Vec<f64>,
    /// Critic values recorded at sampling time.
    pub values: Vec<f64>,
    /// Episodes with `start` re-based to the batch.
    pub episodes: Vec<EpisodeSummary>,
    /// Undiscounted returns of the episodes that ended (terminal or time limit), for metrics.
    pub episode_returns: Vec<f64>,
    /// Their lengths in policy decisions.
    pub episode_lengths: Vec<f64>,
}

/// Validates `trajs` against the policy (dimensions, finiteness, action indices) and builds a
/// batch, normalising observations with `normalizer` exactly as actors did (in f32).
pub fn build_batch<T: Scalar>(spec: &PolicySpec, normalizer: &ObsNormalizer, trajs: &[Trajectory]) -> Result<Batch<T>> {
    let obs_dim = spec.obs_dim();
    let aw = spec.action_width();
    let mut b = Batch { obs_dim, ..Default::default() };
    let mut norm = vec![0.0f32; obs_dim];
    for (index, t) in trajs.iter().enumerate() {
        if t.obs_dim != obs_dim {
            return Err(LearnerError::Dimension { index, field: "obs_dim", expected: obs_dim, got: t.obs_dim });
        }
        if t.act_dim != aw {
            return Err(LearnerError::Dimension { index, field: "act_dim", expected: aw, got: t.act_dim });
        }
        t.validate().map_err(|source| LearnerError::Trajectory { index, source })?;
        if let Head::Categorical { n } = spec.head
            && let Some(step) = t.actions.iter().position(|&a| !(a >= 0.0 && a < n as f32 && a.fract() == 0.0))
        {
            return Err(LearnerError::BadAction { index, step, value: t.actions[step], n });
        }
        for row in t.obs.chunks_exact(obs_dim) {
            normalizer.apply(row, &mut norm);
            b.obs.extend(norm.iter().map(|&x| T::from_f32(x)));
        }
        b.actions.extend(t.actions.iter().map(|&x| T::from_f32(x)));
        b.old_log_probs.extend(t.log_probs.iter().map(|&x| T::from_f32(x)));
        b.rewards.extend(t.rewards.iter().map(|&x| x as f64));
        b.values.extend(t.values.iter().map(|&x| x as f64));
        for e in &t.episodes {
            b.episodes.push(EpisodeSummary { start: e.start + b.n as u32, ..*e });
            if e.end != metahrl_core::trajectory::EpisodeEnd::RolloutEnd {
                b.episode_returns.push(e.ret);
                b.episode_lengths.push(f64::from(e.len));
            }
        }
        b.n += t.len();
    }
    if b.n == 0 {
        return Err(LearnerError::Empty("the trajectories hold no steps"));
    }
    Ok(b)
}

/// Generalised advantage estimation over the batch's episodes. `values[t]` is V(s_t); the value
/// after an episode's last step is `bootstrap(episode)` (0 for terminal episodes is the
/// caller's rule). Returns (advantages, returns = advantages + values).
pub fn gae(
    rewards: &[f64],
    values: &[f64],
    episodes: &[EpisodeSummary],
    bootstrap: impl Fn(&EpisodeSummary) -> f64,
    gamma: f64,
    lambda: f64,
) -> (Vec<f64>, Vec<f64>) {
    let mut adv = vec![0.0; rewards.len()];
    for e in episodes {
        let (s, l) = (e.start as usize, e.len as usize);
        let mut next_value = bootstrap(e);
        let mut acc = 0.0;
        for t in (s..s + l).rev() {
            let delta = rewards[t] + gamma * next_value - values[t];
            acc = delta + gamma * lambda * acc;
            adv[t] = acc;
            next_value = values[t];
        }
    }
    let ret = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

/// The critic's bootstrap rule: V(s_T) for truncated episodes, 0 for terminal ones.
pub fn critic_bootstrap(e: &EpisodeSummary) -> f64 {
    if e.end.is_terminal() { 0.0 } else { e.bootstrap_value as f64 }
}

/// Normalises to zero mean and unit std (std + 1e-8, as CleanRL); an error if any is non-finite.
pub fn normalize_advantages(adv: &mut [f64]) -> Result<()> {
    check_finite("advantages", adv)?;
    let n = adv.len() as f64;
    let mean = adv.iter().sum::<f64>() / n;
    // Unbiased std like torch.std, guarded for a single sample.
    let var = adv.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    let inv = 1.0 / (var.sqrt() + 1e-8);
    adv.iter_mut().for_each(|a| *a = (*a - mean) * inv);
    Ok(())
}

/// Discounted reward-to-go within each episode (no bootstrap, as MAML-RL's baselines fit).
pub fn returns_to_go(rewards: &[f64], episodes: &[EpisodeSummary], gamma: f64) -> Vec<f64> {
    let mut ret = vec![0.0; rewards.len()];
    for e in episodes {
        let (s, l) = (e.start as usize, e.len as usize);
        let mut acc = 0.0;
        for t in (s..s + l).rev() {
            acc = rewards[t] + gamma * acc;
            ret[t] = acc;
        }
    }
    ret
}

/// The linear feature baseline of MAML-RL (rllab/garage `LinearFeatureBaseline`, also used by
/// ProMP and pytorch-maml-rl): ridge regression of the reward-to-go on
/// `[o, o^2, t/100, (t/100)^2, (t/100)^3, 1]`, fitted per task on that task's own episodes and
/// evaluated on them. Why not a critic: a task's adaptation sees one small batch, too little to
/// train a value network, and a critic shared across tasks would bias every task's advantages.
/// Returns the baseline value of every step.
pub fn linear_baseline<T: Scalar>(obs: &[T], obs_dim: usize, episodes: &[EpisodeSummary], targets: &[f64]) -> Vec<f64> {
    fit_linear(obs, obs_dim, true, episodes, targets)
}

/// [`linear_baseline`]'s ridge fit, with the observation features or (ProMP's
/// `LinearTimeBaseline`) the time features alone.
fn fit_linear<T: Scalar>(
    obs: &[T],
    obs_dim: usize,
    with_obs: bool,
    episodes: &[EpisodeSummary],
    targets: &[f64],
) -> Vec<f64> {
    let obs_feats = if with_obs { obs_dim } else { 0 };
    let d = 2 * obs_feats + 4;
    let feat = |t: usize, step: usize, out: &mut Vec<f64>| {
        out.clear();
        for &o in &obs[t * obs_dim..t * obs_dim + obs_feats] {
            let o = o.to_f64().clamp(-10.0, 10.0);
            out.push(o);
        }
        for i in 0..obs_feats {
            let o = out[i];
            out.push(o * o);
        }
        let a = step as f64 / 100.0;
        out.extend([a, a * a, a * a * a, 1.0]);
    };
    let mut xtx = vec![0.0; d * d];
    let mut xty = vec![0.0; d];
    let mut f = Vec::with_capacity(d);
    for e in episodes {
        for k in 0..e.len as usize {
            let t = e.start as usize + k;
            feat(t, k, &mut f);
            for i in 0..d {
                xty[i] += f[i] * targets[t];
                for j in 0..=i {
                    xtx[i * d + j] += f[i] * f[j];
                }
            }
        }
    }
    for i in 0..d {
        for j in 0..i {
            xtx[j * d + i] = xtx[i * d + j];
        }
    }
    // garage's rule: start with a tiny ridge and grow it until the solve is well conditioned.
    let mut reg = 1e-5;
    let mut w = None;
    for _ in 0..5 {
        let mut a = xtx.clone();
        for i in 0..d {
            a[i * d + i] += reg;
        }
        if let Some(sol) = cholesky_solve(&mut a, &xty, d)
            && sol.iter().all(|x| x.is_finite())
        {
            w = Some(sol);
            break;
        }
        reg *= 10.0;
    }
    let w = w.unwrap_or_else(|| vec![0.0; d]);
    let mut out = vec![0.0; targets.len()];
    for e in episodes {
        for k in 0..e.len as usize {
            let t = e.start as usize + k;
            feat(t, k, &mut f);
            out[t] = f.iter().zip(&w).map(|(a, b)| a * b).sum();
        }
    }
    out
}

/// Solves `A x = b` for symmetric positive definite `A` (overwritten); `None` if not SPD.
fn cholesky_solve(a: &mut [f64], b: &[f64], d: usize) -> Option<Vec<f64>> {
    for j in 0..d {
        let mut s = a[j * d + j];
        for k in 0..j {
            s -= a[j * d + k] * a[j * d + k];
        }
        if s <= 0.0 || !s.is_finite() {
            return None;
        }
        let l = s.sqrt();
        a[j * d + j] = l;
        for i in j + 1..d {
            let mut s = a[i * d + j];
            for k in 0..j {
                s -= a[i * d + k] * a[j * d + k];
            }
            a[i * d + j] = s / l;
        }
    }
    let mut y = b.to_vec();
    for i in 0..d {
        for k in 0..i {
            y[i] -= a[i * d + k] * y[k];
        }
        y[i] /= a[i * d + i];
    }
    for i in (0..d).rev() {
        for k in i + 1..d {
            y[i] -= a[k * d + i] * y[k];
        }
        y[i] /= a[i * d + i];
    }
    Some(y)
}

/// The baseline MAML's advantages subtract, fitted per task on that task's own batch.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Baseline {
    /// [`linear_baseline`]: observations, their squares and time (MAML-RL, garage, ProMP).
    #[default]
    LinearFeature,
    /// The same ridge fit on the time features alone (ProMP's `LinearTimeBaseline`): the mean
    /// return-to-go at each step, blind to the state.
    LinearTime,
    /// No baseline: the advantage is the reward-to-go (then normalised, if asked).
    Zero,
}

/// The baseline's value of every step of `b`, fitted to `targets` (its reward-to-go).
pub fn baseline_values<T: Scalar>(baseline: Baseline, b: &Batch<T>, targets: &[f64]) -> Vec<f64> {
    match baseline {
        Baseline::LinearFeature => fit_linear(&b.obs, b.obs_dim, true, &b.episodes, targets),
        Baseline::LinearTime => fit_linear(&b.obs, b.obs_dim, false, &b.episodes, targets),
        Baseline::Zero => vec![0.0; targets.len()],
    }
}

/// Advantages for MAML's losses: GAE over `baseline` fitted to this task's reward-to-go
/// (episode ends are not bootstrapped, as in MAML-RL), normalised per task.
pub fn baseline_advantages<T: Scalar>(
    b: &Batch<T>,
    baseline: Baseline,
    gamma: f64,
    lambda: f64,
    normalize: bool,
) -> Result<Vec<f64>> {
    Ok(baseline_fit(b, baseline, gamma, lambda, normalize)?.0)
}

/// [`baseline_advantages`] and the baseline's explained variance of the reward-to-go (1: a
/// perfect fit, 0: no better than its mean), the diagnostic of the fit.
pub fn baseline_fit<T: Scalar>(
    b: &Batch<T>,
    baseline: Baseline,
    gamma: f64,
    lambda: f64,
    normalize: bool,
) -> Result<(Vec<f64>, f64)> {
    let targets = returns_to_go(&b.rewards, &b.episodes, gamma);
    let values = baseline_values(baseline, b, &targets);
    let ev = crate::ppo::explained_variance(&values, &targets);
    let (mut adv, _) = gae(&b.rewards, &values, &b.episodes, |_| 0.0, gamma, lambda);
    if normalize {
        normalize_advantages(&mut adv)?;
    } else {
        check_finite("advantages", &adv)?;
    }
    Ok((adv, ev))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two episodes of 50 steps with rewards `reward(episode, t)`; the one observation feature
    /// is the reward-to-go (scaled into the baseline's clip range) if `observed`, else noise.
    fn batch(reward: impl Fn(usize, usize) -> f64, observed: bool) -> Batch<f64> {
        let len = 50;
        let mut b = Batch { obs_dim: 1, ..Batch::default() };
        for e in 0..2 {
            b.episodes.push(EpisodeSummary {
                start: (e * len) as u32,
                len: len as u32,
                env_steps: len as u32,
                ret: 0.0,
                end: metahrl_core::trajectory::EpisodeEnd::Fell,
                bootstrap_value: 0.0,
            });
            b.rewards.extend((0..len).map(|t| reward(e, t)));
        }
        b.n = b.rewards.len();
        let rtg = returns_to_go(&b.rewards, &b.episodes, 1.0);
        b.obs = (0..b.n).map(|t| if observed { rtg[t] / 100.0 } else { ((t * 13) % 5) as f64 }).collect();
        b
    }

    fn ev(baseline: Baseline, b: &Batch<f64>) -> f64 {
        baseline_fit(b, baseline, 1.0, 1.0, false).unwrap().1
    }

    #[test]
    fn each_baseline_fits_what_it_sees() {
        // Reward-to-go a function of time only: the time baseline explains it.
        let timed = batch(|_, _| 1.0, false);
        assert!(ev(Baseline::LinearTime, &timed) > 0.99, "{}", ev(Baseline::LinearTime, &timed));
        // Reward-to-go that differs between episodes and is observed: only the feature
        // baseline sees it.
        let stated = batch(|e, t| if e == 0 { 1.0 } else { ((t * 7) % 3) as f64 * 2.0 }, true);
        let (feature, time) = (ev(Baseline::LinearFeature, &stated), ev(Baseline::LinearTime, &stated));
        assert!(feature > 0.99 && feature > time + 0.1, "feature {feature}, time {time}");
        // No baseline: the advantage is the reward-to-go itself, explaining nothing.
        let (adv, e0) = baseline_fit(&timed, Baseline::Zero, 1.0, 1.0, false).unwrap();
        assert_eq!(adv, returns_to_go(&timed.rewards, &timed.episodes, 1.0));
        assert!(e0 <= 0.0, "{e0}");
    }
}
