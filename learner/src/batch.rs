//! From trajectories to training arrays: validation, observation normalisation (with the frozen
//! normaliser the data was collected under), GAE, and the linear feature baseline of MAML-RL.

use metahrl_core::policy::{Head, ObsNormalizer};
use metahrl_core::trajectory::{EpisodeSummary, Trajectory};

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
    let d = 2 * obs_dim + 4;
    let feat = |t: usize, step: usize, out: &mut Vec<f64>| {
        out.clear();
        for &o in &obs[t * obs_dim..(t + 1) * obs_dim] {
            let o = o.to_f64().clamp(-10.0, 10.0);
            out.push(o);
        }
        for i in 0..obs_dim {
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

/// Advantages for MAML's losses: GAE over the linear baseline fitted to this task's reward-to-go
/// (episode ends are not bootstrapped, as in MAML-RL), normalised per task.
pub fn baseline_advantages<T: Scalar>(b: &Batch<T>, gamma: f64, lambda: f64, normalize: bool) -> Result<Vec<f64>> {
    let targets = returns_to_go(&b.rewards, &b.episodes, gamma);
    let values = linear_baseline(&b.obs, b.obs_dim, &b.episodes, &targets);
    let (mut adv, _) = gae(&b.rewards, &values, &b.episodes, |_| 0.0, gamma, lambda);
    if normalize {
        normalize_advantages(&mut adv)?;
    } else {
        check_finite("advantages", &adv)?;
    }
    Ok(adv)
}
