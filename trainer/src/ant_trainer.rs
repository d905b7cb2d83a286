//! The real [`Trainer`]: the paper's four stages on the MuJoCo Ant, with the learner's PPO,
//! MAML and meta-test, sampling through any [`AntSampler`] (worker threads in this process, or
//! the actor pool). Each stage reads top to bottom in its own file: `skills.rs` (Algorithm 1
//! and the pre-trained baseline), `meta_test.rs` (Table 1, Figure 2), `master.rs` (Algorithm 2,
//! Table 2). This file holds what they share: the sampler bound, the checkpoint archive, the
//! progress record.
//!
//! Every rollout seed derives from the unit seed, and training units checkpoint the learner's
//! whole state (weights, Adam, normaliser, iteration) every `checkpoint_every` iterations, so a
//! resumed unit ends exactly where an uninterrupted one would.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use metahrl_core::task::{SkillRewardOptions, SkillStart, TaskKind};
use metahrl_core::{SkillDirection, Trajectory};
use metahrl_job::{
    Budget, Context, EvaluateMaster, EvaluationOutcome, MasterTraining, MetaTest, MetaTestOutcome, PoolStats, Progress,
    SkillMethod, SkillTraining, TrainError, Trainer,
};
use metahrl_learner::LearnerError;
use metahrl_learner::sampler::{RolloutRequest, SampleError, Sampler};

use crate::policy_file;
use crate::sampler::AntEnv;

/// A sampler of Ant rollouts the trainer can share between units: each unit samples through
/// its own clone, so units running at once have their batches in flight together (the pool
/// serves them from the same actors; local threads share the cores).
pub trait AntSampler: Sampler<Env = AntEnv> + Clone + Send + Sync + 'static {
    /// Pool health for the progress reports, where there is a pool.
    fn pool_stats(&self) -> Option<PoolStats> {
        None
    }
}

impl AntSampler for crate::sampler::LocalSampler {}

/// The trainer's sampler as one unit uses it: its own clone, counting the env steps of this
/// unit's batches.
pub(crate) struct Counting<S> {
    pub(crate) inner: S,
    pub(crate) env_steps: u64,
}

impl<S: AntSampler> Counting<S> {
    pub(crate) fn pool_stats(&self) -> Option<PoolStats> {
        self.inner.pool_stats()
    }
}

impl<S: AntSampler> Sampler for Counting<S> {
    type Env = AntEnv;

    fn sample(&mut self, requests: &[RolloutRequest<AntEnv>]) -> Result<Vec<Trajectory>, SampleError> {
        let trajs = self.inner.sample(requests)?;
        self.env_steps += trajs.iter().map(Trajectory::env_steps).sum::<u64>();
        Ok(trajs)
    }
}

pub(crate) fn learner(e: LearnerError) -> TrainError {
    match e {
        // The unit's stop check said so (see `metahrl_learner::StopCheck`).
        LearnerError::Interrupted => TrainError::Stopped,
        e => TrainError::Failed(e.to_string()),
    }
}

pub(crate) fn file(e: policy_file::PolicyFileError) -> TrainError {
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
    sampler: S,
    /// Where learner checkpoints are unpacked and packed (one directory per call).
    scratch: PathBuf,
    calls: AtomicU64,
}

impl<S: AntSampler> AntTrainer<S> {
    pub fn new(sampler: S, scratch: PathBuf) -> Arc<Self> {
        Arc::new(AntTrainer { sampler, scratch, calls: AtomicU64::new(0) })
    }

    pub(crate) fn scratch_dir(&self) -> PathBuf {
        let n = self.calls.fetch_add(1, Ordering::Relaxed);
        self.scratch.join(format!("ckpt-{}-{n}", std::process::id()))
    }

    /// The sampler for one unit (see [`Counting`]). Each rollout is a pure function of its
    /// request, so how the batches of units running at once interleave changes no result.
    pub(crate) fn sampler(&self) -> Counting<S> {
        Counting { inner: self.sampler.clone(), env_steps: 0 }
    }
}

/// A skill task from the reset pose: meta-test, fine-tuning and the gate measure skills there.
pub(crate) fn skill_kind(direction: SkillDirection, reward: SkillRewardOptions) -> TaskKind {
    TaskKind::Skill { direction, reward, start: SkillStart::RESET, takeover: None, arena: None }
}

pub(crate) fn every(b: &Budget) -> u64 {
    u64::from(b.checkpoint_every.max(1))
}

pub(crate) fn progress(
    iteration: u64,
    env_steps: u64,
    metrics: Vec<(&'static str, f64)>,
    pool: Option<PoolStats>,
) -> Progress {
    Progress { iteration, env_steps, metrics: metrics.into_iter().map(|(k, v)| (k.to_owned(), v)).collect(), pool }
}

/// Saves the learner state through `ctx` (packed from the scratch directory `dir`).
pub(crate) fn checkpoint(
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
pub(crate) fn resume(ctx: &mut dyn Context, dir: &Path) -> Result<Option<u64>, TrainError> {
    match ctx.load_checkpoint()? {
        Some((_, bytes)) => Ok(Some(Archive::decode(&bytes)?.to_dir(dir)?)),
        None => Ok(None),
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
        self.run_meta_test(job, ctx)
    }

    fn train_master(&self, job: &MasterTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        self.run_master_training(job, ctx)
    }

    fn evaluate_master(&self, job: &EvaluateMaster, ctx: &mut dyn Context) -> Result<EvaluationOutcome, TrainError> {
        self.run_master_evaluation(job, ctx)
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
