//! Every learning hyperparameter of a job, in one place: the learners' own configurations
//! ([`PpoConfig`], [`MamlConfig`], [`MetaTestConfig`]) and the check a trained skill must
//! pass ([`SkillGate`]), each field documented where it is
//! defined, with the defaults of this project (see each section's `default_*` function for
//! where the values come from).
//!
//! A job names only what it changes: `{"skill_ppo": {"adam": {"lr": 1e-3}}}` is merged over
//! [`Hyperparameters::default`] before it is parsed, so an omitted field keeps this project's
//! default (not the bare struct's), and an unknown field is an error naming its path
//! (`skill_ppo.adam.lrr`). Serialised, the struct is the whole resolved configuration, which
//! is what results.json records.
//!
//! Fields that the job's seed and budget decide (seeds, sample counts, schedule lengths, the
//! MAML variant) are set by the trainer for every unit; [`Hyperparameters::validate`] refuses
//! them here so that no setting is silently overridden.

use metahrl_core::task::SkillStart;
use serde::{Deserialize, Deserializer, Serialize};

use crate::error::{LearnerError, Result};
use crate::maml::{MamlConfig, MetaTestConfig};
use crate::ppo::{AdvantageNorm, LrSchedule, PpoConfig, WeightInit};

/// The learning hyperparameters of a job. Serialised, each section leaves out the fields the
/// trainer sets ([`TRAINER_OWNED`]): what a report shows is what the job decided.
#[derive(Debug, Clone, PartialEq)]
pub struct Hyperparameters {
    /// PPO of the skills' pre-trained baseline (and of `metahrl bench learn`).
    pub skill_ppo: PpoConfig,
    /// PPO of the master policy over the four frozen skills.
    pub master_ppo: PpoConfig,
    /// MAML's meta-training of the skills (Algorithm 1).
    pub maml: MamlConfig,
    /// Meta-test (Table 1, Figure 2) and the fine-tuning of the skills before the maze.
    pub meta_test: MetaTestConfig,
    /// The check every trained skill must pass before the later stages use it.
    pub skill_gate: SkillGate,
    /// Where the skills' training episodes start (MAML's and the pre-trained baseline's): the
    /// reset pose by default, or a share of random states like those a switch of skill leaves
    /// ([`SkillStart`]). Meta-test, the fine-tuning before the maze and the skill gate always
    /// start from the reset pose, so Table 1 is measured as the paper measures it.
    pub skill_start: SkillStart,
}

/// The check a trained skill must pass, so that no table is measured on skills that stand
/// still: its policy's mean velocity along its own
/// direction, over `episodes` episodes from the training distribution (sampled actions, the
/// job's episode length), at least `min_forward_velocity_m_s`. A skill that fails is trained
/// again from scratch with a new seed, up to `attempts` trainings in all; the last one is kept
/// whatever it reaches. Both initialisations pass the same check, and every attempt's velocity
/// is recorded (`gate/*` in metrics.csv). The check reads the training distribution only, never
/// a Table 1 or Table 2 setting.
///
/// The default (`attempts` 1) trains once and checks nothing: the results are those of a job
/// without the gate. With more attempts the first is the same training, so a skill that passes
/// at once gives the same bits as without the gate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkillGate {
    /// Trainings per skill at most, the first included (1 to [`SkillGate::MAX_ATTEMPTS`]).
    pub attempts: u32,
    /// What the policy must reach along its direction (m/s); 1.0 is the learning issue's target.
    pub min_forward_velocity_m_s: f64,
    /// Episodes of the check, each in a new configuration (1 to [`SkillGate::MAX_EPISODES`]).
    pub episodes: u32,
}

impl SkillGate {
    pub const MAX_ATTEMPTS: u32 = 5;
    pub const MAX_EPISODES: u32 = 100;

    fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, reason: String| Err(LearnerError::Config { field, reason });
        if !(1..=Self::MAX_ATTEMPTS).contains(&self.attempts) {
            return bad("attempts", format!("must be 1 to {}, got {}", Self::MAX_ATTEMPTS, self.attempts));
        }
        if !(1..=Self::MAX_EPISODES).contains(&self.episodes) {
            return bad("episodes", format!("must be 1 to {}, got {}", Self::MAX_EPISODES, self.episodes));
        }
        if !self.min_forward_velocity_m_s.is_finite() {
            return bad("min_forward_velocity_m_s", format!("must be finite, got {}", self.min_forward_velocity_m_s));
        }
        Ok(())
    }
}

impl Default for SkillGate {
    fn default() -> Self {
        SkillGate { attempts: 1, min_forward_velocity_m_s: 1.0, episodes: 10 }
    }
}

/// The skills' PPO. The paper fixes Adam at 5e-4, gamma 0.995, 10 epochs and 2-episode
/// batches; the rest are the choices measured in `docs/learning.md` against Stable-Baselines3
/// on the same body and reward.
pub fn default_skill_ppo() -> PpoConfig {
    PpoConfig {
        // SB3's VecNormalize(norm_reward=True): without it the value loss dwarfs the policy
        // loss under the joint gradient clip.
        normalize_reward: true,
        // SB3 and CleanRL normalise per minibatch.
        norm_adv: AdvantageNorm::Minibatch,
        init: WeightInit::Orthogonal,
        // Measured: without a KL stop every run's KL grows into the units once the policy's
        // noise shrinks, and the return decays from its peak.
        target_kl: Some(0.02),
        // Measured: annealing to 0 (CleanRL) ended lower (2175 against 2707 at 3M steps).
        lr_schedule: LrSchedule::Constant,
        ..PpoConfig::default()
    }
}

/// MAML's outer loop. The spec's 5 full-batch steps at 5e-4 hardly move psi in a budget of
/// millions of env steps (log-std still 0 after 200 iterations); ProMP's outer lr 1e-3 and
/// clip 0.3, ten epochs of five task-groups each (PPO's minibatches, over tasks), and a KL stop
/// as the skills' PPO has. Measured in `docs/learning.md`.
pub fn default_maml() -> MamlConfig {
    MamlConfig {
        outer_adam: crate::optim::AdamConfig { lr: 1e-3, ..crate::optim::AdamConfig::default() },
        clip_coef: 0.3,
        outer_steps: 10,
        outer_minibatches: 5,
        outer_target_kl: Some(0.02),
        ..MamlConfig::default()
    }
}

/// The master's PPO: the spec's settings (every 4 episodes, Adam 5e-4, gamma 0.995), and a
/// batch without reward trains the critic only. The maze pays 1 at the goal and nothing
/// else, so before its first success every batch is silent; stepping the policy on those
/// (learner/tests/it/sparse.rs, measured in `docs/results.md`) closed the choice to an entropy
/// of 0.46 on `difficult` without a single success, where a uniform choice is 1.39.
pub fn default_master_ppo() -> PpoConfig {
    PpoConfig { policy_step_without_reward: false, ..PpoConfig::default() }
}

impl Default for Hyperparameters {
    fn default() -> Self {
        Hyperparameters {
            skill_ppo: default_skill_ppo(),
            master_ppo: default_master_ppo(),
            maml: default_maml(),
            meta_test: MetaTestConfig::default(),
            skill_gate: SkillGate::default(),
            skill_start: SkillStart::RESET,
        }
    }
}

/// Per section, the fields the job's seed and budget decide, set by the trainer for each unit.
pub const TRAINER_OWNED: [(&str, &[&str]); 4] = [
    ("skill_ppo", &["seed", "rollouts_per_update", "rollout_length", "total_updates"]),
    ("master_ppo", &["seed", "rollouts_per_update", "rollout_length", "total_updates"]),
    ("maml", &["seed", "meta_batch", "inner_length", "outer_length", "inner_lr", "inner_steps", "order", "threads"]),
    ("meta_test", &["seed", "updates", "lr", "length", "eval_length"]),
];

impl Serialize for Hyperparameters {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut v = serde_json::json!({
            "skill_ppo": self.skill_ppo,
            "master_ppo": self.master_ppo,
            "maml": self.maml,
            "meta_test": self.meta_test,
            "skill_gate": self.skill_gate,
        });
        // Written only when set, so a job without it resolves (and digests) as it always did.
        if !self.skill_start.is_reset() {
            v["skill_start"] = serde_json::json!(self.skill_start);
        }
        for (section, fields) in TRAINER_OWNED {
            if let Some(m) = v.get_mut(section).and_then(serde_json::Value::as_object_mut) {
                for f in fields {
                    m.remove(*f);
                }
            }
        }
        v.serialize(s)
    }
}

/// The strict shape a merged document must have.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Strict {
    skill_ppo: PpoConfig,
    master_ppo: PpoConfig,
    maml: MamlConfig,
    meta_test: MetaTestConfig,
    skill_gate: SkillGate,
    #[serde(default)]
    skill_start: SkillStart,
}

/// `base` with every key of `patch` written over it, recursively into objects.
pub fn merge_json(base: &mut serde_json::Value, patch: &serde_json::Value) {
    match (base, patch) {
        (serde_json::Value::Object(a), serde_json::Value::Object(b)) => {
            for (k, v) in b {
                merge_json(a.entry(k.clone()).or_insert(serde_json::Value::Null), v);
            }
        }
        (a, b) => *a = b.clone(),
    }
}

impl Hyperparameters {
    /// The defaults with `patch` (a JSON object, possibly partial) merged over them. The error
    /// names the path of the offending field.
    pub fn from_patch(patch: &serde_json::Value) -> std::result::Result<Self, PatchError> {
        if !patch.is_object() && !patch.is_null() {
            return Err(PatchError { path: String::new(), reason: "must be a JSON object".into() });
        }
        let d = Hyperparameters::default();
        let mut v = serde_json::json!({
            "skill_ppo": d.skill_ppo,
            "master_ppo": d.master_ppo,
            "maml": d.maml,
            "meta_test": d.meta_test,
            "skill_gate": d.skill_gate,
        });
        merge_json(&mut v, patch);
        let s: Strict = serde_path_to_error::deserialize(v).map_err(|e| PatchError {
            path: e.path().to_string().trim_start_matches('.').to_owned(),
            reason: e.inner().to_string(),
        })?;
        Ok(Hyperparameters {
            skill_ppo: s.skill_ppo,
            master_ppo: s.master_ppo,
            maml: s.maml,
            meta_test: s.meta_test,
            skill_gate: s.skill_gate,
            skill_start: s.skill_start,
        })
    }

    /// Each section's own checks, and the refusal of the fields the trainer sets. The error's
    /// field is the full path (`skill_ppo.adam.lr`).
    pub fn validate(&self) -> std::result::Result<(), PatchError> {
        let section = |name: &str, r: Result<()>| {
            r.map_err(|e| match e {
                LearnerError::Config { field, reason } => PatchError { path: format!("{name}.{field}"), reason },
                e => PatchError { path: name.to_owned(), reason: e.to_string() },
            })
        };
        section("skill_ppo", self.skill_ppo.validate_settings())?;
        section("master_ppo", self.master_ppo.validate_settings())?;
        section("maml", self.maml.validate())?;
        section("meta_test", self.meta_test.validate())?;
        section("skill_gate", self.skill_gate.validate())?;
        self.skill_start
            .validate()
            .map_err(|(field, reason)| PatchError { path: format!("skill_start.{field}"), reason })?;
        let d = Hyperparameters::default();
        let owned = |path: &str, same: bool, by: &str| {
            if same {
                Ok(())
            } else {
                Err(PatchError { path: path.to_owned(), reason: format!("is set by the job's {by}; remove it here") })
            }
        };
        for (name, p, dp) in
            [("skill_ppo", &self.skill_ppo, &d.skill_ppo), ("master_ppo", &self.master_ppo, &d.master_ppo)]
        {
            owned(&format!("{name}.seed"), p.seed == dp.seed, "seed")?;
            owned(&format!("{name}.rollouts_per_update"), p.rollouts_per_update == dp.rollouts_per_update, "budget")?;
            owned(&format!("{name}.rollout_length"), p.rollout_length == dp.rollout_length, "budget")?;
            owned(&format!("{name}.total_updates"), p.total_updates == dp.total_updates, "budget")?;
        }
        let (m, dm) = (&self.maml, &d.maml);
        owned("maml.seed", m.seed == dm.seed, "seed")?;
        owned("maml.meta_batch", m.meta_batch == dm.meta_batch, "budget (meta_batch)")?;
        owned("maml.inner_length", m.inner_length == dm.inner_length, "budget (k)")?;
        owned("maml.outer_length", m.outer_length == dm.outer_length, "budget (k_prime)")?;
        owned("maml.inner_lr", m.inner_lr == dm.inner_lr, "budget (inner_lr)")?;
        owned("maml.inner_steps", m.inner_steps == dm.inner_steps, "budget (inner_steps)")?;
        owned("maml.order", m.order == dm.order, "variants")?;
        let (t, dt) = (&self.meta_test, &d.meta_test);
        owned("meta_test.seed", t.seed == dt.seed, "seed")?;
        owned("meta_test.updates", t.updates == dt.updates, "budget (meta_test_updates)")?;
        owned("meta_test.lr", t.lr == dt.lr, "budget (meta_test_lr)")?;
        owned("meta_test.length", t.length == dt.length, "budget (meta_test_episodes_per_update)")?;
        owned("meta_test.eval_length", t.eval_length == dt.eval_length, "budget (meta_test_eval_episodes)")?;
        Ok(())
    }
}

impl<'de> Deserialize<'de> for Hyperparameters {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let patch = serde_json::Value::deserialize(d)?;
        Hyperparameters::from_patch(&patch).map_err(serde::de::Error::custom)
    }
}

/// A hyperparameter that could not be taken: `path` names it (`skill_ppo.adam.lr`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{path}: {reason}")]
pub struct PatchError {
    pub path: String,
    pub reason: String,
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn a_partial_patch_keeps_the_project_defaults() {
        let h = Hyperparameters::from_patch(&json!({"skill_ppo": {"adam": {"lr": 1e-3}}})).unwrap();
        assert_eq!(h.skill_ppo.adam.lr, 1e-3);
        // Not PpoConfig's bare default: the skill section's own.
        assert_eq!(h.skill_ppo.target_kl, default_skill_ppo().target_kl);
        assert_eq!(h.master_ppo, default_master_ppo());
        assert_eq!(Hyperparameters::from_patch(&json!({})).unwrap(), Hyperparameters::default());
        let t = Hyperparameters::from_patch(&json!({"maml": {"baseline": "linear_time"}})).unwrap();
        assert_eq!(t.maml.baseline, crate::batch::Baseline::LinearTime);
        // The resolved form round-trips, and shows only what a job decides.
        let v = serde_json::to_value(&h).unwrap();
        assert_eq!(serde_json::from_value::<Hyperparameters>(v.clone()).unwrap(), h);
        assert!(v["skill_ppo"].get("seed").is_none() && v["maml"].get("meta_batch").is_none(), "{v}");
        assert_eq!(v["skill_ppo"]["target_kl"], serde_json::json!(0.02));
        assert!(v.get("skill_start").is_none(), "the reset pose is not written: {v}");
        let r = Hyperparameters::from_patch(&json!({"skill_start": {"fraction": 0.5, "speed": 2.0}})).unwrap();
        assert_eq!(r.skill_start.fraction, 0.5);
        assert_eq!(serde_json::from_value::<Hyperparameters>(serde_json::to_value(&r).unwrap()).unwrap(), r);
    }

    /// The rules are job fields; the vanilla step, the default, is never written, so a job
    /// that leaves it out resolves (and digests) as before the rules existed.
    #[test]
    fn inner_rules_parse_and_the_default_is_not_written() {
        use crate::inner::InnerRule;
        let d = serde_json::to_value(Hyperparameters::default()).unwrap();
        assert!(d["maml"].get("inner_rule").is_none() && d["meta_test"].get("inner_rule").is_none(), "{d}");
        let h = Hyperparameters::from_patch(&json!({
            "maml": {"inner_rule": {"rule": "kl_normalized", "kl_target": 0.01}},
            "meta_test": {"inner_rule": {"rule": "kl_normalized", "kl_target": 0.02, "max_lr": 1.0}},
        }))
        .unwrap();
        h.validate().unwrap();
        assert_eq!(h.maml.inner_rule, InnerRule::KlNormalized { kl_target: 0.01, max_lr: 10.0 });
        assert_eq!(h.meta_test.inner_rule, InnerRule::KlNormalized { kl_target: 0.02, max_lr: 1.0 });
        let v = serde_json::to_value(&h).unwrap();
        assert_eq!(v["maml"]["inner_rule"], json!({"rule": "kl_normalized", "kl_target": 0.01, "max_lr": 10.0}));
        assert_eq!(serde_json::from_value::<Hyperparameters>(v).unwrap(), h);
        let s = Hyperparameters::from_patch(&json!({"maml": {"inner_rule": {"rule": "meta_sgd"}}})).unwrap();
        s.validate().unwrap();
        assert_eq!(s.maml.inner_rule, InnerRule::MetaSgd);
        let v = Hyperparameters::from_patch(&json!({"maml": {"inner_rule": {"rule": "vanilla"}}})).unwrap();
        assert_eq!(v, Hyperparameters::default(), "vanilla written out is the default");
    }

    #[test]
    fn bad_fields_are_named_by_path() {
        let cases = [
            (json!({"skill_ppo": {"adam": {"lrr": 1}}}), "skill_ppo.adam.lrr"),
            (json!({"maml": {"outer_steps": "many"}}), "maml.outer_steps"),
            (json!({"critic": {}}), "critic"),
            (json!({"maml": {"baseline": "critic"}}), "maml.baseline"),
            (json!({"meta_test": {"baseline": 1}}), "meta_test.baseline"),
            (json!({"skill_gate": {"retries": 2}}), "skill_gate.retries"),
            (json!({"skill_start": {"yaw": 1}}), "skill_start.yaw"),
            (json!({"maml": {"inner_rule": {"rule": "natural"}}}), "maml.inner_rule.rule"),
            (json!({"maml": {"inner_rule": {"rule": "kl_normalized"}}}), "maml.inner_rule"),
            (json!({"maml": {"inner_rule": {"rule": "kl_normalized", "kl_target": 0.01, "lr": 1}}}), "maml.inner_rule"),
            (
                json!({"meta_test": {"inner_rule": {"rule": "kl_normalized", "kl_target": "big"}}}),
                "meta_test.inner_rule",
            ),
        ];
        for (patch, path) in cases {
            let e = Hyperparameters::from_patch(&patch).unwrap_err();
            assert_eq!(e.path, path, "{e}");
        }
        let invalid = [
            (json!({"skill_ppo": {"adam": {"lr": -1.0}}}), "skill_ppo.adam.lr"),
            (json!({"skill_ppo": {"target_kl": 0.0}}), "skill_ppo.target_kl"),
            (json!({"master_ppo": {"gamma": 1.5}}), "master_ppo.gamma"),
            (json!({"skill_ppo": {"seed": 4}}), "skill_ppo.seed"),
            (json!({"maml": {"meta_batch": 3}}), "maml.meta_batch"),
            (json!({"maml": {"outer_adam": {"beta1": 1.0}}}), "maml.outer_adam.beta1"),
            (json!({"skill_gate": {"attempts": 0}}), "skill_gate.attempts"),
            (json!({"skill_gate": {"episodes": 101}}), "skill_gate.episodes"),
            (json!({"skill_start": {"fraction": 1.5}}), "skill_start.fraction"),
            (json!({"skill_start": {"speed": -1.0}}), "skill_start.speed"),
            (json!({"maml": {"inner_rule": {"rule": "kl_normalized", "kl_target": 0.0}}}), "maml.inner_rule.kl_target"),
            (
                json!({"maml": {"inner_rule": {"rule": "kl_normalized", "kl_target": 0.01, "max_lr": -1.0}}}),
                "maml.inner_rule.max_lr",
            ),
            (
                json!({"meta_test": {"inner_rule": {"rule": "kl_normalized", "kl_target": -0.01}}}),
                "meta_test.inner_rule.kl_target",
            ),
            (json!({"meta_test": {"inner_rule": {"rule": "meta_sgd"}}}), "meta_test.inner_rule"),
            // Finite and positive, and still far past any step size Adam can use.
            (json!({"skill_ppo": {"adam": {"lr": 1e308}}}), "skill_ppo.adam.lr"),
            (json!({"master_ppo": {"adam": {"lr": 2.0}}}), "master_ppo.adam.lr"),
            (json!({"maml": {"outer_adam": {"lr": 1e308}}}), "maml.outer_adam.lr"),
        ];
        for (patch, path) in invalid {
            let e = Hyperparameters::from_patch(&patch).unwrap().validate().unwrap_err();
            assert_eq!(e.path, path, "{e}");
            if path.ends_with("adam.lr") && !e.to_string().contains("non-negative") {
                assert!(e.to_string().contains("at most 1"), "{e}");
            }
        }
    }
}
