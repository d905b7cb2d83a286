//! Algorithm 1 (MAML) and the pre-trained baseline: how a skill's weights are learned.
//!
//! - **MAML** in f32 (its Hessian-vector products are exact R-operator passes, so f32 loses
//!   nothing a test can see against the f64 gradient checks) with the job's meta-batch, K, K',
//!   alpha and inner steps: each meta-iteration samples `meta_batch` configurations from p(E),
//!   adapts on K episodes of each, and takes the meta-step on K' episodes of the adapted
//!   policies (`metahrl_learner::maml`).
//! - **Pre-trained**: PPO in f32 with a new configuration from the training distribution every
//!   episode, on the same sample budget.
//!
//! Both share one loop: resume from the last checkpoint or start, step, checkpoint every
//! `checkpoint_every` iterations, report, and write the final policy as safetensors.

use std::path::Path;

use metahrl_core::layout::{ACT_DIM, SKILL_OBS_DIM};
use metahrl_core::policy::Head;
use metahrl_core::rng::Rng;
use metahrl_core::task::{PolicyBundle, RolloutLength};
use metahrl_job::{Context, SkillTraining, TrainError, Variant};
use metahrl_learner::sampler::Sampler;
use metahrl_learner::{Maml, MamlConfig, MamlOrder, Ppo, PpoConfig};

use crate::ant_trainer::{AntSampler, AntTrainer, checkpoint, every, file, learner, progress, resume, skill_kind};
use crate::policy_file;
use crate::sampler::AntEnv;

/// Threads of the MAML meta-step: the cores this process may use.
fn meta_step_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// What the skill-training loop needs of a learner: MAML and PPO both provide it.
trait SkillLearner {
    fn iteration(&self) -> u64;
    fn step<S: Sampler<Env = AntEnv>>(
        &mut self,
        sampler: &mut S,
        envs: &impl Fn(u64) -> AntEnv,
    ) -> metahrl_learner::Result<Vec<(&'static str, f64)>>;
    fn save(&self, dir: &Path) -> metahrl_learner::Result<()>;
    fn bundle(&self) -> PolicyBundle;
}

impl SkillLearner for Maml<f32> {
    fn iteration(&self) -> u64 {
        self.iteration
    }
    fn step<S: Sampler<Env = AntEnv>>(
        &mut self,
        sampler: &mut S,
        envs: &impl Fn(u64) -> AntEnv,
    ) -> metahrl_learner::Result<Vec<(&'static str, f64)>> {
        Maml::step(self, sampler, envs).map(|m| m.named())
    }
    fn save(&self, dir: &Path) -> metahrl_learner::Result<()> {
        Maml::save(self, dir)
    }
    fn bundle(&self) -> PolicyBundle {
        Maml::bundle(self)
    }
}

impl SkillLearner for Ppo<f32> {
    fn iteration(&self) -> u64 {
        self.iteration
    }
    fn step<S: Sampler<Env = AntEnv>>(
        &mut self,
        sampler: &mut S,
        envs: &impl Fn(u64) -> AntEnv,
    ) -> metahrl_learner::Result<Vec<(&'static str, f64)>> {
        Ppo::step(self, sampler, envs).map(|m| m.named())
    }
    fn save(&self, dir: &Path) -> metahrl_learner::Result<()> {
        Ppo::save(self, dir)
    }
    fn bundle(&self) -> PolicyBundle {
        Ppo::bundle(self)
    }
}

impl<S: AntSampler> AntTrainer<S> {
    pub(crate) fn train_maml(
        &self,
        job: &SkillTraining,
        variant: Variant,
        ctx: &mut dyn Context,
    ) -> Result<(), TrainError> {
        let b = &job.budget;
        let cfg = MamlConfig {
            seed: job.seed,
            meta_batch: b.meta_batch as usize,
            inner_length: RolloutLength::Episodes(b.k),
            outer_length: RolloutLength::Episodes(b.k_prime),
            inner_lr: b.inner_lr,
            inner_steps: b.inner_steps as usize,
            order: match variant {
                Variant::SecondOrder => MamlOrder::SecondOrder,
                Variant::FirstOrder => MamlOrder::FirstOrder,
            },
            // The meta-step's per-task gradients on every core of this process: it is the
            // critical path once the rollouts are done, and they sum in task order, so the
            // bits do not depend on the count.
            threads: meta_step_threads(),
            ..job.hyper.maml.clone()
        };
        self.train_skill_with(job, ctx, |dir| match dir {
            Some(dir) => Maml::<f32>::load(dir).map(|mut m| {
                m.cfg.threads = cfg.threads;
                m
            }),
            None => Maml::<f32>::new(cfg.clone(), SKILL_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM }),
        })
    }

    pub(crate) fn train_pretrained(&self, job: &SkillTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        let cfg = PpoConfig {
            seed: job.seed,
            rollouts_per_update: job.budget.pretrain_episodes_per_update as usize,
            rollout_length: RolloutLength::Episodes(1),
            total_updates: job.iterations,
            ..job.hyper.skill_ppo.clone()
        };
        self.train_skill_with(job, ctx, |dir| match dir {
            Some(dir) => Ppo::<f32>::load(dir),
            None => Ppo::<f32>::new(cfg.clone(), SKILL_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM }),
        })
    }

    /// The skill-training loop both methods share: resume or start (`open` gets the unpacked
    /// checkpoint directory, or None), step until `job.iterations`, checkpoint and report, and
    /// write the final policy.
    fn train_skill_with<L: SkillLearner>(
        &self,
        job: &SkillTraining,
        ctx: &mut dyn Context,
        open: impl Fn(Option<&Path>) -> metahrl_learner::Result<L>,
    ) -> Result<(), TrainError> {
        let b = &job.budget;
        let dir = self.scratch_dir();
        let (mut learner_state, mut env_steps) = match resume(ctx, &dir)? {
            Some(steps) => (open(Some(&dir)).map_err(learner)?, steps),
            None => (open(None).map_err(learner)?, 0),
        };
        // A new configuration for every draw: MAML draws per task, PPO per episode and update.
        let envs = |seed: u64| AntEnv {
            config: job.distribution.sample(&mut Rng::new(seed)),
            kind: skill_kind(job.skill, job.reward),
            max_episode_steps: b.episode_length,
        };
        while learner_state.iteration() < job.iterations {
            let mut counting = self.sampler();
            let metrics = learner_state.step(&mut counting, &envs).map_err(learner)?;
            env_steps += counting.env_steps;
            let it = learner_state.iteration();
            if it % every(b) == 0 || it == job.iterations {
                checkpoint(ctx, &dir, it, env_steps, |d| learner_state.save(d))?;
            }
            ctx.report(progress(it, env_steps, metrics, counting.pool_stats()))?;
        }
        let _ = std::fs::remove_dir_all(&dir);
        policy_file::save(&job.output, &learner_state.bundle()).map_err(file)
    }
}
