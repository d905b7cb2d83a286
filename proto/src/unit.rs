//! The learner service's messages (`learner.proto`) to and from the units of `metahrl-job`:
//! what a unit is ([`UnitRequest`] as `metahrl.v1.UnitRequest`), what it reports while it runs
//! ([`Progress`]) and what it returns ([`UnitOutcome`]).
//!
//! Conversions from the wire validate, as the job API's do: names are parsed (skills, presets,
//! initialisations, methods), sizes checked, required messages required, and each nested value
//! goes through its own checks ([`Budget`], [`EnvConfig`], the training distribution, the reward
//! terms, [`Hyperparameters`]). The error names the field relative to the converted message
//! (`meta_test.env.ankle_scale` in a `UnitRequest`); the service adds the outer field
//! (`unit_request.meta_test.env.ankle_scale`).

use std::path::PathBuf;

use metahrl_core::config::{Preset, TestConfig};
use metahrl_core::task::{PAPER_DRIFT_WEIGHT, SkillRewardOptions};
use metahrl_core::{EnvConfig, SkillDirection};
use metahrl_job::{
    Budget, EvaluateMaster, EvaluationOutcome, FieldError, Hyperparameters, Init, MAX_REWARD_WEIGHT, MasterTraining,
    MetaTest, MetaTestOutcome, PoolStats, Progress, SkillMethod, SkillTraining, UnitOutcome, UnitRequest, Variant,
};

use crate::convert::{json_to_struct, struct_to_json};
use crate::pb;
use crate::pb::unit_outcome::Outcome;
use crate::pb::unit_request::Unit;

/// Policies are ~100 KB and checkpoints ~1 MB; this leaves room for much larger networks.
pub const MAX_MESSAGE_BYTES: usize = 256 << 20;

impl From<&Progress> for pb::UnitProgress {
    fn from(p: &Progress) -> Self {
        pb::UnitProgress {
            iteration: p.iteration,
            env_steps: p.env_steps,
            metrics: p.metrics.iter().map(|(name, value)| pb::Metric { name: name.clone(), value: *value }).collect(),
            pool: p.pool.map(|s| pb::PoolStats {
                queue_depth: s.queue_depth,
                actors_alive: s.actors_alive,
                tasks_reissued: s.tasks_reissued,
                policy_version_lag: s.policy_version_lag,
            }),
        }
    }
}

impl From<pb::UnitProgress> for Progress {
    fn from(p: pb::UnitProgress) -> Self {
        Progress {
            iteration: p.iteration,
            env_steps: p.env_steps,
            metrics: p.metrics.into_iter().map(|m| (m.name, m.value)).collect(),
            pool: p.pool.map(|s| PoolStats {
                queue_depth: s.queue_depth,
                actors_alive: s.actors_alive,
                tasks_reissued: s.tasks_reissued,
                policy_version_lag: s.policy_version_lag,
            }),
        }
    }
}

/// The wire name of a skill's training method: `maml_second_order`, `maml_first_order`
/// (the initialisations' names, [`Init::name`]) or `pretrain`.
pub fn method_name(m: SkillMethod) -> &'static str {
    match m {
        SkillMethod::Maml(v) => Init::Maml(v).name(),
        SkillMethod::Pretrain => "pretrain",
    }
}

/// The method named by [`method_name`].
pub fn method_from_name(name: &str) -> Option<SkillMethod> {
    [SkillMethod::Maml(Variant::SecondOrder), SkillMethod::Maml(Variant::FirstOrder), SkillMethod::Pretrain]
        .into_iter()
        .find(|m| method_name(*m) == name)
}

fn err(field: impl Into<String>, reason: impl Into<String>) -> FieldError {
    FieldError::new(field, reason)
}

fn required<'a, T>(field: &str, m: &'a Option<T>) -> Result<&'a T, FieldError> {
    m.as_ref().ok_or_else(|| err(field, "is required"))
}

/// A name parsed by `parse`; the error lists the known names.
fn named<T>(field: &str, s: &str, parse: impl Fn(&str) -> Option<T>, known: &[&str]) -> Result<T, FieldError> {
    if s.is_empty() {
        return Err(err(field, format!("is required (one of {})", known.join(", "))));
    }
    parse(s).ok_or_else(|| err(field, format!("unknown value `{s}` (known: {})", known.join(", "))))
}

fn skill(field: &str, s: &str) -> Result<SkillDirection, FieldError> {
    named(field, s, SkillDirection::from_name, &SkillDirection::ALL.map(SkillDirection::name))
}

/// A configuration named `name` with values `env`: the preset of that name (whose values
/// `env` must be), or a user's configuration, validated.
fn test_config(field: &str, name: &str, m: &Option<pb::EnvConfig>) -> Result<TestConfig, FieldError> {
    let config = env(m)?;
    match Preset::from_name(name) {
        Some(p) if p.config() == config => Ok(TestConfig::from(p)),
        Some(p) => Err(err("env", format!("is not preset {}'s (a user's configuration needs its own name)", p.name()))),
        None => TestConfig::custom(name, config).map_err(|e| {
            let at = if e.field == "name" { field.to_owned() } else { format!("env.{}", e.field) };
            err(at, e.to_string())
        }),
    }
}

fn init(field: &str, s: &str) -> Result<Init, FieldError> {
    let all = [Init::Maml(Variant::SecondOrder), Init::Maml(Variant::FirstOrder), Init::Pretrained];
    named(field, s, Init::from_name, &all.map(Init::name))
}

fn method(field: &str, s: &str) -> Result<SkillMethod, FieldError> {
    let all = [SkillMethod::Maml(Variant::SecondOrder), SkillMethod::Maml(Variant::FirstOrder), SkillMethod::Pretrain];
    named(field, s, method_from_name, &all.map(method_name))
}

fn path_str(p: &std::path::Path) -> String {
    p.to_string_lossy().into_owned()
}

fn path(field: &str, s: &str) -> Result<PathBuf, FieldError> {
    if s.is_empty() { Err(err(field, "is required (a path)")) } else { Ok(PathBuf::from(s)) }
}

/// The four skills' files, in [`SkillDirection::ALL`] order.
fn four_paths(field: &str, v: &[String]) -> Result<[PathBuf; 4], FieldError> {
    let v: &[String; 4] = v.try_into().map_err(|_| err(field, format!("expected 4 paths, got {}", v.len())))?;
    let mut out: [PathBuf; 4] = Default::default();
    for (i, s) in v.iter().enumerate() {
        out[i] = path(&format!("{field}[{i}]"), s)?;
    }
    Ok(out)
}

fn env(m: &Option<pb::EnvConfig>) -> Result<EnvConfig, FieldError> {
    EnvConfig::try_from(required("env", m)?).map_err(|e| e.within("env"))
}

/// [`Budget::try_from`] names its fields `budget.<field>` already.
fn budget(m: &Option<pb::Budget>) -> Result<Budget, FieldError> {
    Budget::try_from(required("budget", m)?)
}

/// The reward terms, checked as [`metahrl_job::JobSpec::validate`] checks the job's.
fn reward(m: &Option<pb::SkillReward>) -> Result<SkillRewardOptions, FieldError> {
    let r = required("reward", m)?;
    for (field, v) in [
        ("ctrl_cost_weight", r.ctrl_cost_weight),
        ("contact_cost_weight", r.contact_cost_weight),
        ("survive_bonus", r.survive_bonus),
        ("drift_weight", r.drift_weight.unwrap_or(PAPER_DRIFT_WEIGHT)),
    ] {
        if !(v.is_finite() && (0.0..=MAX_REWARD_WEIGHT).contains(&v)) {
            return Err(err(format!("reward.{field}"), format!("{v} is outside 0..={MAX_REWARD_WEIGHT}")));
        }
    }
    Ok(SkillRewardOptions {
        ctrl_cost_weight: r.ctrl_cost_weight,
        contact_cost_weight: r.contact_cost_weight,
        survive_bonus: r.survive_bonus,
        drift_weight: r.drift_weight.unwrap_or(PAPER_DRIFT_WEIGHT),
    })
}

fn reward_pb(r: &SkillRewardOptions) -> Option<pb::SkillReward> {
    Some(crate::job::skill_reward_pb(r))
}

/// The resolved hyperparameters, whole, as `JobSpec.hyperparameters` carries them.
fn hyper_pb(h: &Hyperparameters) -> Option<prost_types::Struct> {
    Some(json_to_struct(&serde_json::to_value(h).expect("plain data serialises")))
}

/// Merged over the defaults (as the job API does) and checked by [`Hyperparameters::validate`].
fn hyper(m: &Option<prost_types::Struct>) -> Result<Hyperparameters, FieldError> {
    let h = Hyperparameters::from_patch(&struct_to_json(required("hyper", m)?))
        .map_err(|e| err(format!("hyper.{}", e.path).trim_end_matches('.'), e.reason))?;
    h.validate().map_err(|e| err(format!("hyper.{}", e.path).trim_end_matches('.'), e.reason))?;
    Ok(h)
}

impl From<&SkillTraining> for pb::SkillTraining {
    fn from(j: &SkillTraining) -> Self {
        let d = &j.distribution;
        pb::SkillTraining {
            skill: j.skill.name().to_owned(),
            method: method_name(j.method).to_owned(),
            seed: j.seed,
            distribution: Some(pb::TrainingDistribution::from(d)),
            reward: reward_pb(&j.reward),
            budget: Some(pb::Budget::from(&j.budget)),
            hyper: hyper_pb(&j.hyper),
            iterations: j.iterations,
            output: path_str(&j.output),
        }
    }
}

impl TryFrom<&pb::SkillTraining> for SkillTraining {
    type Error = FieldError;

    fn try_from(m: &pb::SkillTraining) -> Result<Self, FieldError> {
        let d = required("distribution", &m.distribution)?;
        let distribution = crate::job::training_distribution(d).map_err(|e| e.within("distribution"))?;
        distribution.validate().map_err(|e| err(format!("distribution.{}", e.field), e.to_string()))?;
        Ok(SkillTraining {
            skill: skill("skill", &m.skill)?,
            method: method("method", &m.method)?,
            seed: m.seed,
            distribution,
            reward: reward(&m.reward)?,
            budget: budget(&m.budget)?,
            hyper: hyper(&m.hyper)?,
            iterations: m.iterations,
            output: path("output", &m.output)?,
        })
    }
}

impl From<&MetaTest> for pb::MetaTest {
    fn from(j: &MetaTest) -> Self {
        pb::MetaTest {
            skill: j.skill.name().to_owned(),
            init: j.init.name().to_owned(),
            preset: j.preset.name().to_owned(),
            env: Some(pb::EnvConfig::from(&j.preset.config())),
            seed: j.seed,
            reward: reward_pb(&j.reward),
            budget: Some(pb::Budget::from(&j.budget)),
            hyper: hyper_pb(&j.hyper),
            initial: path_str(&j.initial),
        }
    }
}

impl TryFrom<&pb::MetaTest> for MetaTest {
    type Error = FieldError;

    fn try_from(m: &pb::MetaTest) -> Result<Self, FieldError> {
        Ok(MetaTest {
            skill: skill("skill", &m.skill)?,
            init: init("init", &m.init)?,
            preset: test_config("preset", &m.preset, &m.env)?,
            seed: m.seed,
            reward: reward(&m.reward)?,
            budget: budget(&m.budget)?,
            hyper: hyper(&m.hyper)?,
            initial: path("initial", &m.initial)?,
        })
    }
}

impl From<&MasterTraining> for pb::MasterTraining {
    fn from(j: &MasterTraining) -> Self {
        pb::MasterTraining {
            setting: j.setting.name().to_owned(),
            env: Some(pb::EnvConfig::from(&j.setting.config())),
            init: j.init.name().to_owned(),
            seed: j.seed,
            reward: reward_pb(&j.reward),
            budget: Some(pb::Budget::from(&j.budget)),
            hyper: hyper_pb(&j.hyper),
            skills: j.skills.iter().map(|p| path_str(p)).collect(),
            fine_tuned: j.fine_tuned.iter().map(|p| path_str(p)).collect(),
            master: path_str(&j.master),
            maze: Some(crate::convert::maze_value(&j.maze)),
        }
    }
}

impl TryFrom<&pb::MasterTraining> for MasterTraining {
    type Error = FieldError;

    fn try_from(m: &pb::MasterTraining) -> Result<Self, FieldError> {
        Ok(MasterTraining {
            setting: test_config("setting", &m.setting, &m.env)?,
            init: init("init", &m.init)?,
            seed: m.seed,
            reward: reward(&m.reward)?,
            budget: budget(&m.budget)?,
            hyper: hyper(&m.hyper)?,
            maze: crate::convert::maze_from_value("maze", Some(required("maze", &m.maze)?))?,
            skills: four_paths("skills", &m.skills)?,
            fine_tuned: four_paths("fine_tuned", &m.fine_tuned)?,
            master: path("master", &m.master)?,
        })
    }
}

impl From<&EvaluateMaster> for pb::EvaluateMaster {
    fn from(j: &EvaluateMaster) -> Self {
        pb::EvaluateMaster {
            setting: j.setting.name().to_owned(),
            env: Some(pb::EnvConfig::from(&j.setting.config())),
            init: j.init.name().to_owned(),
            seed: j.seed,
            budget: Some(pb::Budget::from(&j.budget)),
            skills: j.skills.iter().map(|p| path_str(p)).collect(),
            master: path_str(&j.master),
            maze: Some(crate::convert::maze_value(&j.maze)),
        }
    }
}

impl TryFrom<&pb::EvaluateMaster> for EvaluateMaster {
    type Error = FieldError;

    fn try_from(m: &pb::EvaluateMaster) -> Result<Self, FieldError> {
        Ok(EvaluateMaster {
            setting: test_config("setting", &m.setting, &m.env)?,
            init: init("init", &m.init)?,
            seed: m.seed,
            budget: budget(&m.budget)?,
            maze: crate::convert::maze_from_value("maze", Some(required("maze", &m.maze)?))?,
            skills: four_paths("skills", &m.skills)?,
            master: path("master", &m.master)?,
        })
    }
}

impl From<&UnitRequest> for pb::UnitRequest {
    fn from(u: &UnitRequest) -> Self {
        let unit = match u {
            UnitRequest::TrainSkill(j) => Unit::TrainSkill(j.into()),
            UnitRequest::MetaTest(j) => Unit::MetaTest(j.into()),
            UnitRequest::Master(j) => Unit::Master(j.into()),
            UnitRequest::Evaluate(j) => Unit::Evaluate(j.into()),
        };
        pb::UnitRequest { unit: Some(unit) }
    }
}

impl TryFrom<&pb::UnitRequest> for UnitRequest {
    type Error = FieldError;

    /// The error names the field within the message: `meta_test.env.ankle_scale`, or `unit`
    /// when no kind is set.
    fn try_from(m: &pb::UnitRequest) -> Result<Self, FieldError> {
        Ok(match &m.unit {
            Some(Unit::TrainSkill(j)) => {
                UnitRequest::TrainSkill(j.try_into().map_err(|e: FieldError| e.within("train_skill"))?)
            }
            Some(Unit::MetaTest(j)) => {
                UnitRequest::MetaTest(j.try_into().map_err(|e: FieldError| e.within("meta_test"))?)
            }
            Some(Unit::Master(j)) => UnitRequest::Master(j.try_into().map_err(|e: FieldError| e.within("master"))?),
            Some(Unit::Evaluate(j)) => {
                UnitRequest::Evaluate(j.try_into().map_err(|e: FieldError| e.within("evaluate"))?)
            }
            None => return Err(err("unit", "is required (one of train_skill, meta_test, master, evaluate)")),
        })
    }
}

impl From<&UnitOutcome> for pb::UnitOutcome {
    fn from(o: &UnitOutcome) -> Self {
        let outcome = match o {
            UnitOutcome::Done => Outcome::Done(pb::Done {}),
            UnitOutcome::MetaTest(o) => Outcome::MetaTest(pb::MetaTestOutcome {
                reward_after_update: o.reward_after_update.clone(),
                eval_mean: o.eval_mean,
                eval_std: o.eval_std,
                eval_episodes: o.eval_episodes,
            }),
            UnitOutcome::Evaluate(o) => Outcome::Evaluate(pb::EvaluationOutcome {
                episodes: o.episodes,
                success_steps: o.success_steps.clone(),
            }),
        };
        pb::UnitOutcome { outcome: Some(outcome) }
    }
}

impl TryFrom<&pb::UnitOutcome> for UnitOutcome {
    type Error = FieldError;

    /// Measurements are taken as they are (a NaN reward is a result, as it is in one process);
    /// what cannot be a result is refused: no kind set, or more successes than episodes.
    fn try_from(m: &pb::UnitOutcome) -> Result<Self, FieldError> {
        Ok(match &m.outcome {
            Some(Outcome::Done(pb::Done {})) => UnitOutcome::Done,
            Some(Outcome::MetaTest(o)) => UnitOutcome::MetaTest(MetaTestOutcome {
                reward_after_update: o.reward_after_update.clone(),
                eval_mean: o.eval_mean,
                eval_std: o.eval_std,
                eval_episodes: o.eval_episodes,
            }),
            Some(Outcome::Evaluate(o)) => {
                if o.success_steps.len() > o.episodes as usize {
                    return Err(err(
                        "evaluate.success_steps",
                        format!("{} successes in {} episodes", o.success_steps.len(), o.episodes),
                    ));
                }
                UnitOutcome::Evaluate(EvaluationOutcome {
                    episodes: o.episodes,
                    success_steps: o.success_steps.clone(),
                })
            }
            None => return Err(err("outcome", "is required (one of done, meta_test, evaluate)")),
        })
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use metahrl_core::config::TrainingDistribution;
    use metahrl_job::MasterFiles;

    use super::*;
    use metahrl_core::maze::{MazeLayout, MazeSpec};

    /// The job tests' tiny budget.
    fn budget() -> Budget {
        crate::job::tests::tiny().budget
    }

    const JOB: &str = "/data/jobs/job-000001";

    /// One unit of each kind, as the pipeline plans them.
    fn units() -> Vec<UnitRequest> {
        let hyper =
            Hyperparameters::from_patch(&serde_json::json!({"skill_ppo": {"adam": {"lr": 1e-3}, "update_epochs": 7}}))
                .unwrap();
        let master = MasterFiles::of(&Path::new(JOB).join("policies/master/difficult__maml_second_order"));
        let skills = SkillDirection::ALL.map(|s| {
            Path::new(JOB)
                .join(format!("policies/skills/{}__maml_second_order.safetensors", metahrl_job::skill_file(s)))
        });
        let mut v = Vec::new();
        for method in
            [SkillMethod::Maml(Variant::SecondOrder), SkillMethod::Maml(Variant::FirstOrder), SkillMethod::Pretrain]
        {
            v.push(UnitRequest::TrainSkill(SkillTraining {
                skill: SkillDirection::PlusY,
                method,
                // Beyond 2^53: seeds must not pass through a double.
                seed: u64::MAX - 12_345,
                distribution: TrainingDistribution {
                    friction: metahrl_core::config::FrictionRange::Shared([0.2, 0.6]),
                    ..TrainingDistribution::default()
                },
                reward: SkillRewardOptions::RLLAB,
                budget: budget(),
                hyper: hyper.clone(),
                iterations: 20,
                output: Path::new(JOB).join(format!("policies/skills/py__{}.safetensors", method_name(method))),
            }));
        }
        v.push(UnitRequest::MetaTest(MetaTest {
            skill: SkillDirection::MinusX,
            init: Init::Pretrained,
            preset: Preset::AsymmetricAnkles.into(),
            seed: 42,
            reward: SkillRewardOptions::VELOCITY_ONLY,
            budget: budget(),
            hyper: Hyperparameters::default(),
            initial: Path::new(JOB).join("policies/skills/mx__pretrained.safetensors"),
        }));
        v.push(UnitRequest::Master(MasterTraining {
            setting: Preset::Difficult.into(),
            init: Init::Maml(Variant::SecondOrder),
            seed: 9,
            reward: SkillRewardOptions { survive_bonus: 1.0, ..SkillRewardOptions::RLLAB },
            budget: budget(),
            hyper: Hyperparameters::default(),
            maze: MazeSpec {
                layout: MazeLayout::Grid(vec!["1 1 1 1".into(), "1 r g 1".into(), "1 1 1 1".into()]),
                cell_size: 3.5,
                wall_height: 0.5,
                skill_stall: None,
            },
            skills: skills.clone(),
            fine_tuned: master.skills(),
            master: master.master.clone(),
        }));
        v.push(UnitRequest::Evaluate(EvaluateMaster {
            setting: Preset::Difficult.into(),
            init: Init::Maml(Variant::FirstOrder),
            seed: 10,
            budget: budget(),
            maze: MazeSpec { layout: MazeLayout::Maze2, ..MazeSpec::default() },
            skills: master.skills(),
            master: master.master,
        }));
        v
    }

    #[test]
    fn unit_requests_round_trip() {
        let mut units = units();
        assert_eq!(units.len(), 6);
        // A user's configuration travels as its name and values, and comes back as itself.
        let robot = metahrl_core::EnvConfig { friction: [0.6, 0.2], torso_scale: 0.9, ..Default::default() };
        let mine = TestConfig::custom("my_robot", robot).unwrap();
        for u in units.clone() {
            match u {
                UnitRequest::MetaTest(j) => units.push(UnitRequest::MetaTest(MetaTest { preset: mine.clone(), ..j })),
                UnitRequest::Evaluate(j) => {
                    units.push(UnitRequest::Evaluate(EvaluateMaster { setting: mine.clone(), ..j }))
                }
                _ => {}
            }
        }
        assert_eq!(units.len(), 8);
        for u in &units {
            let wire = pb::UnitRequest::from(u);
            assert_eq!(&UnitRequest::try_from(&wire).unwrap(), u);
            // And through the bytes.
            use prost::Message as _;
            let decoded = pb::UnitRequest::decode(wire.encode_to_vec().as_slice()).unwrap();
            assert_eq!(&UnitRequest::try_from(&decoded).unwrap(), u);
        }
        let UnitRequest::TrainSkill(j) = UnitRequest::try_from(&pb::UnitRequest::from(&units[0])).unwrap() else {
            panic!("a skill training");
        };
        assert_eq!(j.hyper.skill_ppo.update_epochs, 7);
        assert_eq!(j.seed, u64::MAX - 12_345);
    }

    #[test]
    fn method_names() {
        for (m, name) in [
            (SkillMethod::Maml(Variant::SecondOrder), "maml_second_order"),
            (SkillMethod::Maml(Variant::FirstOrder), "maml_first_order"),
            (SkillMethod::Pretrain, "pretrain"),
        ] {
            assert_eq!(method_name(m), name);
            assert_eq!(method_from_name(name), Some(m));
        }
        assert_eq!(method_from_name("pretrained"), None);
    }

    #[test]
    fn unit_outcomes_round_trip() {
        for o in [
            UnitOutcome::Done,
            UnitOutcome::MetaTest(MetaTestOutcome {
                reward_after_update: vec![-12.5, 3.25, 40.0, 81.125, 97.0],
                eval_mean: 95.5,
                eval_std: 4.75,
                eval_episodes: 50,
            }),
            UnitOutcome::Evaluate(EvaluationOutcome { episodes: 6, success_steps: vec![1200, 9800, 4321] }),
            UnitOutcome::Evaluate(EvaluationOutcome { episodes: 6, success_steps: Vec::new() }),
        ] {
            assert_eq!(UnitOutcome::try_from(&pb::UnitOutcome::from(&o)).unwrap(), o);
        }
    }

    fn refused(u: &UnitRequest, edit: impl Fn(&mut Unit)) -> FieldError {
        let mut m = pb::UnitRequest::from(u);
        edit(m.unit.as_mut().unwrap());
        UnitRequest::try_from(&m).unwrap_err()
    }

    #[test]
    fn bad_unit_requests_are_refused_naming_the_field() {
        let units = units();
        let (skill, meta_test, master, evaluate) = (&units[0], &units[3], &units[4], &units[5]);
        type Edit = Box<dyn Fn(&mut Unit)>;
        let cases: Vec<(&UnitRequest, Edit, &str)> = vec![
            (
                skill,
                Box::new(|u| {
                    if let Unit::TrainSkill(j) = u {
                        j.skill = "+z".into()
                    }
                }),
                "train_skill.skill",
            ),
            (
                skill,
                Box::new(|u| {
                    if let Unit::TrainSkill(j) = u {
                        j.skill.clear()
                    }
                }),
                "train_skill.skill",
            ),
            (
                skill,
                Box::new(|u| {
                    if let Unit::TrainSkill(j) = u {
                        j.method = "maml".into()
                    }
                }),
                "train_skill.method",
            ),
            (
                skill,
                Box::new(|u| {
                    if let Unit::TrainSkill(j) = u {
                        j.output.clear()
                    }
                }),
                "train_skill.output",
            ),
            (
                skill,
                Box::new(|u| {
                    if let Unit::TrainSkill(j) = u {
                        j.distribution = None
                    }
                }),
                "train_skill.distribution",
            ),
            (
                skill,
                Box::new(|u| {
                    if let Unit::TrainSkill(j) = u {
                        j.distribution.as_mut().unwrap().torso_scale.push(1.5)
                    }
                }),
                "train_skill.distribution.torso_scale",
            ),
            (
                skill,
                Box::new(|u| {
                    if let Unit::TrainSkill(j) = u {
                        j.distribution.as_mut().unwrap().friction = vec![0.9, 0.1]
                    }
                }),
                "train_skill.distribution.friction[0]",
            ),
            (
                skill,
                Box::new(|u| {
                    if let Unit::TrainSkill(j) = u {
                        j.hyper = None
                    }
                }),
                "train_skill.hyper",
            ),
            (
                skill,
                Box::new(|u| {
                    if let Unit::TrainSkill(j) = u {
                        j.hyper = Some(json_to_struct(&serde_json::json!({"maml": {"outer_steps": "many"}})))
                    }
                }),
                "train_skill.hyper.maml.outer_steps",
            ),
            (
                skill,
                Box::new(|u| {
                    if let Unit::TrainSkill(j) = u {
                        j.hyper = Some(json_to_struct(&serde_json::json!({"maml": {"seed": 3}})))
                    }
                }),
                "train_skill.hyper.maml.seed",
            ),
            (
                meta_test,
                Box::new(|u| {
                    if let Unit::MetaTest(j) = u {
                        j.env.as_mut().unwrap().ankle_scale.pop();
                    }
                }),
                "meta_test.env.ankle_scale",
            ),
            (
                meta_test,
                Box::new(|u| {
                    if let Unit::MetaTest(j) = u {
                        j.env = None
                    }
                }),
                "meta_test.env",
            ),
            (
                meta_test,
                Box::new(|u| {
                    if let Unit::MetaTest(j) = u {
                        // Not a preset, so a user's configuration: whose name must be usable.
                        j.preset = "the moon".into()
                    }
                }),
                "meta_test.preset",
            ),
            (
                meta_test,
                Box::new(|u| {
                    if let Unit::MetaTest(j) = u {
                        // A preset's name with other values is neither.
                        j.preset = "low_friction".into()
                    }
                }),
                "meta_test.env",
            ),
            (
                meta_test,
                Box::new(|u| {
                    if let Unit::MetaTest(j) = u {
                        j.init = "random".into()
                    }
                }),
                "meta_test.init",
            ),
            (
                meta_test,
                Box::new(|u| {
                    if let Unit::MetaTest(j) = u {
                        j.initial.clear()
                    }
                }),
                "meta_test.initial",
            ),
            (
                meta_test,
                Box::new(|u| {
                    if let Unit::MetaTest(j) = u {
                        j.reward.as_mut().unwrap().survive_bonus = -0.05
                    }
                }),
                "meta_test.reward.survive_bonus",
            ),
            (
                meta_test,
                Box::new(|u| {
                    if let Unit::MetaTest(j) = u {
                        j.reward = None
                    }
                }),
                "meta_test.reward",
            ),
            (
                master,
                Box::new(|u| {
                    if let Unit::Master(j) = u {
                        j.budget = None
                    }
                }),
                "master.budget",
            ),
            (
                master,
                Box::new(|u| {
                    if let Unit::Master(j) = u {
                        j.budget.as_mut().unwrap().k = 0
                    }
                }),
                "master.budget.k",
            ),
            (
                master,
                Box::new(|u| {
                    if let Unit::Master(j) = u {
                        j.setting = "no/slash".into()
                    }
                }),
                "master.setting",
            ),
            (
                master,
                Box::new(|u| {
                    if let Unit::Master(j) = u {
                        j.skills.truncate(3)
                    }
                }),
                "master.skills",
            ),
            (
                master,
                Box::new(|u| {
                    if let Unit::Master(j) = u {
                        j.fine_tuned[2].clear()
                    }
                }),
                "master.fine_tuned[2]",
            ),
            (
                master,
                Box::new(|u| {
                    if let Unit::Master(j) = u {
                        j.master.clear()
                    }
                }),
                "master.master",
            ),
            (
                evaluate,
                Box::new(|u| {
                    if let Unit::Evaluate(j) = u {
                        j.skills.push("x".into())
                    }
                }),
                "evaluate.skills",
            ),
            (
                evaluate,
                Box::new(|u| {
                    if let Unit::Evaluate(j) = u {
                        j.env.as_mut().unwrap().friction[1] = -1.0
                    }
                }),
                "evaluate.env.friction[1]",
            ),
            (
                evaluate,
                Box::new(|u| {
                    if let Unit::Evaluate(j) = u {
                        j.budget.as_mut().unwrap().eval_episodes = -6
                    }
                }),
                "evaluate.budget.eval_episodes",
            ),
        ];
        for (u, edit, field) in cases {
            let e = refused(u, edit);
            assert_eq!(e.field, field, "{e}");
        }
        // No kind at all.
        let e = UnitRequest::try_from(&pb::UnitRequest { unit: None }).unwrap_err();
        assert_eq!(e.field, "unit");
        // As the learner service names it to the coordinator.
        let e = refused(meta_test, |u| {
            if let Unit::MetaTest(j) = u {
                j.env.as_mut().unwrap().ankle_scale = vec![1.0, 1.0, 1.0];
            }
        });
        assert_eq!(
            e.within("unit_request").to_string(),
            "unit_request.meta_test.env.ankle_scale: expected 4 values, got 3"
        );
    }

    #[test]
    fn bad_unit_outcomes_are_refused_naming_the_field() {
        let e = UnitOutcome::try_from(&pb::UnitOutcome { outcome: None }).unwrap_err();
        assert_eq!(e.field, "outcome");
        let mut m =
            pb::UnitOutcome::from(&UnitOutcome::Evaluate(EvaluationOutcome { episodes: 6, success_steps: vec![] }));
        if let Some(Outcome::Evaluate(o)) = &mut m.outcome {
            o.success_steps = vec![10; 7];
        }
        assert_eq!(UnitOutcome::try_from(&m).unwrap_err().field, "evaluate.success_steps");
    }
}
