//! The `metahrl bench` subcommands: their arguments (clap), and [`run`], which measures and
//! prints one JSON line. The binary only parses [`BenchArgs`] and calls [`run`].

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use metahrl_actor::transport::TransportKind;
use metahrl_job::JobSpec;

use crate::learn::{Configs, CurveRow, LearnSetup, paired_adaptation, targets, train_maml, train_ppo, write_curve};

/// Reads a `--job` argument (a preset name or a job file) into a job.
pub type JobLoader = fn(&str) -> Result<JobSpec>;

fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub bench: Bench,
}

#[derive(Subcommand, Debug)]
pub enum Bench {
    /// Env steps/s: random actions, with a 3x64 policy, and the bare mj_step loop beside them.
    Env(BenchCommon),
    /// PPO update samples/s and MAML meta-step seconds (second and first order), optionally
    /// beside the PyTorch reference.
    Learner(LearnerBenchArgs),
    /// gRPC and iceoryx2 throughput (1 MiB chunks) and small-message latency.
    Transport(TransportBenchArgs),
    /// End-to-end env steps/s of the rollout pool with N actors.
    Rollout(RolloutBenchArgs),
    /// PPO and MAML skill units end to end through the pool, one alone and several at once,
    /// against the two-core bound from this run's own single-thread costs.
    Train(TrainBenchArgs),
    /// Learning: a skill trained from scratch by PPO and by MAML for a fixed budget, and how
    /// fast the final policy walks (50-episode evaluation), with the run's KL, clip fraction,
    /// entropy and return by tenths.
    Learn(LearnBenchArgs),
    /// Adaptation: a saved policy's paired evaluation before and after MAML's inner step on new
    /// configurations, at each of several step sizes (a line search over alpha).
    Adapt(AdaptBenchArgs),
    /// The maze task apart from the master: a run's skills sequenced by the cell oracle, the
    /// waypoint oracle and its trained master, per Table 2 setting and initialisation (success,
    /// steps to the goal, how episodes end, how far they get), paired seeds across arms.
    Maze(MazeBenchArgs),
    /// Whether the skills take over from each other: each skill's velocity on the open floor
    /// after another skill ran h steps, beside its velocity from the reset pose.
    Switch(SwitchBenchArgs),
    /// The master trained on a run's skills (any maze, h and budget), with its success rate
    /// and PPO diagnostics per update; the masters are written as a job directory that
    /// `bench maze --run` evaluates.
    Master(MasterBenchArgs),
}

/// Which of a run's skills a maze or switch bench uses.
#[derive(Args, Debug)]
pub struct RunSkillArgs {
    /// A job's data directory (a `reproduce` run's `--data-dir`, or its `jobs/<id>/`).
    #[arg(long)]
    pub run: PathBuf,
    /// Only these Table 2 settings of the job (comma-separated names; default: all).
    #[arg(long, value_delimiter = ',')]
    pub settings: Vec<String>,
    /// Only these initialisations (`maml_second_order`, `maml_first_order`, `pretrained`).
    #[arg(long, value_delimiter = ',')]
    pub inits: Vec<String>,
    /// The initialisations as trained, not fine-tuned on the setting.
    #[arg(long)]
    pub raw: bool,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

#[derive(Args, Debug)]
pub struct MazeBenchArgs {
    /// Print JSON (the only format; accepted for scripts that pass it).
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub skills: RunSkillArgs,
    /// Who chooses the skills: `cell-oracle`, `waypoint-oracle`, `braking-oracle` (the waypoint
    /// oracle, turning only once the ant is under 0.25 m/s, braking with the opposite skill),
    /// `master`, `random` (a skill drawn uniformly every h steps: what an untrained master finds
    /// by chance); comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "cell-oracle,waypoint-oracle,master")]
    pub arms: Vec<String>,
    /// Episodes per (arm, setting, initialisation).
    #[arg(long, default_value_t = 50)]
    pub episodes: u32,
    #[command(flatten)]
    pub task: MazeTaskArgs,
    /// The skills act with this Gaussian noise (std, in action units) in every dimension in
    /// place of their trained log-std: does a hierarchy's exploration come from its skills'
    /// noise? Default: as trained.
    #[arg(long)]
    pub skill_action_std: Option<f64>,
}

/// The maze task a maze or master bench runs, the job's unless overridden.
#[derive(Args, Debug)]
pub struct MazeTaskArgs {
    /// h, env steps per decision (default: the job's).
    #[arg(long)]
    pub skill_horizon: Option<u32>,
    /// Episode limit in env steps (default: the job's maze episode length).
    #[arg(long)]
    pub max_steps: Option<u32>,
    /// Another maze than the job's, as a job's `maze` JSON, e.g. `{"cell_size": 8}`.
    #[arg(long)]
    pub maze: Option<String>,
}

#[derive(Args, Debug)]
pub struct SwitchBenchArgs {
    /// Print JSON (the only format; accepted for scripts that pass it).
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub skills: RunSkillArgs,
    #[arg(long, default_value_t = 20)]
    pub episodes: u32,
    /// Env steps of the first skill before the switch (the maze's h).
    #[arg(long, default_value_t = 200)]
    pub before: u32,
    /// Env steps of the second skill after it.
    #[arg(long, default_value_t = 200)]
    pub after: u32,
    /// As `bench maze --skill-action-std`: both skills act with this noise.
    #[arg(long)]
    pub skill_action_std: Option<f64>,
}

#[derive(Args, Debug)]
pub struct MasterBenchArgs {
    /// Print JSON (the only format; accepted for scripts that pass it).
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub skills: RunSkillArgs,
    /// The job directory to write: `results.json` (the job as trained here), the run's
    /// initialisations, and `policies/master/<setting>__<init>/` (master and fine-tuned skills).
    #[arg(long)]
    pub out: PathBuf,
    /// Master updates (default: the job's `budget.master_iterations`).
    #[arg(long)]
    pub updates: Option<u64>,
    /// Maze episodes per update (default: the job's `budget.master_episodes_per_update`).
    #[arg(long)]
    pub episodes_per_update: Option<u32>,
    /// JSON merged over the job's `hyperparameters.master_ppo`, e.g. `{"target_kl": 0.02}`.
    #[arg(long)]
    pub ppo: Option<String>,
    #[command(flatten)]
    pub task: MazeTaskArgs,
}

/// `--maze`: the job's maze with the JSON object `text` merged over it, validated.
fn maze_patch(run: &std::path::Path, text: Option<&str>) -> Result<Option<metahrl_core::maze::MazeSpec>> {
    let Some(text) = text else { return Ok(None) };
    let run = crate::maze::Run::open(run)?;
    let spec: metahrl_core::maze::MazeSpec = patched(&run.spec.maze, Some(text), "--maze")?;
    spec.validate().map_err(|e| anyhow::anyhow!("--maze {e}"))?;
    Ok(Some(spec))
}

fn bench_master(a: &MasterBenchArgs) -> Result<()> {
    if a.updates == Some(0) || a.episodes_per_update == Some(0) {
        bail!("--updates and --episodes-per-update must be positive");
    }
    let run = crate::maze::Run::open(&a.skills.run)?;
    let ppo = patched(&run.spec.hyperparameters.master_ppo, a.ppo.as_deref(), "--ppo")?;
    let b = crate::master::MasterBench {
        run: a.skills.run.clone(),
        out: a.out.clone(),
        maze: maze_patch(&a.skills.run, a.task.maze.as_deref())?,
        skill_horizon: a.task.skill_horizon,
        max_steps: a.task.max_steps,
        updates: a.updates,
        episodes_per_update: a.episodes_per_update,
        ppo,
        settings: a.skills.settings.clone(),
        inits: inits(&a.skills.inits)?,
        raw: a.skills.raw,
        seed: a.skills.seed,
        threads: a.skills.threads.unwrap_or_else(cores),
    };
    println!("{}", serde_json::to_string(&crate::master::bench_master(&b)?)?);
    Ok(())
}

fn inits(names: &[String]) -> Result<Vec<metahrl_job::Init>> {
    names
        .iter()
        .map(|n| {
            metahrl_job::Init::from_name(n).ok_or_else(|| {
                anyhow::anyhow!("--inits: expected maml_second_order, maml_first_order or pretrained, got {n:?}")
            })
        })
        .collect()
}

fn bench_maze(a: &MazeBenchArgs) -> Result<()> {
    use metahrl_actor::hierarchy::Arm;
    let arms = a
        .arms
        .iter()
        .map(|n| {
            Arm::from_name(n).ok_or_else(|| {
                anyhow::anyhow!(
                    "--arms: expected cell-oracle, waypoint-oracle, braking-oracle, master or random, got {n:?}"
                )
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let maze = maze_patch(&a.skills.run, a.task.maze.as_deref())?;
    if a.episodes == 0 {
        bail!("--episodes must be positive");
    }
    let b = crate::maze::MazeBench {
        run: a.skills.run.clone(),
        arms,
        episodes: a.episodes,
        skill_horizon: a.task.skill_horizon,
        maze,
        max_steps: a.task.max_steps,
        settings: a.skills.settings.clone(),
        inits: inits(&a.skills.inits)?,
        raw: a.skills.raw,
        skill_action_std: action_std(a.skill_action_std)?,
        seed: a.skills.seed,
        threads: a.skills.threads.unwrap_or_else(cores),
    };
    println!("{}", serde_json::to_string(&crate::maze::bench_maze(&b)?)?);
    Ok(())
}

fn bench_switch(a: &SwitchBenchArgs) -> Result<()> {
    if a.episodes == 0 || a.after == 0 {
        bail!("--episodes and --after must be positive");
    }
    let b = crate::maze::SwitchBench {
        run: a.skills.run.clone(),
        episodes: a.episodes,
        before: a.before,
        after: a.after,
        settings: a.skills.settings.clone(),
        inits: inits(&a.skills.inits)?,
        raw: a.skills.raw,
        skill_action_std: action_std(a.skill_action_std)?,
        seed: a.skills.seed,
        threads: a.skills.threads.unwrap_or_else(cores),
    };
    println!("{}", serde_json::to_string(&crate::maze::bench_switch(&b)?)?);
    Ok(())
}

/// `--skill-action-std`: a standard deviation, so finite and above zero.
fn action_std(std: Option<f64>) -> Result<Option<f64>> {
    match std {
        Some(s) if !(s.is_finite() && s > 0.0) => bail!("--skill-action-std must be finite and above 0, got {s}"),
        s => Ok(s),
    }
}

#[derive(Args, Debug)]
pub struct LearnBenchArgs {
    /// Print JSON (the only format; accepted for scripts that pass it).
    #[arg(long)]
    pub json: bool,
    /// The job (preset name or file) whose reward, training distribution, episode length,
    /// hyperparameters and meta-test rule to use.
    #[arg(long, default_value = "quick")]
    pub job: String,
    /// Which learners: `ppo`, `maml` or `both`.
    #[arg(long, value_parser = ["ppo", "maml", "both"], default_value = "both")]
    pub method: String,
    /// The skill to train: +x, -x, +y or -y.
    #[arg(long, value_parser = ["+x", "-x", "+y", "-y"], default_value = "+x", allow_hyphen_values = true)]
    pub skill: String,
    /// Train and report all four skills by PPO (the `skills` key; `--skill`'s run is also `ppo`).
    #[arg(long)]
    pub all_skills: bool,
    /// Env steps of the PPO run.
    #[arg(long, default_value_t = 3_000_000)]
    pub ppo_env_steps: u64,
    /// Env steps of the MAML run.
    #[arg(long, default_value_t = 10_000_000)]
    pub maml_env_steps: u64,
    /// `training` (a new configuration from the job's distribution every episode) or `nominal`.
    #[arg(long, value_parser = ["training", "nominal"], default_value = "training")]
    pub config: String,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long, default_value_t = 50)]
    pub eval_episodes: u32,
    /// MAML: adapt on this many evaluation configurations (the episodes split among them).
    #[arg(long, default_value_t = 10)]
    pub adapt_configs: u32,
    /// JSON merged over the job's skill PPO settings, e.g. `{"normalize_reward": true}`.
    #[arg(long)]
    pub ppo: Option<String>,
    /// JSON merged over the job's MAML settings, e.g. `{"outer_steps": 10}`.
    #[arg(long)]
    pub maml: Option<String>,
    /// Write each run's per-update metrics to `<PREFIX>-<method>.csv`.
    #[arg(long)]
    pub curve: Option<PathBuf>,
    /// Write each run's final policy to `<PREFIX>-<method>.safetensors`.
    #[arg(long)]
    pub policy_out: Option<PathBuf>,
    /// With `--all-skills`: also write the four PPO skills as a job directory of the
    /// pre-trained initialisation (`results.json` holding the job, `policies/skills/`), which
    /// `bench maze --run` and `bench switch --run` read like a `reproduce` run's.
    #[arg(long)]
    pub run_out: Option<PathBuf>,
    /// MAML starts from this policy (e.g. a PPO skill's `--policy-out`) instead of from scratch;
    /// the report's `maml.warm_start` names it. Not the paper's method: a labelled option.
    #[arg(long)]
    pub maml_warm_start: Option<PathBuf>,
    /// PPO starts each skill from this run's trained skill (policy, critic, normaliser) of
    /// `--from-init` instead of from scratch, and `--takeover-fraction` draws its frozen skills
    /// from it: a job's data directory, as `bench maze --run` reads it.
    #[arg(long)]
    pub from_run: Option<PathBuf>,
    /// The initialisation `--from-run` supplies: `pretrained`, `maml_second_order` or
    /// `maml_first_order`.
    #[arg(long, default_value = "pretrained")]
    pub from_init: String,
    /// Share of training episodes that start where one of the other three skills of
    /// `--from-run` (frozen, as trained) left the ant after `--takeover-steps` env steps.
    #[arg(long, default_value_t = 0.0)]
    pub takeover_fraction: f64,
    /// The prefix's length in env steps, uniform in `MIN,MAX`.
    #[arg(long, default_value = "50,300", value_delimiter = ',')]
    pub takeover_steps: Vec<u32>,
    /// Train among walls: every training episode (and takeover prefix) runs in a corridor
    /// along its skill's direction, this many cells long and one cell wide, closed behind the
    /// start (see [`crate::learn::corridor`]); 0: the open floor. The evaluation stays on the
    /// open floor.
    #[arg(long, default_value_t = 0)]
    pub corridor_cells: usize,
    /// The corridor's cell size in m (default: the job's maze cell size).
    #[arg(long)]
    pub corridor_cell_size: Option<f64>,
    /// Rollout threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// `base` with the JSON object `patch` (from flag `flag`) merged over it, strictly parsed.
fn patched<T: serde::Serialize + serde::de::DeserializeOwned>(base: &T, patch: Option<&str>, flag: &str) -> Result<T> {
    let Some(patch) = patch else { return Ok(serde_json::from_value(serde_json::to_value(base)?)?) };
    let patch: serde_json::Value = serde_json::from_str(patch).with_context(|| format!("{flag}: not JSON"))?;
    let mut v = serde_json::to_value(base)?;
    metahrl_learner::hyper::merge_json(&mut v, &patch);
    serde_json::from_value(v).with_context(|| flag.to_owned())
}

fn with_suffix(prefix: &std::path::Path, suffix: &str) -> PathBuf {
    let mut s = prefix.as_os_str().to_owned();
    s.push(suffix);
    PathBuf::from(s)
}

fn bench_learn(a: &LearnBenchArgs, load_job: JobLoader) -> Result<()> {
    let job = load_job(&a.job)?;
    let skill = metahrl_core::SkillDirection::from_name(&a.skill)
        .ok_or_else(|| anyhow::anyhow!("--skill: expected +x, -x, +y or -y, got {:?}", a.skill))?;
    let configs = learn_configs(&job, &a.config, false)?;
    let (ppo, maml) = match a.method.as_str() {
        "ppo" => (true, false),
        "maml" => (false, true),
        "both" => (true, true),
        other => bail!("--method: expected ppo, maml or both, got {other:?}"),
    };
    let setup = LearnSetup {
        skill,
        reward: job.skill_reward,
        configs,
        episode_length: job.budget.episode_length,
        start: job.hyperparameters.skill_start,
        takeover: None,
        arena: None,
        seed: a.seed,
        eval_episodes: a.eval_episodes.max(1),
        threads: a.threads.unwrap_or_else(cores),
    };
    let from = match &a.from_run {
        Some(dir) => {
            let init = metahrl_job::Init::from_name(&a.from_init)
                .ok_or_else(|| anyhow::anyhow!("--from-init: unknown initialisation {:?}", a.from_init))?;
            Some(crate::maze::Run::open(dir)?.initial_skills(init).context("--from-run")?)
        }
        None => None,
    };
    if a.run_out.is_some() && !(a.all_skills && ppo) {
        bail!("--run-out needs --all-skills and a PPO method: a run directory holds all four skills");
    }
    if let Some(dir) = &a.run_out {
        // Written first, so a run that is stopped part-way is still a readable job directory.
        std::fs::create_dir_all(dir).with_context(|| format!("--run-out: creating {}", dir.display()))?;
        let results = serde_json::json!({"spec": job, "source": "metahrl bench learn --all-skills"});
        std::fs::write(dir.join("results.json"), serde_json::to_string_pretty(&results)?)
            .with_context(|| format!("--run-out: writing {}", dir.join("results.json").display()))?;
    }
    if a.takeover_fraction != 0.0 && from.is_none() {
        bail!("--takeover-fraction needs --from-run, whose skills run the prefixes");
    }
    let b = &job.budget;
    let ppo_cfg = metahrl_learner::PpoConfig {
        rollouts_per_update: b.pretrain_episodes_per_update as usize,
        ..patched(&job.hyperparameters.skill_ppo, a.ppo.as_deref(), "--ppo")?
    };
    ppo_cfg.validate_settings().context("--ppo")?;
    // The sizes of Algorithm 1 come from the job's budget, as in the pipeline.
    let maml_cfg = metahrl_learner::MamlConfig {
        meta_batch: b.meta_batch as usize,
        inner_length: metahrl_core::task::RolloutLength::Episodes(b.k),
        outer_length: metahrl_core::task::RolloutLength::Episodes(b.k_prime),
        inner_lr: b.inner_lr,
        inner_steps: b.inner_steps as usize,
        ..patched(&job.hyperparameters.maml, a.maml.as_deref(), "--maml")?
    };
    maml_cfg.validate().context("--maml")?;
    let progress = |method: &'static str| {
        move |r: &CurveRow| {
            let get = |k: &str| r.metrics.iter().find(|(n, _)| n == k).map_or(f64::NAN, |&(_, v)| v);
            tracing::info!(
                method,
                iteration = r.iteration,
                env_steps = r.env_steps,
                ret = get("charts/episodic_return"),
                kl = get("losses/approx_kl"),
                clip = get("losses/clip_frac"),
                ent = get("losses/entropy"),
                len = get("charts/episodic_length"),
                pre = get("charts/pre_adaptation_return"),
                inner_kl = get("adaptation/inner_kl"),
                "update"
            );
        }
    };
    let mut out = serde_json::Map::new();
    out.insert("skill".into(), skill.name().into());
    out.insert("config".into(), a.config.clone().into());
    out.insert("seed".into(), a.seed.into());
    out.insert("skill_reward".into(), serde_json::to_value(job.skill_reward)?);
    out.insert("episode_length".into(), job.budget.episode_length.into());
    if let Some(dir) = &a.from_run {
        out.insert("from_run".into(), dir.display().to_string().into());
        out.insert("from_init".into(), a.from_init.clone().into());
        out.insert("takeover".into(), serde_json::json!({"fraction": a.takeover_fraction, "steps": a.takeover_steps}));
    }
    if a.corridor_cells > 0 {
        let size = a.corridor_cell_size.unwrap_or(job.maze.cell_size);
        out.insert("corridor".into(), serde_json::json!({"cells": a.corridor_cells, "cell_size": size}));
    }
    // With --all-skills every skill is trained once; `skill`'s run is also the `ppo` entry.
    let skills = if a.all_skills { metahrl_core::SkillDirection::ALL.to_vec() } else { vec![skill] };
    let mut per_skill = serde_json::Map::new();
    for s in skills.into_iter().filter(|_| ppo) {
        // The other three skills run the prefixes: a skill never takes over from itself.
        let takeover = match &from {
            Some(skills) if a.takeover_fraction > 0.0 => {
                let [lo, hi] = a.takeover_steps[..] else { bail!("--takeover-steps: expected MIN,MAX") };
                let others = (0..4).filter(|&k| k != s.index()).map(|k| skills[k].clone()).collect();
                let t = metahrl_core::task::Takeover { fraction: a.takeover_fraction, steps: [lo, hi], skills: others };
                t.validate().map_err(|(field, reason)| anyhow::anyhow!("--takeover-{field}: {reason}"))?;
                Some(std::sync::Arc::new(t))
            }
            _ => None,
        };
        let arena = (a.corridor_cells > 0).then(|| {
            let size = a.corridor_cell_size.unwrap_or(job.maze.cell_size);
            crate::learn::corridor(s, a.corridor_cells, size, job.maze.wall_height)
        });
        if let Some(arena) = &arena {
            arena.validate().map_err(|e| anyhow::anyhow!("--corridor-cell-size: {e}"))?;
        }
        let setup = LearnSetup { skill: s, takeover, arena, ..setup.clone() };
        let warm = from.as_ref().map(|skills| &*skills[s.index()]);
        let r = train_ppo(&setup, ppo_cfg.clone(), a.ppo_env_steps, warm, progress("ppo"))?;
        let tag = if s == skill { String::new() } else { format!("-{}", s.name()) };
        if let Some(p) = &a.curve {
            let path = with_suffix(p, &format!("{tag}-ppo.csv"));
            write_curve(&path, &r.curve).with_context(|| format!("writing {}", path.display()))?;
        }
        if let (Some(p), Some(b)) = (&a.policy_out, &r.policy) {
            metahrl_trainer::policy_file::save(&with_suffix(p, &format!("{tag}-ppo.safetensors")), b)?;
        }
        if let (Some(dir), Some(b)) = (&a.run_out, &r.policy) {
            let path = metahrl_job::skill_policy_path(dir, s, metahrl_job::Init::Pretrained);
            std::fs::create_dir_all(path.parent().expect("a skill policy path has a parent directory"))
                .with_context(|| format!("--run-out: creating {}", dir.display()))?;
            metahrl_trainer::policy_file::save(&path, b)?;
        }
        per_skill.insert(
            s.name().into(),
            serde_json::json!({
                "forward_velocity_m_s": r.eval_forward_velocity_m_s,
                "perp_velocity_m_s": r.eval_perp_velocity_m_s,
                "perp_drift_m_s": r.eval.perp_drift_m_s,
                "perp_over_forward": r.eval_perp_velocity_m_s / r.eval_forward_velocity_m_s,
                "final_return": r.tenths.final_return,
                "peak_return": r.tenths.peak_return,
                "approx_kl_max_tenth": r.tenths.approx_kl_max_tenth,
                "env_steps": r.env_steps,
            }),
        );
        if s == skill {
            out.insert("ppo".into(), serde_json::to_value(&r)?);
        }
    }
    if a.all_skills && ppo {
        out.insert("skills".into(), per_skill.into());
    }
    if maml {
        // "After adaptation": Algorithm 1's own inner step (alpha, K episodes), as in training,
        // by the training's rule where a meta-test can take it (Meta-SGD's learned rates do not
        // leave the learner: its evaluation steps at alpha).
        let rule = match maml_cfg.inner_rule {
            r @ metahrl_learner::InnerRule::KlNormalized { .. } => r,
            _ => metahrl_learner::InnerRule::Vanilla,
        };
        let mt = metahrl_learner::MetaTestConfig {
            inner_rule: rule,
            updates: b.inner_steps as usize,
            lr: b.inner_lr,
            length: metahrl_core::task::RolloutLength::Episodes(b.k),
            gamma: maml_cfg.gamma,
            gae_lambda: maml_cfg.gae_lambda,
            baseline: maml_cfg.baseline,
            normalize_adv: maml_cfg.normalize_adv,
            ..job.hyperparameters.meta_test.clone()
        };
        let warm = match &a.maml_warm_start {
            Some(p) => Some(
                metahrl_trainer::policy_file::load(p)
                    .with_context(|| format!("--maml-warm-start: loading {}", p.display()))?,
            ),
            None => None,
        };
        let r = train_maml(&setup, maml_cfg, a.maml_env_steps, mt, a.adapt_configs, warm.as_ref(), progress("maml"))?;
        if let Some(p) = &a.curve {
            let path = with_suffix(p, "-maml.csv");
            write_curve(&path, &r.curve).with_context(|| format!("writing {}", path.display()))?;
        }
        if let (Some(p), Some(b)) = (&a.policy_out, &r.policy) {
            metahrl_trainer::policy_file::save(&with_suffix(p, "-maml.safetensors"), b)?;
        }
        let mut report = serde_json::to_value(&r)?;
        report["warm_start"] = match &a.maml_warm_start {
            Some(p) => p.display().to_string().into(),
            None => serde_json::Value::Null,
        };
        out.insert("maml".into(), report);
    }
    out.insert("targets".into(), targets(&out).into());
    println!("{}", serde_json::Value::Object(out));
    Ok(())
}

#[derive(Args, Debug)]
pub struct AdaptBenchArgs {
    /// Print JSON (the only format; accepted for scripts that pass it).
    #[arg(long)]
    pub json: bool,
    /// The policy to adapt (`bench learn --policy-out`, `metahrl export`).
    #[arg(long)]
    pub policy: PathBuf,
    /// The job whose reward, training distribution, episode length and inner step to use.
    #[arg(long, default_value = "quick")]
    pub job: String,
    #[arg(long, value_parser = ["+x", "-x", "+y", "-y"], default_value = "+x", allow_hyphen_values = true)]
    pub skill: String,
    /// `training` (a new draw for each of `--configs`), `nominal`, or a test preset's name (the
    /// job's or the paper's six: `low_friction_big_torso`): every one of `--configs` is then an
    /// independent adaptation on that preset, so the gain's standard error covers the
    /// adaptation's own sampling, as a meta-test's gain on a Table 1 preset.
    #[arg(long, default_value = "training")]
    pub config: String,
    /// Step sizes, comma-separated (default: the job's `inner_lr`).
    #[arg(long, value_delimiter = ',')]
    pub lrs: Vec<f64>,
    /// A JSON object merged over the job's `hyperparameters.meta_test` (e.g. `{"inner_rule":
    /// {"rule": "kl_normalized", "kl_target": 0.003}}`), as `bench learn --maml` does for MAML.
    #[arg(long)]
    pub meta_test: Option<String>,
    /// Episodes per update (default: the job's K).
    #[arg(long)]
    pub k: Option<u32>,
    /// Updates (default: the job's inner steps).
    #[arg(long)]
    pub updates: Option<usize>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Evaluation episodes, split among `--configs` configurations.
    #[arg(long, default_value_t = 50)]
    pub eval_episodes: u32,
    #[arg(long, default_value_t = 10)]
    pub configs: u32,
    /// Rollout threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// `--config`: `training`, `nominal`, or (where a fixed configuration is meaningful) the name
/// of one of the job's test presets or of the paper's six.
fn learn_configs(job: &JobSpec, config: &str, fixed_allowed: bool) -> Result<Configs> {
    match config {
        "training" => return Ok(Configs::Drawn(job.training_distribution)),
        "nominal" => return Ok(Configs::Nominal),
        _ => {}
    }
    if !fixed_allowed {
        bail!("--config: expected training or nominal, got {config:?}");
    }
    let preset = job.table1_presets.iter().chain(&job.table2_presets).find(|p| p.name() == config);
    match (preset, metahrl_core::config::Preset::from_name(config)) {
        (Some(p), _) => Ok(Configs::Fixed(p.config())),
        (None, Some(p)) => Ok(Configs::Fixed(p.config())),
        (None, None) => {
            bail!("--config: expected training, nominal, or a test preset of the job or the paper, got {config:?}")
        }
    }
}

fn bench_adapt(a: &AdaptBenchArgs, load_job: JobLoader) -> Result<()> {
    let job = load_job(&a.job)?;
    let skill = metahrl_core::SkillDirection::from_name(&a.skill)
        .ok_or_else(|| anyhow::anyhow!("--skill: expected +x, -x, +y or -y, got {:?}", a.skill))?;
    // Flags before files: a misspelt preset is named even when the policy is missing too.
    let configs = learn_configs(&job, &a.config, true)?;
    let meta_test = patched(&job.hyperparameters.meta_test, a.meta_test.as_deref(), "--meta-test")?;
    let init =
        metahrl_trainer::policy_file::load(&a.policy).with_context(|| format!("loading {}", a.policy.display()))?;
    let b = &job.budget;
    let setup = LearnSetup {
        skill,
        reward: job.skill_reward,
        configs,
        episode_length: b.episode_length,
        start: job.hyperparameters.skill_start,
        takeover: None,
        arena: None,
        seed: a.seed,
        eval_episodes: a.eval_episodes.max(1),
        threads: a.threads.unwrap_or_else(cores),
    };
    let maml = &job.hyperparameters.maml;
    let (k, updates) = (a.k.unwrap_or(b.k), a.updates.unwrap_or(b.inner_steps as usize));
    let lrs = if a.lrs.is_empty() { vec![b.inner_lr] } else { a.lrs.clone() };
    let mut sampler = metahrl_trainer::sampler::LocalSampler::new(setup.threads);
    let mut rows = Vec::new();
    for &lr in &lrs {
        // The inner step exactly as Algorithm 1 takes it, at this step size.
        let mt = metahrl_learner::MetaTestConfig {
            updates,
            lr,
            length: metahrl_core::task::RolloutLength::Episodes(k),
            gamma: maml.gamma,
            gae_lambda: maml.gae_lambda,
            baseline: maml.baseline,
            normalize_adv: maml.normalize_adv,
            ..meta_test.clone()
        };
        mt.validate().with_context(|| format!("--lrs {lr}"))?;
        let p = paired_adaptation(&setup, &mut sampler, &init, &mt, a.configs)?;
        let (gain, gain_se) = p.gain(|e| e.return_mean);
        let (fwd_gain, fwd_gain_se) = p.gain(|e| e.forward_velocity_m_s);
        let avg = |v: &[metahrl_actor::eval::SkillEval], f: fn(&metahrl_actor::eval::SkillEval) -> f64| {
            v.iter().map(f).sum::<f64>() / v.len().max(1) as f64
        };
        tracing::info!(lr, gain, gain_se, "adapted");
        rows.push(serde_json::json!({
            "lr": lr,
            "step_kl": p.mean_step_kl(),
            "step_kl_exact": p.mean_step_kl_exact(),
            "step_lr": p.mean_step_lr(),
            "return_before": avg(&p.before, |e| e.return_mean),
            "return_after": avg(&p.after, |e| e.return_mean),
            "return_gain": gain,
            "return_gain_se": gain_se,
            "forward_velocity_before_m_s": avg(&p.before, |e| e.forward_velocity_m_s),
            "forward_velocity_after_m_s": avg(&p.after, |e| e.forward_velocity_m_s),
            "forward_velocity_gain_m_s": fwd_gain,
            "forward_velocity_gain_se_m_s": fwd_gain_se,
        }));
    }
    let out = serde_json::json!({
        "policy": a.policy.display().to_string(),
        "skill": skill.name(),
        "config": a.config,
        "seed": a.seed,
        "k": k,
        "updates": updates,
        "configs": a.configs,
        "eval_episodes": a.eval_episodes,
        "skill_reward": job.skill_reward,
        "inner_rule": meta_test.inner_rule,
        "rows": rows,
    });
    println!("{out}");
    Ok(())
}

#[derive(Args, Debug)]
pub struct TrainBenchArgs {
    /// Print JSON (the only format; accepted for scripts that pass it).
    #[arg(long)]
    pub json: bool,
    /// Actor processes (one rollout thread each).
    #[arg(long, default_value_t = 2)]
    pub actors: usize,
    /// Trajectory transport of the actors: grpc or iceoryx2.
    #[arg(long, value_parser = ["grpc", "iceoryx2"], default_value = "grpc")]
    pub transport: String,
    /// The job (preset name or file) whose budget (episode length, episodes per update,
    /// meta-batch, K), reward, training distribution and hyperparameters the units use.
    #[arg(long, default_value = "quick")]
    pub job: String,
    /// Timed runs; the report gives medians.
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// Units at once in the concurrent measurement (the pipeline's default is 2).
    #[arg(long, default_value_t = 2)]
    pub units: usize,
    /// PPO updates per unit (each on 2 episodes of 1000 steps, as `quick`'s pre-training).
    /// `quick`'s units run 320 updates and 40 meta-iterations; the end of a measurement, when
    /// one unit is left and its last update runs alone, weighs more the shorter the units, and
    /// with 10 and 2 it left the cores 4-8% idle.
    #[arg(long, default_value_t = 20)]
    pub updates: u64,
    /// MAML meta-iterations per unit (each on `quick`'s 8 tasks, K = K' = 1).
    #[arg(long, default_value_t = 4)]
    pub maml_iterations: u64,
}

#[derive(Args, Debug)]
pub struct LearnerBenchArgs {
    /// Print JSON (the only format; accepted for scripts that pass it).
    #[arg(long)]
    pub json: bool,
    /// Timed runs per figure (medians are reported), or rounds with `--torch`.
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// A Python with torch (`scripts/setup_torch.sh` makes `.venv-torch/bin/python`): run the
    /// PyTorch reference of the same shapes in the same command, in rounds alternating with
    /// ours, and report the ratios the targets are stated in.
    #[arg(long)]
    pub torch: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct BenchCommon {
    /// Print JSON (the only format; accepted for scripts that pass it).
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct TransportBenchArgs {
    /// Print JSON (the only format; accepted for scripts that pass it).
    #[arg(long)]
    pub json: bool,
    /// Runs per transport; the report gives medians.
    #[arg(long, default_value_t = 5)]
    pub runs: usize,
    /// 1 MiB chunks per run.
    #[arg(long, default_value_t = 1024)]
    pub messages: u64,
    /// Internal: `sender` is the child process the bench spawns.
    #[arg(long, hide = true, default_value = "receiver")]
    pub role: String,
    #[arg(long, value_parser = ["grpc", "iceoryx2"], hide = true, default_value = "grpc")]
    pub transport: String,
    #[arg(long, hide = true, default_value = "")]
    pub target: String,
    #[arg(long, hide = true, default_value_t = 1 << 20)]
    pub chunk_bytes: usize,
    #[arg(long, hide = true, default_value_t = 0)]
    pub small_messages: u64,
}

#[derive(Args, Debug)]
pub struct RolloutBenchArgs {
    /// Print JSON (the only format; accepted for scripts that pass it).
    #[arg(long)]
    pub json: bool,
    /// grpc or iceoryx2.
    #[arg(long, value_parser = ["grpc", "iceoryx2"], default_value = "grpc")]
    pub transport: String,
    /// Actor processes (one worker each).
    #[arg(long, default_value_t = 2)]
    pub actors: usize,
    /// Timed batches after the warm-up; the report gives the median.
    #[arg(long, default_value_t = 5)]
    pub runs: usize,
}

fn bench_transport(a: TransportBenchArgs) -> Result<()> {
    use crate::transport as b;
    if a.role == "sender" {
        let transport = TransportKind::from_name(&a.transport)
            .ok_or_else(|| anyhow::anyhow!("--transport: expected grpc or iceoryx2, got {:?}", a.transport))?;
        let spec = b::SenderSpec {
            transport,
            target: a.target,
            messages: a.messages,
            chunk_bytes: a.chunk_bytes,
            small_messages: a.small_messages,
        };
        return Ok(b::run_sender(&spec)?);
    }
    let report = b::bench_transport(&std::env::current_exe()?, a.runs, a.messages)?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

/// Runs the benchmark `args` names and prints its JSON line on stdout. `load_job` reads a
/// `--job` argument (a preset name or a job file); the binary passes the one `metahrl run`
/// uses, so both read jobs alike.
pub fn run(args: BenchArgs, load_job: JobLoader) -> Result<()> {
    match args.bench {
        Bench::Env(_) => {
            let report = crate::env::env_bench(&Default::default())?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
        Bench::Learner(a) => match &a.torch {
            None => {
                let report = crate::learner::run(a.repeats)?;
                println!("{}", serde_json::to_string(&report)?);
                Ok(())
            }
            Some(python) => crate::torch::beside_torch(python, a.repeats.max(1)),
        },
        Bench::Transport(a) => bench_transport(a),
        Bench::Rollout(a) => {
            let transport = TransportKind::from_name(&a.transport)
                .ok_or_else(|| anyhow::anyhow!("--transport: expected grpc or iceoryx2, got {:?}", a.transport))?;
            let exe = std::env::current_exe()?;
            let report = crate::transport::bench_rollout(&exe, transport, a.actors.max(1), a.runs)?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
        Bench::Learn(a) => bench_learn(&a, load_job),
        Bench::Adapt(a) => bench_adapt(&a, load_job),
        Bench::Maze(a) => bench_maze(&a),
        Bench::Switch(a) => bench_switch(&a),
        Bench::Master(a) => bench_master(&a),
        Bench::Train(a) => {
            let exe = std::env::current_exe()?;
            let transport = TransportKind::from_name(&a.transport)
                .ok_or_else(|| anyhow::anyhow!("--transport: expected grpc or iceoryx2, got {:?}", a.transport))?;
            let spec = load_job(&a.job)?;
            let cfg = crate::train::TrainBenchConfig {
                actors: a.actors.max(1),
                transport,
                runs: a.runs,
                units: a.units.max(1),
                ppo_updates: a.updates.max(1),
                maml_iterations: a.maml_iterations.max(1),
            };
            let report = crate::train::run(&exe, &spec, &cfg)?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
    }
}
