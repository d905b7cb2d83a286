//! The learner's [`Sampler`] for the MuJoCo Ant: learner requests become [`RolloutTask`]s,
//! run in this process on worker threads by [`metahrl_actor::rollout::run_batch`].
//!
//! Task ids are numbered in request order within each call, and every rollout is a pure
//! function of its task, so the trajectories (and hence every learner update) do not depend on
//! the number of threads. The distributed pool implements the same trait over the network.

use metahrl_actor::rollout;
use metahrl_core::task::{RolloutTask, TaskKind};
use metahrl_core::{EnvConfig, Trajectory};
use metahrl_learner::sampler::{RolloutRequest, SampleError, Sampler};

/// One Ant environment as the learner sees it: the body and floor, the task, the time limit.
#[derive(Debug, Clone, PartialEq)]
pub struct AntEnv {
    pub config: EnvConfig,
    pub kind: TaskKind,
    pub max_episode_steps: u32,
}

/// Runs rollouts in this process.
#[derive(Debug, Clone)]
pub struct LocalSampler {
    threads: usize,
    /// Env steps simulated so far, for progress reports.
    pub env_steps: u64,
}

impl LocalSampler {
    pub fn new(threads: usize) -> Self {
        LocalSampler { threads: threads.max(1), env_steps: 0 }
    }
}

impl Sampler for LocalSampler {
    type Env = AntEnv;

    fn sample(&mut self, requests: &[RolloutRequest<AntEnv>]) -> Result<Vec<Trajectory>, SampleError> {
        let tasks: Vec<RolloutTask> = requests.iter().zip(0u64..).map(|(r, task_id)| task(r, task_id)).collect();
        let mut out = Vec::with_capacity(tasks.len());
        for (task, result) in tasks.iter().zip(rollout::run_batch(&tasks, self.threads)) {
            let traj = result.map_err(|e| SampleError(format!("task {}: {e}", task.task_id)))?;
            self.env_steps += traj.env_steps();
            out.push(traj);
        }
        Ok(out)
    }
}

/// Runs rollouts on the actor pool: actors in other processes (or hosts) attach to the pool's
/// gateway and pull the tasks. Task ids keep growing across calls, and are shared by the
/// clones (one per unit running at once), so an actor's late answer to an earlier batch can
/// never be mistaken for one of a current batch.
#[derive(Clone)]
pub struct PoolSampler {
    pool: crate::pool::Pool,
    runtime: tokio::runtime::Handle,
    next_task: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// Set when the process shuts down: a batch waiting for actors gives up instead of
    /// holding the shutdown until actors that are gone come back.
    shutdown: Option<tokio::sync::watch::Receiver<bool>>,
}

impl PoolSampler {
    /// `runtime` drives the pool; `sample` blocks on it, so call it from a blocking thread.
    pub fn new(pool: crate::pool::Pool, runtime: tokio::runtime::Handle) -> Self {
        PoolSampler { pool, runtime, next_task: Default::default(), shutdown: None }
    }

    /// Gives up a batch (an error) as soon as `shutdown` reads true.
    pub fn with_shutdown(mut self, shutdown: tokio::sync::watch::Receiver<bool>) -> Self {
        self.shutdown = Some(shutdown);
        self
    }
}

impl Sampler for PoolSampler {
    type Env = AntEnv;

    fn sample(&mut self, requests: &[RolloutRequest<AntEnv>]) -> Result<Vec<Trajectory>, SampleError> {
        let first = self.next_task.fetch_add(requests.len() as u64, std::sync::atomic::Ordering::Relaxed);
        let tasks = requests.iter().zip(first..).map(|(r, task_id)| task(r, task_id)).collect();
        let run = self.pool.run(tasks);
        let Some(mut shutdown) = self.shutdown.clone() else {
            return self.runtime.block_on(run).map_err(|e| SampleError(e.to_string()));
        };
        self.runtime.block_on(async move {
            tokio::select! {
                r = run => r.map_err(|e| SampleError(e.to_string())),
                // Dropping `run` withdraws the batch from the pool.
                _ = shutdown.wait_for(|s| *s) => Err(SampleError("shutting down".into())),
            }
        })
    }
}

impl crate::ant_trainer::AntSampler for PoolSampler {
    fn pool_stats(&self) -> Option<metahrl_job::PoolStats> {
        let c = self.pool.counters();
        Some(metahrl_job::PoolStats {
            queue_depth: 0,
            actors_alive: self.pool.actors().len() as u64,
            tasks_reissued: c.tasks_reissued,
            // Every task carries the policy it must run, so no actor ever acts on an old one.
            policy_version_lag: 0,
        })
    }
}

fn task(r: &RolloutRequest<AntEnv>, task_id: u64) -> RolloutTask {
    RolloutTask {
        task_id,
        seed: r.seed,
        env: r.env.config,
        kind: r.env.kind.clone(),
        policy: r.policy.clone(),
        length: r.length,
        max_episode_steps: r.env.max_episode_steps,
        deterministic: r.deterministic,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use metahrl_core::SkillDirection;
    use metahrl_core::config::TrainingDistribution;
    use metahrl_core::layout::{ACT_DIM, SKILL_OBS_DIM};
    use metahrl_core::policy::Head;
    use metahrl_core::rng::Rng;
    use metahrl_core::task::{RolloutLength, SkillRewardOptions};
    use metahrl_learner::ppo::{Ppo, PpoConfig};

    fn skill_env(seed: u64) -> AntEnv {
        AntEnv {
            config: TrainingDistribution::default().sample(&mut Rng::new(seed)),
            kind: TaskKind::Skill {
                direction: SkillDirection::PlusX,
                reward: SkillRewardOptions::default(),
                start: metahrl_core::task::SkillStart::RESET,
                takeover: None,
                arena: None,
            },
            max_episode_steps: 60,
        }
    }

    /// Three PPO updates of the +x skill on real Ant rollouts; returns the final policy weights.
    fn train(threads: usize) -> (Vec<f32>, u64) {
        let cfg = PpoConfig {
            seed: 5,
            hidden: vec![16, 16],
            rollouts_per_update: 4,
            rollout_length: RolloutLength::Episodes(1),
            update_epochs: 2,
            ..PpoConfig::default()
        };
        let mut ppo = Ppo::<f32>::new(cfg, SKILL_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM }).unwrap();
        let mut sampler = LocalSampler::new(threads);
        for _ in 0..3 {
            let metrics = ppo.step(&mut sampler, &skill_env).unwrap();
            assert!(metrics.named().iter().all(|(_, v)| v.is_finite()), "{:?}", metrics.named());
        }
        (ppo.bundle().policy.params, sampler.env_steps)
    }

    #[test]
    fn ppo_on_the_ant_is_independent_of_thread_count() {
        let (one, steps) = train(1);
        let (three, steps3) = train(3);
        assert!(steps > 0 && steps == steps3);
        assert_eq!(one, three, "weights differ between 1 and 3 rollout threads");
        // And the updates did something: the weights moved away from the seeded initialisation.
        let cfg = PpoConfig { seed: 5, hidden: vec![16, 16], ..PpoConfig::default() };
        let init = Ppo::<f32>::new(cfg, SKILL_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM }).unwrap();
        assert_ne!(one, init.bundle().policy.params);
    }

    #[test]
    fn a_bad_task_is_an_error_naming_it() {
        let cfg = PpoConfig { seed: 1, hidden: vec![8], ..PpoConfig::default() };
        let ppo = Ppo::<f32>::new(cfg, SKILL_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM }).unwrap();
        let mut env = skill_env(1);
        env.config.torso_scale = -1.0;
        let request = RolloutRequest {
            env,
            policy: std::sync::Arc::new(ppo.bundle()),
            seed: 1,
            length: RolloutLength::Episodes(1),
            deterministic: false,
        };
        let err = LocalSampler::new(1).sample(&[request]).unwrap_err();
        assert!(err.0.contains("task 0") && err.0.contains("torso_scale"), "{err}");
    }
}

#[cfg(test)]
mod logprob_tests {
    use super::*;
    use metahrl_core::SkillDirection;
    use metahrl_core::layout::{ACT_DIM, SKILL_OBS_DIM};
    use metahrl_core::policy::Head;
    use metahrl_core::task::{RolloutLength, SkillRewardOptions};
    use metahrl_learner::ppo::{Ppo, PpoConfig};

    /// The log-probabilities actors record are the learner's own, so PPO's first ratio is 1.
    #[test]
    fn recorded_log_probs_match_the_learner() {
        let cfg = PpoConfig { seed: 3, rollout_length: RolloutLength::Steps(300), ..PpoConfig::default() };
        let mut ppo = Ppo::<f32>::new(cfg, SKILL_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM }).unwrap();
        let env = |_s: u64| AntEnv {
            config: EnvConfig::default(),
            kind: TaskKind::Skill {
                direction: SkillDirection::PlusX,
                reward: SkillRewardOptions::default(),
                start: metahrl_core::task::SkillStart::RESET,
                takeover: None,
                arena: None,
            },
            max_episode_steps: 1000,
        };
        let mut sampler = LocalSampler::new(1);
        // A few updates first, so the normaliser is not the identity.
        for _ in 0..3 {
            ppo.step(&mut sampler, &env).unwrap();
        }
        let bundle = std::sync::Arc::new(ppo.bundle());
        let req = RolloutRequest {
            env: env(0),
            policy: bundle.clone(),
            seed: 9,
            length: RolloutLength::Steps(300),
            deterministic: false,
        };
        let trajs = sampler.sample(&[req]).unwrap();
        let b: metahrl_learner::batch::Batch<f32> =
            metahrl_learner::batch::build_batch(&ppo.spec, &bundle.normalizer, &trajs).unwrap();
        let mut tape = metahrl_learner::nn::PolicyTape::new();
        let (logp, _) =
            metahrl_learner::nn::policy_log_prob(&ppo.spec, &ppo.policy, &b.obs, &b.actions, b.n, &mut tape);
        let worst = logp.iter().zip(&b.old_log_probs).map(|(a, o)| (a - o).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-3, "largest |log p - recorded| = {worst}");
    }
}
