//! The one seam between the pipeline and the training code: [`Trainer`].
//!
//! The pipeline decides *what* runs (units, seeds, budgets, where files go) and records every
//! step durably; a `Trainer` does the work of one unit, synchronously, reporting progress and
//! saving checkpoints through the [`Context`] it is handed. The learner and the actor pool
//! implement it; tests implement it with a small deterministic fake.
//!
//! Contract: a unit's outputs are a pure function of its request (seed included) and of the
//! checkpoint it resumes from. The pipeline may stop a unit at any [`Context::report`] and run
//! it again later, with [`Context::load_checkpoint`] returning the last checkpoint saved; the
//! unit's final outputs must equal those of an uninterrupted run.

use std::path::{Path, PathBuf};

use metahrl_core::SkillDirection;
use metahrl_core::config::{TestConfig, TrainingDistribution};
use metahrl_core::maze::MazeSpec;
use metahrl_core::task::SkillRewardOptions;
use metahrl_learner::Hyperparameters;
use serde::{Deserialize, Serialize};

use crate::{Budget, Init, Variant};

/// Why a unit did not finish.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The job was cancelled or the coordinator is shutting down; not a failure.
    #[error("stopped")]
    Stopped,
    #[error("checkpoint I/O: {0}")]
    Io(#[from] std::io::Error),
    #[error("{0}")]
    Failed(String),
}

/// How a skill's weights are learned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SkillMethod {
    /// Algorithm 1 with the given meta-gradient.
    Maml(Variant),
    /// The pre-trained baseline: PPO on the training distribution, a new config every episode.
    Pretrain,
}

/// Train one skill: MAML for `iterations` meta-iterations, or PPO for `iterations` updates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SkillTraining {
    pub skill: SkillDirection,
    pub method: SkillMethod,
    pub seed: u64,
    pub distribution: TrainingDistribution,
    pub reward: SkillRewardOptions,
    pub budget: Budget,
    /// The job's resolved hyperparameters (`skill_ppo` for pre-training, `maml` for MAML).
    pub hyper: Hyperparameters,
    /// Meta-iterations (MAML) or PPO updates (pre-training): what [`Progress::iteration`] counts.
    pub iterations: u64,
    /// Where the trained policy goes (the trainer's format; safetensors for the real one).
    pub output: PathBuf,
}

/// Meta-test one initialisation of one skill on one Table 1 configuration (Table 1, Figure 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetaTest {
    pub skill: SkillDirection,
    pub init: Init,
    /// A preset or a user's configuration: its name for reports, its values for the ant.
    pub preset: TestConfig,
    pub seed: u64,
    pub reward: SkillRewardOptions,
    pub budget: Budget,
    /// The job's resolved hyperparameters (`meta_test`).
    pub hyper: Hyperparameters,
    /// The initial policy, as written by [`Trainer::train_skill`].
    pub initial: PathBuf,
}

/// What meta-test measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetaTestOutcome {
    /// Mean episode reward after 0, 1, ..., `meta_test_updates` updates (Figure 2).
    pub reward_after_update: Vec<f64>,
    /// Mean and standard deviation of the reward over the evaluation episodes after the last
    /// update (Table 1).
    pub eval_mean: f64,
    pub eval_std: f64,
    pub eval_episodes: u32,
}

/// Fine-tune the four skills on a maze setting, freeze them, train the master (Algorithm 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MasterTraining {
    /// The maze setting (a preset or a user's configuration).
    pub setting: TestConfig,
    pub init: Init,
    pub seed: u64,
    /// The skills' reward while they are fine-tuned on the setting.
    pub reward: SkillRewardOptions,
    pub budget: Budget,
    /// The maze the master learns in.
    pub maze: MazeSpec,
    /// The job's resolved hyperparameters (`meta_test` for fine-tuning, `master_ppo`).
    pub hyper: Hyperparameters,
    /// Initial skills, indexed by [`SkillDirection::index`].
    pub skills: [PathBuf; 4],
    /// Where the fine-tuned, frozen skills go (same order).
    pub fine_tuned: [PathBuf; 4],
    pub master: PathBuf,
}

/// Run the master with its frozen skills on the maze (Table 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvaluateMaster {
    pub setting: TestConfig,
    pub init: Init,
    pub seed: u64,
    pub budget: Budget,
    /// The maze the master was trained in.
    pub maze: MazeSpec,
    pub skills: [PathBuf; 4],
    pub master: PathBuf,
}

/// What the evaluation measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvaluationOutcome {
    pub episodes: u32,
    /// Env steps of each successful episode (the goal was reached), in episode order.
    pub success_steps: Vec<u64>,
}

/// Actor-pool health, as far as the trainer knows it (fed to the Prometheus endpoint).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PoolStats {
    pub queue_depth: u64,
    pub actors_alive: u64,
    /// Total over the unit so far.
    pub tasks_reissued: u64,
    pub policy_version_lag: u64,
}

/// One step of a unit: after an iteration (or a chunk of evaluation episodes).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Progress {
    /// Iterations done so far (1-based after the first).
    pub iteration: u64,
    /// Env steps done by this unit so far.
    pub env_steps: u64,
    /// Namespaced metrics of this step (`charts/episodic_return`, `losses/approx_kl`, ...).
    pub metrics: Vec<(String, f64)>,
    pub pool: Option<PoolStats>,
}

/// What the pipeline offers a running unit.
pub trait Context {
    /// Records a step durably and returns [`TrainError::Stopped`] if the unit must stop now.
    fn report(&mut self, progress: Progress) -> Result<(), TrainError>;
    /// Whether the unit must stop (cancel or shutdown), without recording anything.
    fn stop_requested(&self) -> bool;
    /// Saves the unit's resumable state atomically, replacing the previous checkpoint. The
    /// bytes must include everything that matters (weights, optimiser, normaliser, RNG).
    fn save_checkpoint(&mut self, iteration: u64, state: &[u8]) -> Result<(), TrainError>;
    /// The last checkpoint of this unit, if an earlier run of it saved one.
    fn load_checkpoint(&mut self) -> Result<Option<(u64, Vec<u8>)>, TrainError>;
    /// The unit cannot proceed now for a transient reason it is retrying (`Some`: e.g. no
    /// learner is reachable), or proceeds again (`None`). The pipeline shows it as the job's
    /// error while the job stays `running`, so that `running` with no error means it moves.
    fn waiting(&mut self, _why: Option<String>) {}
    /// The job and the unit this context records for (`job-000001`,
    /// `skills/+x/maml_second_order`), so that a trainer in another process (the learner) logs
    /// the names the coordinator's logs, metrics and WatchJob use; empty outside a job.
    fn identity(&self) -> (&str, &str) {
        ("", "")
    }
}

/// The training work of the pipeline's four stages.
pub trait Trainer: Send + Sync + 'static {
    fn train_skill(&self, job: &SkillTraining, ctx: &mut dyn Context) -> Result<(), TrainError>;
    fn meta_test(&self, job: &MetaTest, ctx: &mut dyn Context) -> Result<MetaTestOutcome, TrainError>;
    fn train_master(&self, job: &MasterTraining, ctx: &mut dyn Context) -> Result<(), TrainError>;
    fn evaluate_master(&self, job: &EvaluateMaster, ctx: &mut dyn Context) -> Result<EvaluationOutcome, TrainError>;
}

/// One unit's work as a value, for a trainer in another process (the learner service).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[allow(
    clippy::large_enum_variant,
    reason = "built once per unit of minutes of training and sent across a process; boxing the \
              variants would buy nothing measurable"
)]
pub enum UnitRequest {
    TrainSkill(SkillTraining),
    MetaTest(MetaTest),
    Master(MasterTraining),
    Evaluate(EvaluateMaster),
}

/// What a unit returns.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum UnitOutcome {
    Done,
    MetaTest(MetaTestOutcome),
    Evaluate(EvaluationOutcome),
}

impl UnitRequest {
    /// The files the unit reads (written by earlier units).
    pub fn inputs(&self) -> Vec<&PathBuf> {
        match self {
            UnitRequest::TrainSkill(_) => Vec::new(),
            UnitRequest::MetaTest(j) => vec![&j.initial],
            UnitRequest::Master(j) => j.skills.iter().collect(),
            UnitRequest::Evaluate(j) => j.skills.iter().chain([&j.master]).collect(),
        }
    }

    /// The files the unit writes.
    pub fn outputs(&self) -> Vec<&PathBuf> {
        match self {
            UnitRequest::TrainSkill(j) => vec![&j.output],
            UnitRequest::MetaTest(_) | UnitRequest::Evaluate(_) => Vec::new(),
            UnitRequest::Master(j) => j.fine_tuned.iter().chain([&j.master]).collect(),
        }
    }

    /// Every path, inputs and outputs, for rewriting into another file system.
    pub fn paths_mut(&mut self) -> Vec<&mut PathBuf> {
        match self {
            UnitRequest::TrainSkill(j) => vec![&mut j.output],
            UnitRequest::MetaTest(j) => vec![&mut j.initial],
            UnitRequest::Master(j) => {
                j.skills.iter_mut().chain(j.fine_tuned.iter_mut()).chain([&mut j.master]).collect()
            }
            UnitRequest::Evaluate(j) => j.skills.iter_mut().chain([&mut j.master]).collect(),
        }
    }

    /// Runs the unit on `trainer`.
    pub fn run(&self, trainer: &dyn Trainer, ctx: &mut dyn Context) -> Result<UnitOutcome, TrainError> {
        Ok(match self {
            UnitRequest::TrainSkill(j) => {
                trainer.train_skill(j, ctx)?;
                UnitOutcome::Done
            }
            UnitRequest::MetaTest(j) => UnitOutcome::MetaTest(trainer.meta_test(j, ctx)?),
            UnitRequest::Master(j) => {
                trainer.train_master(j, ctx)?;
                UnitOutcome::Done
            }
            UnitRequest::Evaluate(j) => UnitOutcome::Evaluate(trainer.evaluate_master(j, ctx)?),
        })
    }
}

/// File-name form of a skill (`+x` -> `px`).
pub fn skill_file(s: SkillDirection) -> String {
    s.name().replace('+', "p").replace('-', "m")
}

/// Where a job directory keeps a trained skill initialisation:
/// `policies/skills/<px|mx|py|my>__<init>.safetensors`.
pub fn skill_policy_path(job_dir: &Path, skill: SkillDirection, init: Init) -> PathBuf {
    job_dir.join("policies").join("skills").join(format!("{}__{}.safetensors", skill_file(skill), init.name()))
}

/// Where a job directory keeps the hierarchy of one maze setting and initialisation (its
/// [`MasterFiles`]): `policies/master/<setting>__<init>/`.
pub fn master_dir_path(job_dir: &Path, setting: &str, init: Init) -> PathBuf {
    job_dir.join("policies").join("master").join(format!("{setting}__{}", init.name()))
}

/// A trained hierarchy's directory (`policies/master/<setting>__<init>/`): the master and the
/// four skills it chooses among, each fine-tuned on the setting.
#[derive(Debug, Clone, PartialEq)]
pub struct MasterFiles {
    pub dir: PathBuf,
    pub master: PathBuf,
}

impl MasterFiles {
    pub fn of(dir: &Path) -> Self {
        MasterFiles { dir: dir.to_path_buf(), master: dir.join("master.safetensors") }
    }

    pub fn skill(&self, skill: SkillDirection) -> PathBuf {
        self.dir.join(format!("skill_{}.safetensors", skill_file(skill)))
    }

    /// The skills in the order of the master's actions.
    pub fn skills(&self) -> [PathBuf; 4] {
        SkillDirection::ALL.map(|s| self.skill(s))
    }
}
