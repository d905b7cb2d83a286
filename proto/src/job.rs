//! The wire form of a job (`metahrl.v1.JobSpec`, `metahrl.v1.Budget`) and its validating
//! conversion to [`metahrl_job::JobSpec`]: names are parsed, sizes checked, then the spec's own
//! [`JobSpec::validate`] runs, so a bad field is a [`FieldError`] naming it either way.

use metahrl_core::SkillDirection;
use metahrl_core::config::{AnkleRange, FrictionRange, TestConfig, TrainingDistribution};
use metahrl_core::task::{PAPER_DRIFT_WEIGHT, SkillRewardOptions};
use metahrl_job::{Budget, FieldError, Hyperparameters, JobSpec, MAX_NAME_LEN, MAX_TEST_CONFIGS, Stage, Variant};

use crate::pb;

fn err(field: impl Into<String>, reason: impl Into<String>) -> FieldError {
    FieldError::new(field, reason)
}

fn names<T: Copy>(
    field: &str,
    items: &[String],
    parse: impl Fn(&str) -> Option<T>,
    known: &str,
) -> Result<Vec<T>, FieldError> {
    items
        .iter()
        .enumerate()
        .map(|(i, s)| {
            parse(s).ok_or_else(|| err(format!("{field}[{i}]"), format!("unknown value `{s}` (known: {known})")))
        })
        .collect()
}

fn count(field: &str, v: i64, zero_ok: bool) -> Result<u32, FieldError> {
    let field = format!("budget.{field}");
    if v < 0 || (v == 0 && !zero_ok) {
        return Err(err(field, format!("{v} must be positive")));
    }
    u32::try_from(v).map_err(|_| err(field, format!("{v} is too large")))
}

fn range(field: &str, v: &[f64]) -> Result<[f64; 2], FieldError> {
    v.try_into().map_err(|_| err(field, format!("expected 2 values, got {}", v.len())))
}

/// `n` consecutive `[lo, hi]` ranges from a flat list of `2 n` values.
fn ranges<const N: usize>(v: &[f64]) -> Option<[[f64; 2]; N]> {
    let flat: &[f64] = v.get(..2 * N).filter(|_| v.len() == 2 * N)?;
    Some(std::array::from_fn(|i| [flat[2 * i], flat[2 * i + 1]]))
}

/// The ranges of a `TrainingDistribution` message, sizes checked (not the values: that is
/// [`TrainingDistribution::validate`]); the error names the field within the message.
/// `friction` is 2 values (both axes draw from one range) or 4 (x's range, then y's);
/// `ankle_scale` 2 (one draw for the four legs) or 8 (a range per leg, in leg order).
///
/// A field not set (an empty list, `ctrl_range` 0, which proto3 cannot tell from absent)
/// is the default's, as in a job file: a message that sets only `friction` was refused
/// naming `torso_scale`, a field the user never gave.
pub(crate) fn training_distribution(d: &pb::TrainingDistribution) -> Result<TrainingDistribution, FieldError> {
    let default = TrainingDistribution::default();
    let friction = match d.friction.len() {
        0 => default.friction,
        4 => FrictionRange::PerAxis(ranges(&d.friction).expect("4 values")),
        _ => FrictionRange::Shared(
            range("friction", &d.friction)
                .map_err(|_| err("friction", format!("expected 2 or 4 values, got {}", d.friction.len())))?,
        ),
    };
    let ankle_scale = match d.ankle_scale.len() {
        0 => default.ankle_scale,
        8 => AnkleRange::PerLeg(ranges(&d.ankle_scale).expect("8 values")),
        _ => AnkleRange::Shared(
            range("ankle_scale", &d.ankle_scale)
                .map_err(|_| err("ankle_scale", format!("expected 2 or 8 values, got {}", d.ankle_scale.len())))?,
        ),
    };
    Ok(TrainingDistribution {
        friction,
        torso_scale: if d.torso_scale.is_empty() { default.torso_scale } else { range("torso_scale", &d.torso_scale)? },
        ankle_scale,
        ctrl_range: if d.ctrl_range == 0.0 { default.ctrl_range } else { d.ctrl_range },
    })
}

impl From<&TrainingDistribution> for pb::TrainingDistribution {
    fn from(d: &TrainingDistribution) -> Self {
        let flat = |r: &[[f64; 2]]| r.iter().flatten().copied().collect::<Vec<f64>>();
        pb::TrainingDistribution {
            friction: match &d.friction {
                FrictionRange::Shared(r) => r.to_vec(),
                FrictionRange::PerAxis(r) => flat(r),
            },
            torso_scale: d.torso_scale.to_vec(),
            ankle_scale: match &d.ankle_scale {
                AnkleRange::Shared(r) => r.to_vec(),
                AnkleRange::PerLeg(r) => flat(r),
            },
            ctrl_range: d.ctrl_range,
        }
    }
}

/// A Table 1 or Table 2 list: preset names (strings) or inline configurations (objects),
/// shapes checked here, values by [`JobSpec::validate`].
fn test_configs(field: &str, values: &[prost_types::Value]) -> Result<Vec<TestConfig>, FieldError> {
    values
        .iter()
        .enumerate()
        .map(|(i, v)| {
            if let Some((at, x)) = crate::convert::non_finite(v) {
                return Err(crate::convert::non_finite_error(format!("{field}[{i}]{at}"), x));
            }
            let json = crate::convert::value_to_json(v);
            serde_path_to_error::deserialize(json).map_err(|e| {
                let path = e.path().to_string();
                let at = if path == "." { format!("{field}[{i}]") } else { format!("{field}[{i}].{path}") };
                err(at, e.into_inner().to_string())
            })
        })
        .collect()
}

/// A preset as its name, a user's configuration as its object.
fn test_config_value(c: &TestConfig) -> prost_types::Value {
    crate::convert::json_to_value(&serde_json::to_value(c).expect("a configuration is plain data"))
}

impl TryFrom<&pb::Budget> for Budget {
    type Error = FieldError;

    fn try_from(m: &pb::Budget) -> Result<Self, FieldError> {
        Ok(Budget {
            meta_iterations: count("meta_iterations", m.meta_iterations, false)?,
            meta_batch: count("meta_batch", m.meta_batch, false)?,
            k: count("k", m.k, false)?,
            k_prime: count("k_prime", m.k_prime, false)?,
            episode_length: count("episode_length", m.episode_length, false)?,
            inner_steps: count("inner_steps", m.inner_steps, false)?,
            inner_lr: m.inner_lr,
            pretrain_iterations: count("pretrain_iterations", m.pretrain_iterations, true)?,
            pretrain_episodes_per_update: count("pretrain_episodes_per_update", m.pretrain_episodes_per_update, false)?,
            meta_test_updates: count("meta_test_updates", m.meta_test_updates, false)?,
            meta_test_lr: m.meta_test_lr,
            meta_test_episodes_per_update: count(
                "meta_test_episodes_per_update",
                m.meta_test_episodes_per_update,
                false,
            )?,
            meta_test_eval_episodes: count("meta_test_eval_episodes", m.meta_test_eval_episodes, false)?,
            master_iterations: count("master_iterations", m.master_iterations, false)?,
            master_episodes_per_update: count("master_episodes_per_update", m.master_episodes_per_update, false)?,
            skill_horizon: count("skill_horizon", m.skill_horizon, false)?,
            maze_episode_length: count("maze_episode_length", m.maze_episode_length, false)?,
            eval_episodes: count("eval_episodes", m.eval_episodes, false)?,
            checkpoint_every: count("checkpoint_every", m.checkpoint_every, false)?,
        })
    }
}

impl From<&Budget> for pb::Budget {
    fn from(b: &Budget) -> Self {
        pb::Budget {
            meta_iterations: b.meta_iterations.into(),
            meta_batch: b.meta_batch.into(),
            k: b.k.into(),
            k_prime: b.k_prime.into(),
            episode_length: b.episode_length.into(),
            inner_steps: b.inner_steps.into(),
            inner_lr: b.inner_lr,
            pretrain_iterations: b.pretrain_iterations.into(),
            pretrain_episodes_per_update: b.pretrain_episodes_per_update.into(),
            meta_test_updates: b.meta_test_updates.into(),
            meta_test_lr: b.meta_test_lr,
            meta_test_episodes_per_update: b.meta_test_episodes_per_update.into(),
            meta_test_eval_episodes: b.meta_test_eval_episodes.into(),
            master_iterations: b.master_iterations.into(),
            master_episodes_per_update: b.master_episodes_per_update.into(),
            skill_horizon: b.skill_horizon.into(),
            maze_episode_length: b.maze_episode_length.into(),
            eval_episodes: b.eval_episodes.into(),
            checkpoint_every: b.checkpoint_every.into(),
        }
    }
}

impl TryFrom<&pb::JobSpec> for JobSpec {
    type Error = FieldError;

    /// Parses names and sizes, then runs [`JobSpec::validate`].
    fn try_from(m: &pb::JobSpec) -> Result<Self, FieldError> {
        if m.name.len() > MAX_NAME_LEN {
            return Err(err("name", format!("is {} bytes long (at most {MAX_NAME_LEN})", m.name.len())));
        }
        // Every list names distinct members of a small set; a longer list is refused before
        // its entries are looked at.
        for (field, len, max) in [
            ("stages", m.stages.len(), Stage::ALL.len()),
            ("skills", m.skills.len(), SkillDirection::ALL.len()),
            ("table1_presets", m.table1_presets.len(), MAX_TEST_CONFIGS),
            ("table2_presets", m.table2_presets.len(), MAX_TEST_CONFIGS),
            ("variants", m.variants.len(), Variant::ALL.len()),
        ] {
            if len > max {
                return Err(err(field, format!("has {len} entries (at most {max})")));
            }
        }
        let budget = m.budget.as_ref().ok_or_else(|| err("budget", "is required"))?;
        let training_distribution = match &m.training_distribution {
            None => TrainingDistribution::default(),
            Some(d) => training_distribution(d).map_err(|e| e.within("training_distribution"))?,
        };
        let spec = JobSpec {
            name: m.name.clone(),
            description: m.description.clone(),
            seed: m.seed,
            stages: names("stages", &m.stages, Stage::from_name, "skills, meta_test, master, evaluate")?,
            skills: names("skills", &m.skills, SkillDirection::from_name, "+x, -x, +y, -y")?,
            table1_presets: test_configs("table1_presets", &m.table1_presets)?,
            table2_presets: test_configs("table2_presets", &m.table2_presets)?,
            variants: names("variants", &m.variants, Variant::from_name, "second_order, first_order")?,
            budget: Budget::try_from(budget)?,
            training_distribution,
            skill_reward: m.skill_reward.as_ref().map_or_else(SkillRewardOptions::default, |r| SkillRewardOptions {
                ctrl_cost_weight: r.ctrl_cost_weight,
                contact_cost_weight: r.contact_cost_weight,
                survive_bonus: r.survive_bonus,
                drift_weight: r.drift_weight.unwrap_or(PAPER_DRIFT_WEIGHT),
            }),
            hyperparameters: match &m.hyperparameters {
                None => Hyperparameters::default(),
                Some(st) => {
                    if let Some((at, x)) = crate::convert::non_finite_in_struct(st) {
                        return Err(crate::convert::non_finite_error(format!("hyperparameters{at}"), x));
                    }
                    Hyperparameters::from_patch(&crate::convert::struct_to_json(st))
                        .map_err(|e| err(format!("hyperparameters.{}", e.path).trim_end_matches('.'), e.reason))?
                }
            },
            maze: crate::convert::maze_from_value("maze", m.maze.as_ref())?,
        };
        spec.validate()?;
        Ok(spec)
    }
}

/// The reward terms on the wire; the drift weight only where it is not the paper's, so that a
/// job written before the field reads and digests as before.
pub(crate) fn skill_reward_pb(r: &SkillRewardOptions) -> pb::SkillReward {
    pb::SkillReward {
        ctrl_cost_weight: r.ctrl_cost_weight,
        contact_cost_weight: r.contact_cost_weight,
        survive_bonus: r.survive_bonus,
        drift_weight: (r.drift_weight != PAPER_DRIFT_WEIGHT).then_some(r.drift_weight),
    }
}

impl From<&JobSpec> for pb::JobSpec {
    fn from(s: &JobSpec) -> Self {
        let d = &s.training_distribution;
        pb::JobSpec {
            name: s.name.clone(),
            description: s.description.clone(),
            seed: s.seed,
            stages: s.stages.iter().map(|x| x.name().to_owned()).collect(),
            skills: s.skills.iter().map(|x| x.name().to_owned()).collect(),
            table1_presets: s.table1_presets.iter().map(test_config_value).collect(),
            table2_presets: s.table2_presets.iter().map(test_config_value).collect(),
            variants: s.variants.iter().map(|x| x.name().to_owned()).collect(),
            budget: Some(pb::Budget::from(&s.budget)),
            training_distribution: Some(pb::TrainingDistribution::from(d)),
            skill_reward: Some(skill_reward_pb(&s.skill_reward)),
            hyperparameters: Some(crate::convert::json_to_struct(
                &serde_json::to_value(&s.hyperparameters).expect("plain data serialises"),
            )),
            maze: (!s.maze.is_default()).then(|| crate::convert::maze_value(&s.maze)),
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use metahrl_core::config::Preset;
    use metahrl_job::{MAX_EPISODE_LENGTH, MAX_MAZE_EPISODE_LENGTH};

    /// A small job of every stage, the fixture of this crate's tests.
    pub(crate) fn tiny() -> JobSpec {
        JobSpec {
            name: "tiny".into(),
            description: String::new(),
            seed: 7,
            stages: Stage::ALL.to_vec(),
            skills: SkillDirection::ALL.to_vec(),
            table1_presets: Preset::TABLE1.map(TestConfig::from).to_vec(),
            table2_presets: Preset::TABLE2.map(TestConfig::from).to_vec(),
            variants: Variant::ALL.to_vec(),
            budget: Budget {
                meta_iterations: 2,
                meta_batch: 2,
                k: 2,
                k_prime: 3,
                episode_length: 10,
                inner_steps: 1,
                inner_lr: 0.1,
                pretrain_iterations: 0,
                pretrain_episodes_per_update: 2,
                meta_test_updates: 4,
                meta_test_lr: 0.01,
                meta_test_episodes_per_update: 2,
                meta_test_eval_episodes: 5,
                master_iterations: 3,
                master_episodes_per_update: 4,
                skill_horizon: 5,
                maze_episode_length: 50,
                eval_episodes: 6,
                checkpoint_every: 1,
            },
            training_distribution: TrainingDistribution::default(),
            skill_reward: SkillRewardOptions::default(),
            hyperparameters: Hyperparameters::default(),
            maze: metahrl_core::maze::MazeSpec::default(),
        }
    }

    #[test]
    fn a_non_finite_number_in_a_structured_field_is_refused_as_it_was_sent() {
        use prost_types::value::Kind;
        fn number(x: f64) -> prost_types::Value {
            prost_types::Value { kind: Some(Kind::NumberValue(x)) }
        }
        fn object(fields: Vec<(&str, prost_types::Value)>) -> prost_types::Struct {
            prost_types::Struct { fields: fields.into_iter().map(|(k, v)| (k.to_owned(), v)).collect() }
        }
        fn nested(k: &str, s: prost_types::Struct) -> (&str, prost_types::Value) {
            (k, prost_types::Value { kind: Some(Kind::StructValue(s)) })
        }
        for (x, shown) in [(f64::NAN, "NaN"), (f64::INFINITY, "inf"), (f64::NEG_INFINITY, "-inf")] {
            let mut m = pb::JobSpec::from(&tiny());
            m.hyperparameters =
                Some(object(vec![nested("skill_ppo", object(vec![nested("adam", object(vec![("lr", number(x))]))]))]));
            let e = JobSpec::try_from(&m).unwrap_err();
            assert_eq!(e.field, "hyperparameters.skill_ppo.adam.lr");
            assert!(e.reason.starts_with(&format!("{shown} is not a finite number")), "{}", e.reason);

            let mut m = pb::JobSpec::from(&tiny());
            let friction = prost_types::Value {
                kind: Some(Kind::ListValue(prost_types::ListValue { values: vec![number(1.0), number(x)] })),
            };
            let config = object(vec![
                ("name", prost_types::Value { kind: Some(Kind::StringValue("mine".into())) }),
                ("friction", friction),
            ]);
            m.table1_presets[1] = prost_types::Value { kind: Some(Kind::StructValue(config)) };
            let e = JobSpec::try_from(&m).unwrap_err();
            assert_eq!(e.field, "table1_presets[1].friction[1]");
            assert!(e.reason.starts_with(&format!("{shown} is not")), "{}", e.reason);
        }
    }

    #[test]
    fn wire_round_trip_and_json_round_trip() {
        let mut spec = tiny();
        for reward in [
            SkillRewardOptions::default(),
            SkillRewardOptions { survive_bonus: 0.05, ..Default::default() },
            SkillRewardOptions { drift_weight: 3.0, ..Default::default() },
        ] {
            spec.skill_reward = reward;
            spec.validate().unwrap();
            assert_eq!(JobSpec::try_from(&pb::JobSpec::from(&spec)).unwrap(), spec);
            let json = serde_json::to_string(&spec).unwrap();
            assert_eq!(JobSpec::from_json(&json).unwrap(), spec);
        }
        // Hyperparameters: a partial object resolved over the defaults, and back whole, through
        // the wire's Struct (whose numbers are all doubles: counts must come back as counts).
        spec.hyperparameters = Hyperparameters::from_patch(
            &serde_json::json!({"skill_ppo": {"adam": {"lr": 1e-3}, "update_epochs": 7}, "maml": {"outer_steps": 3}}),
        )
        .unwrap();
        spec.validate().unwrap();
        let back = JobSpec::try_from(&pb::JobSpec::from(&spec)).unwrap();
        assert_eq!(back, spec);
        assert_eq!(back.hyperparameters.skill_ppo.update_epochs, 7);
        assert_eq!(JobSpec::from_json(&serde_json::to_string(&spec).unwrap()).unwrap(), spec);
        // A spec without the field means the default terms (the authors' rllab terms).
        let mut value = serde_json::to_value(tiny()).unwrap();
        value.as_object_mut().unwrap().remove("skill_reward");
        assert_eq!(JobSpec::from_json(&value.to_string()).unwrap().skill_reward, SkillRewardOptions::default());
        let mut wire = pb::JobSpec::from(&tiny());
        wire.skill_reward = None;
        assert_eq!(JobSpec::try_from(&wire).unwrap().skill_reward, SkillRewardOptions::default());
    }

    #[test]
    fn the_maze_and_skill_starts_round_trip_and_bad_ones_are_named() {
        use metahrl_core::maze::{MazeLayout, MazeSpec};
        let mut spec = tiny();
        // The default maze is left out of the resolved job, so older jobs keep their digest.
        assert!(serde_json::to_value(&spec).unwrap().get("maze").is_none());
        assert!(pb::JobSpec::from(&spec).maze.is_none());
        spec.maze = MazeSpec {
            layout: MazeLayout::Grid(vec![
                "1 1 1 1 1".into(),
                "1 r 0 0 1".into(),
                "1 1 1 g 1".into(),
                "1 1 1 1 1".into(),
            ]),
            cell_size: 4.0,
            wall_height: 0.5,
            skill_stall: Some(metahrl_core::maze::SkillStall { window: 3, min_progress_m: 0.5 }),
        };
        spec.hyperparameters =
            Hyperparameters::from_patch(&serde_json::json!({"skill_start": {"fraction": 0.5, "heading_range": 2.5}}))
                .unwrap();
        spec.validate().unwrap();
        assert_eq!(JobSpec::try_from(&pb::JobSpec::from(&spec)).unwrap(), spec);
        assert_eq!(JobSpec::from_json(&serde_json::to_string(&spec).unwrap()).unwrap(), spec);
        let maze2 = JobSpec { maze: MazeSpec { layout: MazeLayout::Maze2, ..MazeSpec::default() }, ..tiny() };
        assert_eq!(JobSpec::try_from(&pb::JobSpec::from(&maze2)).unwrap(), maze2);
        // Bad values, in a job file and over the wire, name the field.
        let cases = [
            (serde_json::json!({"layout": {"grid": ["1 1 1", "1 0 g", "1 1 1"]}}), "maze.layout.grid", "no start"),
            (serde_json::json!({"layout": {"grid": ["r 0 g", "0 g 0"]}}), "maze.layout.grid[1]", "second goal"),
            (serde_json::json!({"layout": {"grid": ["r 0 g", "0 0"]}}), "maze.layout.grid[1]", "row 0 has 3"),
            (serde_json::json!({"cell_size": 0}), "maze.cell_size", "outside"),
            (serde_json::json!({"wall_height": -1}), "maze.wall_height", "outside"),
            (serde_json::json!({"layout": "maze3"}), "maze.layout", "unknown variant"),
            (serde_json::json!({"cells": 3}), "maze.cells", "unknown field"),
            (
                serde_json::json!({"skill_stall": {"window": 0, "min_progress_m": 0.5}}),
                "maze.skill_stall.window",
                "outside",
            ),
            (
                serde_json::json!({"skill_stall": {"window": 3, "min_progress_m": -1}}),
                "maze.skill_stall.min_progress_m",
                "outside",
            ),
            (serde_json::json!({"skill_stall": {"window": 3}}), "maze.skill_stall", "missing field `min_progress_m`"),
            (
                serde_json::json!({"skill_stall": {"window": 6, "min_progress_m": 0.5}}),
                "maze.skill_stall.window",
                "h = 5",
            ),
        ];
        for (maze, field, reason) in cases {
            let mut file = serde_json::to_value(tiny()).unwrap();
            file["maze"] = maze.clone();
            let e = JobSpec::from_json(&file.to_string()).unwrap_err();
            assert_eq!(e.field, field, "job file {maze}: {e}");
            assert!(e.to_string().contains(reason), "job file {maze}: {e}");
            let mut wire = pb::JobSpec::from(&tiny());
            wire.maze = Some(crate::convert::json_to_value(&maze));
            let e = JobSpec::try_from(&wire).unwrap_err();
            assert_eq!(e.field, field, "wire {maze}: {e}");
        }
        let mut wire = pb::JobSpec::from(&tiny());
        wire.hyperparameters =
            Some(crate::convert::json_to_struct(&serde_json::json!({"skill_start": {"joint_spread": 2.0}})));
        assert_eq!(JobSpec::try_from(&wire).unwrap_err().field, "hyperparameters.skill_start.joint_spread");
    }

    #[test]
    fn pretrain_matches_the_maml_sample_budget() {
        let b = tiny().budget;
        // 2 iterations x 2 configs x (2 + 3) trajectories = 20 episodes, 2 per update.
        assert_eq!(b.effective_pretrain_iterations(0), 10);
        // In env steps: 20 episodes x 10 steps over batches of 30.
        assert_eq!(b.effective_pretrain_iterations(30), 7);
        let p = tiny().planned_env_steps();
        // Per skill: 2 variants x 2 x 100 steps of MAML + 10 x 2 x 10 of pre-training.
        assert_eq!(p.skills, 4 * (2 * 2 * 100 + 200));
        assert_eq!(p.total, p.skills + p.meta_test + p.master + p.evaluate);
        assert_eq!(p.evaluate, 3 * 3 * 6 * 50);
    }

    /// `tiny` with a user's configuration in each table, and per-axis and per-leg ranges.
    fn mixed() -> JobSpec {
        let mut spec = tiny();
        let robot = metahrl_core::EnvConfig {
            friction: [0.6, 0.2],
            torso_scale: 0.9,
            ankle_scale: [1.0, 1.0, 1.0, 0.5],
            ..Default::default()
        };
        spec.table1_presets.insert(1, TestConfig::custom("my_robot", robot).unwrap());
        spec.table2_presets
            .push(TestConfig::custom("my_floor", metahrl_core::EnvConfig { friction: [0.3, 0.05], ..robot }).unwrap());
        spec.training_distribution.friction = FrictionRange::PerAxis([[0.2, 0.8], [0.05, 0.3]]);
        spec.training_distribution.ankle_scale =
            AnkleRange::PerLeg([[0.5, 1.0], [0.75, 1.25], [0.75, 1.25], [1.0, 1.5]]);
        spec
    }

    #[test]
    fn inline_configurations_and_own_ranges_round_trip() {
        let spec = mixed();
        spec.validate().unwrap();
        let wire = pb::JobSpec::from(&spec);
        assert_eq!(wire.training_distribution.as_ref().unwrap().friction, vec![0.2, 0.8, 0.05, 0.3]);
        assert_eq!(wire.training_distribution.as_ref().unwrap().ankle_scale.len(), 8);
        assert_eq!(JobSpec::try_from(&wire).unwrap(), spec);
        let json = serde_json::to_string(&spec).unwrap();
        assert!(json.contains(r#""table1_presets":["low_friction_big_torso",{"name":"my_robot","#), "{json}");
        assert_eq!(JobSpec::from_json(&json).unwrap(), spec);
        // Presets alone serialise as names, as before there were inline configurations.
        let presets = serde_json::to_value(tiny()).unwrap();
        assert_eq!(presets["table2_presets"], serde_json::json!(["low_friction", "asymmetric_friction", "difficult"]));
        assert_eq!(presets["training_distribution"]["friction"], serde_json::json!([0.1, 0.8]));
    }

    #[test]
    fn bad_inline_values_are_named_in_job_files_and_on_the_wire() {
        let json = serde_json::to_value(mixed()).unwrap();
        let cases: Vec<(&str, serde_json::Value, &str)> = vec![
            ("/table1_presets/1/ankle_scale/3", serde_json::json!(0.0), "table1_presets[1].ankle_scale[3]"),
            ("/table1_presets/1/friction/0", serde_json::json!(-1.0), "table1_presets[1].friction[0]"),
            ("/table2_presets/3/torso_scale", serde_json::json!(100.0), "table2_presets[3].torso_scale"),
            ("/table2_presets/3/name", serde_json::json!("difficult"), "table2_presets[3].name"),
            ("/table2_presets/3/name", serde_json::json!("low_friction"), "table2_presets[3].name"),
            ("/table1_presets/1/name", serde_json::json!("a b"), "table1_presets[1].name"),
            ("/table1_presets/1/ankle_scale", serde_json::json!([1, 1, 1]), "table1_presets[1].ankle_scale"),
            ("/table1_presets/1/gravity", serde_json::json!(3), "table1_presets[1].gravity"),
            ("/table1_presets/2", serde_json::json!("moon"), "table1_presets[2]"),
            ("/training_distribution/friction/1/0", serde_json::json!(0.9), "training_distribution.friction[1][0]"),
        ];
        for (pointer, value, field) in cases {
            let mut bad = json.clone();
            match bad.pointer_mut(pointer) {
                Some(v) => *v = value.clone(),
                None => {
                    let (parent, key) = pointer.rsplit_once('/').unwrap();
                    bad.pointer_mut(parent).unwrap().as_object_mut().unwrap().insert(key.into(), value.clone());
                }
            }
            let e = JobSpec::from_json(&bad.to_string()).unwrap_err();
            assert_eq!(e.field, field, "job file, {pointer} = {value}: {e}");
            // The same body over the wire (what grpcurl sends): same field, same name.
            let mut wire = pb::JobSpec::from(&mixed());
            wire.table1_presets =
                bad["table1_presets"].as_array().unwrap().iter().map(crate::convert::json_to_value).collect();
            wire.table2_presets =
                bad["table2_presets"].as_array().unwrap().iter().map(crate::convert::json_to_value).collect();
            if pointer.starts_with("/training_distribution") {
                continue;
            }
            let e = JobSpec::try_from(&wire).unwrap_err();
            assert_eq!(e.field, field, "wire, {pointer} = {value}: {e}");
        }
        let mut dup = mixed();
        dup.table1_presets.push(dup.table1_presets[1].clone());
        assert_eq!(dup.validate().unwrap_err().field, "table1_presets[4]");
    }

    #[test]
    fn bad_fields_are_named() {
        type Edit = Box<dyn Fn(&mut pb::JobSpec)>;
        let cases: Vec<(Edit, &str)> = vec![
            (Box::new(|m| m.table1_presets[1] = crate::convert::json_to_value(&"moon".into())), "table1_presets[1]"),
            (Box::new(|m| m.stages.push("meta_test".into())), "stages"),
            (Box::new(|m| m.stages.retain(|s| s != "skills")), "stages"),
            (Box::new(|m| m.budget.as_mut().unwrap().k_prime = -3), "budget.k_prime"),
            (Box::new(|m| m.budget.as_mut().unwrap().meta_batch = 0), "budget.meta_batch"),
            (Box::new(|m| m.budget.as_mut().unwrap().eval_episodes = 1 << 40), "budget.eval_episodes"),
            (Box::new(|m| m.budget.as_mut().unwrap().skill_horizon = 51), "budget.skill_horizon"),
            (Box::new(|m| m.budget.as_mut().unwrap().inner_lr = f64::NAN), "budget.inner_lr"),
            (Box::new(|m| m.budget = None), "budget"),
            (
                Box::new(|m| {
                    m.skills.pop();
                }),
                "skills",
            ),
            (Box::new(|m| m.skills.push("+z".into())), "skills"),
            (Box::new(|m| m.variants = vec!["zeroth_order".into()]), "variants[0]"),
            (Box::new(|m| m.name = "n".repeat(MAX_NAME_LEN + 1)), "name"),
            (
                Box::new(|m| m.training_distribution.as_mut().unwrap().friction = vec![0.9, 0.1]),
                "training_distribution.friction[0]",
            ),
            (Box::new(|m| m.skill_reward.as_mut().unwrap().survive_bonus = -0.05), "skill_reward.survive_bonus"),
            (
                Box::new(|m| m.skill_reward.as_mut().unwrap().ctrl_cost_weight = f64::NAN),
                "skill_reward.ctrl_cost_weight",
            ),
            (Box::new(|m| m.skill_reward.as_mut().unwrap().drift_weight = Some(-1.0)), "skill_reward.drift_weight"),
            (
                Box::new(|m| m.skill_reward.as_mut().unwrap().drift_weight = Some(f64::INFINITY)),
                "skill_reward.drift_weight",
            ),
            (Box::new(|m| m.budget.as_mut().unwrap().meta_iterations = i64::from(u32::MAX)), "budget.meta_iterations"),
        ];
        for (edit, field) in cases {
            let mut m = pb::JobSpec::from(&tiny());
            edit(&mut m);
            let e = JobSpec::try_from(&m).unwrap_err();
            assert_eq!(e.field, field, "{e}");
        }
    }

    /// This body once wrapped in release builds (planned as 4,721,792 env steps, really
    /// about 1.2e21) and was accepted; it must be refused naming a budget field.
    #[test]
    fn overflowing_budgets_are_refused_naming_the_field() {
        let mut m = pb::JobSpec::from(&tiny());
        let b = m.budget.as_mut().unwrap();
        b.meta_batch = 524_288;
        b.k = 1;
        b.inner_steps = 4_294_967_295;
        b.k_prime = 1;
        b.episode_length = 65_536;
        b.pretrain_iterations = 1;
        let e = JobSpec::try_from(&m).unwrap_err();
        assert!(e.field.starts_with("budget."), "{e}");
        assert!(e.reason.contains("limit"), "{e}");
        // The domain type is refused the same way, and the infallible accessors saturate
        // rather than wrap.
        let mut spec = tiny();
        spec.budget = Budget::try_from(m.budget.as_ref().unwrap()).unwrap();
        assert!(spec.validate().unwrap_err().field.starts_with("budget."));
        assert_eq!(spec.budget.maml_iteration_env_steps(), u64::MAX);
        assert_eq!(spec.planned_env_steps().total, u64::MAX);
        assert!(spec.budget.checked_effective_pretrain_iterations(0).is_ok(), "pretrain_iterations is given");
        spec.budget.pretrain_iterations = 0;
        assert!(spec.budget.checked_effective_pretrain_iterations(0).is_err());
        assert_eq!(spec.budget.effective_pretrain_iterations(1), u64::MAX);

        // Every u32 field at its maximum: refused, never a panic (debug) or a wrap (release).
        let mut spec = tiny();
        let b = &mut spec.budget;
        for v in [
            &mut b.meta_iterations,
            &mut b.meta_batch,
            &mut b.k,
            &mut b.k_prime,
            &mut b.inner_steps,
            &mut b.pretrain_iterations,
            &mut b.pretrain_episodes_per_update,
            &mut b.meta_test_updates,
            &mut b.meta_test_episodes_per_update,
            &mut b.meta_test_eval_episodes,
            &mut b.master_iterations,
            &mut b.master_episodes_per_update,
            &mut b.eval_episodes,
        ] {
            *v = u32::MAX;
        }
        b.episode_length = MAX_EPISODE_LENGTH;
        b.maze_episode_length = MAX_MAZE_EPISODE_LENGTH;
        assert!(spec.checked_planned_env_steps().unwrap_err().field.starts_with("budget."));
        // One stage at a time, each field alone: a large value in any factor is refused, by
        // name, in checked arithmetic.
        for (field, edit) in [
            ("budget.pretrain_iterations", (|b: &mut Budget| b.pretrain_iterations = u32::MAX) as fn(&mut Budget)),
            ("budget.meta_test_episodes_per_update", |b| {
                b.meta_test_updates = u32::MAX;
                b.meta_test_episodes_per_update = u32::MAX
            }),
            ("budget.master_episodes_per_update", |b| {
                b.master_iterations = u32::MAX;
                b.master_episodes_per_update = u32::MAX
            }),
        ] {
            let mut spec = tiny();
            edit(&mut spec.budget);
            spec.budget.episode_length = MAX_EPISODE_LENGTH;
            spec.budget.maze_episode_length = MAX_MAZE_EPISODE_LENGTH;
            assert_eq!(spec.checked_planned_env_steps().unwrap_err().field, field);
        }
        // A job just under the cap is still accepted, and planned exactly.
        let mut spec = tiny();
        spec.budget.meta_iterations = 1000;
        spec.validate().unwrap();
        assert_eq!(spec.checked_planned_env_steps().unwrap(), spec.planned_env_steps());
    }

    #[test]
    fn the_digest_changes_with_the_spec() {
        let a = tiny();
        assert_eq!(a.digest(), tiny().digest());
        assert_eq!(a.digest().len(), 64);
        let mut b = tiny();
        b.seed += 1;
        assert_ne!(a.digest(), b.digest());
    }

    #[test]
    fn json_files_are_strict() {
        let mut v = serde_json::to_value(tiny()).unwrap();
        v["budget"]["gamma"] = 0.99.into();
        let e = JobSpec::from_json(&v.to_string()).unwrap_err();
        assert!(e.reason.contains("gamma"), "{e}");
        let mut v = serde_json::to_value(tiny()).unwrap();
        v["budget"]["k"] = 0.into();
        assert_eq!(JobSpec::from_json(&v.to_string()).unwrap_err().field, "budget.k");
    }

    /// A training distribution given in part over the wire (what grpcurl sends for
    /// `{"training_distribution": {"friction": [...]}}`) was refused naming `torso_scale`,
    /// which the user never set. The fields not given are the defaults, as in a job file, and
    /// a bad value given is refused naming its own field, as given.
    #[test]
    fn a_partial_training_distribution_is_completed_and_refusals_name_the_field_given() {
        let default = TrainingDistribution::default();
        let only = |d: pb::TrainingDistribution| {
            let mut wire = pb::JobSpec::from(&tiny());
            wire.training_distribution = Some(d);
            JobSpec::try_from(&wire).and_then(|s| s.validate().map(|()| s))
        };
        let friction = pb::TrainingDistribution { friction: vec![0.2, 0.6], ..Default::default() };
        let got = only(friction).unwrap().training_distribution;
        assert_eq!(got, TrainingDistribution { friction: FrictionRange::Shared([0.2, 0.6]), ..default });
        let torso = pb::TrainingDistribution { torso_scale: vec![0.9, 1.1], ..Default::default() };
        assert_eq!(only(torso).unwrap().training_distribution.torso_scale, [0.9, 1.1]);
        // A bad value given is named as given, not a field left out.
        let bad = pb::TrainingDistribution { friction: vec![0.9, 0.1], ..Default::default() };
        let e = only(bad).unwrap_err();
        assert!(e.field.starts_with("training_distribution.friction"), "{e}");
        assert!(e.to_string().contains("0.9"), "{e}");
        let bad = pb::TrainingDistribution { ankle_scale: vec![1.0, 1.0, 1.0], ..Default::default() };
        let e = only(bad).unwrap_err();
        assert_eq!(e.field, "training_distribution.ankle_scale", "{e}");
        // An empty message is the whole default.
        assert_eq!(only(pb::TrainingDistribution::default()).unwrap().training_distribution, default);
    }

    /// 10,000 nested objects in a free-form field of a job file were refused with serde_json's
    /// "recursion limit exceeded" under a field path 127 levels long.
    #[test]
    fn a_deeply_nested_field_of_a_job_file_is_named_with_the_limit() {
        let nested = format!("{}1{}", "{\"a\":".repeat(10_000), "}".repeat(10_000));
        let mut v = serde_json::to_value(tiny()).unwrap();
        v["hyperparameters"] = "NESTED HERE".into();
        let bad = v.to_string().replace("\"NESTED HERE\"", &nested);
        let e = JobSpec::from_json(&bad).unwrap_err();
        assert_eq!(e.field, "hyperparameters", "{e}");
        assert!(e.reason.starts_with("nested more than 128 levels deep"), "{e}");
        assert!(e.to_string().len() < 200, "{e}");
    }
}
