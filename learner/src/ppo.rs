//! PPO (Schulman et al. 2017), CleanRL style: clipped surrogate, value loss, optional entropy
//! bonus, epochs over shuffled minibatches, per-batch advantage normalisation, joint
//! gradient-norm clipping, Adam. Serves the skill policies and the pre-trained baseline
//! (Gaussian head) and the master (categorical over the four skills).
//!
//! One [`Ppo::step`] = sample `rollouts_per_update` rollouts (a fresh env config each, drawn
//! from the training distribution) + one [`Ppo::update`]. Every random choice is derived from
//! `(seed, stream, iteration, index)`, so the algorithm's state is its parameters, Adam moments,
//! normaliser and iteration counter, all in the checkpoint.

use std::sync::Arc;

use metahrl_core::policy::{Head, Mlp, MlpShape, ObsNormalizer, PolicyNet, RunningMeanStd};
use metahrl_core::rng::{Rng, derive_seed};
use metahrl_core::task::{PolicyBundle, RolloutLength};
use metahrl_core::trajectory::Trajectory;
use serde::{Deserialize, Serialize};

use crate::batch::{Batch, build_batch, critic_bootstrap, gae, normalize_advantages};
use crate::error::{LearnerError, Result, check_counts, check_finite, check_hidden, check_non_negative};
use crate::nn::{MlpTape, PolicySpec, PolicyTape, mlp_backward, mlp_forward, policy_backward, policy_log_prob, to_f32};
use crate::optim::{Adam, AdamConfig, clip_grad_norm};
use crate::sampler::{EnvDistribution, RolloutRequest, Sampler, stream};
use crate::scalar::Scalar;

/// PPO hyperparameters; defaults from `spec/algorithms.md`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    pub seed: u64,
    /// Hidden layers of actor and critic (separate networks), tanh.
    pub hidden: Vec<usize>,
    /// Adam; the spec's learning rate 5e-4.
    pub adam: AdamConfig,
    pub gamma: f64,
    pub gae_lambda: f64,
    pub update_epochs: usize,
    pub minibatch_size: usize,
    pub clip_coef: f64,
    pub vf_coef: f64,
    pub ent_coef: f64,
    pub max_grad_norm: f64,
    /// Normalise advantages over the whole batch (the spec), before the epochs.
    pub norm_adv: bool,
    /// Rollouts per update (the paper updates every 2 episodes for skills, 4 for the master).
    pub rollouts_per_update: usize,
    pub rollout_length: RolloutLength,
    /// Keep a running observation normaliser (frozen within an update, shipped with weights).
    pub normalize_obs: bool,
    pub init_log_std: f64,
    /// Init gain of the policy's output layer (CleanRL: 0.01) and the critic's (1.0).
    pub policy_out_gain: f64,
    pub critic_out_gain: f64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            seed: 0,
            hidden: vec![64, 64, 64],
            adam: AdamConfig::default(),
            gamma: 0.995,
            gae_lambda: 0.95,
            update_epochs: 10,
            minibatch_size: 64,
            clip_coef: 0.2,
            vf_coef: 0.5,
            ent_coef: 0.0,
            max_grad_norm: 0.5,
            norm_adv: true,
            rollouts_per_update: 2,
            rollout_length: RolloutLength::Episodes(1),
            normalize_obs: true,
            init_log_std: 0.0,
            policy_out_gain: 0.01,
            critic_out_gain: 1.0,
        }
    }
}

impl PpoConfig {
    pub fn validate(&self) -> Result<()> {
        check_counts(&[
            ("update_epochs", self.update_epochs),
            ("minibatch_size", self.minibatch_size),
            ("rollouts_per_update", self.rollouts_per_update),
        ])?;
        check_hidden(&self.hidden)?;
        check_non_negative(&[
            ("gamma", self.gamma),
            ("gae_lambda", self.gae_lambda),
            ("clip_coef", self.clip_coef),
            ("adam.lr", self.adam.lr),
            ("max_grad_norm", self.max_grad_norm),
        ])?;
        Ok(())
    }
}

/// What one update reports (CleanRL's names via [`PpoMetrics::named`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PpoMetrics {
    pub iteration: u64,
    pub samples: usize,
    /// Means over the minibatches of the last epoch.
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_frac: f64,
    /// Mean return of the episodes in the batch that ended (None if none did).
    pub episodic_return: Option<f64>,
}

impl PpoMetrics {
    pub fn named(&self) -> Vec<(&'static str, f64)> {
        let mut v = vec![
            ("losses/policy", self.policy_loss),
            ("losses/value", self.value_loss),
            ("losses/entropy", self.entropy),
            ("losses/approx_kl", self.approx_kl),
            ("losses/clip_frac", self.clip_frac),
            ("charts/samples", self.samples as f64),
        ];
        if let Some(r) = self.episodic_return {
            v.push(("charts/episodic_return", r));
        }
        v
    }
}

/// One minibatch, as the loss sees it.
#[derive(Debug, Clone, Default)]
pub struct Minibatch<T> {
    pub n: usize,
    pub obs: Vec<T>,
    pub actions: Vec<T>,
    pub old_log_probs: Vec<T>,
    pub advantages: Vec<T>,
    pub returns: Vec<T>,
}

/// The loss terms of one minibatch.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PpoLoss {
    pub total: f64,
    pub policy: f64,
    pub value: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_frac: f64,
}

/// Reusable buffers of the loss computation.
#[derive(Debug, Clone, Default)]
pub struct PpoScratch<T> {
    pi: PolicyTape<T>,
    v: MlpTape<T>,
    d_logp: Vec<T>,
    d_v: Vec<T>,
}

/// PPO's clipped surrogate `mean(max(-A r, -A clip(r)))` per sample, shared by PPO and MAML's
/// outer loss: fills `d_logp` with d(loss)/d(log-prob) (already scaled by `inv_n`) and returns
/// the sums of the loss and of the approximate KL `r - 1 - log r`, and how many ratios left
/// the clip range.
pub(crate) fn clipped_surrogate<T: Scalar>(
    logp: &[T],
    old_log_probs: &[T],
    adv: &[T],
    clip: f64,
    inv_n: T,
    d_logp: &mut Vec<T>,
) -> (f64, f64, usize) {
    let (lo, hi) = (T::from_f64(1.0 - clip), T::from_f64(1.0 + clip));
    d_logp.clear();
    let (mut loss, mut kl, mut clipped) = (0.0, 0.0, 0usize);
    for ((&lp, &old), &a) in logp.iter().zip(old_log_probs).zip(adv) {
        let log_ratio = lp - old;
        let r = log_ratio.exp();
        let unclipped = -a * r;
        let clipped_obj = -a * r.max(lo).min(hi);
        // The max picks the unclipped branch on ties, where both branches have slope -A r.
        if unclipped >= clipped_obj {
            loss += unclipped.to_f64();
            d_logp.push(unclipped * inv_n);
        } else {
            loss += clipped_obj.to_f64();
            d_logp.push(T::ZERO);
        }
        kl += (r - T::ONE - log_ratio).to_f64();
        if (r - T::ONE).abs().to_f64() > clip {
            clipped += 1;
        }
    }
    (loss, kl, clipped)
}

/// The PPO loss `pg - ent_coef * entropy + vf_coef * value` of one minibatch and its gradients,
/// added to `g_pi` and `g_v`. `pg = mean(max(-A r, -A clip(r, 1-c, 1+c)))`, `r = exp(logp - old)`;
/// `value = 0.5 mean((V - R)^2)`.
#[allow(clippy::too_many_arguments)]
pub fn ppo_loss<T: Scalar>(
    cfg: &PpoConfig,
    spec: &PolicySpec,
    critic_shape: &MlpShape,
    policy: &[T],
    critic: &[T],
    mb: &Minibatch<T>,
    s: &mut PpoScratch<T>,
    g_pi: &mut [T],
    g_v: &mut [T],
) -> PpoLoss {
    let n = mb.n;
    let inv_n = T::from_f64(1.0 / n as f64);
    let (logp, entropy) = policy_log_prob(spec, policy, &mb.obs, &mb.actions, n, &mut s.pi);
    let (pg, kl, clipped) =
        clipped_surrogate(logp, &mb.old_log_probs, &mb.advantages, cfg.clip_coef, inv_n, &mut s.d_logp);
    let entropy = entropy.to_f64();
    let d_logp = std::mem::take(&mut s.d_logp);
    policy_backward(spec, policy, &mut s.pi, &d_logp, T::from_f64(-cfg.ent_coef), g_pi);
    s.d_logp = d_logp;

    let values = mlp_forward(critic_shape, critic, &mb.obs, n, &mut s.v);
    s.d_v.clear();
    let mut vl = 0.0;
    let vf = T::from_f64(cfg.vf_coef);
    for (&v, &r) in values.iter().zip(&mb.returns) {
        let e = v - r;
        vl += 0.5 * (e * e).to_f64();
        s.d_v.push(vf * e * inv_n);
    }
    let d_v = std::mem::take(&mut s.d_v);
    mlp_backward(critic_shape, critic, &mut s.v, &d_v, g_v);
    s.d_v = d_v;

    let nf = n as f64;
    let (policy_loss, value_loss) = (pg / nf, vl / nf);
    PpoLoss {
        total: policy_loss - cfg.ent_coef * entropy + cfg.vf_coef * value_loss,
        policy: policy_loss,
        value: value_loss,
        entropy,
        approx_kl: kl / nf,
        clip_frac: clipped as f64 / nf,
    }
}

/// PPO's full state.
#[derive(Debug, Clone)]
pub struct Ppo<T: Scalar> {
    pub cfg: PpoConfig,
    pub spec: PolicySpec,
    pub critic_shape: MlpShape,
    pub policy: Vec<T>,
    pub critic: Vec<T>,
    pub adam_policy: Adam<T>,
    pub adam_critic: Adam<T>,
    pub obs_rms: RunningMeanStd,
    /// Updates done so far (also the bundle version).
    pub iteration: u64,
    scratch: PpoScratch<T>,
}

impl<T: Scalar> Ppo<T> {
    /// A fresh learner for observations of `obs_dim` and the given head, seeded by `cfg.seed`.
    pub fn new(cfg: PpoConfig, obs_dim: usize, head: Head) -> Result<Self> {
        cfg.validate()?;
        let out = match head {
            Head::Gaussian { act_dim } => act_dim,
            Head::Categorical { n } => n,
        };
        if obs_dim == 0 || out == 0 {
            return Err(LearnerError::Config { field: "obs_dim/head", reason: "dimensions must be positive".into() });
        }
        let spec = PolicySpec { shape: MlpShape::new(obs_dim, &cfg.hidden, out), head };
        let critic_shape = MlpShape::new(obs_dim, &cfg.hidden, 1);
        let mut rng = Rng::derived(cfg.seed, &[stream::INIT]);
        let mut policy = spec.shape.init(&mut rng, cfg.policy_out_gain);
        if let Head::Gaussian { act_dim } = head {
            policy.extend(std::iter::repeat_n(cfg.init_log_std as f32, act_dim));
        }
        let critic = critic_shape.init(&mut rng, cfg.critic_out_gain);
        let (np, nc) = (policy.len(), critic.len());
        Ok(Ppo {
            cfg,
            spec,
            critic_shape,
            policy: policy.iter().map(|&x| T::from_f32(x)).collect(),
            critic: critic.iter().map(|&x| T::from_f32(x)).collect(),
            adam_policy: Adam::new(np),
            adam_critic: Adam::new(nc),
            obs_rms: RunningMeanStd::new(obs_dim),
            iteration: 0,
            scratch: PpoScratch::default(),
        })
    }

    /// The normaliser actors apply (identity when normalisation is off).
    pub fn normalizer(&self) -> ObsNormalizer {
        if self.cfg.normalize_obs { self.obs_rms.frozen() } else { ObsNormalizer::identity(self.spec.obs_dim()) }
    }

    /// The current policy as shipped to actors.
    pub fn bundle(&self) -> PolicyBundle {
        PolicyBundle {
            version: self.iteration,
            policy: PolicyNet { shape: self.spec.shape.clone(), head: self.spec.head, params: to_f32(&self.policy) },
            critic: Mlp { shape: self.critic_shape.clone(), params: to_f32(&self.critic) },
            normalizer: self.normalizer(),
        }
    }

    /// Samples one batch with the current policy and updates on it.
    pub fn step<S: Sampler>(&mut self, sampler: &mut S, envs: &impl EnvDistribution<S::Env>) -> Result<PpoMetrics> {
        let bundle = Arc::new(self.bundle());
        let it = self.iteration;
        let requests: Vec<_> = (0..self.cfg.rollouts_per_update as u64)
            .map(|i| RolloutRequest {
                env: envs.draw(derive_seed(self.cfg.seed, &[stream::PPO_ENV, it, i])),
                policy: bundle.clone(),
                seed: derive_seed(self.cfg.seed, &[stream::PPO_ROLLOUT, it, i]),
                length: self.cfg.rollout_length,
                deterministic: false,
            })
            .collect();
        let trajs = sampler.sample(&requests)?;
        if trajs.len() != requests.len() {
            return Err(LearnerError::SampleCount { expected: requests.len(), got: trajs.len() });
        }
        self.update(&trajs, &bundle.normalizer)
    }

    /// One PPO update on trajectories collected with the current policy under `normalizer`.
    /// All or nothing: on error the state is unchanged (never NaN weights).
    pub fn update(&mut self, trajs: &[Trajectory], normalizer: &ObsNormalizer) -> Result<PpoMetrics> {
        let batch: Batch<T> = build_batch(&self.spec, normalizer, trajs)?;
        let (mut adv, ret) =
            gae(&batch.rewards, &batch.values, &batch.episodes, critic_bootstrap, self.cfg.gamma, self.cfg.gae_lambda);
        // In the compute type: finite f64 returns can still overflow f32.
        check_finite("returns", &ret.iter().map(|&r| T::from_f64(r)).collect::<Vec<T>>())?;
        if self.cfg.norm_adv {
            normalize_advantages(&mut adv)?;
        } else {
            check_finite("advantages", &adv)?;
        }
        let backup = (self.policy.clone(), self.critic.clone(), self.adam_policy.clone(), self.adam_critic.clone());
        match self.epochs(&batch, &adv, &ret) {
            Ok(mut m) => {
                if self.cfg.normalize_obs {
                    for t in trajs {
                        self.obs_rms.update(&t.obs);
                    }
                }
                m.episodic_return = mean(&batch.episode_returns);
                m.iteration = self.iteration;
                self.iteration += 1;
                Ok(m)
            }
            Err(e) => {
                (self.policy, self.critic, self.adam_policy, self.adam_critic) = backup;
                Err(e)
            }
        }
    }

    fn epochs(&mut self, batch: &Batch<T>, adv: &[f64], ret: &[f64]) -> Result<PpoMetrics> {
        let n = batch.n;
        let (od, aw) = (batch.obs_dim, self.spec.action_width());
        let mut rng = Rng::derived(self.cfg.seed, &[stream::PPO_SHUFFLE, self.iteration]);
        let mut idx: Vec<usize> = (0..n).collect();
        let mut mb = Minibatch::default();
        let mut g_pi = vec![T::ZERO; self.policy.len()];
        let mut g_v = vec![T::ZERO; self.critic.len()];
        let mut last = PpoLoss::default();
        let mut last_count = 0usize;
        for epoch in 0..self.cfg.update_epochs {
            rng.shuffle(&mut idx);
            if epoch + 1 == self.cfg.update_epochs {
                last = PpoLoss::default();
            }
            for chunk in idx.chunks(self.cfg.minibatch_size) {
                mb.n = chunk.len();
                mb.obs.clear();
                mb.actions.clear();
                mb.old_log_probs.clear();
                mb.advantages.clear();
                mb.returns.clear();
                for &i in chunk {
                    mb.obs.extend_from_slice(&batch.obs[i * od..(i + 1) * od]);
                    mb.actions.extend_from_slice(&batch.actions[i * aw..(i + 1) * aw]);
                    mb.old_log_probs.push(batch.old_log_probs[i]);
                    mb.advantages.push(T::from_f64(adv[i]));
                    mb.returns.push(T::from_f64(ret[i]));
                }
                g_pi.fill(T::ZERO);
                g_v.fill(T::ZERO);
                let loss = ppo_loss(
                    &self.cfg,
                    &self.spec,
                    &self.critic_shape,
                    &self.policy,
                    &self.critic,
                    &mb,
                    &mut self.scratch,
                    &mut g_pi,
                    &mut g_v,
                );
                check_finite("policy gradient", &g_pi)?;
                check_finite("critic gradient", &g_v)?;
                clip_grad_norm(&mut [&mut g_pi, &mut g_v], self.cfg.max_grad_norm);
                self.adam_policy.update(&self.cfg.adam, &mut self.policy, &g_pi);
                self.adam_critic.update(&self.cfg.adam, &mut self.critic, &g_v);
                if epoch + 1 == self.cfg.update_epochs {
                    last.policy += loss.policy;
                    last.value += loss.value;
                    last.entropy += loss.entropy;
                    last.approx_kl += loss.approx_kl;
                    last.clip_frac += loss.clip_frac;
                    last_count += 1;
                }
            }
        }
        check_finite("policy parameters", &self.policy)?;
        check_finite("critic parameters", &self.critic)?;
        let c = last_count.max(1) as f64;
        Ok(PpoMetrics {
            iteration: self.iteration,
            samples: n,
            policy_loss: last.policy / c,
            value_loss: last.value / c,
            entropy: last.entropy / c,
            approx_kl: last.approx_kl / c,
            clip_frac: last.clip_frac / c,
            episodic_return: None,
        })
    }
}

pub(crate) fn mean(v: &[f64]) -> Option<f64> {
    if v.is_empty() { None } else { Some(v.iter().sum::<f64>() / v.len() as f64) }
}
