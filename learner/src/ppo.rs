//! PPO (Schulman et al. 2017), CleanRL style: clipped surrogate, value loss, optional entropy
//! bonus, epochs over shuffled minibatches, joint gradient-norm clipping, Adam. Serves the
//! skill policies and the pre-trained baseline (Gaussian head) and the master (categorical
//! over the four skills).
//!
//! What the best implementations add, each a [`PpoConfig`] field with a test of its behaviour
//! (`tests/it/ppo_options.rs`): reward scaling by the running std of the discounted return (SB3's
//! VecNormalize), advantage normalisation per batch or per minibatch, a target-KL stop (SB3's
//! rule), a linear learning-rate schedule (CleanRL's `anneal_lr`), orthogonal initialisation,
//! log-std bounds, and a batch given in env steps. Which are on for the skills, and why, is in
//! [`crate::hyper`] and `docs/learning.md`.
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

use crate::StopCheck;
use crate::batch::{Batch, build_batch, critic_bootstrap, gae, normalize_advantages};
use crate::error::{LearnerError, Result, check_counts, check_finite, check_hidden, check_log_std, check_non_negative};
use crate::nn::{MlpTape, PolicySpec, PolicyTape, mlp_backward, mlp_forward, policy_backward, policy_log_prob, to_f32};
use crate::optim::{Adam, AdamConfig, clip_grad_norm};
use crate::sampler::{EnvDistribution, RolloutRequest, Sampler, stream};
use crate::scalar::Scalar;

/// How advantages are normalised to zero mean and unit std.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AdvantageNorm {
    None,
    /// Over the whole batch, once before the epochs.
    Batch,
    /// Over each minibatch (CleanRL's `norm_adv`, SB3's `normalize_advantage`).
    Minibatch,
}

/// The learning rate over the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    Constant,
    /// `lr * (1 - update / total_updates)`, reaching 0 at the end (CleanRL's `anneal_lr`).
    Linear,
}

/// How the networks' weights are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WeightInit {
    /// Uniform with variance `gain^2 / fan_in` (LeCun); hidden gain 1.
    Uniform,
    /// Orthogonal with gain sqrt 2 on hidden layers (CleanRL's `layer_init`, SB3's `ortho_init`).
    Orthogonal,
}

/// PPO hyperparameters, one documented field each; defaults from the paper (Adam at 5e-4,
/// discount 0.995, 10 epochs), common PPO practice where it is silent, and the measurements in
/// `docs/learning.md` (the source of each default is named beside it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Seeds the initialisation, every rollout and every shuffle (set from the job's seed).
    pub seed: u64,
    /// Hidden layers of actor and critic (separate networks), tanh. The paper: 3 x 64.
    pub hidden: Vec<usize>,
    /// Adam; the paper's learning rate 5e-4; eps 1e-5 as CleanRL.
    pub adam: AdamConfig,
    /// Learning-rate schedule over `total_updates`.
    pub lr_schedule: LrSchedule,
    /// Length of the schedule in updates (the trainer sets the unit's iteration count; 0 with
    /// `linear` is refused).
    pub total_updates: u64,
    /// The paper: 0.995.
    pub gamma: f64,
    /// GAE lambda (choice: 0.95, as CleanRL and SB3).
    pub gae_lambda: f64,
    /// Epochs over each batch (the paper: 10).
    pub update_epochs: usize,
    /// Samples per gradient step (choice: 64, as SB3).
    pub minibatch_size: usize,
    /// Surrogate clip range (0.2, as everyone).
    pub clip_coef: f64,
    /// Stop the update's remaining minibatches once one's approx_kl (measured before its step)
    /// exceeds 1.5 x this (SB3's rule). None: never stop early.
    pub target_kl: Option<f64>,
    pub vf_coef: f64,
    /// Entropy bonus (0: the spec's choice, as SB3's default on MuJoCo).
    pub ent_coef: f64,
    /// When false, a batch in which every reward is exactly 0 trains the critic only: the
    /// policy and its Adam state stay as they were. Such a batch says nothing about which action
    /// is better (every return is the critic's own bootstrap), yet its advantages are the
    /// critic's errors, which batch normalisation scales to unit size and Adam steps on at full
    /// rate whatever their size: on a sparse reward before the first success, a hundred such
    /// updates make a uniform choice nearly deterministic with nothing learned. True (every
    /// batch steps the policy) is what SB3 and CleanRL do.
    pub policy_step_without_reward: bool,
    /// Joint gradient-norm clip of actor and critic (0.5, as CleanRL and SB3).
    pub max_grad_norm: f64,
    pub norm_adv: AdvantageNorm,
    /// Rollouts per update (the paper updates every 2 episodes for skills, 4 for the master;
    /// set from the job's budget), each of `rollout_length`.
    pub rollouts_per_update: usize,
    pub rollout_length: RolloutLength,
    /// The batch in env steps instead: when positive, each of the `rollouts_per_update`
    /// rollouts is `batch_env_steps / rollouts_per_update` decisions (rounded up), episodes
    /// restarting inside it and the last one cut (bootstrapped). 0: `rollout_length`.
    pub batch_env_steps: u32,
    /// Keep a running observation normaliser (frozen within an update, shipped with weights,
    /// frozen at evaluation).
    pub normalize_obs: bool,
    /// Scale rewards by the running std of the discounted return, as SB3's VecNormalize
    /// (`norm_reward`) and CleanRL's NormalizeReward do; only the learner sees the scaled
    /// rewards (returns and reports stay in the env's units). State in the checkpoint.
    pub normalize_reward: bool,
    /// Scaled rewards are clipped to +-this (SB3: 10).
    pub reward_clip: f64,
    pub init: WeightInit,
    pub init_log_std: f64,
    /// The Gaussian head's log-std parameters are kept inside [lo, hi] after every step.
    pub log_std_bounds: [f64; 2],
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
            lr_schedule: LrSchedule::Constant,
            total_updates: 0,
            gamma: 0.995,
            gae_lambda: 0.95,
            update_epochs: 10,
            minibatch_size: 64,
            clip_coef: 0.2,
            target_kl: None,
            vf_coef: 0.5,
            ent_coef: 0.0,
            policy_step_without_reward: true,
            max_grad_norm: 0.5,
            norm_adv: AdvantageNorm::Batch,
            rollouts_per_update: 2,
            rollout_length: RolloutLength::Episodes(1),
            batch_env_steps: 0,
            normalize_obs: true,
            normalize_reward: false,
            reward_clip: 10.0,
            init: WeightInit::Uniform,
            init_log_std: 0.0,
            log_std_bounds: [-20.0, 2.0],
            policy_out_gain: 0.01,
            critic_out_gain: 1.0,
        }
    }
}

impl PpoConfig {
    /// Every check, including that a linear schedule knows its length.
    pub fn validate(&self) -> Result<()> {
        self.validate_settings()?;
        if self.lr_schedule == LrSchedule::Linear && self.total_updates == 0 {
            return Err(LearnerError::Config {
                field: "total_updates",
                reason: "a linear schedule needs its length in updates".into(),
            });
        }
        Ok(())
    }

    /// The checks of the fields a job sets (the schedule's length is the trainer's).
    pub fn validate_settings(&self) -> Result<()> {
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
            ("vf_coef", self.vf_coef),
            ("ent_coef", self.ent_coef),
            ("reward_clip", self.reward_clip),
            ("policy_out_gain", self.policy_out_gain),
            ("critic_out_gain", self.critic_out_gain),
        ])?;
        let bad = |field: &'static str, reason: &str| Err(LearnerError::Config { field, reason: reason.into() });
        if self.gamma > 1.0 {
            return bad("gamma", "must be at most 1");
        }
        if self.gae_lambda > 1.0 {
            return bad("gae_lambda", "must be at most 1");
        }
        if let Some(kl) = self.target_kl
            && !(kl.is_finite() && kl > 0.0)
        {
            return bad("target_kl", "must be finite and positive (or null for no early stop)");
        }
        check_log_std(self.log_std_bounds, self.init_log_std)?;
        self.adam.validate()?;
        Ok(())
    }

    /// The learning rate of update `iteration` (0-based).
    pub fn lr_at(&self, iteration: u64) -> f64 {
        match self.lr_schedule {
            LrSchedule::Constant => self.adam.lr,
            LrSchedule::Linear => {
                let frac = 1.0 - (iteration.min(self.total_updates) as f64) / self.total_updates.max(1) as f64;
                self.adam.lr * frac
            }
        }
    }
}

/// What one update reports (CleanRL's names via [`PpoMetrics::named`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PpoMetrics {
    pub iteration: u64,
    pub samples: usize,
    /// Means over every minibatch step of the update (SB3's definitions; CleanRL's
    /// `approx_kl` is the same estimator, `r - 1 - log r`, measured before each step).
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_frac: f64,
    /// The same KL estimator between the sampling policy and the updated one over the whole
    /// batch: how far the update moved the policy.
    pub final_kl: f64,
    /// `1 - Var(R - V) / Var(R)` of the sampling-time critic against the GAE returns.
    pub explained_variance: f64,
    pub learning_rate: f64,
    /// Minibatch steps taken (fewer than epochs x minibatches after a target-KL stop).
    pub minibatch_steps: usize,
    pub stopped_early: bool,
    /// Whether the policy was stepped (false for a batch without reward when
    /// [`PpoConfig::policy_step_without_reward`] is off: the critic alone trained).
    pub policy_stepped: bool,
    /// Mean of the Gaussian head's log-std after the update (0 for a categorical head).
    pub log_std_mean: f64,
    /// Mean return and length of the episodes in the batch that ended (None if none did),
    /// in the env's own reward units.
    pub episodic_return: Option<f64>,
    pub episodic_length: Option<f64>,
}

impl PpoMetrics {
    pub fn named(&self) -> Vec<(&'static str, f64)> {
        let mut v = vec![
            ("losses/policy", self.policy_loss),
            ("losses/value", self.value_loss),
            ("losses/entropy", self.entropy),
            ("losses/approx_kl", self.approx_kl),
            ("losses/clip_frac", self.clip_frac),
            ("losses/final_kl", self.final_kl),
            ("losses/explained_variance", self.explained_variance),
            ("charts/learning_rate", self.learning_rate),
            ("charts/minibatch_steps", self.minibatch_steps as f64),
            ("charts/stopped_early", f64::from(u8::from(self.stopped_early))),
            ("charts/policy_stepped", f64::from(u8::from(self.policy_stepped))),
            ("charts/log_std_mean", self.log_std_mean),
            ("charts/samples", self.samples as f64),
        ];
        if let Some(r) = self.episodic_return {
            v.push(("charts/episodic_return", r));
        }
        if let Some(l) = self.episodic_length {
            v.push(("charts/episodic_length", l));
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
    /// Running variance of the discounted return, for `normalize_reward` (one dimension).
    pub ret_rms: RunningMeanStd,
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
        let init = |shape: &MlpShape, rng: &mut Rng, out_gain: f64| match cfg.init {
            WeightInit::Uniform => shape.init(rng, out_gain),
            WeightInit::Orthogonal => shape.init_orthogonal(rng, std::f64::consts::SQRT_2, out_gain),
        };
        let mut policy = init(&spec.shape, &mut rng, cfg.policy_out_gain);
        if let Head::Gaussian { act_dim } = head {
            policy.extend(std::iter::repeat_n(cfg.init_log_std as f32, act_dim));
        }
        let critic = init(&critic_shape, &mut rng, cfg.critic_out_gain);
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
            ret_rms: RunningMeanStd::prior(1),
            iteration: 0,
            scratch: PpoScratch::default(),
        })
    }

    /// Warm start before the first update: the policy, its observation statistics and, where
    /// the shapes match, its critic become `init`'s (a trained skill continued under another
    /// start distribution, say). A critic of another shape (MAML ships a zero critic of no
    /// hidden layers) keeps this learner's fresh one. Adam starts fresh and so does the return
    /// normaliser, which a bundle does not carry; the observation statistics enter with the
    /// weight of [`crate::maml::WARM_START_OBS_COUNT`] observations.
    pub fn warm_start(&mut self, init: &PolicyBundle) -> Result<()> {
        let bad = |reason: String| Err(LearnerError::Config { field: "warm_start", reason });
        if self.iteration != 0 {
            return bad(format!("only before the first update, not at {}", self.iteration));
        }
        if init.policy.shape != self.spec.shape || init.policy.head != self.spec.head {
            return bad(format!(
                "the policy is {:?} {:?}, this PPO's {:?} {:?}",
                init.policy.shape, init.policy.head, self.spec.shape, self.spec.head
            ));
        }
        if init.policy.params.len() != self.policy.len() {
            return bad(format!("{} parameters, expected {}", init.policy.params.len(), self.policy.len()));
        }
        if init.policy.params.iter().chain(&init.critic.params).any(|x| !x.is_finite()) {
            return bad("non-finite parameters".into());
        }
        self.policy = init.policy.params.iter().map(|&x| T::from_f32(x)).collect();
        if init.critic.shape == self.critic_shape && init.critic.params.len() == self.critic.len() {
            self.critic = init.critic.params.iter().map(|&x| T::from_f32(x)).collect();
        }
        let n = &init.normalizer;
        if self.cfg.normalize_obs && n.mean.len() == self.spec.obs_dim() && n.inv_std.len() == n.mean.len() {
            self.obs_rms = RunningMeanStd::thawed(n, crate::maml::WARM_START_OBS_COUNT);
        }
        Ok(())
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
        self.step_or_stop(sampler, envs, &crate::never_stop)
    }

    /// [`Ppo::step`], giving up when `stop` says so: after the batch is sampled and before
    /// each minibatch step (see [`crate::StopCheck`]).
    pub fn step_or_stop<S: Sampler>(
        &mut self,
        sampler: &mut S,
        envs: &impl EnvDistribution<S::Env>,
        stop: StopCheck<'_>,
    ) -> Result<PpoMetrics> {
        let bundle = Arc::new(self.bundle());
        let it = self.iteration;
        let length = self.rollout_length();
        let requests: Vec<_> = (0..self.cfg.rollouts_per_update as u64)
            .map(|i| RolloutRequest {
                env: envs.draw(derive_seed(self.cfg.seed, &[stream::PPO_ENV, it, i])),
                policy: bundle.clone(),
                seed: derive_seed(self.cfg.seed, &[stream::PPO_ROLLOUT, it, i]),
                length,
                deterministic: false,
            })
            .collect();
        let trajs = sampler.sample(&requests)?;
        if trajs.len() != requests.len() {
            return Err(LearnerError::SampleCount { expected: requests.len(), got: trajs.len() });
        }
        self.update_or_stop(&trajs, &bundle.normalizer, stop)
    }

    /// What each rollout of an update collects (see [`PpoConfig::batch_env_steps`]).
    pub fn rollout_length(&self) -> RolloutLength {
        match self.cfg.batch_env_steps {
            0 => self.cfg.rollout_length,
            n => RolloutLength::Steps(n.div_ceil(self.cfg.rollouts_per_update as u32)),
        }
    }

    /// One PPO update on trajectories collected with the current policy under `normalizer`.
    /// All or nothing: on error the state is unchanged (never NaN weights).
    pub fn update(&mut self, trajs: &[Trajectory], normalizer: &ObsNormalizer) -> Result<PpoMetrics> {
        self.update_or_stop(trajs, normalizer, &crate::never_stop)
    }

    /// [`Ppo::update`], giving up (state unchanged) when `stop` says so before a minibatch step.
    pub fn update_or_stop(
        &mut self,
        trajs: &[Trajectory],
        normalizer: &ObsNormalizer,
        stop: StopCheck<'_>,
    ) -> Result<PpoMetrics> {
        crate::check_stop(stop)?;
        let mut batch: Batch<T> = build_batch(&self.spec, normalizer, trajs)?;
        let ret_rms_before = self.ret_rms.clone();
        if self.cfg.normalize_reward {
            self.scale_rewards(&mut batch);
        }
        let (mut adv, ret) =
            gae(&batch.rewards, &batch.values, &batch.episodes, critic_bootstrap, self.cfg.gamma, self.cfg.gae_lambda);
        // In the compute type: finite f64 returns can still overflow f32.
        check_finite("returns", &ret.iter().map(|&r| T::from_f64(r)).collect::<Vec<T>>())?;
        if self.cfg.norm_adv == AdvantageNorm::Batch {
            normalize_advantages(&mut adv)?;
        } else {
            check_finite("advantages", &adv)?;
        }
        let explained_variance = explained_variance(&batch.values, &ret);
        let step_policy = self.cfg.policy_step_without_reward || batch.rewards.iter().any(|&r| r != 0.0);
        let backup = (self.policy.clone(), self.critic.clone(), self.adam_policy.clone(), self.adam_critic.clone());
        match self.epochs(&batch, &adv, &ret, step_policy, stop) {
            Ok(mut m) => {
                if self.cfg.normalize_obs {
                    for t in trajs {
                        self.obs_rms.update(&t.obs);
                    }
                }
                m.explained_variance = explained_variance;
                m.episodic_return = mean(&batch.episode_returns);
                m.episodic_length = mean(&batch.episode_lengths);
                m.iteration = self.iteration;
                self.iteration += 1;
                Ok(m)
            }
            Err(e) => {
                (self.policy, self.critic, self.adam_policy, self.adam_critic) = backup;
                self.ret_rms = ret_rms_before;
                Err(e)
            }
        }
    }

    /// SB3's VecNormalize reward scaling, episode by episode: the discounted return
    /// `G_t = gamma G_{t-1} + r_t` (0 at each episode's start) feeds the running variance, and
    /// each reward is divided by the running std after its own return was folded in, then
    /// clipped. Episodes start at reset in every rollout, so no return is carried across
    /// updates and the update stays a pure function of its batch and the learner's state.
    fn scale_rewards(&mut self, batch: &mut Batch<T>) {
        let eps = 1e-8;
        let clip = self.cfg.reward_clip;
        for e in &batch.episodes {
            let mut g = 0.0f64;
            for t in e.start as usize..(e.start + e.len) as usize {
                g = self.cfg.gamma * g + batch.rewards[t];
                self.ret_rms.update_one(g);
                let std = (self.ret_rms.var[0] + eps).sqrt();
                batch.rewards[t] = (batch.rewards[t] / std).clamp(-clip, clip);
            }
        }
    }

    fn epochs(
        &mut self,
        batch: &Batch<T>,
        adv: &[f64],
        ret: &[f64],
        step_policy: bool,
        stop: StopCheck<'_>,
    ) -> Result<PpoMetrics> {
        let n = batch.n;
        let (od, aw) = (batch.obs_dim, self.spec.action_width());
        let mut rng = Rng::derived(self.cfg.seed, &[stream::PPO_SHUFFLE, self.iteration]);
        let mut idx: Vec<usize> = (0..n).collect();
        let mut mb = Minibatch::default();
        let mut g_pi = vec![T::ZERO; self.policy.len()];
        let mut g_v = vec![T::ZERO; self.critic.len()];
        let mut sum = PpoLoss::default();
        let mut steps = 0usize;
        let mut stopped_early = false;
        let lr = self.cfg.lr_at(self.iteration);
        let adam = AdamConfig { lr, ..self.cfg.adam };
        let stop_kl = self.cfg.target_kl.map(|k| 1.5 * k);
        'epochs: for _ in 0..self.cfg.update_epochs {
            rng.shuffle(&mut idx);
            for chunk in idx.chunks(self.cfg.minibatch_size) {
                // `update_epochs` x minibatches may be thousands of steps: a stop is seen
                // within one of them (the caller restores the state from before the update).
                crate::check_stop(stop)?;
                mb.n = chunk.len();
                mb.obs.clear();
                mb.actions.clear();
                mb.old_log_probs.clear();
                mb.advantages.clear();
                mb.returns.clear();
                let mut mb_adv: Vec<f64> = chunk.iter().map(|&i| adv[i]).collect();
                if self.cfg.norm_adv == AdvantageNorm::Minibatch && mb_adv.len() > 1 {
                    normalize_advantages(&mut mb_adv)?;
                }
                for (&i, &a) in chunk.iter().zip(&mb_adv) {
                    mb.obs.extend_from_slice(&batch.obs[i * od..(i + 1) * od]);
                    mb.actions.extend_from_slice(&batch.actions[i * aw..(i + 1) * aw]);
                    mb.old_log_probs.push(batch.old_log_probs[i]);
                    mb.advantages.push(T::from_f64(a));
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
                // SB3's rule: the KL is measured before the step, and a minibatch past the
                // threshold is not stepped on.
                if let Some(limit) = stop_kl
                    && loss.approx_kl > limit
                {
                    stopped_early = true;
                    break 'epochs;
                }
                check_finite("policy gradient", &g_pi)?;
                check_finite("critic gradient", &g_v)?;
                if step_policy {
                    clip_grad_norm(&mut [&mut g_pi, &mut g_v], self.cfg.max_grad_norm);
                    self.adam_policy.update(&adam, &mut self.policy, &g_pi);
                    crate::nn::clamp_log_std(&self.spec, &mut self.policy, self.cfg.log_std_bounds);
                } else {
                    clip_grad_norm(&mut [&mut g_v], self.cfg.max_grad_norm);
                }
                self.adam_critic.update(&adam, &mut self.critic, &g_v);
                sum.policy += loss.policy;
                sum.value += loss.value;
                sum.entropy += loss.entropy;
                sum.approx_kl += loss.approx_kl;
                sum.clip_frac += loss.clip_frac;
                steps += 1;
            }
        }
        check_finite("policy parameters", &self.policy)?;
        check_finite("critic parameters", &self.critic)?;
        let c = steps.max(1) as f64;
        Ok(PpoMetrics {
            iteration: self.iteration,
            samples: n,
            policy_loss: sum.policy / c,
            value_loss: sum.value / c,
            entropy: sum.entropy / c,
            approx_kl: sum.approx_kl / c,
            clip_frac: sum.clip_frac / c,
            final_kl: self.batch_kl(batch),
            explained_variance: 0.0,
            learning_rate: lr,
            minibatch_steps: steps,
            stopped_early,
            policy_stepped: step_policy,
            log_std_mean: crate::nn::log_std_mean(&self.spec, &self.policy),
            episodic_return: None,
            episodic_length: None,
        })
    }

    /// `mean(r - 1 - log r)` of the current policy against the batch's sampling policy.
    fn batch_kl(&mut self, batch: &Batch<T>) -> f64 {
        crate::nn::sampled_kl(
            &self.spec,
            &self.policy,
            &batch.obs,
            &batch.actions,
            &batch.old_log_probs,
            &mut self.scratch.pi,
        )
    }
}

/// `1 - Var(returns - values) / Var(returns)`; NaN-free: 0 when the returns do not vary.
pub fn explained_variance(values: &[f64], returns: &[f64]) -> f64 {
    let var = |x: &mut dyn Iterator<Item = f64>, n: f64| {
        let v: Vec<f64> = x.collect();
        let m = v.iter().sum::<f64>() / n;
        v.iter().map(|a| (a - m).powi(2)).sum::<f64>() / n
    };
    let n = returns.len() as f64;
    if n == 0.0 {
        return 0.0;
    }
    let var_r = var(&mut returns.iter().copied(), n);
    if var_r <= 0.0 {
        return 0.0;
    }
    1.0 - var(&mut returns.iter().zip(values).map(|(r, v)| r - v), n) / var_r
}

pub(crate) fn mean(v: &[f64]) -> Option<f64> {
    if v.is_empty() { None } else { Some(v.iter().sum::<f64>() / v.len() as f64) }
}
