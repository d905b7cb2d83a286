//! The cost bound of a job: a documented maximum for every hyperparameter that scales memory
//! or compute ([`check_maxima`], part of [`JobSpec::validate`]), and an estimate of a job's
//! peak memory and total compute ([`estimate`]) that the coordinator checks against the
//! [`CostLimits`] of its configuration before it accepts the job ([`check_cost`]).
//!
//! Why both: the maxima refuse a single absurd value (a layer of 10^8 units, 10^9 epochs)
//! with the field's own bound; the estimate refuses the product of several values that are
//! each in range (four 4096-wide layers trained over a meta-batch of 500 tasks). A Rust
//! process aborts when an allocation fails, so a unit that does not fit cannot be caught where
//! it runs: it has to be refused before it is accepted.
//!
//! The estimate is coarse and errs high: every number an `f64`, every buffer of a unit alive
//! at once, the units of a job that may run together all at their peak. It is meant to tell
//! a job that needs gigabytes from one that needs terabytes, not to predict a measured peak.

use metahrl_core::layout::{ACT_DIM, MASTER_OBS_DIM, N_SKILLS, SKILL_OBS_DIM};
use metahrl_learner::Hyperparameters;

use crate::{FieldError, JobSpec, Stage, Variant};

/// Most hidden layers of any network (the paper: 3).
pub const MAX_HIDDEN_LAYERS: usize = 8;
/// Widest hidden layer of any network (the paper: 64).
pub const MAX_HIDDEN_WIDTH: usize = 4096;
/// Most PPO epochs over one batch (the paper: 10).
pub const MAX_UPDATE_EPOCHS: usize = 100;
/// Largest PPO minibatch (samples; the default 64). A minibatch larger than the batch is the
/// batch, so this only bounds the activations kept for one gradient step.
pub const MAX_MINIBATCH_SIZE: usize = 1_000_000;
/// Largest PPO batch in env steps (`batch_env_steps`; 0 means whole episodes).
pub const MAX_BATCH_ENV_STEPS: u32 = 10_000_000;
/// Most outer epochs of one MAML meta-iteration (ProMP: 5; our default 10).
pub const MAX_OUTER_STEPS: usize = 100;
/// Most task groups of one MAML outer epoch (at most one per task is used).
pub const MAX_OUTER_MINIBATCHES: usize = 10_000;
/// Most inner gradient steps of MAML (the paper: 1): each keeps its own adapted parameters
/// and Hessian-vector buffers per task.
pub const MAX_INNER_STEPS: u32 = 10;
/// Most meta-test (and fine-tuning) updates (the paper: 4): Figure 2 has a point per update.
pub const MAX_META_TEST_UPDATES: u32 = 1_000;

/// Default [`CostLimits::max_memory_bytes`]: 8 GiB, a third of the 24 GiB machine this
/// service is sized for; the paper preset's estimate is 3.5 GiB with two units at once.
pub const DEFAULT_MAX_MEMORY_BYTES: u64 = 8 << 30;
/// Default [`CostLimits::max_compute_flop`]: 1e17 floating-point operations, about seven times
/// the paper preset's estimate (1.4e16, a run of about 73 hours on 2 cores).
pub const DEFAULT_MAX_COMPUTE_FLOP: f64 = 1e17;

/// Assumed cost of one simulated env step (MuJoCo's Ant with contacts), in flop.
const SIM_FLOP_PER_STEP: f64 = 1e6;
/// Per-task meta-gradients run on the cores in parallel; the estimate assumes this many at once.
const ASSUMED_THREADS: f64 = 4.0;
/// Bytes per stored sample beyond the observation and action: reward, done, log-probability,
/// value, advantage, return, in `f32` on the wire and `f64` in the learner.
const SAMPLE_EXTRA: f64 = 6.0;

/// What a coordinator accepts: a job's estimated peak memory and total compute.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CostLimits {
    /// Largest estimated peak memory of a job (bytes), all its concurrent units together.
    pub max_memory_bytes: u64,
    /// Largest estimated compute of a job (flop), simulation and learning.
    pub max_compute_flop: f64,
    /// Units of a job that run at once (the coordinator's `concurrent_units`).
    pub concurrent_units: usize,
}

impl Default for CostLimits {
    fn default() -> Self {
        CostLimits {
            max_memory_bytes: DEFAULT_MAX_MEMORY_BYTES,
            max_compute_flop: DEFAULT_MAX_COMPUTE_FLOP,
            concurrent_units: 2,
        }
    }
}

/// A job's estimated cost.
#[derive(Debug, Clone, PartialEq)]
pub struct Cost {
    /// Peak memory of the largest unit (bytes) and the field that drives it.
    pub unit_peak_bytes: f64,
    pub memory_field: &'static str,
    /// The whole job's compute (flop) and the field that drives it.
    pub compute_flop: f64,
    pub compute_field: &'static str,
}

impl Cost {
    /// Peak memory of the job when `concurrent` units run at once, all at the largest peak.
    pub fn peak_bytes(&self, concurrent: usize) -> f64 {
        self.unit_peak_bytes * concurrent.max(1) as f64
    }
}

fn err(field: impl Into<String>, reason: impl Into<String>) -> FieldError {
    FieldError::new(field, reason)
}

fn at_most_usize(field: &str, v: usize, max: usize) -> Result<(), FieldError> {
    if v > max { Err(err(field, format!("{v} is too large (at most {max})"))) } else { Ok(()) }
}

fn check_hidden(field: &str, hidden: &[usize]) -> Result<(), FieldError> {
    if hidden.len() > MAX_HIDDEN_LAYERS {
        return Err(err(field, format!("has {} layers (at most {MAX_HIDDEN_LAYERS})", hidden.len())));
    }
    for (i, &w) in hidden.iter().enumerate() {
        at_most_usize(&format!("{field}[{i}]"), w, MAX_HIDDEN_WIDTH)?;
    }
    Ok(())
}

/// The documented maxima of every field that scales memory or compute and that the planned
/// size ([`JobSpec::checked_planned_env_steps`]) does not bound. The error names the field
/// and its maximum.
pub fn check_maxima(spec: &JobSpec) -> Result<(), FieldError> {
    let h = &spec.hyperparameters;
    for (name, p) in [("skill_ppo", &h.skill_ppo), ("master_ppo", &h.master_ppo)] {
        check_hidden(&format!("hyperparameters.{name}.hidden"), &p.hidden)?;
        at_most_usize(&format!("hyperparameters.{name}.update_epochs"), p.update_epochs, MAX_UPDATE_EPOCHS)?;
        at_most_usize(&format!("hyperparameters.{name}.minibatch_size"), p.minibatch_size, MAX_MINIBATCH_SIZE)?;
        if p.batch_env_steps > MAX_BATCH_ENV_STEPS {
            return Err(err(
                format!("hyperparameters.{name}.batch_env_steps"),
                format!("{} is too large (at most {MAX_BATCH_ENV_STEPS})", p.batch_env_steps),
            ));
        }
    }
    check_hidden("hyperparameters.maml.hidden", &h.maml.hidden)?;
    at_most_usize("hyperparameters.maml.outer_steps", h.maml.outer_steps, MAX_OUTER_STEPS)?;
    at_most_usize("hyperparameters.maml.outer_minibatches", h.maml.outer_minibatches, MAX_OUTER_MINIBATCHES)?;
    let b = &spec.budget;
    for (field, v, max) in [
        ("budget.inner_steps", b.inner_steps, MAX_INNER_STEPS),
        ("budget.meta_test_updates", b.meta_test_updates, MAX_META_TEST_UPDATES),
    ] {
        if v > max {
            return Err(err(field, format!("{v} is too large (at most {max})")));
        }
    }
    Ok(())
}

/// Parameters of a tanh MLP `input -> hidden... -> output` (weights and biases).
fn mlp_params(input: usize, hidden: &[usize], output: usize) -> f64 {
    let mut sizes = vec![input as f64];
    sizes.extend(hidden.iter().map(|&h| h as f64));
    sizes.push(output as f64);
    sizes.windows(2).map(|w| (w[0] + 1.0) * w[1]).sum()
}

fn width_sum(hidden: &[usize]) -> f64 {
    hidden.iter().map(|&h| h as f64).sum()
}

/// Bytes of one stored sample of an `obs`-dimensional observation and `act`-dimensional
/// action: the `f32` trajectory and the learner's `f64` copy.
fn sample_bytes(obs: usize, act: usize) -> f64 {
    let n = (obs + act) as f64 + SAMPLE_EXTRA;
    n * 4.0 + n * 8.0
}

/// The peak of one unit and what drives it.
struct Peak {
    bytes: f64,
    field: &'static str,
}

fn larger(a: Peak, b: Peak) -> Peak {
    if b.bytes > a.bytes { b } else { a }
}

/// The estimated cost of `spec` (assumes a validated spec: positive counts, maxima held).
pub fn estimate(spec: &JobSpec) -> Cost {
    let b = &spec.budget;
    let h: &Hyperparameters = &spec.hyperparameters;
    let ep = f64::from(b.episode_length);
    let planned = spec.planned_env_steps();
    let second_order = spec.variants.contains(&Variant::SecondOrder);
    // A Hessian-vector product costs about two more passes than a gradient.
    let order_factor = if second_order { 3.0 } else { 1.0 };

    let maml_p = mlp_params(SKILL_OBS_DIM, &h.maml.hidden, ACT_DIM) + ACT_DIM as f64;
    let ppo = &h.skill_ppo;
    let ppo_p =
        mlp_params(SKILL_OBS_DIM, &ppo.hidden, ACT_DIM) + ACT_DIM as f64 + mlp_params(SKILL_OBS_DIM, &ppo.hidden, 1);
    let skill_p = maml_p.max(ppo_p);
    let m = &h.master_ppo;
    let master_p = mlp_params(MASTER_OBS_DIM, &m.hidden, N_SKILLS) + mlp_params(MASTER_OBS_DIM, &m.hidden, 1);
    let skill_sample = sample_bytes(SKILL_OBS_DIM, ACT_DIM);

    let mut peak = Peak { bytes: 0.0, field: "budget" };
    let mut compute: Vec<(f64, &'static str)> = Vec::new();
    let f = |x: u32| f64::from(x);

    if spec.runs(Stage::Skills) {
        // MAML: psi, its Adam moments and meta-gradient; per task the adapted parameters of
        // each inner step, the inner gradient, the Hessian-vector tangent and its meta-gradient.
        let tasks = f(b.meta_batch);
        let per_task = (f(b.k) * f(b.inner_steps) + f(b.k_prime)) * ep;
        let shared = 8.0 * maml_p * 4.0;
        let per_task_params = 8.0 * maml_p * tasks * (f(b.inner_steps) + 3.0);
        let batch = tasks * per_task * skill_sample;
        let activations = ASSUMED_THREADS.min(tasks) * per_task * width_sum(&h.maml.hidden) * 8.0 * 2.0 * order_factor;
        // The per-task copies of the parameters are a product of the network's size and the
        // tasks: they are the network's doing only when it is wider than the paper's by far,
        // otherwise the meta-batch's (524288 tasks of the default network were once refused
        // naming `maml.hidden`, a field the job never set).
        let wide = maml_p > mlp_params(SKILL_OBS_DIM, &[64, 64, 64], ACT_DIM) * 4.0;
        let (of_hidden, of_tasks) =
            if wide { (shared + per_task_params, batch) } else { (shared, per_task_params + batch) };
        let field = if of_hidden >= of_tasks.max(activations) {
            "hyperparameters.maml.hidden"
        } else if of_tasks >= activations {
            "budget.meta_batch"
        } else {
            "budget.k_prime"
        };
        peak = larger(peak, Peak { bytes: shared + per_task_params + batch + activations, field });
        // PPO of the baseline: actor and critic, gradients and Adam moments, one batch, one
        // minibatch's activations.
        let samples = b.pretrain_batch_env_steps(ppo.batch_env_steps) as f64;
        let params = 8.0 * ppo_p * 4.0;
        let batch = samples * skill_sample;
        let activations = (ppo.minibatch_size as f64).min(samples) * width_sum(&ppo.hidden) * 8.0 * 2.0 * 2.0;
        let field = if params >= batch.max(activations) {
            "hyperparameters.skill_ppo.hidden"
        } else if batch >= activations {
            if ppo.batch_env_steps > 0 {
                "hyperparameters.skill_ppo.batch_env_steps"
            } else {
                "budget.pretrain_episodes_per_update"
            }
        } else {
            "hyperparameters.skill_ppo.minibatch_size"
        };
        peak = larger(peak, Peak { bytes: params + batch + activations, field });

        let maml_steps = b.maml_iteration_env_steps() as f64
            * f(b.meta_iterations)
            * spec.variants.len() as f64
            * spec.skills.len() as f64;
        let pretrain_steps = (planned.skills as f64 - maml_steps).max(0.0);
        // Acting, then per outer epoch a meta-gradient over every sample; and PPO's epochs.
        let maml_learn = 2.0 * maml_p + 6.0 * maml_p * order_factor * (1.0 + h.maml.outer_steps as f64);
        let ppo_learn = 2.0 * ppo_p + 6.0 * ppo_p * ppo.update_epochs as f64;
        let maml_flop = maml_steps * (SIM_FLOP_PER_STEP + maml_learn);
        let pretrain_flop = pretrain_steps * (SIM_FLOP_PER_STEP + ppo_learn);
        let maml_field = if maml_learn > SIM_FLOP_PER_STEP {
            if maml_p > mlp_params(SKILL_OBS_DIM, &[64, 64, 64], ACT_DIM) * 4.0 {
                "hyperparameters.maml.hidden"
            } else {
                "hyperparameters.maml.outer_steps"
            }
        } else {
            "budget.meta_iterations"
        };
        let ppo_field = if ppo_learn > SIM_FLOP_PER_STEP {
            if ppo.update_epochs > 10 {
                "hyperparameters.skill_ppo.update_epochs"
            } else {
                "hyperparameters.skill_ppo.hidden"
            }
        } else if b.pretrain_iterations > 0 {
            "budget.pretrain_iterations"
        } else {
            "budget.meta_iterations"
        };
        compute.push((maml_flop, maml_field));
        compute.push((pretrain_flop, ppo_field));
    }
    if spec.runs(Stage::MetaTest) {
        let samples = f(b.meta_test_episodes_per_update.max(b.meta_test_eval_episodes)) * ep;
        let bytes = 8.0 * skill_p * 4.0 + samples * skill_sample;
        peak = larger(peak, Peak { bytes, field: "budget.meta_test_eval_episodes" });
        compute
            .push((planned.meta_test as f64 * (SIM_FLOP_PER_STEP + 8.0 * skill_p), "budget.meta_test_eval_episodes"));
    }
    // A choice lasts h env steps, or as few as the stall window where choices end on a stall.
    let shortest_choice = f(spec.maze.skill_stall.map_or(b.skill_horizon, |s| s.window.min(b.skill_horizon)));
    let decisions_per_episode = (f(b.maze_episode_length) / shortest_choice).ceil();
    let master_sample = sample_bytes(MASTER_OBS_DIM, 1);
    if spec.runs(Stage::Master) {
        // The fine-tuning of four skills, then PPO over the frozen skills.
        let decisions = f(b.master_episodes_per_update) * decisions_per_episode;
        let fine_tune = f(b.meta_test_episodes_per_update) * ep * skill_sample;
        let activations = (m.minibatch_size as f64).min(decisions) * width_sum(&m.hidden) * 8.0 * 4.0;
        let params = 8.0 * (master_p * 4.0 + N_SKILLS as f64 * skill_p);
        let batch = decisions * master_sample + fine_tune;
        let field = if params >= batch.max(activations) {
            "hyperparameters.master_ppo.hidden"
        } else if batch >= activations {
            "budget.master_episodes_per_update"
        } else {
            "hyperparameters.master_ppo.minibatch_size"
        };
        peak = larger(peak, Peak { bytes: params + batch + activations, field });
        let per_step = SIM_FLOP_PER_STEP
            + 2.0 * skill_p
            + (2.0 * master_p + 6.0 * master_p * m.update_epochs as f64) / shortest_choice;
        let field = if m.update_epochs > 10 {
            "hyperparameters.master_ppo.update_epochs"
        } else if per_step > 2.0 * SIM_FLOP_PER_STEP {
            "hyperparameters.master_ppo.hidden"
        } else {
            "budget.master_iterations"
        };
        compute.push((planned.master as f64 * per_step, field));
    }
    if spec.runs(Stage::Evaluate) {
        let per_step = SIM_FLOP_PER_STEP + 2.0 * skill_p + 2.0 * master_p / shortest_choice;
        compute.push((planned.evaluate as f64 * per_step, "budget.eval_episodes"));
    }
    let compute_flop = compute.iter().map(|(c, _)| c).sum();
    let compute_field = compute.iter().max_by(|a, b| a.0.total_cmp(&b.0)).map_or("budget", |(_, field)| field);
    Cost { unit_peak_bytes: peak.bytes, memory_field: peak.field, compute_flop, compute_field }
}

/// Human-readable bytes (GiB above 1 GiB, MiB otherwise).
fn bytes(v: f64) -> String {
    const GIB: f64 = (1u64 << 30) as f64;
    if v >= GIB { format!("{:.1} GiB", v / GIB) } else { format!("{:.1} MiB", v / (1u64 << 20) as f64) }
}

/// Refuses a job whose estimated peak memory or compute exceeds `limits`; the error names the
/// field that drives the estimate, the estimate and the coordinator's limit.
pub fn check_cost(spec: &JobSpec, limits: &CostLimits) -> Result<Cost, FieldError> {
    let cost = estimate(spec);
    let concurrent = limits.concurrent_units.max(1);
    let peak = cost.peak_bytes(concurrent);
    if peak.is_nan() || peak > limits.max_memory_bytes as f64 {
        return Err(err(
            cost.memory_field,
            format!(
                "makes the job's estimated peak memory {} ({} units at once, {} each), over the coordinator's \
                 limit max_job_memory_bytes = {} ({})",
                bytes(peak),
                concurrent,
                bytes(cost.unit_peak_bytes),
                limits.max_memory_bytes,
                bytes(limits.max_memory_bytes as f64),
            ),
        ));
    }
    if cost.compute_flop.is_nan() || cost.compute_flop > limits.max_compute_flop {
        return Err(err(
            cost.compute_field,
            format!(
                "makes the job's estimated compute {:.2e} flop, over the coordinator's limit max_job_compute_flop = {:.2e}",
                cost.compute_flop, limits.max_compute_flop,
            ),
        ));
    }
    Ok(cost)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::builtin_preset;

    fn with_patch(patch: serde_json::Value) -> JobSpec {
        let mut spec = builtin_preset("quick").expect("the quick preset is valid");
        spec.hyperparameters = Hyperparameters::from_patch(&patch).expect("the patch parses");
        spec
    }

    /// The poison jobs of the adversarial round: each was accepted and then exhausted the
    /// coordinator's memory or would never have finished.
    #[test]
    fn absurd_hyperparameters_are_refused_naming_the_field_and_its_maximum() {
        let cases = [
            (serde_json::json!({"maml": {"hidden": [100_000_000]}}), "hyperparameters.maml.hidden[0]", "4096"),
            (serde_json::json!({"maml": {"hidden": vec![64; 2000]}}), "hyperparameters.maml.hidden", "at most 8"),
            (
                serde_json::json!({"skill_ppo": {"update_epochs": 1_000_000_000u64}}),
                "hyperparameters.skill_ppo.update_epochs",
                "100",
            ),
            (
                serde_json::json!({"maml": {"outer_steps": 1_000_000_000_000u64}}),
                "hyperparameters.maml.outer_steps",
                "100",
            ),
            (
                serde_json::json!({"master_ppo": {"minibatch_size": 1u64 << 40}}),
                "hyperparameters.master_ppo.minibatch_size",
                "1000000",
            ),
            (
                serde_json::json!({"skill_ppo": {"batch_env_steps": 4_000_000_000u64}}),
                "hyperparameters.skill_ppo.batch_env_steps",
                "10000000",
            ),
        ];
        for (patch, field, limit) in cases {
            let e = with_patch(patch.clone()).validate().expect_err("must be refused");
            assert_eq!(e.field, field, "{patch}: {e}");
            assert!(e.reason.contains(limit), "{patch}: {e}");
        }
        let mut spec = builtin_preset("quick").unwrap();
        spec.budget.inner_steps = 1000;
        assert_eq!(spec.validate().unwrap_err().field, "budget.inner_steps");
    }

    /// Values each within its maximum can still multiply into a job that does not fit.
    #[test]
    fn the_estimate_refuses_what_the_maxima_let_through_naming_the_field_and_the_limit() {
        let wide = with_patch(serde_json::json!({"maml": {"hidden": [4096, 4096, 4096, 4096]}}));
        wide.validate().expect("each value is within its maximum");
        let e = check_cost(&wide, &CostLimits::default()).expect_err("tens of GiB of parameters");
        assert_eq!(e.field, "hyperparameters.maml.hidden", "{e}");
        assert!(e.reason.contains("max_job_memory_bytes = 8589934592"), "{e}");

        let mut tasks = builtin_preset("quick").unwrap();
        tasks.budget.meta_batch = 100_000;
        tasks.validate().expect("within the planned-size cap");
        let e = check_cost(&tasks, &CostLimits::default()).expect_err("a batch of 2e8 samples");
        assert_eq!(e.field, "budget.meta_batch", "{e}");

        let mut epochs = with_patch(serde_json::json!({"skill_ppo": {"update_epochs": 100, "hidden": [4096, 4096]}}));
        epochs.budget.pretrain_iterations = 100_000;
        epochs.validate().unwrap();
        let big = CostLimits { max_memory_bytes: u64::MAX, ..CostLimits::default() };
        let e = check_cost(&epochs, &big).expect_err("1e19 flop");
        assert!(e.reason.contains("max_job_compute_flop"), "{e}");
        assert!(e.field.starts_with("hyperparameters.skill_ppo."), "{e}");

        // Many tasks of the default network: the per-task copies of its parameters dominate,
        // and the field that makes them many is the meta-batch, not the network the job never set.
        let mut many = builtin_preset("quick").unwrap();
        many.budget.meta_batch = 524_288;
        many.budget.k = 2;
        // Short episodes: the tasks' samples weigh less than their copies of the parameters.
        many.budget.episode_length = 100;
        many.validate().expect("within the planned-size cap");
        let e = check_cost(&many, &CostLimits::default()).expect_err("hundreds of GiB");
        assert_eq!(e.field, "budget.meta_batch", "{e}");

        // A tighter coordinator refuses what the default accepts, and says its own limit.
        let quick = builtin_preset("quick").unwrap();
        let tight = CostLimits { max_memory_bytes: 1 << 20, ..CostLimits::default() };
        assert!(check_cost(&quick, &tight).unwrap_err().reason.contains("= 1048576 (1.0 MiB)"));
    }

    /// Every built-in preset and the deploy job fit the default limits with room to spare.
    #[test]
    fn the_presets_fit_the_default_limits() {
        for (name, _) in crate::PRESETS {
            let spec = builtin_preset(name).unwrap();
            let cost = check_cost(&spec, &CostLimits::default()).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(cost.peak_bytes(2) < DEFAULT_MAX_MEMORY_BYTES as f64 / 2.0, "{name}: {cost:?}");
            assert!(cost.compute_flop < DEFAULT_MAX_COMPUTE_FLOP / 4.0, "{name}: {cost:?}");
        }
    }
}
