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
//! `checkpoint_every` iterations, report, check that the skill walks (the job's
//! [`SkillGate`]: train again with a new seed when it does not), and write the final policy as
//! safetensors.

use std::path::Path;

use metahrl_core::layout::{ACT_DIM, SKILL_OBS_DIM};
use metahrl_core::policy::Head;
use metahrl_core::rng::{Rng, derive_seed};
use metahrl_core::task::{PolicyBundle, RolloutLength, TaskKind};
use metahrl_job::{Context, SkillTraining, TrainError, Variant};
use metahrl_learner::sampler::Sampler;
use metahrl_learner::{LearnerError, Maml, MamlConfig, MamlOrder, Ppo, PpoConfig, SkillGate, StopCheck};
use tracing::warn;

use crate::ant_trainer::{AntSampler, AntTrainer, checkpoint, every, file, learner, progress, resume};
use crate::policy_file;
use crate::sampler::AntEnv;

/// `derive_seed(seed, [GATE_SEED_TAG, 0, a])` seeds attempt `a > 0` of a skill's training,
/// `[GATE_SEED_TAG, 1, a]` the check of attempt `a`. Attempt 0 is seeded with the unit's own
/// seed, as a job without the gate is.
const GATE_SEED_TAG: u64 = 0x6761_7465;

/// The learner's seed for attempt `attempt` of a unit seeded `seed`.
fn attempt_seed(seed: u64, attempt: u32) -> u64 {
    if attempt == 0 { seed } else { derive_seed(seed, &[GATE_SEED_TAG, 0, u64::from(attempt)]) }
}

/// The checkpoint file (beside the learner's) that says which attempt the checkpoint is of.
const ATTEMPT_FILE: &str = "skill_attempt";

/// The attempt of the checkpoint unpacked in `dir`: 0 for one written before the gate existed.
fn read_attempt(dir: &Path) -> Result<u32, TrainError> {
    match std::fs::read_to_string(dir.join(ATTEMPT_FILE)) {
        Ok(text) => text
            .trim()
            .parse()
            .map_err(|_| TrainError::Failed(format!("checkpoint: {ATTEMPT_FILE} holds {text:?}, not an attempt"))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(0),
        Err(e) => Err(e.into()),
    }
}

fn write_attempt(dir: &Path, attempt: u32) -> metahrl_learner::Result<()> {
    let path = dir.join(ATTEMPT_FILE);
    std::fs::write(&path, attempt.to_string())
        .map_err(|source| LearnerError::Io { path: path.display().to_string(), source })
}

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
        stop: StopCheck<'_>,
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
        stop: StopCheck<'_>,
    ) -> metahrl_learner::Result<Vec<(&'static str, f64)>> {
        Maml::step_or_stop(self, sampler, envs, stop).map(|m| m.named())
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
        stop: StopCheck<'_>,
    ) -> metahrl_learner::Result<Vec<(&'static str, f64)>> {
        Ppo::step_or_stop(self, sampler, envs, stop).map(|m| m.named())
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
        self.train_skill_with(job, ctx, |dir, seed| match dir {
            Some(dir) => Maml::<f32>::load(dir).map(|mut m| {
                m.cfg.threads = cfg.threads;
                m
            }),
            None => {
                Maml::<f32>::new(MamlConfig { seed, ..cfg.clone() }, SKILL_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM })
            }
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
        self.train_skill_with(job, ctx, |dir, seed| match dir {
            Some(dir) => Ppo::<f32>::load(dir),
            None => {
                Ppo::<f32>::new(PpoConfig { seed, ..cfg.clone() }, SKILL_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM })
            }
        })
    }

    /// The skill-training loop both methods share: resume or start (`open` gets the unpacked
    /// checkpoint directory, or None and the seed of a fresh learner), step until
    /// `job.iterations`, checkpoint and report, pass the gate or train again, and write the
    /// final policy.
    fn train_skill_with<L: SkillLearner>(
        &self,
        job: &SkillTraining,
        ctx: &mut dyn Context,
        open: impl Fn(Option<&Path>, u64) -> metahrl_learner::Result<L>,
    ) -> Result<(), TrainError> {
        let b = &job.budget;
        let gate = job.hyper.skill_gate;
        let dir = self.scratch_dir();
        let (mut attempt, mut learner_state, mut env_steps) = match resume(ctx, &dir)? {
            Some(steps) => (read_attempt(&dir)?, open(Some(&dir), 0).map_err(learner)?, steps),
            None => (0, open(None, attempt_seed(job.seed, 0)).map_err(learner)?, 0),
        };
        // A new configuration for every draw: MAML draws per task, PPO per episode and update.
        let envs = |seed: u64| AntEnv {
            config: job.distribution.sample(&mut Rng::new(seed)),
            // Training episodes start where the job says (the reset pose unless it asks for
            // random starts); everything that measures a skill starts from the reset pose.
            kind: TaskKind::Skill {
                direction: job.skill,
                reward: job.reward,
                start: job.hyper.skill_start,
                takeover: None,
                arena: None,
            },
            max_episode_steps: b.episode_length,
        };
        let kept = loop {
            // Attempt a's iterations are reported after the earlier attempts' (a x iterations
            // + i), so that every metric row and checkpoint keeps its own iteration.
            let offset = u64::from(attempt) * job.iterations;
            while learner_state.iteration() < job.iterations {
                let mut counting = self.sampler();
                // A cancel is seen inside the iteration too, not only at its report.
                let stop = || ctx.stop_requested();
                let metrics = learner_state.step(&mut counting, &envs, &stop).map_err(learner)?;
                env_steps += counting.env_steps;
                let it = learner_state.iteration();
                if it % every(b) == 0 || it == job.iterations {
                    checkpoint(ctx, &dir, offset + it, env_steps, |d| {
                        learner_state.save(d)?;
                        write_attempt(d, attempt)
                    })?;
                }
                ctx.report(progress(offset + it, env_steps, metrics, counting.pool_stats()))?;
            }
            let bundle = learner_state.bundle();
            if gate.attempts <= 1 {
                break bundle;
            }
            // A pure function of the policy and the seeds: a resumed unit that repeats the
            // check of its last checkpoint decides as before.
            let check_seed = derive_seed(job.seed, &[GATE_SEED_TAG, 1, u64::from(attempt)]);
            let walk = walk_check(job, &gate, &bundle, check_seed)?;
            let passed = walk.forward_velocity_m_s >= gate.min_forward_velocity_m_s;
            let metrics = vec![
                ("gate/attempt", f64::from(attempt)),
                ("gate/forward_velocity_m_s", walk.forward_velocity_m_s),
                ("gate/perp_velocity_m_s", walk.perp_velocity_m_s),
                ("gate/return", walk.return_mean),
                ("gate/passed", f64::from(u8::from(passed))),
            ];
            // At the attempt's last iteration: the row joins that iteration's metrics.
            ctx.report(progress(offset + job.iterations, env_steps, metrics, None))?;
            if passed || attempt + 1 >= gate.attempts {
                break bundle;
            }
            warn!(
                skill = job.skill.name(),
                attempt,
                forward_velocity_m_s = walk.forward_velocity_m_s,
                min_forward_velocity_m_s = gate.min_forward_velocity_m_s,
                "the trained skill does not walk; training it again from scratch with a new seed"
            );
            attempt += 1;
            learner_state = open(None, attempt_seed(job.seed, attempt)).map_err(learner)?;
        };
        let _ = std::fs::remove_dir_all(&dir);
        policy_file::save(&job.output, &kept).map_err(file)
    }
}

/// The gate's episodes: each in a new configuration of the job's training distribution, with
/// sampled actions, at the job's episode length (`metahrl episodes --walk` measures the same).
fn walk_check(
    job: &SkillTraining,
    gate: &SkillGate,
    bundle: &PolicyBundle,
    seed: u64,
) -> Result<metahrl_actor::eval::SkillEval, TrainError> {
    // The configurations' stream is not the episodes' (`evaluate_skill` seeds episode e with
    // `[e]`).
    let config = |e: u64| job.distribution.sample(&mut Rng::new(derive_seed(seed, &[1, e])));
    metahrl_actor::eval::evaluate_skill(
        bundle,
        job.skill,
        job.reward,
        config,
        gate.episodes,
        job.budget.episode_length,
        seed,
        false,
    )
    .map_err(|e| TrainError::Failed(format!("the skill gate's episodes: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use metahrl_job::{Progress, SkillMethod, Trainer};

    /// A unit's context in memory: its checkpoint, its reports, and a stop at one iteration.
    #[derive(Default)]
    struct MemoryContext {
        checkpoint: Option<(u64, Vec<u8>)>,
        reports: Vec<Progress>,
        stop_at: Option<u64>,
    }

    impl Context for MemoryContext {
        fn report(&mut self, progress: Progress) -> Result<(), TrainError> {
            let stop = self.stop_at == Some(progress.iteration);
            self.reports.push(progress);
            if stop {
                self.stop_at = None;
                return Err(TrainError::Stopped);
            }
            Ok(())
        }
        fn stop_requested(&self) -> bool {
            false
        }
        fn save_checkpoint(&mut self, iteration: u64, state: &[u8]) -> Result<(), TrainError> {
            self.checkpoint = Some((iteration, state.to_vec()));
            Ok(())
        }
        fn load_checkpoint(&mut self) -> Result<Option<(u64, Vec<u8>)>, TrainError> {
            Ok(self.checkpoint.clone())
        }
    }

    fn metric(p: &Progress, name: &str) -> Option<f64> {
        p.metrics.iter().find(|(n, _)| n == name).map(|&(_, v)| v)
    }

    /// Pre-training of `+x` for 3 PPO updates of 2 episodes of 40 steps, under `gate`.
    fn train(dir: &Path, gate: SkillGate, ctx: &mut MemoryContext) -> Result<String, TrainError> {
        let spec = metahrl_job::builtin_preset("quick").expect("the built-in preset parses");
        let mut budget = spec.budget;
        (budget.episode_length, budget.pretrain_episodes_per_update, budget.checkpoint_every) = (40, 2, 2);
        let mut hyper = spec.hyperparameters.clone();
        hyper.skill_gate = gate;
        let job = SkillTraining {
            skill: metahrl_core::SkillDirection::PlusX,
            method: SkillMethod::Pretrain,
            seed: 11,
            distribution: spec.training_distribution,
            reward: spec.skill_reward,
            budget,
            hyper,
            iterations: 3,
            output: dir.join("policy.safetensors"),
        };
        let trainer = AntTrainer::new(crate::sampler::LocalSampler::new(1), dir.join("scratch"));
        trainer.train_skill(&job, ctx)?;
        // The file's content digest (its bytes are not comparable: the header's metadata is a
        // HashMap, serialised in no fixed order), which a failed comparison prints in 64 characters.
        let bytes = std::fs::read(&job.output)?;
        let (_, header) =
            safetensors::SafeTensors::read_metadata(&bytes).expect("the trainer wrote a safetensors file");
        Ok(header.metadata().as_ref().and_then(|m| m.get("sha256")).cloned().expect("policy files carry a sha256"))
    }

    #[test]
    fn a_skill_that_fails_the_gate_is_trained_again_and_one_that_passes_is_kept_as_without_it() {
        let dir = tempfile::tempdir().unwrap();
        let iterations = |ctx: &MemoryContext| ctx.reports.iter().map(|p| p.iteration).collect::<Vec<_>>();
        let gates = |ctx: &MemoryContext| {
            let rows = ctx.reports.iter().filter(|p| metric(p, "gate/attempt").is_some());
            rows.map(|p| (metric(p, "gate/attempt").unwrap(), metric(p, "gate/passed").unwrap())).collect::<Vec<_>>()
        };

        let mut once = MemoryContext::default();
        let ungated = train(dir.path(), SkillGate::default(), &mut once).unwrap();
        assert_eq!(iterations(&once), [1, 2, 3]);

        assert!(gates(&once).is_empty(), "attempts 1 checks nothing");

        let always = SkillGate { attempts: 3, min_forward_velocity_m_s: -1e9, ..SkillGate::default() };
        let mut passed = MemoryContext::default();
        assert_eq!(
            train(dir.path(), always, &mut passed).unwrap(),
            ungated,
            "the first attempt is the ungated training"
        );
        assert_eq!(iterations(&passed), [1, 2, 3, 3]);
        assert_eq!(gates(&passed), [(0.0, 1.0)]);

        let never = SkillGate { attempts: 2, min_forward_velocity_m_s: 1e9, ..SkillGate::default() };
        let mut failed = MemoryContext::default();
        let retrained = train(dir.path(), never, &mut failed).unwrap();
        assert_eq!(iterations(&failed), [1, 2, 3, 3, 4, 5, 6, 6], "the second attempt counts on");
        assert_eq!(gates(&failed), [(0.0, 0.0), (1.0, 0.0)], "the last attempt is kept whatever it reaches");
        assert_ne!(retrained, ungated, "the second attempt has its own seed");
        let steps = |ctx: &MemoryContext| ctx.reports.last().unwrap().env_steps;
        assert_eq!(steps(&failed), 2 * steps(&passed), "both attempts' env steps count");

        // Stopped in the second attempt before its first checkpoint: the resumed unit repeats
        // the first attempt's check from its last checkpoint and ends as the unstopped one.
        let mut stopped = MemoryContext { stop_at: Some(4), ..MemoryContext::default() };
        assert!(matches!(train(dir.path(), never, &mut stopped), Err(TrainError::Stopped)));
        assert_eq!(stopped.checkpoint.as_ref().map(|c| c.0), Some(3));
        stopped.reports.clear();
        assert_eq!(train(dir.path(), never, &mut stopped).unwrap(), retrained);
        assert_eq!(iterations(&stopped), [3, 4, 5, 6, 6]);
        // Stopped after the second attempt's first checkpoint: it resumes inside that attempt.
        let mut late = MemoryContext { stop_at: Some(6), ..MemoryContext::default() };
        assert!(matches!(train(dir.path(), never, &mut late), Err(TrainError::Stopped)));
        assert_eq!(late.checkpoint.as_ref().map(|c| c.0), Some(6));
        late.reports.clear();
        assert_eq!(train(dir.path(), never, &mut late).unwrap(), retrained);
        assert_eq!(gates(&late), [(1.0, 0.0)]);
    }
}
