//! Algorithm 2 and Table 2: the master over four frozen skills in the job's maze.
//!
//! - **Train** (`run_master_training`): the four skills are fine-tuned on the setting's
//!   configuration by the meta-test rule and frozen; the master is PPO (f32, categorical over
//!   the skills, its own critic) on the job's maze (Maze 1 by default), choosing a skill every h = `skill_horizon` steps
//!   (the hierarchical rollout is `metahrl_actor::env::maze`), updating every
//!   `master_episodes_per_update` episodes. The fine-tuned skills are saved next to the master.
//! - **Evaluate** (`run_master_evaluation`): `eval_episodes` maze episodes with the sampled
//!   (not arg-max) master and skills, as trained; success means the goal cell was reached
//!   within the time limit.

use std::path::PathBuf;
use std::sync::Arc;

use metahrl_core::SkillDirection;
use metahrl_core::config::TestConfig;
use metahrl_core::layout::MASTER_OBS_DIM;
use metahrl_core::maze::MazeSpec;
use metahrl_core::policy::Head;
use metahrl_core::rng::derive_seed;
use metahrl_core::task::SkillRewardOptions;
use metahrl_core::task::{PolicyBundle, RolloutLength, TaskKind};
use metahrl_core::trajectory::EpisodeEnd;
use metahrl_job::{Budget, Context, EvaluateMaster, EvaluationOutcome, JobSpec, MasterTraining, TrainError};
use metahrl_learner::sampler::{RolloutRequest, Sampler};
use metahrl_learner::{Hyperparameters, MetaTestConfig, Ppo, PpoConfig, StopCheck, meta_test_or_stop};

use crate::ant_trainer::{
    AntSampler, AntTrainer, Counting, checkpoint, every, file, learner, progress, resume, skill_kind,
};
use crate::meta_test::meta_test_config;
use crate::policy_file;
use crate::sampler::{AntEnv, LocalSampler};

impl<S: AntSampler> AntTrainer<S> {
    pub(crate) fn run_master_training(&self, job: &MasterTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        let b = &job.budget;
        let dir = self.scratch_dir();
        let resumed = resume(ctx, &dir)?;
        let mut counting = self.sampler();
        // Fine-tuning is a pure function of the unit seed, so a resumed unit redoes it (a few
        // thousand steps) rather than storing four more bundles in every checkpoint.
        // Four meta-tests before the first report: a cancel is seen before each of their updates.
        let skills = self.fine_tune_skills(job, &mut counting, &|| ctx.stop_requested())?;
        let fine_tune_steps = counting.env_steps;
        let cfg = PpoConfig {
            seed: derive_seed(job.seed, &[2]),
            rollouts_per_update: b.master_episodes_per_update as usize,
            rollout_length: RolloutLength::Episodes(1),
            total_updates: u64::from(b.master_iterations),
            ..job.hyper.master_ppo.clone()
        };
        let (mut ppo, mut env_steps) = match resumed {
            Some(steps) => (Ppo::<f32>::load(&dir).map_err(learner)?, steps),
            None => {
                (Ppo::<f32>::new(cfg, MASTER_OBS_DIM, Head::Categorical { n: 4 }).map_err(learner)?, fine_tune_steps)
            }
        };
        let env = maze_env(job.setting.config(), &job.maze, b, skills);
        let envs = |_seed: u64| env.clone();
        let iterations = u64::from(b.master_iterations);
        while ppo.iteration < iterations {
            counting.env_steps = 0;
            let m = ppo.step_or_stop(&mut counting, &envs, &|| ctx.stop_requested()).map_err(learner)?;
            env_steps += counting.env_steps;
            if ppo.iteration % every(b) == 0 || ppo.iteration == iterations {
                checkpoint(ctx, &dir, ppo.iteration, env_steps, |d| ppo.save(d))?;
            }
            let mut metrics = m.named();
            // The maze pays 1 on reaching the goal and nothing else: the mean return of the
            // batch's episodes is their success rate.
            if let Some(r) = m.episodic_return {
                metrics.push(("charts/success_rate", r));
            }
            ctx.report(progress(ppo.iteration, env_steps, metrics, counting.pool_stats()))?;
        }
        let _ = std::fs::remove_dir_all(&dir);
        policy_file::save(&job.master, &ppo.bundle()).map_err(file)
    }

    pub(crate) fn run_master_evaluation(
        &self,
        job: &EvaluateMaster,
        ctx: &mut dyn Context,
    ) -> Result<EvaluationOutcome, TrainError> {
        let b = &job.budget;
        let load = |p: &PathBuf| policy_file::load(p).map(Arc::new).map_err(file);
        let skills: [Arc<PolicyBundle>; 4] =
            [load(&job.skills[0])?, load(&job.skills[1])?, load(&job.skills[2])?, load(&job.skills[3])?];
        let master = load(&job.master)?;
        let env = maze_env(job.setting.config(), &job.maze, b, skills);
        let episodes = b.eval_episodes;
        let mut counting = self.sampler();
        let mut success_steps = Vec::new();
        // Chunks keep the progress bar moving and every core busy (one episode per request).
        const CHUNK: u32 = 16;
        let mut done = 0;
        while done < episodes {
            let n = CHUNK.min(episodes - done);
            let requests: Vec<_> = (done..done + n)
                .map(|i| RolloutRequest {
                    env: env.clone(),
                    policy: master.clone(),
                    seed: derive_seed(job.seed, &[u64::from(i)]),
                    length: RolloutLength::Episodes(1),
                    deterministic: false,
                })
                .collect();
            let trajs = counting.sample(&requests).map_err(|e| TrainError::Failed(e.to_string()))?;
            for t in &trajs {
                for e in &t.episodes {
                    if e.end == EpisodeEnd::Goal {
                        success_steps.push(u64::from(e.env_steps));
                    }
                }
            }
            done += n;
            let rate = success_steps.len() as f64 / f64::from(done);
            let pool = counting.pool_stats();
            ctx.report(progress(u64::from(done), counting.env_steps, vec![("eval/success_rate", rate)], pool))?;
        }
        Ok(EvaluationOutcome { episodes, success_steps })
    }

    /// Fine-tunes the four skills on the setting (the meta-test rule) and saves them to
    /// `job.fine_tuned`; returns them in skill order.
    fn fine_tune_skills(
        &self,
        job: &MasterTraining,
        sampler: &mut Counting<S>,
        stop: StopCheck<'_>,
    ) -> Result<[Arc<PolicyBundle>; 4], TrainError> {
        let initial = job.skills.each_ref().map(|p| policy_file::load(p).map_err(file));
        let [a, b, c, d] = initial;
        let initial = [a?, b?, c?, d?];
        let tuned =
            fine_tune_or_stop(sampler, &job.setting, job.reward, &job.budget, &job.hyper, job.seed, initial, stop)?;
        for (skill, policy) in SkillDirection::ALL.into_iter().zip(&tuned) {
            policy_file::save(&job.fine_tuned[skill.index()], policy).map_err(file)?;
        }
        Ok(tuned.map(Arc::new))
    }
}

/// The master stage's first step: each of the four skill initialisations (in skill order)
/// fine-tuned on `setting` by the meta-test rule (`budget.meta_test_*`, `hyper.meta_test`),
/// skill k's updates seeded from `derive_seed(seed, [1, k])`. The evaluation meta-test ends with
/// is not used here; one episode keeps it cheap, and Figure 2's evaluation at every point is not
/// drawn at all.
pub fn fine_tune(
    sampler: &mut impl Sampler<Env = AntEnv>,
    setting: &TestConfig,
    reward: SkillRewardOptions,
    b: &Budget,
    hyper: &Hyperparameters,
    seed: u64,
    initial: [PolicyBundle; 4],
) -> Result<[PolicyBundle; 4], TrainError> {
    fine_tune_or_stop(sampler, setting, reward, b, hyper, seed, initial, &metahrl_learner::never_stop)
}

/// [`fine_tune`], giving up ([`TrainError::Stopped`]) when `stop` says so before an update.
#[allow(clippy::too_many_arguments)]
fn fine_tune_or_stop(
    sampler: &mut impl Sampler<Env = AntEnv>,
    setting: &TestConfig,
    reward: SkillRewardOptions,
    b: &Budget,
    hyper: &Hyperparameters,
    seed: u64,
    initial: [PolicyBundle; 4],
    stop: StopCheck<'_>,
) -> Result<[PolicyBundle; 4], TrainError> {
    let mut out = Vec::with_capacity(4);
    for (skill, init) in SkillDirection::ALL.into_iter().zip(initial) {
        let env =
            AntEnv { config: setting.config(), kind: skill_kind(skill, reward), max_episode_steps: b.episode_length };
        let cfg = MetaTestConfig {
            eval_every_update: false,
            ..meta_test_config(&hyper.meta_test, b, derive_seed(seed, &[1, skill.index() as u64]), 1)
        };
        out.push(meta_test_or_stop(sampler, &env, &init, &cfg, stop).map_err(learner)?.policy);
    }
    Ok(out.try_into().expect("one bundle per skill, four skills"))
}

/// [`fine_tune`] for a person or a bench, on `threads` rollout threads in this process.
pub fn fine_tune_once(
    spec: &JobSpec,
    setting: &TestConfig,
    initial: [PolicyBundle; 4],
    seed: u64,
    threads: usize,
) -> Result<[PolicyBundle; 4], TrainError> {
    let mut sampler = LocalSampler::new(threads.max(1));
    fine_tune(&mut sampler, setting, spec.skill_reward, &spec.budget, &spec.hyperparameters, seed, initial)
}

/// The master of Algorithm 2 trained on four frozen skills, for a person or a bench: what
/// [`train_master_once`] needs beyond the job's master PPO settings.
pub struct MasterRun {
    /// The setting's configuration, the one the skills were fine-tuned on.
    pub config: metahrl_core::EnvConfig,
    pub maze: MazeSpec,
    /// The frozen skills, in skill order.
    pub skills: [Arc<PolicyBundle>; 4],
    /// h, env steps per skill decision.
    pub skill_horizon: u32,
    /// The maze episode's limit in env steps.
    pub max_steps: u32,
    pub updates: u64,
    pub episodes_per_update: u32,
    pub seed: u64,
    pub threads: usize,
}

/// Trains a master by PPO (`ppo`, the job's `hyperparameters.master_ppo` with its sizes from
/// `run`) as the pipeline's master stage does, on `run.threads` rollout threads in this
/// process; `on_update` sees every update's metrics and the env steps so far.
pub fn train_master_once(
    ppo: &PpoConfig,
    run: &MasterRun,
    on_update: &mut dyn FnMut(&metahrl_learner::PpoMetrics, u64),
) -> Result<PolicyBundle, TrainError> {
    let cfg = PpoConfig {
        seed: run.seed,
        rollouts_per_update: run.episodes_per_update as usize,
        rollout_length: RolloutLength::Episodes(1),
        total_updates: run.updates,
        ..ppo.clone()
    };
    let mut master = Ppo::<f32>::new(cfg, MASTER_OBS_DIM, Head::Categorical { n: 4 }).map_err(learner)?;
    let env = AntEnv {
        config: run.config,
        kind: TaskKind::Maze {
            maze: run.maze.clone(),
            skill_horizon: run.skill_horizon,
            skills: run.skills.clone(),
            deterministic_skills: false,
        },
        max_episode_steps: run.max_steps,
    };
    let envs = |_seed: u64| env.clone();
    let mut sampler = Counting { inner: LocalSampler::new(run.threads.max(1)), env_steps: 0 };
    while master.iteration < run.updates {
        let m = master.step(&mut sampler, &envs).map_err(learner)?;
        on_update(&m, sampler.env_steps);
    }
    Ok(master.bundle())
}

fn maze_env(env: metahrl_core::EnvConfig, maze: &MazeSpec, b: &Budget, skills: [Arc<PolicyBundle>; 4]) -> AntEnv {
    AntEnv {
        config: env,
        kind: TaskKind::Maze {
            maze: maze.clone(),
            skill_horizon: b.skill_horizon,
            skills,
            deterministic_skills: false,
        },
        max_episode_steps: b.maze_episode_length,
    }
}
