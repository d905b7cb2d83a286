//! The job a user submits: [`JobSpec`] (stages, skills, presets, MAML variants, seed, budgets),
//! its validation, its planned size, and its wire form (`metahrl.v1.JobSpec`).
//!
//! The domain type lives here rather than in the coordinator so that the validating conversion
//! from the wire sits beside the other conversions; JSON job files (`presets/*.json`) and the
//! gRPC body (`examples/quick.json`) use the same field names. Every error is a [`WireError`]
//! naming the field (`budget.k_prime`, `stages[2]`), whether it came from a file or the wire.

use metahrl_core::SkillDirection;
use metahrl_core::config::{Preset, TrainingDistribution};
use metahrl_core::task::SkillRewardOptions;
use metahrl_learner::Hyperparameters;
use serde::{Deserialize, Serialize};

use crate::convert::WireError;
use crate::pb;

/// Longest accepted job name and description (bytes): a request is data, not a payload.
pub const MAX_NAME_LEN: usize = 128;
pub const MAX_DESCRIPTION_LEN: usize = 4096;
/// Largest accepted planned size of one job (env steps). The paper preset is about 3e9.
pub const MAX_PLANNED_ENV_STEPS: u64 = 1_000_000_000_000;
/// Largest accepted skill episode, maze episode and episode count.
pub const MAX_EPISODE_LENGTH: u32 = 100_000;
pub const MAX_MAZE_EPISODE_LENGTH: u32 = 1_000_000;
pub const MAX_EPISODES: u32 = 1_000_000;
/// Largest accepted learning rate.
pub const MAX_LR: f64 = 10.0;
/// Largest weight of an rllab reward term (theirs are at most 0.05).
pub const MAX_REWARD_WEIGHT: f64 = 10.0;

/// The stages of the pipeline, in the order they always run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Meta-train each skill by MAML and train its pre-trained baseline.
    Skills,
    /// Table 1 and Figure 2: k updates from each initialisation on each Table 1 preset.
    MetaTest,
    /// Table 2: fine-tune the four skills on each setting, freeze them, train the master.
    Master,
    /// Success fraction and steps of successful episodes of each master.
    Evaluate,
}

impl Stage {
    pub const ALL: [Stage; 4] = [Stage::Skills, Stage::MetaTest, Stage::Master, Stage::Evaluate];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Skills => "skills",
            Stage::MetaTest => "meta_test",
            Stage::Master => "master",
            Stage::Evaluate => "evaluate",
        }
    }

    pub fn from_name(name: &str) -> Option<Stage> {
        Stage::ALL.into_iter().find(|s| s.name() == name)
    }
}

/// How the MAML meta-gradient is taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// Exact: differentiate through the adaptation (Hessian-vector products), the paper.
    SecondOrder,
    /// FOMAML: drop the Hessian term.
    FirstOrder,
}

impl Variant {
    pub const ALL: [Variant; 2] = [Variant::SecondOrder, Variant::FirstOrder];

    pub fn name(self) -> &'static str {
        match self {
            Variant::SecondOrder => "second_order",
            Variant::FirstOrder => "first_order",
        }
    }

    pub fn from_name(name: &str) -> Option<Variant> {
        Variant::ALL.into_iter().find(|v| v.name() == name)
    }
}

/// Where a skill's initial weights come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Init {
    Maml(Variant),
    Pretrained,
}

impl Init {
    pub fn name(self) -> &'static str {
        match self {
            Init::Maml(Variant::SecondOrder) => "maml_second_order",
            Init::Maml(Variant::FirstOrder) => "maml_first_order",
            Init::Pretrained => "pretrained",
        }
    }

    pub fn from_name(name: &str) -> Option<Init> {
        [Init::Maml(Variant::SecondOrder), Init::Maml(Variant::FirstOrder), Init::Pretrained]
            .into_iter()
            .find(|i| i.name() == name)
    }

    /// A small stable code, for seed derivation.
    pub fn code(self) -> u64 {
        match self {
            Init::Maml(Variant::SecondOrder) => 0,
            Init::Maml(Variant::FirstOrder) => 1,
            Init::Pretrained => 2,
        }
    }
}

/// Sizes of every stage (see shared/spec/algorithms.md for the paper's values).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Budget {
    /// MAML outer iterations per skill and variant.
    pub meta_iterations: u32,
    /// Configurations E_i per meta-iteration.
    pub meta_batch: u32,
    /// Trajectories per configuration before adaptation (per inner step).
    pub k: u32,
    /// Trajectories per configuration after adaptation.
    pub k_prime: u32,
    /// Skill episode length (env steps) while training and meta-testing skills.
    pub episode_length: u32,
    pub inner_steps: u32,
    /// alpha of Algorithm 1.
    pub inner_lr: f64,
    /// PPO updates of the pre-trained baseline; 0 = the same sample budget as MAML.
    pub pretrain_iterations: u32,
    pub pretrain_episodes_per_update: u32,
    /// Gradient updates of meta-test and of the fine-tuning before the maze (the paper: 4).
    pub meta_test_updates: u32,
    pub meta_test_lr: f64,
    pub meta_test_episodes_per_update: u32,
    /// Table 1 evaluation episodes after the updates (the paper: 50).
    pub meta_test_eval_episodes: u32,
    /// Master PPO updates per setting and initialisation.
    pub master_iterations: u32,
    pub master_episodes_per_update: u32,
    /// h: env steps per master decision (the paper: 200).
    pub skill_horizon: u32,
    /// Maze episode limit in env steps (the paper: 10,000).
    pub maze_episode_length: u32,
    /// Table 2 evaluation episodes per setting and initialisation (the paper: 3,000).
    pub eval_episodes: u32,
    /// Training units save a checkpoint every this many iterations.
    pub checkpoint_every: u32,
}

/// One factor of a planned quantity, multiplied in with overflow and the size cap checked.
///
/// Every planned quantity (env steps, episodes, iterations) is a product of positive job fields,
/// and every partial product is at most the job's planned env steps (an episode has at least
/// one step), so a partial product over [`MAX_PLANNED_ENV_STEPS`] already means the job is too
/// large: it is refused there, naming the field whose factor crossed the cap, before `u64` could
/// wrap (plain `*` wraps in release builds and once let a 1.2e21-step job be planned as 4.7e6).
fn mul(acc: u64, factor: u64, field: &str, what: &str) -> Result<u64, WireError> {
    acc.checked_mul(factor).filter(|&v| v <= MAX_PLANNED_ENV_STEPS).ok_or_else(|| too_large(field, what))
}

/// A sum of planned quantities, checked like [`mul`].
fn add(acc: u64, term: u64, field: &str, what: &str) -> Result<u64, WireError> {
    acc.checked_add(term).filter(|&v| v <= MAX_PLANNED_ENV_STEPS).ok_or_else(|| too_large(field, what))
}

fn too_large(field: &str, what: &str) -> WireError {
    err(field, format!("makes {what} larger than the limit of {MAX_PLANNED_ENV_STEPS} env steps per job"))
}

impl Budget {
    /// Env steps of one MAML meta-iteration: K per inner step and K' after, per configuration.
    ///
    /// For a budget that [`Budget::checked_maml_iteration_env_steps`] refuses this saturates at
    /// `u64::MAX` rather than wrapping; a validated job never gets there.
    pub fn maml_iteration_env_steps(&self) -> u64 {
        self.checked_maml_iteration_env_steps().unwrap_or(u64::MAX)
    }

    /// [`Budget::maml_iteration_env_steps`], or an error naming the field that makes it exceed
    /// [`MAX_PLANNED_ENV_STEPS`].
    pub fn checked_maml_iteration_env_steps(&self) -> Result<u64, WireError> {
        let what = "one MAML meta-iteration (meta_batch x (k x inner_steps + k_prime) x episode_length)";
        let episodes = self.checked_maml_iteration_episodes(what)?;
        mul(episodes, self.episode_length.into(), "budget.episode_length", what)
    }

    /// Trajectories of one meta-iteration: meta_batch x (k x inner_steps + k_prime).
    fn checked_maml_iteration_episodes(&self, what: &str) -> Result<u64, WireError> {
        let inner = mul(self.k.into(), self.inner_steps.into(), "budget.inner_steps", what)?;
        let per_config = add(inner, self.k_prime.into(), "budget.k_prime", what)?;
        mul(per_config, self.meta_batch.into(), "budget.meta_batch", what)
    }

    /// PPO updates of the pre-trained baseline: as given, or matched to MAML's sample budget
    /// (in episodes, or in env steps when the PPO batch is `batch_env_steps`).
    ///
    /// Saturates at `u64::MAX` where [`Budget::checked_effective_pretrain_iterations`] refuses.
    pub fn effective_pretrain_iterations(&self, batch_env_steps: u32) -> u64 {
        self.checked_effective_pretrain_iterations(batch_env_steps).unwrap_or(u64::MAX)
    }

    /// [`Budget::effective_pretrain_iterations`], or an error naming the field that makes the
    /// matched sample budget exceed [`MAX_PLANNED_ENV_STEPS`].
    pub fn checked_effective_pretrain_iterations(&self, batch_env_steps: u32) -> Result<u64, WireError> {
        if self.pretrain_iterations > 0 {
            return Ok(u64::from(self.pretrain_iterations));
        }
        let what = "the pre-training matched to MAML (meta_iterations x meta_batch x (k x inner_steps + k_prime))";
        let per_iteration = self.checked_maml_iteration_episodes(what)?;
        let episodes = mul(per_iteration, self.meta_iterations.into(), "budget.meta_iterations", what)?;
        if batch_env_steps > 0 {
            let steps = mul(episodes, self.episode_length.into(), "budget.episode_length", what)?;
            return Ok(steps.div_ceil(u64::from(batch_env_steps)));
        }
        Ok(episodes.div_ceil(u64::from(self.pretrain_episodes_per_update.max(1))))
    }

    /// Env steps of one PPO update of the pre-trained baseline (nominal: whole episodes).
    /// Cannot overflow: a product of two `u32`s fits a `u64`.
    pub fn pretrain_batch_env_steps(&self, batch_env_steps: u32) -> u64 {
        if batch_env_steps > 0 {
            u64::from(batch_env_steps)
        } else {
            u64::from(self.pretrain_episodes_per_update) * u64::from(self.episode_length)
        }
    }
}

/// Nominal env steps of a job, per stage (episodes that end early use fewer).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct PlannedSteps {
    pub skills: u64,
    pub meta_test: u64,
    pub master: u64,
    pub evaluate: u64,
    pub total: u64,
}

/// One job: which of the paper's experiments to run, with which seed and sizes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobSpec {
    #[serde(default)]
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub seed: u64,
    pub stages: Vec<Stage>,
    pub skills: Vec<SkillDirection>,
    #[serde(default)]
    pub table1_presets: Vec<Preset>,
    #[serde(default)]
    pub table2_presets: Vec<Preset>,
    pub variants: Vec<Variant>,
    pub budget: Budget,
    #[serde(default)]
    pub training_distribution: TrainingDistribution,
    /// The rllab reward terms of the skill tasks (the authors' values by default).
    #[serde(default)]
    pub skill_reward: SkillRewardOptions,
    /// Learning hyperparameters: a partial object merged over the defaults (see
    /// [`metahrl_learner::hyper`]); serialised whole, as resolved.
    #[serde(default)]
    pub hyperparameters: Hyperparameters,
}

fn err(field: impl Into<String>, reason: impl Into<String>) -> WireError {
    WireError::new(field, reason)
}

fn no_duplicates<T: PartialEq + Copy>(field: &str, items: &[T]) -> Result<(), WireError> {
    for (i, a) in items.iter().enumerate() {
        if items[..i].contains(a) {
            return Err(err(format!("{field}[{i}]"), "is listed twice"));
        }
    }
    Ok(())
}

fn positive(field: &str, v: u32) -> Result<(), WireError> {
    if v == 0 { Err(err(format!("budget.{field}"), "must be positive")) } else { Ok(()) }
}

fn at_most(field: &str, v: u32, max: u32) -> Result<(), WireError> {
    if v > max { Err(err(format!("budget.{field}"), format!("{v} is too large (at most {max})"))) } else { Ok(()) }
}

fn learning_rate(field: &str, v: f64) -> Result<(), WireError> {
    if !v.is_finite() || v <= 0.0 || v > MAX_LR {
        return Err(err(
            format!("budget.{field}"),
            format!("{v} must be a positive learning rate of at most {MAX_LR}"),
        ));
    }
    Ok(())
}

impl JobSpec {
    pub fn runs(&self, stage: Stage) -> bool {
        self.stages.contains(&stage)
    }

    /// The initialisations the job compares: each MAML variant, then the pre-trained baseline.
    pub fn inits(&self) -> Vec<Init> {
        let mut v: Vec<Init> = self.variants.iter().map(|&v| Init::Maml(v)).collect();
        v.push(Init::Pretrained);
        v
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), WireError> {
        if self.name.len() > MAX_NAME_LEN {
            return Err(err("name", format!("is {} bytes long (at most {MAX_NAME_LEN})", self.name.len())));
        }
        if self.description.len() > MAX_DESCRIPTION_LEN {
            return Err(err("description", format!("is too long (at most {MAX_DESCRIPTION_LEN} bytes)")));
        }
        if self.stages.is_empty() {
            return Err(err("stages", "must name at least one stage"));
        }
        no_duplicates("stages", &self.stages)?;
        no_duplicates("skills", &self.skills)?;
        no_duplicates("table1_presets", &self.table1_presets)?;
        no_duplicates("table2_presets", &self.table2_presets)?;
        no_duplicates("variants", &self.variants)?;
        // Later stages consume earlier stages' artifacts from the same job.
        for (stage, needs) in
            [(Stage::MetaTest, Stage::Skills), (Stage::Master, Stage::Skills), (Stage::Evaluate, Stage::Master)]
        {
            if self.runs(stage) && !self.runs(needs) {
                return Err(err("stages", format!("{} needs the {} stage", stage.name(), needs.name())));
            }
        }
        if self.runs(Stage::Skills) {
            if self.skills.is_empty() {
                return Err(err("skills", "must name at least one skill"));
            }
            if self.variants.is_empty() {
                return Err(err("variants", "must name at least one MAML variant"));
            }
        }
        if self.runs(Stage::Master) && self.skills.len() != SkillDirection::ALL.len() {
            return Err(err("skills", "the master stage chooses among all four skills: list +x, -x, +y, -y"));
        }
        if self.runs(Stage::MetaTest) == self.table1_presets.is_empty() {
            let reason = if self.table1_presets.is_empty() {
                "the meta_test stage needs at least one preset"
            } else {
                "are given but the meta_test stage is not run"
            };
            return Err(err("table1_presets", reason));
        }
        if self.runs(Stage::Master) == self.table2_presets.is_empty() {
            let reason = if self.table2_presets.is_empty() {
                "the master stage needs at least one setting"
            } else {
                "are given but the master stage is not run"
            };
            return Err(err("table2_presets", reason));
        }
        self.training_distribution
            .validate()
            .map_err(|e| err(format!("training_distribution.{}", e.field), e.to_string()))?;
        let r = &self.skill_reward;
        for (field, v) in [
            ("ctrl_cost_weight", r.ctrl_cost_weight),
            ("contact_cost_weight", r.contact_cost_weight),
            ("survive_bonus", r.survive_bonus),
        ] {
            if !(v.is_finite() && (0.0..=MAX_REWARD_WEIGHT).contains(&v)) {
                return Err(err(format!("skill_reward.{field}"), format!("{v} is outside 0..={MAX_REWARD_WEIGHT}")));
            }
        }
        self.validate_budget()?;
        self.hyperparameters.validate().map_err(|e| err(format!("hyperparameters.{}", e.path), e.reason))?;
        // Checked arithmetic: refuses a job over MAX_PLANNED_ENV_STEPS, naming the field.
        self.checked_planned_env_steps()?;
        Ok(())
    }

    fn validate_budget(&self) -> Result<(), WireError> {
        let b = &self.budget;
        for (field, v) in [
            ("meta_iterations", b.meta_iterations),
            ("meta_batch", b.meta_batch),
            ("k", b.k),
            ("k_prime", b.k_prime),
            ("episode_length", b.episode_length),
            ("inner_steps", b.inner_steps),
            ("pretrain_episodes_per_update", b.pretrain_episodes_per_update),
            ("meta_test_updates", b.meta_test_updates),
            ("meta_test_episodes_per_update", b.meta_test_episodes_per_update),
            ("meta_test_eval_episodes", b.meta_test_eval_episodes),
            ("master_iterations", b.master_iterations),
            ("master_episodes_per_update", b.master_episodes_per_update),
            ("skill_horizon", b.skill_horizon),
            ("maze_episode_length", b.maze_episode_length),
            ("eval_episodes", b.eval_episodes),
            ("checkpoint_every", b.checkpoint_every),
        ] {
            positive(field, v)?;
        }
        at_most("episode_length", b.episode_length, MAX_EPISODE_LENGTH)?;
        at_most("maze_episode_length", b.maze_episode_length, MAX_MAZE_EPISODE_LENGTH)?;
        for (field, v) in [
            ("k", b.k),
            ("k_prime", b.k_prime),
            ("meta_batch", b.meta_batch),
            ("meta_test_eval_episodes", b.meta_test_eval_episodes),
            ("eval_episodes", b.eval_episodes),
            ("pretrain_episodes_per_update", b.pretrain_episodes_per_update),
            ("meta_test_episodes_per_update", b.meta_test_episodes_per_update),
            ("master_episodes_per_update", b.master_episodes_per_update),
        ] {
            at_most(field, v, MAX_EPISODES)?;
        }
        learning_rate("inner_lr", b.inner_lr)?;
        learning_rate("meta_test_lr", b.meta_test_lr)?;
        if b.skill_horizon > b.maze_episode_length {
            return Err(err(
                "budget.skill_horizon",
                format!("{} is longer than the maze episode ({})", b.skill_horizon, b.maze_episode_length),
            ));
        }
        Ok(())
    }

    /// Nominal env steps per stage, for the plan shown to users and the size limit.
    ///
    /// Saturates at `u64::MAX` (in `total` and the stage over the cap) for a spec that
    /// [`JobSpec::checked_planned_env_steps`] refuses; [`JobSpec::validate`] refuses such specs.
    pub fn planned_env_steps(&self) -> PlannedSteps {
        self.checked_planned_env_steps().unwrap_or(PlannedSteps {
            skills: u64::MAX,
            meta_test: u64::MAX,
            master: u64::MAX,
            evaluate: u64::MAX,
            total: u64::MAX,
        })
    }

    /// [`JobSpec::planned_env_steps`] in checked arithmetic: an error naming the field whose
    /// factor makes a stage, or the whole job, plan more than [`MAX_PLANNED_ENV_STEPS`].
    /// Assumes positive counts (validation checks those first).
    pub fn checked_planned_env_steps(&self) -> Result<PlannedSteps, WireError> {
        let b = &self.budget;
        let ep = u64::from(b.episode_length);
        let skills = self.skills.len() as u64;
        let inits = self.inits().len() as u64;
        let variants = self.variants.len() as u64;
        let mut p = PlannedSteps::default();
        if self.runs(Stage::Skills) {
            let what = "the skills stage";
            let iteration = b.checked_maml_iteration_env_steps()?;
            let per_variant = mul(iteration, b.meta_iterations.into(), "budget.meta_iterations", what)?;
            let maml = mul(per_variant, variants, "variants", what)?;
            let batch = self.hyperparameters.skill_ppo.batch_env_steps;
            // Pre-training is as long as given, or else matched to MAML's meta_iterations.
            let driver =
                if b.pretrain_iterations > 0 { "budget.pretrain_iterations" } else { "budget.meta_iterations" };
            let pretrain =
                mul(b.checked_effective_pretrain_iterations(batch)?, b.pretrain_batch_env_steps(batch), driver, what)?;
            p.skills = mul(add(maml, pretrain, driver, what)?, skills, "skills", what)?;
        }
        // Fine-tuning of one skill: meta_test_updates x meta_test_episodes_per_update episodes.
        let fine_tune = |what: &str| -> Result<u64, WireError> {
            let episodes = mul(
                b.meta_test_updates.into(),
                b.meta_test_episodes_per_update.into(),
                "budget.meta_test_episodes_per_update",
                what,
            )?;
            mul(episodes, ep, "budget.episode_length", what)
        };
        if self.runs(Stage::MetaTest) {
            let what = "the meta_test stage";
            let eval = mul(b.meta_test_eval_episodes.into(), ep, "budget.meta_test_eval_episodes", what)?;
            let per = add(fine_tune(what)?, eval, "budget.meta_test_eval_episodes", what)?;
            let per_preset = mul(mul(per, skills, "skills", what)?, inits, "variants", what)?;
            p.meta_test = mul(per_preset, self.table1_presets.len() as u64, "table1_presets", what)?;
        }
        let maze = u64::from(b.maze_episode_length);
        if self.runs(Stage::Master) {
            let what = "the master stage";
            let episodes = mul(
                b.master_iterations.into(),
                b.master_episodes_per_update.into(),
                "budget.master_episodes_per_update",
                what,
            )?;
            let master = mul(episodes, maze, "budget.maze_episode_length", what)?;
            let per = add(mul(fine_tune(what)?, skills, "skills", what)?, master, "budget.master_iterations", what)?;
            p.master =
                mul(mul(per, inits, "variants", what)?, self.table2_presets.len() as u64, "table2_presets", what)?;
        }
        if self.runs(Stage::Evaluate) {
            let what = "the evaluate stage";
            let per = mul(b.eval_episodes.into(), maze, "budget.eval_episodes", what)?;
            p.evaluate =
                mul(mul(per, inits, "variants", what)?, self.table2_presets.len() as u64, "table2_presets", what)?;
        }
        let what = "the job";
        p.total = add(
            add(add(p.skills, p.meta_test, "budget", what)?, p.master, "budget", what)?,
            p.evaluate,
            "budget",
            what,
        )?;
        Ok(p)
    }

    /// SHA-256 (hex) of the spec as resolved (its JSON form, fields in declaration order): what
    /// binds a job's directory and checkpoints to the spec they were made for. Any change to
    /// the spec, including a hyperparameter default resolved into it, changes the digest.
    pub fn digest(&self) -> String {
        use sha2::Digest as _;
        let json = serde_json::to_vec(self).expect("a JobSpec is plain data and always serialises");
        sha2::Sha256::digest(json).iter().map(|b| format!("{b:02x}")).collect()
    }

    /// Parses and validates a JSON job file.
    pub fn from_json(text: &str) -> Result<JobSpec, WireError> {
        let spec: JobSpec = serde_json::from_str(text).map_err(|e| err("job", e.to_string()))?;
        spec.validate()?;
        Ok(spec)
    }
}

fn names<T: Copy>(
    field: &str,
    items: &[String],
    parse: impl Fn(&str) -> Option<T>,
    known: &str,
) -> Result<Vec<T>, WireError> {
    items
        .iter()
        .enumerate()
        .map(|(i, s)| {
            parse(s).ok_or_else(|| err(format!("{field}[{i}]"), format!("unknown value `{s}` (known: {known})")))
        })
        .collect()
}

fn count(field: &str, v: i64, zero_ok: bool) -> Result<u32, WireError> {
    let field = format!("budget.{field}");
    if v < 0 || (v == 0 && !zero_ok) {
        return Err(err(field, format!("{v} must be positive")));
    }
    u32::try_from(v).map_err(|_| err(field, format!("{v} is too large")))
}

fn range(field: &str, v: &[f64]) -> Result<[f64; 2], WireError> {
    v.try_into()
        .map_err(|_| err(format!("training_distribution.{field}"), format!("expected 2 values, got {}", v.len())))
}

impl TryFrom<&pb::Budget> for Budget {
    type Error = WireError;

    fn try_from(m: &pb::Budget) -> Result<Self, WireError> {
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
    type Error = WireError;

    /// Parses names and sizes, then runs [`JobSpec::validate`].
    fn try_from(m: &pb::JobSpec) -> Result<Self, WireError> {
        if m.name.len() > MAX_NAME_LEN {
            return Err(err("name", format!("is {} bytes long (at most {MAX_NAME_LEN})", m.name.len())));
        }
        // Every list names distinct members of a small set; a longer list is refused before
        // its entries are looked at.
        for (field, len, max) in [
            ("stages", m.stages.len(), Stage::ALL.len()),
            ("skills", m.skills.len(), SkillDirection::ALL.len()),
            ("table1_presets", m.table1_presets.len(), Preset::ALL.len()),
            ("table2_presets", m.table2_presets.len(), Preset::ALL.len()),
            ("variants", m.variants.len(), Variant::ALL.len()),
        ] {
            if len > max {
                return Err(err(field, format!("has {len} entries (at most {max})")));
            }
        }
        let preset_names = Preset::ALL.map(Preset::name).join(", ");
        let budget = m.budget.as_ref().ok_or_else(|| err("budget", "is required"))?;
        let training_distribution = match &m.training_distribution {
            None => TrainingDistribution::default(),
            Some(d) => TrainingDistribution {
                friction: range("friction", &d.friction)?,
                torso_scale: range("torso_scale", &d.torso_scale)?,
                ankle_scale: range("ankle_scale", &d.ankle_scale)?,
                ctrl_range: d.ctrl_range,
            },
        };
        let spec = JobSpec {
            name: m.name.clone(),
            description: m.description.clone(),
            seed: m.seed,
            stages: names("stages", &m.stages, Stage::from_name, "skills, meta_test, master, evaluate")?,
            skills: names("skills", &m.skills, SkillDirection::from_name, "+x, -x, +y, -y")?,
            table1_presets: names("table1_presets", &m.table1_presets, Preset::from_name, &preset_names)?,
            table2_presets: names("table2_presets", &m.table2_presets, Preset::from_name, &preset_names)?,
            variants: names("variants", &m.variants, Variant::from_name, "second_order, first_order")?,
            budget: Budget::try_from(budget)?,
            training_distribution,
            skill_reward: m.skill_reward.as_ref().map_or_else(SkillRewardOptions::default, |r| SkillRewardOptions {
                ctrl_cost_weight: r.ctrl_cost_weight,
                contact_cost_weight: r.contact_cost_weight,
                survive_bonus: r.survive_bonus,
            }),
            hyperparameters: match &m.hyperparameters {
                None => Hyperparameters::default(),
                Some(st) => Hyperparameters::from_patch(&crate::convert::struct_to_json(st))
                    .map_err(|e| err(format!("hyperparameters.{}", e.path).trim_end_matches('.'), e.reason))?,
            },
        };
        spec.validate()?;
        Ok(spec)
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
            table1_presets: s.table1_presets.iter().map(|x| x.name().to_owned()).collect(),
            table2_presets: s.table2_presets.iter().map(|x| x.name().to_owned()).collect(),
            variants: s.variants.iter().map(|x| x.name().to_owned()).collect(),
            budget: Some(pb::Budget::from(&s.budget)),
            training_distribution: Some(pb::TrainingDistribution {
                friction: d.friction.to_vec(),
                torso_scale: d.torso_scale.to_vec(),
                ankle_scale: d.ankle_scale.to_vec(),
                ctrl_range: d.ctrl_range,
            }),
            skill_reward: Some(pb::SkillReward {
                ctrl_cost_weight: s.skill_reward.ctrl_cost_weight,
                contact_cost_weight: s.skill_reward.contact_cost_weight,
                survive_bonus: s.skill_reward.survive_bonus,
            }),
            hyperparameters: Some(crate::convert::json_to_struct(
                &serde_json::to_value(&s.hyperparameters).expect("plain data serialises"),
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> JobSpec {
        JobSpec {
            name: "tiny".into(),
            description: String::new(),
            seed: 7,
            stages: Stage::ALL.to_vec(),
            skills: SkillDirection::ALL.to_vec(),
            table1_presets: Preset::TABLE1.to_vec(),
            table2_presets: Preset::TABLE2.to_vec(),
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
        }
    }

    #[test]
    fn wire_round_trip_and_json_round_trip() {
        let mut spec = tiny();
        for reward in [SkillRewardOptions::default(), SkillRewardOptions { survive_bonus: 0.05, ..Default::default() }]
        {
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

    #[test]
    fn bad_fields_are_named() {
        type Edit = Box<dyn Fn(&mut pb::JobSpec)>;
        let cases: Vec<(Edit, &str)> = vec![
            (Box::new(|m| m.table1_presets[1] = "moon".into()), "table1_presets[1]"),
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
            (Box::new(|m| m.budget.as_mut().unwrap().meta_iterations = i64::from(u32::MAX)), "budget.meta_iterations"),
        ];
        for (edit, field) in cases {
            let mut m = pb::JobSpec::from(&tiny());
            edit(&mut m);
            let e = JobSpec::try_from(&m).unwrap_err();
            assert_eq!(e.field, field, "{e}");
        }
    }

    /// Issue 17: this body wrapped in release builds (planned as 4,721,792 env steps, really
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
}
