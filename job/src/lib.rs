//! `metahrl-job`: what a user asks metahrl to run, and the units of work it is planned into.
//!
//! - [`JobSpec`] (`spec.rs`): stages, skills, presets, MAML variants, seed, [`Budget`] and
//!   [`Hyperparameters`]; its validation, planned size and digest. Built-in job presets
//!   ([`builtin_preset`]) are the files under `presets/`.
//! - The units (`unit.rs`): one unit of a job as a value ([`UnitRequest`]: a skill to train, a
//!   meta-test, a master to train, a master to evaluate), what it returns ([`UnitOutcome`]),
//!   and the one seam between the coordinator and the training code: the [`Trainer`] trait
//!   and the [`Context`] a running unit reports through; where a trained hierarchy's files are
//!   ([`MasterFiles`]).
//! - [`limits`]: the documented maxima of the fields that scale a job's memory and compute, and
//!   the estimate of both that a coordinator checks against its configured [`limits::CostLimits`].
//! - [`FieldError`]: a value that is not valid, naming the field (`budget.k_prime`).
//!
//! No I/O and no async: the coordinator plans and records units, the learner service
//! (`metahrl-trainer`) runs them, the wire crate (`metahrl-proto`) converts both.

pub mod limits;
mod shown;
mod spec;
mod unit;

pub use metahrl_learner::Hyperparameters;
pub use spec::{
    Budget, Init, JobSpec, MAX_DESCRIPTION_LEN, MAX_EPISODE_LENGTH, MAX_EPISODES, MAX_LR, MAX_MAZE_EPISODE_LENGTH,
    MAX_NAME_LEN, MAX_PLANNED_ENV_STEPS, MAX_REWARD_WEIGHT, MAX_TEST_CONFIGS, PlannedSteps, Stage, Variant,
};
pub use unit::{
    Context, EvaluateMaster, EvaluationOutcome, MasterTraining, MetaTest, MetaTestOutcome, PoolStats, Progress,
    SkillMethod, SkillTraining, TrainError, Trainer, UnitOutcome, UnitRequest,
};
pub use unit::{MasterFiles, master_dir_path, skill_file, skill_policy_path};

/// A value that does not describe a valid job, unit or wire message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct FieldError {
    /// Dotted path of the offending field, e.g. `env.ankle_scale` or `table1_presets[2]`.
    pub field: String,
    pub reason: String,
}

impl FieldError {
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        FieldError { field: field.into(), reason: reason.into() }
    }

    /// The same error one message further out: `ankle_scale` inside `env` becomes `env.ankle_scale`.
    pub fn within(self, parent: &str) -> Self {
        FieldError { field: format!("{parent}.{}", self.field), reason: self.reason }
    }
}

/// The built-in job presets (the files under `presets/`), by name.
pub const PRESETS: [(&str, &str); 3] = [
    ("quick", include_str!("../../presets/quick.json")),
    ("reproduce", include_str!("../../presets/reproduce.json")),
    ("paper", include_str!("../../presets/paper.json")),
];

/// The built-in job preset `name`, parsed and validated.
pub fn builtin_preset(name: &str) -> Result<JobSpec, FieldError> {
    let (_, text) = PRESETS.iter().find(|(n, _)| *n == name).ok_or_else(|| {
        let known: Vec<&str> = PRESETS.iter().map(|(n, _)| *n).collect();
        FieldError::new("preset", format!("unknown job preset `{name}` (known: {})", known.join(", ")))
    })?;
    JobSpec::from_json(text)
}
