//! The real [`Trainer`]: the paper's four stages on the MuJoCo Ant, with the learner's PPO,
//! MAML and meta-test, sampling through any [`AntSampler`] (worker threads in this process, or
//! the actor pool).
//!
//! What each unit does, and the choices the paper leaves open:
//! - **Skills.** MAML (Algorithm 1) in f32 (its Hessian-vector products are exact R-operator
//!   passes, so f32 loses nothing a test can see against the f64 gradient checks) with the job's meta-batch, K, K', alpha and inner
//!   steps; or the pre-trained baseline, PPO in f32 with a new configuration from the training
//!   distribution every episode. Both write the final policy as safetensors ([`policy_file`]).
//! - **Meta-test.** The learner's [`meta_test`]: `meta_test_updates` updates at `meta_test_lr`,
//!   each on fresh episodes, then `meta_test_eval_episodes` evaluation episodes.
//! - **Master.** The four skills are fine-tuned on the setting's configuration by the same
//!   meta-test rule and frozen; the master is PPO (f32, categorical over the skills, its own
//!   critic) on Maze 1 with h = `skill_horizon`, updating every `master_episodes_per_update`
//!   episodes. The fine-tuned skills are saved next to the master.
//! - **Evaluate.** `eval_episodes` maze episodes with the sampled (not arg-max) master and
//!   skills, as trained; success means the goal cell was reached within the time limit.
//!
//! Every rollout seed derives from the unit seed, and training units checkpoint the learner's
//! whole state (weights, Adam, normaliser, iteration) every `checkpoint_every` iterations, so a
//! resumed unit ends exactly where an uninterrupted one would.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use metahrl_core::layout::{ACT_DIM, MASTER_OBS_DIM, SKILL_OBS_DIM};
use metahrl_core::policy::Head;
use metahrl_core::rng::{Rng, derive_seed};
use metahrl_core::task::{MazeId, PolicyBundle, RolloutLength, SkillRewardOptions, TaskKind};
use metahrl_core::trajectory::EpisodeEnd;
use metahrl_core::{SkillDirection, Trajectory};
use metahrl_learner::sampler::{RolloutRequest, SampleError, Sampler};
use metahrl_learner::{LearnerError, Maml, MamlConfig, MamlOrder, MetaTestConfig, Ppo, PpoConfig, meta_test};
use metahrl_proto::job::{Budget, Variant};

use crate::ant::AntEnv;
use crate::policy_file;
use crate::trainer::{
    Context, EvaluateMaster, EvaluationOutcome, MasterTraining, MetaTest, MetaTestOutcome, PoolStats, Progress,
    SkillMethod, SkillTraining, TrainError, Trainer,
};

/// A sampler of Ant rollouts the trainer can share between units.
pub trait AntSampler: Sampler<Env = AntEnv> + Send + 'static {
    /// Pool health for the progress reports, where there is a pool.
    fn pool_stats(&self) -> Option<PoolStats> {
        None
    }
}

impl AntSampler for crate::ant::LocalSampler {}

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

/// Counts the env steps of what passes through.
struct Counting<'a, S> {
    inner: &'a mut S,
    env_steps: u64,
}

impl<S: Sampler> Sampler for Counting<'_, S> {
    type Env = S::Env;

    fn sample(&mut self, requests: &[RolloutRequest<S::Env>]) -> Result<Vec<Trajectory>, SampleError> {
        let trajs = self.inner.sample(requests)?;
        self.env_steps += trajs.iter().map(Trajectory::env_steps).sum::<u64>();
        Ok(trajs)
    }
}

fn learner(e: LearnerError) -> TrainError {
    TrainError::Failed(e.to_string())
}

fn file(e: policy_file::PolicyFileError) -> TrainError {
    TrainError::Failed(e.to_string())
}

/// A unit's checkpoint: the learner's checkpoint files plus the unit's own counters, as one
/// byte string (names and contents, length-prefixed, in name order).
#[derive(Debug, Default, PartialEq)]
struct Archive {
    files: BTreeMap<String, Vec<u8>>,
}

impl Archive {
    const MAGIC: &'static [u8; 8] = b"mhrlck01";

    fn encode(&self) -> Vec<u8> {
        let mut out = Self::MAGIC.to_vec();
        for (name, data) in &self.files {
            out.extend_from_slice(&(name.len() as u64).to_le_bytes());
            out.extend_from_slice(name.as_bytes());
            out.extend_from_slice(&(data.len() as u64).to_le_bytes());
            out.extend_from_slice(data);
        }
        out
    }

    fn decode(bytes: &[u8]) -> Result<Self, TrainError> {
        let bad = |what: &str| TrainError::Failed(format!("checkpoint archive: {what}"));
        let body = bytes.strip_prefix(Self::MAGIC.as_slice()).ok_or_else(|| bad("wrong magic"))?;
        let mut at = 0;
        let mut take = |n: usize| -> Result<&[u8], TrainError> {
            let end = at + n;
            let s = body.get(at..end).ok_or_else(|| bad("truncated"))?;
            at = end;
            Ok(s)
        };
        let word = |b: &[u8]| u64::from_le_bytes(b.try_into().expect("take(8) returns 8 bytes")) as usize;
        let mut files = BTreeMap::new();
        let mut consumed = 0;
        while consumed < body.len() {
            let n = word(take(8)?);
            let name = String::from_utf8(take(n)?.to_vec()).map_err(|_| bad("entry name is not UTF-8"))?;
            let m = word(take(8)?);
            files.insert(name, take(m)?.to_vec());
            consumed += 16 + n + m;
        }
        Ok(Archive { files })
    }

    /// Packs every file of `dir` (flat) plus the counters.
    fn from_dir(dir: &Path, env_steps: u64) -> Result<Self, TrainError> {
        let mut files = BTreeMap::new();
        for entry in std::fs::read_dir(dir)? {
            let entry = entry?;
            let name = entry.file_name().to_string_lossy().into_owned();
            files.insert(format!("learner/{name}"), std::fs::read(entry.path())?);
        }
        files.insert("env_steps".into(), env_steps.to_le_bytes().to_vec());
        Ok(Archive { files })
    }

    /// Unpacks the learner files into `dir` (emptied first) and returns the counters.
    fn to_dir(&self, dir: &Path) -> Result<u64, TrainError> {
        let _ = std::fs::remove_dir_all(dir);
        std::fs::create_dir_all(dir)?;
        for (name, data) in &self.files {
            if let Some(file) = name.strip_prefix("learner/") {
                if file.contains('/') || file.contains("..") {
                    return Err(TrainError::Failed(format!("checkpoint archive: bad entry name {name:?}")));
                }
                std::fs::write(dir.join(file), data)?;
            }
        }
        let steps = self.files.get("env_steps").ok_or_else(|| TrainError::Failed("checkpoint: no env_steps".into()))?;
        Ok(u64::from_le_bytes(
            steps.as_slice().try_into().map_err(|_| TrainError::Failed("checkpoint: bad env_steps".into()))?,
        ))
    }
}

/// The trainer of the four stages on the Ant.
pub struct AntTrainer<S> {
    sampler: Mutex<S>,
    /// Where learner checkpoints are unpacked and packed (one directory per call).
    scratch: PathBuf,
    calls: AtomicU64,
}

impl<S: AntSampler> AntTrainer<S> {
    pub fn new(sampler: S, scratch: PathBuf) -> Arc<Self> {
        Arc::new(AntTrainer { sampler: Mutex::new(sampler), scratch, calls: AtomicU64::new(0) })
    }

    fn scratch_dir(&self) -> PathBuf {
        let n = self.calls.fetch_add(1, Ordering::Relaxed);
        self.scratch.join(format!("ckpt-{}-{n}", std::process::id()))
    }

    fn sampler(&self) -> std::sync::MutexGuard<'_, S> {
        // A panic inside a sampler leaves nothing half-updated that the next unit reads: every
        // call starts from its own requests.
        self.sampler.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

fn skill_kind(direction: SkillDirection, reward: SkillRewardOptions) -> TaskKind {
    TaskKind::Skill { direction, reward }
}

fn every(b: &Budget) -> u64 {
    u64::from(b.checkpoint_every.max(1))
}

fn progress(iteration: u64, env_steps: u64, metrics: Vec<(&'static str, f64)>, pool: Option<PoolStats>) -> Progress {
    Progress { iteration, env_steps, metrics: metrics.into_iter().map(|(k, v)| (k.to_owned(), v)).collect(), pool }
}

/// Saves the learner state through `ctx` (packed from the scratch directory `dir`).
fn checkpoint(
    ctx: &mut dyn Context,
    dir: &Path,
    iteration: u64,
    env_steps: u64,
    save: impl FnOnce(&Path) -> metahrl_learner::Result<()>,
) -> Result<(), TrainError> {
    let _ = std::fs::remove_dir_all(dir);
    save(dir).map_err(learner)?;
    let bytes = Archive::from_dir(dir, env_steps)?.encode();
    ctx.save_checkpoint(iteration, &bytes)
}

/// The last checkpoint, unpacked into `dir`, with its env-step count.
fn resume(ctx: &mut dyn Context, dir: &Path) -> Result<Option<u64>, TrainError> {
    match ctx.load_checkpoint()? {
        Some((_, bytes)) => Ok(Some(Archive::decode(&bytes)?.to_dir(dir)?)),
        None => Ok(None),
    }
}

/// The job's meta-test settings with the sizes its budget decides.
fn meta_test_config(hyper: &MetaTestConfig, b: &Budget, seed: u64, eval_episodes: u32) -> MetaTestConfig {
    MetaTestConfig {
        seed,
        updates: b.meta_test_updates as usize,
        lr: b.meta_test_lr,
        length: RolloutLength::Episodes(b.meta_test_episodes_per_update),
        eval_length: RolloutLength::Episodes(eval_episodes.max(1)),
        ..hyper.clone()
    }
}

impl<S: AntSampler> AntTrainer<S> {
    fn train_maml(&self, job: &SkillTraining, variant: Variant, ctx: &mut dyn Context) -> Result<(), TrainError> {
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
            ..job.hyper.maml.clone()
        };
        self.train_skill_with(job, ctx, |dir| match dir {
            Some(dir) => Maml::<f32>::load(dir),
            None => Maml::<f32>::new(cfg.clone(), SKILL_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM }),
        })
    }

    fn train_pretrained(&self, job: &SkillTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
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
        let mut sampler = self.sampler();
        while learner_state.iteration() < job.iterations {
            let mut counting = Counting { inner: &mut *sampler, env_steps: 0 };
            let metrics = learner_state.step(&mut counting, &envs).map_err(learner)?;
            env_steps += counting.env_steps;
            let it = learner_state.iteration();
            if it % every(b) == 0 || it == job.iterations {
                checkpoint(ctx, &dir, it, env_steps, |d| learner_state.save(d))?;
            }
            ctx.report(progress(it, env_steps, metrics, sampler.pool_stats()))?;
        }
        let _ = std::fs::remove_dir_all(&dir);
        policy_file::save(&job.output, &learner_state.bundle()).map_err(file)
    }

    /// Fine-tunes the four skills on `env` (the meta-test rule); returns them in skill order.
    fn fine_tune_skills(
        &self,
        job: &MasterTraining,
        sampler: &mut Counting<'_, S>,
    ) -> Result<[Arc<PolicyBundle>; 4], TrainError> {
        let b = &job.budget;
        let mut out = Vec::with_capacity(4);
        for skill in SkillDirection::ALL {
            let init = policy_file::load(&job.skills[skill.index()]).map_err(file)?;
            let env =
                AntEnv { config: job.env, kind: skill_kind(skill, job.reward), max_episode_steps: b.episode_length };
            // The evaluation episode meta-test ends with is not used here; one keeps it cheap.
            let cfg = meta_test_config(&job.hyper.meta_test, b, derive_seed(job.seed, &[1, skill.index() as u64]), 1);
            let report = meta_test(sampler, &env, &init, &cfg).map_err(learner)?;
            policy_file::save(&job.fine_tuned[skill.index()], &report.policy).map_err(file)?;
            out.push(Arc::new(report.policy));
        }
        Ok(out.try_into().expect("one bundle per skill, four skills"))
    }
}

fn maze_env(env: metahrl_core::EnvConfig, b: &Budget, skills: [Arc<PolicyBundle>; 4]) -> AntEnv {
    AntEnv {
        config: env,
        kind: TaskKind::Maze {
            maze: MazeId::Maze1,
            skill_horizon: b.skill_horizon,
            skills,
            deterministic_skills: false,
        },
        max_episode_steps: b.maze_episode_length,
    }
}

impl<S: AntSampler> Trainer for AntTrainer<S> {
    fn train_skill(&self, job: &SkillTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        match job.method {
            SkillMethod::Maml(v) => self.train_maml(job, v, ctx),
            SkillMethod::Pretrain => self.train_pretrained(job, ctx),
        }
    }

    fn meta_test(&self, job: &MetaTest, ctx: &mut dyn Context) -> Result<MetaTestOutcome, TrainError> {
        let b = &job.budget;
        let init = policy_file::load(&job.initial).map_err(file)?;
        let env =
            AntEnv { config: job.env, kind: skill_kind(job.skill, job.reward), max_episode_steps: b.episode_length };
        let cfg = meta_test_config(&job.hyper.meta_test, b, job.seed, b.meta_test_eval_episodes);
        let mut sampler = self.sampler();
        let mut counting = Counting { inner: &mut *sampler, env_steps: 0 };
        let report = meta_test(&mut counting, &env, &init, &cfg).map_err(learner)?;
        let (eval_mean, eval_std) = crate::results::mean_std(&report.final_episode_returns);
        let mut metrics: Vec<(String, f64)> =
            report.returns.iter().enumerate().map(|(u, &r)| (format!("charts/reward_after_update_{u}"), r)).collect();
        metrics.push(("eval/mean_reward".into(), eval_mean));
        metrics.push(("eval/std_reward".into(), eval_std));
        let pool = counting.inner.pool_stats();
        ctx.report(Progress { iteration: report.returns.len() as u64, env_steps: counting.env_steps, metrics, pool })?;
        Ok(MetaTestOutcome {
            reward_after_update: report.returns,
            eval_mean,
            eval_std,
            eval_episodes: report.final_episode_returns.len() as u32,
        })
    }

    fn train_master(&self, job: &MasterTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        let b = &job.budget;
        let dir = self.scratch_dir();
        let resumed = resume(ctx, &dir)?;
        let mut sampler = self.sampler();
        let mut counting = Counting { inner: &mut *sampler, env_steps: 0 };
        // Fine-tuning is a pure function of the unit seed, so a resumed unit redoes it (a few
        // thousand steps) rather than storing four more bundles in every checkpoint.
        let skills = self.fine_tune_skills(job, &mut counting)?;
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
        let env = maze_env(job.env, b, skills);
        let envs = |_seed: u64| env.clone();
        let iterations = u64::from(b.master_iterations);
        while ppo.iteration < iterations {
            counting.env_steps = 0;
            let m = ppo.step(&mut counting, &envs).map_err(learner)?;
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
            ctx.report(progress(ppo.iteration, env_steps, metrics, counting.inner.pool_stats()))?;
        }
        let _ = std::fs::remove_dir_all(&dir);
        policy_file::save(&job.master, &ppo.bundle()).map_err(file)
    }

    fn evaluate_master(&self, job: &EvaluateMaster, ctx: &mut dyn Context) -> Result<EvaluationOutcome, TrainError> {
        let b = &job.budget;
        let load = |p: &PathBuf| policy_file::load(p).map(Arc::new).map_err(file);
        let skills: [Arc<PolicyBundle>; 4] =
            [load(&job.skills[0])?, load(&job.skills[1])?, load(&job.skills[2])?, load(&job.skills[3])?];
        let master = load(&job.master)?;
        let env = maze_env(job.env, b, skills);
        let episodes = b.eval_episodes;
        let mut sampler = self.sampler();
        let mut counting = Counting { inner: &mut *sampler, env_steps: 0 };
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
            let pool = counting.inner.pool_stats();
            ctx.report(progress(u64::from(done), counting.env_steps, vec![("eval/success_rate", rate)], pool))?;
        }
        Ok(EvaluationOutcome { episodes, success_steps })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn archive_round_trips_and_refuses_damage() {
        let mut a = Archive::default();
        a.files.insert("learner/state.json".into(), b"{}".to_vec());
        a.files.insert("env_steps".into(), 42u64.to_le_bytes().to_vec());
        a.files.insert("empty".into(), Vec::new());
        let bytes = a.encode();
        assert_eq!(Archive::decode(&bytes).unwrap(), a);
        assert!(Archive::decode(&bytes[..bytes.len() - 1]).is_err());
        assert!(Archive::decode(b"nonsense").is_err());
    }
}
