//! What a job must pass, beyond its own validation, before this coordinator accepts it: a
//! name, a cost within the configured limits (`metahrl_job::limits`), and a MuJoCo model that
//! compiles for every configuration a unit of it will build.
//!
//! The values of a user's own configuration can each be in range and still not make a model
//! (friction 5e-324 is under MuJoCo's `mjMINVAL`): found at submit, that is one
//! `InvalidArgument`; found by the unit that needs it, it was the whole skills stage trained for
//! nothing and a failed job. Presets are the paper's and always compile; only the user's own
//! configurations (and a non-default training distribution's extremes) are compiled, once each.

use metahrl_actor::env::{EnvParams, MazeEnv, compile_ant};
use metahrl_core::EnvConfig;
use metahrl_core::config::{TestConfig, TrainingDistribution};
use metahrl_job::{FieldError, JobSpec};

/// The job's name: what its run directory and reports are called. It must show something (a
/// name of zero-width characters only reads as empty), and it may not reorder the text around
/// it: a bidirectional override or isolate makes a listing show another name than the one
/// stored (Unicode's "Trojan Source").
pub fn check_name(spec: &JobSpec) -> Result<(), FieldError> {
    let invisible = |c: char| c.is_whitespace() || metahrl_serve::shown::is_hidden(c);
    if spec.name.chars().all(invisible) {
        return Err(FieldError::new("name", format!("{:?} is empty: name the job", spec.name)));
    }
    let reorders = |c: &char| matches!(c, '\u{202A}'..='\u{202E}' | '\u{2066}'..='\u{2069}');
    if let Some(c) = spec.name.chars().find(reorders) {
        let reason = format!(
            "{:?} holds the bidirectional control U+{:04X}, which makes the name read as another; \
             leave it out",
            spec.name,
            u32::from(c)
        );
        return Err(FieldError::new("name", reason));
    }
    Ok(())
}

/// The hyperparameters the job's own checks let through but the trainer sets for each unit
/// regardless. `maml.threads` was taken and dropped without a word (the rollout threads of
/// `--threads` decide it), so a job asked for what it did not get; it is refused instead, as
/// the seed's and the budget's fields are.
pub fn check_trainer_owned(spec: &JobSpec) -> Result<(), FieldError> {
    let default = metahrl_learner::hyper::Hyperparameters::default();
    if spec.hyperparameters.maml.threads != default.maml.threads {
        return Err(FieldError::new(
            "hyperparameters.maml.threads",
            format!(
                "{} is set by the trainer for each unit (the coordinator's or learner's --threads); remove it here",
                spec.hyperparameters.maml.threads
            ),
        ));
    }
    Ok(())
}

fn show(c: &EnvConfig) -> String {
    format!(
        "friction {:?}, torso_scale {:?}, ankle_scale {:?}, ctrl_range {:?}",
        c.friction, c.torso_scale, c.ankle_scale, c.ctrl_range
    )
}

/// Compiles the model of every configuration of `spec` a unit will build and that is not a
/// preset: Table 1's as the meta-test builds it (no walls), Table 2's with the job's maze's walls
/// (every setting's, presets too, when the maze is not the default one), and the two extreme
/// corners of a training distribution that is not the default.
pub fn check_models(spec: &JobSpec) -> Result<(), FieldError> {
    let params = EnvParams::default();
    let own = |c: &TestConfig| c.preset().is_none();
    for (i, c) in spec.table1_presets.iter().enumerate().filter(|(_, c)| own(c)) {
        let config = c.config();
        compile_ant(&config, &params, &[]).map_err(|e| {
            FieldError::new(format!("table1_presets[{i}]"), format!("{:?} ({}): {e}", c.name(), show(&config)))
        })?;
    }
    let own_maze = !spec.maze.is_default();
    for (i, c) in spec.table2_presets.iter().enumerate().filter(|(_, c)| own(c) || own_maze) {
        let config = c.config();
        MazeEnv::new(&config, &params, &spec.maze, spec.budget.maze_episode_length).map_err(|e| {
            FieldError::new(format!("table2_presets[{i}]"), format!("{:?} ({}): {e}", c.name(), show(&config)))
        })?;
    }
    let d = &spec.training_distribution;
    if *d != TrainingDistribution::default() {
        for (k, end) in ["lower", "upper"].into_iter().enumerate() {
            let config = corner(d, k);
            compile_ant(&config, &params, &[]).map_err(|e| {
                FieldError::new("training_distribution", format!("its {end} bounds ({}): {e}", show(&config)))
            })?;
        }
    }
    Ok(())
}

/// The configuration at bound `k` (0 lower, 1 upper) of every range of `d`.
fn corner(d: &TrainingDistribution, k: usize) -> EnvConfig {
    EnvConfig {
        friction: [d.friction.axis(0)[k], d.friction.axis(1)[k]],
        torso_scale: d.torso_scale[k],
        ankle_scale: [0, 1, 2, 3].map(|i| d.ankle_scale.leg(i)[k]),
        ctrl_range: d.ctrl_range,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_name_must_show_something_and_read_as_itself() {
        let mut spec = JobSpec::from_json(metahrl_job::PRESETS[0].1).expect("the first preset parses");
        for bad in ["", "   ", "\u{200B}", "\u{200B}\u{200D}\u{FEFF}", " \u{2060} "] {
            spec.name = bad.into();
            let e = check_name(&spec).unwrap_err();
            assert!(e.field == "name" && e.reason.contains("is empty"), "{bad:?}: {e:?}");
        }
        for bad in ["abc\u{202E}fdp.exe", "a\u{2066}b", "\u{202A}x"] {
            spec.name = bad.into();
            let e = check_name(&spec).unwrap_err();
            assert!(e.field == "name" && e.reason.contains("bidirectional control U+"), "{bad:?}: {e:?}");
        }
        for good in ["quick run", "実験", "a\u{200d}b", "שלום"] {
            spec.name = good.into();
            assert_eq!(check_name(&spec), Ok(()), "{good:?}");
        }
    }

    #[test]
    fn a_hyperparameter_the_trainer_sets_is_refused_naming_it() {
        let patch = serde_json::json!({"maml": {"threads": 8}});
        let mut spec = JobSpec::from_json(metahrl_job::PRESETS[0].1).expect("the first preset parses");
        spec.hyperparameters =
            metahrl_learner::hyper::Hyperparameters::from_patch(&patch).expect("threads is a known field");
        let e = check_trainer_owned(&spec).unwrap_err();
        assert_eq!(e.field, "hyperparameters.maml.threads");
        assert!(e.reason.contains("--threads"), "{}", e.reason);
        spec.hyperparameters = metahrl_learner::hyper::Hyperparameters::default();
        assert_eq!(check_trainer_owned(&spec), Ok(()));
    }
}
