//! The job a user submits: [`JobSpec`] (stages, skills, presets, MAML variants, seed, budgets),
//! its validation and its planned size.
//!
//! JSON job files (`presets/*.json`) and the gRPC body (`examples/quick.json`, converted in
//! `metahrl_proto::job`) use the same field names. Every error is a [`FieldError`] naming the
//! field (`budget.k_prime`, `stages[2]`), whether it came from a file or the wire.

use metahrl_core::SkillDirection;
use metahrl_core::config::{TestConfig, TrainingDistribution};
use metahrl_core::maze::MazeSpec;
use metahrl_core::task::SkillRewardOptions;
use metahrl_learner::Hyperparameters;
use serde::{Deserialize, Serialize};

use crate::FieldError;

/// Longest accepted job name and description (bytes): a request is data, not a payload.
pub const MAX_NAME_LEN: usize = 128;
pub const MAX_DESCRIPTION_LEN: usize = 4096;
/// Largest accepted planned size of one job (env steps). The paper preset is about 3e9.
pub const MAX_PLANNED_ENV_STEPS: u64 = 1_000_000_000_000;
/// Largest accepted skill episode, maze episode and episode count.
pub const MAX_EPISODE_LENGTH: u32 = 100_000;
pub const MAX_MAZE_EPISODE_LENGTH: u32 = 1_000_000;
pub const MAX_EPISODES: u32 = 1_000_000;
/// Most configurations in `table1_presets` or `table2_presets` (the six presets and user ones).
pub const MAX_TEST_CONFIGS: usize = 16;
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

/// Sizes of every stage. The paper fixes few of them (4 meta-test updates at lr 0.01, 50
/// evaluation episodes, 10,000-step maze episodes, a master update every 4 episodes); the
/// `reproduce` preset uses those and says where it departs.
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
fn mul(acc: u64, factor: u64, field: &str, what: &str) -> Result<u64, FieldError> {
    acc.checked_mul(factor).filter(|&v| v <= MAX_PLANNED_ENV_STEPS).ok_or_else(|| too_large(field, what))
}

/// A sum of planned quantities, checked like [`mul`].
fn add(acc: u64, term: u64, field: &str, what: &str) -> Result<u64, FieldError> {
    acc.checked_add(term).filter(|&v| v <= MAX_PLANNED_ENV_STEPS).ok_or_else(|| too_large(field, what))
}

fn too_large(field: &str, what: &str) -> FieldError {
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
    pub fn checked_maml_iteration_env_steps(&self) -> Result<u64, FieldError> {
        let what = "one MAML meta-iteration (meta_batch x (k x inner_steps + k_prime) x episode_length)";
        let episodes = self.checked_maml_iteration_episodes(what)?;
        mul(episodes, self.episode_length.into(), "budget.episode_length", what)
    }

    /// Trajectories of one meta-iteration: meta_batch x (k x inner_steps + k_prime).
    fn checked_maml_iteration_episodes(&self, what: &str) -> Result<u64, FieldError> {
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
    pub fn checked_effective_pretrain_iterations(&self, batch_env_steps: u32) -> Result<u64, FieldError> {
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
    /// Table 1's configurations: preset names or inline configurations ([`TestConfig`]).
    #[serde(default)]
    pub table1_presets: Vec<TestConfig>,
    /// Table 2's maze settings, likewise.
    #[serde(default)]
    pub table2_presets: Vec<TestConfig>,
    /// The maze of the master and evaluate stages: its layout (Maze 1, Maze 2 or a user's grid),
    /// cell size and wall height. Default: the authors' Maze 1 with 2 m cells and 1 m walls.
    /// Left out of the resolved form when it is the default, so that older jobs keep their
    /// digests. h, the maze episode length and the master's updates are in `budget`; the
    /// master's PPO is `hyperparameters.master_ppo`.
    #[serde(default, skip_serializing_if = "MazeSpec::is_default")]
    pub maze: MazeSpec,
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

/// serde_json's nesting limit (arrays and objects in one another) when it parses a job file.
const JSON_NESTING_LIMIT: u32 = 128;

fn err(field: impl Into<String>, reason: impl Into<String>) -> FieldError {
    FieldError::new(field, reason)
}

fn no_duplicates<T: PartialEq + Copy>(field: &str, items: &[T]) -> Result<(), FieldError> {
    for (i, a) in items.iter().enumerate() {
        if items[..i].contains(a) {
            return Err(err(format!("{field}[{i}]"), "is listed twice"));
        }
    }
    Ok(())
}

fn positive(field: &str, v: u32) -> Result<(), FieldError> {
    if v == 0 { Err(err(format!("budget.{field}"), "must be positive")) } else { Ok(()) }
}

fn at_most(field: &str, v: u32, max: u32) -> Result<(), FieldError> {
    if v > max { Err(err(format!("budget.{field}"), format!("{v} is too large (at most {max})"))) } else { Ok(()) }
}

fn learning_rate(field: &str, v: f64) -> Result<(), FieldError> {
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
    pub fn validate(&self) -> Result<(), FieldError> {
        if self.name.len() > MAX_NAME_LEN {
            return Err(err("name", format!("is {} bytes long (at most {MAX_NAME_LEN})", self.name.len())));
        }
        // The name is printed in reports, logs and the CLI's tables, where a newline or an
        // escape sequence would forge or garble lines.
        if let Some(c) = self.name.chars().find(|c| c.is_control()) {
            let reason =
                format!("{:?} holds the control character U+{:04X}; use printable characters", self.name, u32::from(c));
            return Err(err("name", reason));
        }
        if self.description.len() > MAX_DESCRIPTION_LEN {
            return Err(err("description", format!("is too long (at most {MAX_DESCRIPTION_LEN} bytes)")));
        }
        if self.stages.is_empty() {
            return Err(err("stages", "must name at least one stage"));
        }
        no_duplicates("stages", &self.stages)?;
        no_duplicates("skills", &self.skills)?;
        for (field, list) in [("table1_presets", &self.table1_presets), ("table2_presets", &self.table2_presets)] {
            if list.len() > MAX_TEST_CONFIGS {
                return Err(err(field, format!("has {} entries (at most {MAX_TEST_CONFIGS})", list.len())));
            }
            for (i, c) in list.iter().enumerate() {
                c.validate().map_err(|e| crate::shown::test_config_error(field, i, c, e))?;
                if list[..i].iter().any(|d| d.name() == c.name()) {
                    return Err(err(format!("{field}[{i}]"), "is listed twice"));
                }
            }
        }
        no_duplicates("variants", &self.variants)?;
        self.maze.validate().map_err(|e| err(format!("maze.{}", e.field), e.reason))?;
        if let Some(stall) = &self.maze.skill_stall
            && stall.window >= self.budget.skill_horizon
        {
            return Err(err(
                "maze.skill_stall.window",
                format!(
                    "{} is not shorter than a choice (h = {}), so no choice could end early",
                    stall.window, self.budget.skill_horizon
                ),
            ));
        }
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
        self.training_distribution.validate().map_err(crate::shown::distribution_error)?;
        let r = &self.skill_reward;
        for (field, v) in [
            ("ctrl_cost_weight", r.ctrl_cost_weight),
            ("contact_cost_weight", r.contact_cost_weight),
            ("survive_bonus", r.survive_bonus),
            ("drift_weight", r.drift_weight),
        ] {
            if !(v.is_finite() && (0.0..=MAX_REWARD_WEIGHT).contains(&v)) {
                return Err(err(format!("skill_reward.{field}"), format!("{v} is outside 0..={MAX_REWARD_WEIGHT}")));
            }
        }
        self.validate_budget()?;
        self.hyperparameters.validate().map_err(|e| err(format!("hyperparameters.{}", e.path), e.reason))?;
        // Checked arithmetic: refuses a job over MAX_PLANNED_ENV_STEPS, naming the field.
        self.checked_planned_env_steps()?;
        crate::limits::check_maxima(self)?;
        Ok(())
    }

    fn validate_budget(&self) -> Result<(), FieldError> {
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
    pub fn checked_planned_env_steps(&self) -> Result<PlannedSteps, FieldError> {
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
        let fine_tune = |what: &str| -> Result<u64, FieldError> {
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
            // Figure 2 evaluated at every point, or only after the last update.
            let points =
                if self.hyperparameters.meta_test.eval_every_update { u64::from(b.meta_test_updates) + 1 } else { 1 };
            let eval_episodes = mul(b.meta_test_eval_episodes.into(), points, "budget.meta_test_updates", what)?;
            let eval = mul(eval_episodes, ep, "budget.meta_test_eval_episodes", what)?;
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
    pub fn from_json(text: &str) -> Result<JobSpec, FieldError> {
        let de = &mut serde_json::Deserializer::from_str(text);
        let spec: JobSpec = serde_path_to_error::deserialize(de).map_err(|e| {
            // The path names the field (`table1_presets[2].ankle_scale`); "." is the whole job.
            let path = e.path().to_string();
            let reason = e.into_inner().to_string();
            // serde_json stops at 128 levels; the path then runs 127 levels deep
            // (`table1_presets[0][0]...`) and the reason is the parser's: name the job's field
            // the nesting is in, and the limit.
            if reason.starts_with("recursion limit exceeded") {
                let field = path.split(['[', '.']).next().filter(|f| !f.is_empty()).unwrap_or("job");
                return err(
                    field,
                    format!(
                        "nested more than {JSON_NESTING_LIMIT} levels deep, past the job file parser's limit ({reason})"
                    ),
                );
            }
            err(if path == "." { "job".to_owned() } else { path }, reason)
        })?;
        spec.validate()?;
        Ok(spec)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_name_with_a_control_character_is_refused_naming_the_field() {
        let mut spec = JobSpec::from_json(crate::PRESETS[0].1).unwrap();
        for bad in ["a\nb", "tab\there", "bell\u{7}", "esc\u{1b}[31m", "del\u{7f}", "c1\u{85}"] {
            spec.name = bad.into();
            let e = spec.validate().unwrap_err();
            assert_eq!(e.field, "name", "{bad:?}");
            assert!(e.reason.contains("control character U+"), "{bad:?}: {}", e.reason);
        }
        // Printable text of any script is a name.
        for good in ["quick run", "Läufe 2", "実験", "a\u{200d}b"] {
            spec.name = good.into();
            assert_eq!(spec.validate(), Ok(()), "{good:?}");
        }
    }
}
