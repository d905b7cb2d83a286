//! The learner's one error type: every variant names the input that was wrong.

use metahrl_core::trajectory::TrajectoryError;

use crate::sampler::SampleError;

#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    #[error("trajectory {index}: {source}")]
    Trajectory {
        index: usize,
        #[source]
        source: TrajectoryError,
    },
    #[error("trajectory {index}: {field} has dimension {got}, the policy expects {expected}")]
    Dimension { index: usize, field: &'static str, expected: usize, got: usize },
    #[error("trajectory {index}: action at step {step} is {value}, not a choice index below {n}")]
    BadAction { index: usize, step: usize, value: f32, n: usize },
    #[error("{what} is not finite (at index {index})")]
    NonFinite { what: &'static str, index: usize },
    #[error("empty batch: {0}")]
    Empty(&'static str),
    #[error("sampler: {0}")]
    Sample(#[from] SampleError),
    #[error("sampler returned {got} trajectories for {expected} requests")]
    SampleCount { expected: usize, got: usize },
    #[error("config field {field}: {reason}")]
    Config { field: &'static str, reason: String },
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// The caller's stop check said to give up (a cancelled job, a shutdown): not a failure.
    /// The learner's state is as before the call that returned it.
    #[error("interrupted: the caller asked the learner to stop")]
    Interrupted,
    #[error("checkpoint {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

pub type Result<T, E = LearnerError> = std::result::Result<T, E>;

/// The first non-finite entry of `v`, as an error naming `what`.
pub fn check_finite<T: crate::scalar::Scalar>(what: &'static str, v: &[T]) -> Result<()> {
    // A branch-free pass first (it vectorises; the training loop checks every gradient), the
    // search for the index only when something is wrong.
    if v.iter().fold(true, |ok, x| ok & x.is_finite()) {
        return Ok(());
    }
    match v.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(LearnerError::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// Config check: every named count must be at least 1.
pub fn check_counts(fields: &[(&'static str, usize)]) -> Result<()> {
    match fields.iter().find(|(_, n)| *n == 0) {
        Some(&(field, _)) => Err(LearnerError::Config { field, reason: "must be positive".into() }),
        None => Ok(()),
    }
}

/// Config check: every named rate or coefficient must be finite and non-negative.
pub fn check_non_negative(fields: &[(&'static str, f64)]) -> Result<()> {
    match fields.iter().find(|(_, v)| !(v.is_finite() && *v >= 0.0)) {
        Some(&(field, _)) => Err(LearnerError::Config { field, reason: "must be finite and non-negative".into() }),
        None => Ok(()),
    }
}

/// Config check: hidden layer sizes must all be positive.
/// Log-std bounds are two finite numbers, low <= high, and the initial log-std lies inside.
pub fn check_log_std([lo, hi]: [f64; 2], init: f64) -> Result<()> {
    if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
        return Err(LearnerError::Config {
            field: "log_std_bounds",
            reason: "must be two finite numbers, low <= high".into(),
        });
    }
    if !(init.is_finite() && (lo..=hi).contains(&init)) {
        return Err(LearnerError::Config {
            field: "init_log_std",
            reason: "must be finite and inside log_std_bounds".into(),
        });
    }
    Ok(())
}

pub fn check_hidden(hidden: &[usize]) -> Result<()> {
    if hidden.contains(&0) {
        return Err(LearnerError::Config { field: "hidden", reason: "layer sizes must be positive".into() });
    }
    Ok(())
}
