//! `metahrl bench learn`: does the learning core learn to walk? Trains a skill from scratch for
//! a fixed budget of env steps, by PPO and by MAML, under a job's reward, distribution and
//! hyperparameters, and reports what a reader of a PPO run looks at: the evaluation velocity
//! of the final policy along and across its direction (50 episodes), the training return's
//! peak and end, and the first and last tenths of approx_kl, clip fraction and entropy.
//!
//! Tenths: the updates of a run split into ten contiguous groups; a tenth's figure is the mean
//! of its updates. "Peak return" is the best tenth, "final return" the last one, so neither is
//! one lucky batch.

use std::time::Instant;

use metahrl_actor::eval::{SkillEval, evaluate_skill};
use metahrl_core::config::TrainingDistribution;
use metahrl_core::layout::{ACT_DIM, SKILL_OBS_DIM};
use metahrl_core::policy::Head;
use metahrl_core::rng::{Rng, derive_seed};
use metahrl_core::task::{PolicyBundle, SkillRewardOptions, TaskKind};
use metahrl_core::{EnvConfig, SkillDirection};
use metahrl_learner::{Maml, MamlConfig, Ppo, PpoConfig};
use metahrl_trainer::sampler::{AntEnv, LocalSampler};
use serde::Serialize;

#[derive(Debug, thiserror::Error)]
#[error("bench learn: {0}")]
pub struct LearnError(String);

fn err(e: impl std::fmt::Display) -> LearnError {
    LearnError(e.to_string())
}

/// What is trained, where, and how it is judged.
#[derive(Debug, Clone)]
pub struct LearnSetup {
    pub skill: SkillDirection,
    pub reward: SkillRewardOptions,
    /// The body and floor of each episode.
    pub configs: Configs,
    pub episode_length: u32,
    /// Where training episodes start (the job's `hyperparameters.skill_start`); the evaluation
    /// starts from the reset pose.
    pub start: metahrl_core::task::SkillStart,
    /// Training episodes that start where a frozen skill left the ant (`--takeover-fraction`);
    /// the evaluation starts from the reset pose.
    pub takeover: Option<std::sync::Arc<metahrl_core::task::Takeover>>,
    /// Walls around the training episodes and their prefixes (`--corridor-cells`); the
    /// evaluation is on the open floor.
    pub arena: Option<metahrl_core::maze::MazeSpec>,
    pub seed: u64,
    pub eval_episodes: u32,
    pub threads: usize,
}

/// A corridor along `skill` for its training episodes: `cells` free cells of `cell_size` ahead
/// of the start cell, one cell wide (walls half a cell to either side), closed by a wall one
/// half-cell behind the start and open at the far end. A prefix skill that walks across the
/// direction meets a side wall, as at a corner of the maze, and one that walks against it meets
/// the end wall, as in a dead end.
pub fn corridor(skill: SkillDirection, cells: usize, cell_size: f64, wall_height: f64) -> metahrl_core::maze::MazeSpec {
    let n = cells.max(1);
    let walls = vec!["1"; n + 2].join(" ");
    let mut free = vec!["1", "r"];
    free.extend(std::iter::repeat_n("0", n - 1));
    free.push("g");
    let (along_x, forward) = match skill {
        SkillDirection::PlusX => (true, true),
        SkillDirection::MinusX => (true, false),
        SkillDirection::PlusY => (false, true),
        SkillDirection::MinusY => (false, false),
    };
    if !forward {
        free.reverse();
    }
    // Rows run along x, the first at the lowest y: along x the corridor is one row between two
    // rows of wall; along y it is one column between two columns of wall.
    let rows = if along_x {
        vec![walls.clone(), free.join(" "), walls]
    } else {
        free.iter().map(|c| format!("1 {c} 1")).collect()
    };
    metahrl_core::maze::MazeSpec {
        layout: metahrl_core::maze::MazeLayout::Grid(rows),
        cell_size,
        wall_height,
        skill_stall: None,
    }
}

/// Where an episode's body and floor come from.
#[derive(Debug, Clone)]
pub enum Configs {
    /// The nominal ant on the nominal floor.
    Nominal,
    /// A new draw from the distribution for every episode (the job's training distribution).
    Drawn(TrainingDistribution),
    /// One configuration throughout: a test preset, where `bench adapt` measures what the
    /// meta-test's updates gain on it (each of its `--configs` is then an independent
    /// adaptation on the same body and floor).
    Fixed(EnvConfig),
}

impl LearnSetup {
    fn config(&self, seed: u64) -> EnvConfig {
        match &self.configs {
            Configs::Nominal => EnvConfig::default(),
            Configs::Drawn(d) => d.sample(&mut Rng::new(seed)),
            Configs::Fixed(c) => *c,
        }
    }

    fn env(&self, seed: u64) -> AntEnv {
        AntEnv {
            config: self.config(seed),
            kind: TaskKind::Skill {
                direction: self.skill,
                reward: self.reward,
                start: self.start,
                takeover: self.takeover.clone(),
                arena: self.arena.clone(),
            },
            max_episode_steps: self.episode_length,
        }
    }

    /// The final policy's evaluation: configurations and noise from a stream training never used.
    fn evaluate(&self, bundle: &PolicyBundle, deterministic: bool) -> Result<SkillEval, LearnError> {
        let eval_seed = derive_seed(self.seed, &[0xe7a1]);
        evaluate_skill(
            bundle,
            self.skill,
            self.reward,
            |e| self.config(derive_seed(eval_seed, &[1, e])),
            self.eval_episodes,
            self.episode_length,
            eval_seed,
            deterministic,
        )
        .map_err(err)
    }
}

/// One row of a training curve: the update's metrics by name.
#[derive(Debug, Clone, Serialize)]
pub struct CurveRow {
    pub iteration: u64,
    pub env_steps: u64,
    pub metrics: Vec<(String, f64)>,
}

/// Tenths of a metric over a run's updates (NaN where a tenth has no value).
fn tenths(rows: &[CurveRow], key: &str) -> Vec<f64> {
    let vals: Vec<Option<f64>> =
        rows.iter().map(|r| r.metrics.iter().find(|(k, _)| k == key).map(|&(_, v)| v)).collect();
    let n = vals.len();
    (0..10)
        .map(|t| {
            let (a, b) = (t * n / 10, ((t + 1) * n / 10).max(t * n / 10 + 1).min(n));
            let xs: Vec<f64> = vals.get(a..b).unwrap_or(&[]).iter().flatten().copied().collect();
            if xs.is_empty() { f64::NAN } else { xs.iter().sum::<f64>() / xs.len() as f64 }
        })
        .collect()
}

fn max_finite(v: &[f64]) -> f64 {
    v.iter().copied().filter(|x| x.is_finite()).fold(f64::NAN, f64::max)
}

/// The tenth-figures every report carries, from a run's curve.
#[derive(Debug, Clone, Serialize)]
pub struct Tenths {
    pub return_tenths: Vec<f64>,
    pub peak_return: f64,
    pub final_return: f64,
    pub approx_kl_first_tenth: f64,
    pub approx_kl_last_tenth: f64,
    pub approx_kl_max_tenth: f64,
    pub clip_frac_first_tenth: f64,
    pub clip_frac_last_tenth: f64,
    pub entropy_first_tenth: f64,
    pub entropy_last_tenth: f64,
    pub episode_length_first_tenth: f64,
    pub episode_length_last_tenth: f64,
}

impl Tenths {
    fn of(rows: &[CurveRow], ret: &str, kl: &str, clip: &str, ent: &str, len: &str) -> Tenths {
        let r = tenths(rows, ret);
        let k = tenths(rows, kl);
        let c = tenths(rows, clip);
        let e = tenths(rows, ent);
        let l = tenths(rows, len);
        Tenths {
            peak_return: max_finite(&r),
            final_return: r[9],
            approx_kl_first_tenth: k[0],
            approx_kl_last_tenth: k[9],
            approx_kl_max_tenth: max_finite(&k),
            clip_frac_first_tenth: c[0],
            clip_frac_last_tenth: c[9],
            entropy_first_tenth: e[0],
            entropy_last_tenth: e[9],
            episode_length_first_tenth: l[0],
            episode_length_last_tenth: l[9],
            return_tenths: r,
        }
    }
}

/// A PPO run's report.
#[derive(Debug, Clone, Serialize)]
pub struct PpoLearn {
    pub eval_forward_velocity_m_s: f64,
    pub eval_perp_velocity_m_s: f64,
    pub eval: SkillEval,
    pub eval_deterministic: SkillEval,
    #[serde(flatten)]
    pub tenths: Tenths,
    pub explained_variance_last_tenth: f64,
    pub updates: u64,
    pub env_steps: u64,
    pub wall_s: f64,
    pub config: PpoConfig,
    #[serde(skip)]
    pub policy: Option<PolicyBundle>,
    #[serde(skip)]
    pub curve: Vec<CurveRow>,
}

/// Trains PPO from scratch (or from `warm_start`'s policy and critic) for at least `env_steps`
/// env steps, then evaluates.
pub fn train_ppo(
    setup: &LearnSetup,
    mut cfg: PpoConfig,
    env_steps: u64,
    warm_start: Option<&PolicyBundle>,
    mut on_update: impl FnMut(&CurveRow),
) -> Result<PpoLearn, LearnError> {
    let started = Instant::now();
    cfg.seed = setup.seed;
    let batch = cfg.rollouts_per_update as u64 * u64::from(setup.episode_length);
    if cfg.total_updates == 0 {
        cfg.total_updates = env_steps.div_ceil(batch.max(1));
    }
    let mut ppo = Ppo::<f32>::new(cfg.clone(), SKILL_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM }).map_err(err)?;
    if let Some(init) = warm_start {
        ppo.warm_start(init).map_err(err)?;
    }
    let mut sampler = LocalSampler::new(setup.threads);
    let envs = |seed: u64| setup.env(seed);
    let mut curve = Vec::new();
    while sampler.env_steps < env_steps {
        let m = ppo.step(&mut sampler, &envs).map_err(err)?;
        let row = CurveRow {
            iteration: ppo.iteration,
            env_steps: sampler.env_steps,
            metrics: m.named().into_iter().map(|(k, v)| (k.to_owned(), v)).collect(),
        };
        on_update(&row);
        curve.push(row);
    }
    let bundle = ppo.bundle();
    let eval = setup.evaluate(&bundle, false)?;
    let eval_deterministic = setup.evaluate(&bundle, true)?;
    let t = Tenths::of(
        &curve,
        "charts/episodic_return",
        "losses/approx_kl",
        "losses/clip_frac",
        "losses/entropy",
        "charts/episodic_length",
    );
    Ok(PpoLearn {
        eval_forward_velocity_m_s: eval.forward_velocity_m_s,
        eval_perp_velocity_m_s: eval.perp_velocity_m_s,
        eval,
        eval_deterministic,
        tenths: t,
        explained_variance_last_tenth: tenths(&curve, "losses/explained_variance")[9],
        updates: ppo.iteration,
        env_steps: sampler.env_steps,
        wall_s: started.elapsed().as_secs_f64(),
        config: cfg,
        policy: Some(bundle),
        curve,
    })
}

/// A MAML run's report.
#[derive(Debug, Clone, Serialize)]
pub struct MamlLearn {
    /// The meta-learned initialisation, evaluated as it is on the same configurations and
    /// with the same episode seeds as after adaptation (a paired comparison).
    pub eval_forward_velocity_before_adaptation_m_s: f64,
    /// After the inner step (Algorithm 1's alpha and K) on each evaluation configuration.
    pub eval_forward_velocity_after_adaptation_m_s: f64,
    pub eval_perp_velocity_after_adaptation_m_s: f64,
    /// Paired over the evaluation configurations: after - before, mean and standard error.
    pub eval_adaptation_gain_return: f64,
    pub eval_adaptation_gain_return_se: f64,
    pub eval_adaptation_gain_forward_m_s: f64,
    /// Mean KL of the adaptation step from psi, on its own samples, at evaluation.
    pub eval_adaptation_step_kl: f64,
    pub eval_before: SkillEval,
    pub eval_after: SkillEval,
    /// psi on `eval_episodes` configurations of their own, one episode each (as PPO's).
    pub eval_init: SkillEval,
    pub pre_adaptation_return_first_tenth: f64,
    pub pre_adaptation_return_last_tenth: f64,
    pub post_adaptation_return_first_tenth: f64,
    pub post_adaptation_return_last_tenth: f64,
    /// Post - pre adaptation return per meta-iteration over the last tenth: mean and standard
    /// error (the iterations' tasks are independent draws, so the error is honest).
    pub adaptation_gain_last_tenth: f64,
    pub adaptation_gain_last_tenth_se: f64,
    /// The inner step's KL from psi (`adaptation/inner_kl`), first and last tenth.
    pub adaptation_kl_first_tenth: f64,
    pub adaptation_kl_last_tenth: f64,
    /// Rules that size their steps: the first step's closed-form KL (`adaptation/inner_kl_exact`,
    /// KL-normalised) and learning rate (`adaptation/inner_lr`), first and last tenth; NaN
    /// (null) for the vanilla step, which reports neither.
    pub adaptation_kl_exact_first_tenth: f64,
    pub adaptation_kl_exact_last_tenth: f64,
    pub adaptation_lr_first_tenth: f64,
    pub adaptation_lr_last_tenth: f64,
    pub approx_kl_first_tenth: f64,
    pub approx_kl_last_tenth: f64,
    pub approx_kl_max_tenth: f64,
    pub clip_frac_last_tenth: f64,
    pub log_std_last_tenth: f64,
    pub iterations: u64,
    pub env_steps: u64,
    pub wall_s: f64,
    pub config: MamlConfig,
    #[serde(skip)]
    pub policy: Option<PolicyBundle>,
    #[serde(skip)]
    pub curve: Vec<CurveRow>,
}

/// Meta-trains MAML from scratch (or from `warm_start`'s policy) for at least `env_steps`, then evaluates the initialisation
/// before and after one adaptation (`meta_test_cfg` on `adapt_configs` fresh configurations).
pub fn train_maml(
    setup: &LearnSetup,
    mut cfg: MamlConfig,
    env_steps: u64,
    meta_test_cfg: metahrl_learner::MetaTestConfig,
    adapt_configs: u32,
    warm_start: Option<&PolicyBundle>,
    mut on_update: impl FnMut(&CurveRow),
) -> Result<MamlLearn, LearnError> {
    let started = Instant::now();
    cfg.seed = setup.seed;
    let mut maml = Maml::<f32>::new(cfg.clone(), SKILL_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM }).map_err(err)?;
    if let Some(init) = warm_start {
        maml.warm_start(init).map_err(err)?;
    }
    let mut sampler = LocalSampler::new(setup.threads);
    let envs = |seed: u64| setup.env(seed);
    let mut curve = Vec::new();
    while sampler.env_steps < env_steps {
        let m = maml.step(&mut sampler, &envs).map_err(err)?;
        let row = CurveRow {
            iteration: maml.iteration,
            env_steps: sampler.env_steps,
            metrics: m.named().into_iter().map(|(k, v)| (k.to_owned(), v)).collect(),
        };
        on_update(&row);
        curve.push(row);
    }
    let init = maml.bundle();
    let eval_init = setup.evaluate(&init, false)?;
    let paired = paired_adaptation(setup, &mut sampler, &init, &meta_test_cfg, adapt_configs)?;
    let (eval_before, eval_after) = (pool_evals(&paired.before), pool_evals(&paired.after));
    let pre = tenths(&curve, "charts/pre_adaptation_return");
    let post = tenths(&curve, "charts/post_adaptation_return");
    let kl = tenths(&curve, "losses/approx_kl");
    let inner_kl = tenths(&curve, "adaptation/inner_kl");
    let inner_kl_exact = tenths(&curve, "adaptation/inner_kl_exact");
    let inner_lr = tenths(&curve, "adaptation/inner_lr");
    let (gain, gain_se) = mean_and_se(&last_tenth_gains(&curve));
    let (gain_return, gain_return_se) = paired.gain(|e| e.return_mean);
    Ok(MamlLearn {
        eval_forward_velocity_before_adaptation_m_s: eval_before.forward_velocity_m_s,
        eval_forward_velocity_after_adaptation_m_s: eval_after.forward_velocity_m_s,
        eval_perp_velocity_after_adaptation_m_s: eval_after.perp_velocity_m_s,
        eval_adaptation_gain_return: gain_return,
        eval_adaptation_gain_return_se: gain_return_se,
        eval_adaptation_gain_forward_m_s: paired.gain(|e| e.forward_velocity_m_s).0,
        eval_adaptation_step_kl: paired.mean_step_kl(),
        eval_before,
        eval_after,
        eval_init,
        pre_adaptation_return_first_tenth: pre[0],
        pre_adaptation_return_last_tenth: pre[9],
        post_adaptation_return_first_tenth: post[0],
        post_adaptation_return_last_tenth: post[9],
        adaptation_gain_last_tenth: gain,
        adaptation_gain_last_tenth_se: gain_se,
        adaptation_kl_first_tenth: inner_kl[0],
        adaptation_kl_last_tenth: inner_kl[9],
        adaptation_kl_exact_first_tenth: inner_kl_exact[0],
        adaptation_kl_exact_last_tenth: inner_kl_exact[9],
        adaptation_lr_first_tenth: inner_lr[0],
        adaptation_lr_last_tenth: inner_lr[9],
        approx_kl_first_tenth: kl[0],
        approx_kl_last_tenth: kl[9],
        approx_kl_max_tenth: max_finite(&kl),
        clip_frac_last_tenth: tenths(&curve, "losses/clip_frac")[9],
        log_std_last_tenth: tenths(&curve, "charts/log_std_mean")[9],
        iterations: maml.iteration,
        env_steps: sampler.env_steps,
        wall_s: started.elapsed().as_secs_f64(),
        config: cfg,
        policy: Some(init),
        curve,
    })
}

/// One inner step (or `mt.updates` of them) on each of several new configurations, and the
/// evaluation of the policy before and after it on each, with the same episode seeds.
#[derive(Debug, Clone)]
pub struct PairedAdaptation {
    pub before: Vec<SkillEval>,
    pub after: Vec<SkillEval>,
    /// Per configuration: the mean over updates of the step's KL from the policy that sampled it.
    pub step_kl: Vec<f64>,
    /// Per configuration: the mean over updates of the step's closed-form KL over its batch's
    /// states (what the KL-normalised rule sets to its target) and of its learning rate.
    pub step_kl_exact: Vec<f64>,
    pub step_lr: Vec<f64>,
}

impl PairedAdaptation {
    /// The step's KL, averaged over configurations.
    pub fn mean_step_kl(&self) -> f64 {
        self.step_kl.iter().sum::<f64>() / self.step_kl.len().max(1) as f64
    }

    /// The mean over configurations of [`PairedAdaptation::step_kl_exact`].
    pub fn mean_step_kl_exact(&self) -> f64 {
        self.step_kl_exact.iter().sum::<f64>() / self.step_kl_exact.len().max(1) as f64
    }

    /// The mean over configurations of [`PairedAdaptation::step_lr`].
    pub fn mean_step_lr(&self) -> f64 {
        self.step_lr.iter().sum::<f64>() / self.step_lr.len().max(1) as f64
    }

    /// Mean and standard error over configurations of `after - before` of `f`.
    pub fn gain(&self, f: fn(&SkillEval) -> f64) -> (f64, f64) {
        let d: Vec<f64> = self.before.iter().zip(&self.after).map(|(b, a)| f(a) - f(b)).collect();
        mean_and_se(&d)
    }
}

/// `post - pre` adaptation return of each meta-iteration in the last tenth of the run.
fn last_tenth_gains(rows: &[CurveRow]) -> Vec<f64> {
    let get = |r: &CurveRow, k: &str| r.metrics.iter().find(|(n, _)| n == k).map(|&(_, v)| v);
    // The last tenth as `tenths` cuts it.
    let n = rows.len();
    rows[(9 * n / 10).min(n.saturating_sub(1))..]
        .iter()
        .filter_map(|r| Some(get(r, "charts/post_adaptation_return")? - get(r, "charts/pre_adaptation_return")?))
        .collect()
}

fn mean_and_se(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (m, (var / n).sqrt())
}

/// Adapts `init` by `mt` on `configs` evaluation configurations (the setup's evaluation
/// episodes split among them) and evaluates it before and after on each. Configurations,
/// adaptation samples and evaluation episodes come from streams of their own, the same for
/// every `mt`, so two step sizes are compared on the same configurations and episodes.
pub fn paired_adaptation(
    setup: &LearnSetup,
    sampler: &mut LocalSampler,
    init: &PolicyBundle,
    mt: &metahrl_learner::MetaTestConfig,
    configs: u32,
) -> Result<PairedAdaptation, LearnError> {
    let eval_seed = derive_seed(setup.seed, &[0xada9]);
    let per = (setup.eval_episodes / configs.max(1)).max(1);
    let mut out = PairedAdaptation {
        before: Vec::new(),
        after: Vec::new(),
        step_kl: Vec::new(),
        step_kl_exact: Vec::new(),
        step_lr: Vec::new(),
    };
    for c in 0..u64::from(configs.max(1)) {
        let config = setup.config(derive_seed(eval_seed, &[1, c]));
        let env = AntEnv {
            config,
            kind: TaskKind::Skill {
                direction: setup.skill,
                reward: setup.reward,
                start: metahrl_core::task::SkillStart::RESET,
                takeover: None,
                arena: None,
            },
            max_episode_steps: setup.episode_length,
        };
        let cfg = metahrl_learner::MetaTestConfig {
            seed: derive_seed(eval_seed, &[2, c]),
            eval_length: metahrl_core::task::RolloutLength::Episodes(1),
            ..mt.clone()
        };
        let report = metahrl_learner::meta_test(sampler, &env, init, &cfg).map_err(err)?;
        let eval = |bundle: &PolicyBundle| {
            let seed = derive_seed(eval_seed, &[3, c]);
            evaluate_skill(bundle, setup.skill, setup.reward, |_| config, per, setup.episode_length, seed, false)
                .map_err(err)
        };
        out.before.push(eval(init)?);
        out.after.push(eval(&report.policy)?);
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        out.step_kl.push(mean(&report.step_kl));
        out.step_kl_exact.push(mean(&report.step_kl_exact));
        out.step_lr.push(mean(&report.step_lr));
    }
    Ok(out)
}

/// Step-weighted pooling of evaluations of equal episode counts.
fn pool_evals(evals: &[SkillEval]) -> SkillEval {
    let n = evals.len().max(1) as f64;
    let avg = |f: fn(&SkillEval) -> f64| evals.iter().map(f).sum::<f64>() / n;
    let mean = avg(|e| e.return_mean);
    // Pooled std: within-config variance plus the spread of the config means.
    let var =
        avg(|e| e.return_std * e.return_std) + evals.iter().map(|e| (e.return_mean - mean).powi(2)).sum::<f64>() / n;
    SkillEval {
        episodes: evals.iter().map(|e| e.episodes).sum(),
        forward_velocity_m_s: avg(|e| e.forward_velocity_m_s),
        perp_velocity_m_s: avg(|e| e.perp_velocity_m_s),
        perp_drift_m_s: avg(|e| e.perp_drift_m_s),
        return_mean: mean,
        return_std: var.sqrt(),
        episode_length_mean: avg(|e| e.episode_length_mean),
        time_limit_fraction: avg(|e| e.time_limit_fraction),
    }
}

/// Writes a run's per-update metrics as CSV (`iteration,env_steps,<metric>...`).
pub fn write_curve(path: &std::path::Path, rows: &[CurveRow]) -> std::io::Result<()> {
    use std::fmt::Write as _;
    let mut keys: Vec<String> = Vec::new();
    for r in rows {
        for (k, _) in &r.metrics {
            if !keys.contains(k) {
                keys.push(k.clone());
            }
        }
    }
    let mut out = format!("iteration,env_steps,{}\n", keys.join(","));
    for r in rows {
        let _ = write!(out, "{},{}", r.iteration, r.env_steps);
        for k in &keys {
            match r.metrics.iter().find(|(n, _)| n == k) {
                Some((_, v)) => {
                    let _ = write!(out, ",{v}");
                }
                None => out.push(','),
            }
        }
        out.push('\n');
    }
    std::fs::write(path, out)
}

/// The learning issue's targets, read off a report (keys absent when their run was not made).
pub fn targets(out: &serde_json::Map<String, serde_json::Value>) -> serde_json::Map<String, serde_json::Value> {
    let f = |run: &str, k: &str| out.get(run).and_then(|r| r.get(k)).and_then(serde_json::Value::as_f64);
    let mut t = serde_json::Map::new();
    if let (Some(v), Some(fin), Some(peak), Some(kl)) = (
        f("ppo", "eval_forward_velocity_m_s"),
        f("ppo", "final_return"),
        f("ppo", "peak_return"),
        f("ppo", "approx_kl_max_tenth"),
    ) {
        t.insert("ppo_forward_velocity_at_least_1".into(), (v >= 1.0).into());
        t.insert("ppo_final_return_at_least_0.9_of_peak".into(), (fin >= 0.9 * peak).into());
        t.insert("ppo_approx_kl_at_most_0.05_every_tenth".into(), (kl <= 0.05).into());
    }
    if let (Some(v), Some(pre), Some(post)) = (
        f("maml", "eval_forward_velocity_after_adaptation_m_s"),
        f("maml", "pre_adaptation_return_last_tenth"),
        f("maml", "post_adaptation_return_last_tenth"),
    ) {
        t.insert("maml_forward_velocity_after_adaptation_at_least_1".into(), (v >= 1.0).into());
        t.insert("maml_post_above_pre_adaptation_last_tenth".into(), (post > pre).into());
    }
    if let Some(skills) = out.get("skills").and_then(serde_json::Value::as_object) {
        let ok = skills.values().all(|s| {
            let v = s.get("forward_velocity_m_s").and_then(serde_json::Value::as_f64).unwrap_or(0.0);
            let p = s.get("perp_velocity_m_s").and_then(serde_json::Value::as_f64).unwrap_or(f64::INFINITY);
            v >= 1.0 && p <= 0.2 * v
        });
        t.insert("all_skills_at_least_1_with_perp_at_most_0.2_of_it".into(), ok.into());
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each skill's corridor, read back in world coordinates: free ahead of the start, walls
    /// half a cell behind it and to either side, open at the far end.
    #[test]
    fn a_corridor_runs_along_its_skill_and_is_closed_behind_the_start() {
        use metahrl_core::maze::Cell;
        for skill in SkillDirection::ALL {
            let maze = corridor(skill, 5, 2.0, 1.0).grid().unwrap();
            let (dx, dy) = match skill {
                SkillDirection::PlusX => (1.0, 0.0),
                SkillDirection::MinusX => (-1.0, 0.0),
                SkillDirection::PlusY => (0.0, 1.0),
                SkillDirection::MinusY => (0.0, -1.0),
            };
            let cell = |along: f64, side: f64| {
                let (x, y) = (2.0 * (along * dx - side * dy), 2.0 * (along * dy + side * dx));
                maze.cell_at(x, y).map(|(i, j)| maze.cells[i][j])
            };
            assert_eq!(maze.cell_center(maze.start), [0.0, 0.0], "{skill:?}: the ant starts at the origin");
            for k in 1..=5 {
                assert_ne!(cell(f64::from(k), 0.0), Some(Cell::Wall), "{skill:?}: free {k} cells ahead");
            }
            assert_eq!(cell(-1.0, 0.0), Some(Cell::Wall), "{skill:?}: closed behind");
            for side in [-1.0, 1.0] {
                assert_eq!(cell(0.0, side), Some(Cell::Wall), "{skill:?}: walls beside the start");
                assert_eq!(cell(3.0, side), Some(Cell::Wall), "{skill:?}: and along the corridor");
            }
            assert_eq!(cell(7.0, 0.0), None, "{skill:?}: open at the far end");
        }
    }
}
