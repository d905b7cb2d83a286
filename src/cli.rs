//! Subcommand arguments and their dispatch to the library crates.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use metahrl_actor::transport::TransportKind;
use metahrl_coordinator::embedded;
use metahrl_coordinator::learner_client::RemoteTrainer;
use metahrl_coordinator::store::JobStatus;
use metahrl_core::SkillDirection;
use metahrl_core::config::Preset;
use metahrl_core::task::MazeId;
use metahrl_serve::Auth;
use metahrl_trainer::{AntTrainer, LearnerConfig, LocalSampler, PoolConfig, Sampling};

#[derive(Args, Debug)]
pub struct RunArgs {
    /// A built-in job preset (`quick`, `paper`) or a job file: a JSON JobSpec, or a SubmitJob
    /// body (`{"spec": {...}}` or `{"preset": "quick"}`) as in `examples/`.
    #[arg(long, default_value = "quick")]
    pub job: String,
    /// Database and per-job artifacts (checkpoints, metrics, plots, report). Running again on
    /// the same directory resumes the unfinished job of the same spec.
    #[arg(long, default_value = "artifacts")]
    pub artifacts: PathBuf,
    /// Rollout worker threads [default: the number of cores].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Override the job's seed (e.g. the seeds of a Table 1 spread).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override one field of the job, validated as the job file is: `--set
    /// budget.meta_iterations=50`, `--set hyperparameters.maml.outer_steps=20`. The value is
    /// JSON (a number, `true`, `[1, 2]`, `"text"`) or else taken as a string. Repeatable.
    #[arg(long = "set", value_name = "PATH=VALUE")]
    pub set: Vec<String>,
}

#[derive(Args, Debug)]
pub struct HealthArgs {
    /// The server: a coordinator's job API or a learner.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub addr: String,
    /// The service to ask about ("" for the whole server, `metahrl.v1.Coordinator`,
    /// `metahrl.v1.Learner`).
    #[arg(long, default_value = "")]
    pub service: String,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 5)]
    pub timeout_s: u64,
}

pub fn health(args: HealthArgs) -> Result<()> {
    let rt =
        tokio::runtime::Builder::new_current_thread().enable_all().build().context("starting the tokio runtime")?;
    let timeout = std::time::Duration::from_secs(args.timeout_s.max(1));
    let status = rt.block_on(metahrl_serve::health::check(&args.addr, &args.service, timeout))?;
    println!("{}", status.as_str_name());
    if status != metahrl_serve::health::ServingStatus::Serving {
        bail!("{} is {}", args.addr, status.as_str_name());
    }
    Ok(())
}

#[derive(Args, Debug)]
pub struct ReportArgs {
    /// The data directory of `metahrl run` or the coordinator.
    #[arg(long, default_value = "artifacts")]
    pub artifacts: PathBuf,
}

pub fn report(args: ReportArgs) -> Result<()> {
    for dir in metahrl_coordinator::embedded::rewrite_reports(&args.artifacts)? {
        println!("{}", dir.join("report.md").display());
    }
    Ok(())
}

#[derive(Args, Debug)]
pub struct LearnerArgs {
    /// The learner service (`metahrl.v1.Learner`) the coordinator drives.
    #[arg(long, default_value = "127.0.0.1:50052")]
    pub listen: std::net::SocketAddr,
    /// The actor gateway (`metahrl.v1.ActorGateway`) actors attach to.
    #[arg(long, default_value = "127.0.0.1:50061")]
    pub actor_listen: std::net::SocketAddr,
    /// Prometheus `/metrics` listen address (plain HTTP); none = no endpoint.
    #[arg(long)]
    pub metrics_listen: Option<std::net::SocketAddr>,
    /// Scratch space for the unit in progress (the learner keeps no state that matters).
    #[arg(long, default_value = "learner-scratch")]
    pub data_dir: PathBuf,
    /// Bearer token the coordinator presents.
    #[arg(long, env = "METAHRL_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Token actors present [default: the same as --token].
    #[arg(long, env = "METAHRL_ACTOR_TOKEN", hide_env_values = true)]
    pub actor_token: Option<String>,
    /// Serve both the learner API and the actor gateway without authentication.
    #[arg(long)]
    pub no_auth: bool,
    /// Sample on this many threads in this process instead of through actors (0 = actors).
    #[arg(long, default_value_t = 0)]
    pub local_workers: usize,
}

#[derive(Args, Debug)]
pub struct CoordinatorArgs {
    /// Configuration file (JSON, unknown fields refused): listen, metrics_listen, data_dir,
    /// token, no_auth. Flags override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// gRPC listen address [default: 127.0.0.1:50051].
    #[arg(long)]
    pub listen: Option<std::net::SocketAddr>,
    /// Prometheus `/metrics` listen address (plain HTTP); none = no endpoint.
    #[arg(long)]
    pub metrics_listen: Option<std::net::SocketAddr>,
    /// Database and per-job artifact directories [default: artifacts].
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// Bearer token the job API requires.
    #[arg(long, env = "METAHRL_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Serve the job API without authentication.
    #[arg(long)]
    pub no_auth: bool,
    /// The learner service (`http://host:50052`); absent = train in this process.
    #[arg(long)]
    pub learner: Option<String>,
    /// Token for the learner [default: the job API's token].
    #[arg(long, env = "METAHRL_LEARNER_TOKEN", hide_env_values = true)]
    pub learner_token: Option<String>,
    /// Rollout threads when training in this process [default: the number of cores].
    #[arg(long)]
    pub local_workers: Option<usize>,
}

#[derive(Args, Debug)]
pub struct ActorArgs {
    /// Configuration file (JSON `ActorConfig`, unknown fields refused). Flags override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The rollout pool's gRPC address [default: http://127.0.0.1:50061].
    #[arg(long)]
    pub learner: Option<String>,
    /// Shared token the pool requires.
    #[arg(long, env = "METAHRL_ACTOR_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Connect without a token (only to a pool that has authentication disabled).
    #[arg(long, alias = "auth-disabled")]
    pub no_auth: bool,
    /// Name in the pool's logs [default: actor-<pid>].
    #[arg(long)]
    pub name: Option<String>,
    /// Rollout worker threads (environments) [default: 2].
    #[arg(long)]
    pub workers: Option<usize>,
    /// Trajectory transport: grpc or iceoryx2 (same host as the pool) [default: grpc].
    #[arg(long, value_parser = ["grpc", "iceoryx2"])]
    pub transport: Option<String>,
    /// `ant` (MuJoCo) or `synthetic` (deterministic stand-in without physics, for transport tests).
    #[arg(long, value_parser = ["ant", "synthetic"], default_value = "ant")]
    pub rollout: String,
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

pub fn actor(args: ActorArgs) -> Result<()> {
    let mut config = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?
        }
        None => metahrl_actor::worker::ActorConfig::default(),
    };
    if let Some(l) = args.learner {
        config.learner = l;
    }
    if args.token.is_some() {
        config.token = args.token;
    }
    config.no_auth |= args.no_auth;
    if let Some(n) = args.name {
        config.name = n;
    }
    if let Some(w) = args.workers {
        config.worker_threads = w;
    }
    if let Some(t) = &args.transport {
        config.transport = TransportKind::from_name(t)
            .ok_or_else(|| anyhow::anyhow!("--transport: expected grpc or iceoryx2, got {t:?}"))?;
    }
    let rollout = match args.rollout.as_str() {
        "ant" => metahrl_actor::worker::ant_rollout(),
        "synthetic" => metahrl_actor::worker::synthetic_rollout(),
        other => bail!("--rollout: expected ant or synthetic, got {other:?}"),
    };
    let rt = tokio::runtime::Runtime::new().context("starting the tokio runtime")?;
    rt.block_on(async move {
        let (tx, rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            shutdown_signal().await;
            tracing::info!("shutdown signal: finishing the current tasks");
            let _ = tx.send(true);
        });
        metahrl_actor::worker::run(config, rollout, rx).await
    })?;
    Ok(())
}

fn bench_transport(a: TransportBenchArgs) -> Result<()> {
    use metahrl_actor::bench_transport as b;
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

#[derive(Args, Debug)]
pub struct RenderArgs {
    /// Output PNG of the ant (MuJoCo offscreen rendering through EGL).
    #[arg(long, default_value = "ant.png")]
    pub out: PathBuf,
    /// Environment preset (`low_friction_big_torso`, `difficult`, ...); the nominal ant if absent.
    #[arg(long, value_parser = parse_preset)]
    pub preset: Option<metahrl_core::config::Preset>,
    /// Output PNG of the top-down maze picture with the ant's path.
    #[arg(long, default_value = "maze.png")]
    pub maze_out: PathBuf,
    /// Which maze: `maze1` or `maze2`.
    #[arg(long, value_parser = parse_maze, default_value = "maze1")]
    pub maze: metahrl_core::task::MazeId,
    /// Seed of the path's policies (when untrained) and of its reset noise and actions.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Env steps of the path: the maze episode's length.
    #[arg(long, default_value_t = 2000)]
    pub steps: u32,
    /// A trained hierarchy, `policies/master/<setting>__<init>/` of a job: draw its episodes
    /// (the master sampling skills every `--skill-horizon` steps, as in evaluation) instead of
    /// random skills, and no ant picture. `--preset` should then name the setting.
    #[arg(long)]
    pub master_dir: Option<PathBuf>,
    /// With `--master-dir`: episodes to run, until one reaches the goal and one does not.
    /// The first of each is drawn, to `<maze-out>` with `-success` or `-failure` before `.png`.
    #[arg(long, default_value_t = 20)]
    pub episodes: u32,
    #[arg(long, default_value_t = 200)]
    pub skill_horizon: u32,
    /// With `--master-dir`: sequence its skills by an oracle that knows the ant's cell and
    /// the shortest path, instead of by the trained master (files get `-oracle` in the name).
    /// A diagnosis: can these skills reach the goal when chosen well?
    #[arg(long)]
    pub oracle: bool,
    /// Image size of the ant picture, width x height pixels (at most 1280 x 960).
    #[arg(long, default_value_t = 640)]
    pub width: usize,
    #[arg(long, default_value_t = 480)]
    pub height: usize,
}

#[derive(Args, Debug)]
pub struct MetaTestArgs {
    /// The job whose budget to use: a preset name or a job file.
    #[arg(long, default_value = "quick")]
    pub job: String,
    /// A skill policy file, e.g. `<artifacts>/jobs/<id>/policies/skills/px__pretrained.safetensors`.
    #[arg(long)]
    pub policy: PathBuf,
    /// The skill the policy was trained for: `+x`, `-x`, `+y` or `-y`.
    #[arg(long, value_parser = parse_skill, allow_hyphen_values = true)]
    pub skill: metahrl_core::SkillDirection,
    /// The Table 1 preset to adapt to.
    #[arg(long, value_parser = parse_preset)]
    pub preset: metahrl_core::config::Preset,
    /// Step size of the updates; the job's `meta_test_lr` if absent.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Seed of the meta-test's rollouts.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Rollout threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

#[derive(Args, Debug)]
pub struct EpisodesArgs {
    /// A skill policy file.
    #[arg(long)]
    pub policy: PathBuf,
    /// The skill the policy was trained for: `+x`, `-x`, `+y` or `-y` (its reward is reported).
    #[arg(long, value_parser = parse_skill, allow_hyphen_values = true)]
    pub skill: metahrl_core::SkillDirection,
    /// A preset to run in; absent: a new configuration from the training distribution each
    /// episode, as the skills train.
    #[arg(long, value_parser = parse_preset)]
    pub preset: Option<metahrl_core::config::Preset>,
    #[arg(long, default_value_t = 50)]
    pub episodes: u32,
    /// The episode's time limit (skills train on 1,000-step episodes).
    #[arg(long, default_value_t = 1000)]
    pub steps: u32,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// A job (preset name or file) whose `skill_reward` to pay; absent: the default (the
    /// authors' rllab terms).
    #[arg(long)]
    pub job: Option<String>,
}

/// `metahrl episodes`: how a policy's episodes end (`metahrl_actor::eval::episode_ends`).
pub fn episodes(args: EpisodesArgs) -> Result<()> {
    if args.episodes == 0 || args.steps == 0 {
        bail!("--episodes and --steps must be positive");
    }
    let reward = args.job.as_deref().map(load_job).transpose()?.map(|j| j.skill_reward).unwrap_or_default();
    let bundle = load_policy(&args.policy)?;
    let distribution = metahrl_core::config::TrainingDistribution::default();
    let config = |rng: &mut metahrl_core::rng::Rng| args.preset.map_or_else(|| distribution.sample(rng), |p| p.config());
    let ends = metahrl_actor::eval::episode_ends(&bundle, args.skill, reward, config, args.episodes, args.steps, args.seed)?;
    let mut line = serde_json::to_value(ends)?;
    line["policy"] = serde_json::json!(args.policy);
    line["skill"] = args.skill.name().into();
    line["preset"] = args.preset.map_or("training_distribution", |p| p.name()).into();
    println!("{line}");
    Ok(())
}

/// `metahrl meta-test`: one meta-test as the pipeline runs it (`metahrl_trainer::meta_test_once`).
pub fn meta_test(args: MetaTestArgs) -> Result<()> {
    let mut spec = load_job(&args.job)?;
    if let Some(lr) = args.lr {
        // 0 is allowed here (no adaptation, a baseline) though a job's meta-test needs lr > 0.
        if !(lr.is_finite() && lr >= 0.0) {
            bail!("--lr: must be a finite number >= 0, got {lr}");
        }
        spec.budget.meta_test_lr = lr;
    }
    let threads = args.threads.unwrap_or_else(cores);
    let outcome = metahrl_trainer::meta_test_once(&spec, &args.policy, args.skill, args.preset, args.seed, threads)
        .with_context(|| format!("meta-test of {}", args.policy.display()))?;
    let line = serde_json::json!({
        "policy": args.policy,
        "skill": args.skill.name(),
        "preset": args.preset.name(),
        "lr": spec.budget.meta_test_lr,
        "seed": args.seed,
        "outcome": outcome,
    });
    println!("{line}");
    Ok(())
}

/// A policy file, integrity-checked (`metahrl_trainer::policy_file`).
fn load_policy(path: &std::path::Path) -> Result<metahrl_core::task::PolicyBundle> {
    metahrl_trainer::policy_file::load(path).with_context(|| format!("loading {}", path.display()))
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
    /// PPO training of the +x skill end to end: env steps/s and where the time goes.
    Train(TrainBenchArgs),
    /// Learning: a skill trained from scratch by PPO and by MAML for a fixed budget, and how
    /// fast the final policy walks (50-episode evaluation), with the run's KL, clip fraction,
    /// entropy and return by tenths.
    Learn(LearnBenchArgs),
    /// Adaptation: a saved policy's paired evaluation before and after MAML's inner step on new
    /// configurations, at each of several step sizes (a line search over alpha).
    Adapt(AdaptBenchArgs),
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
    /// MAML starts from this policy (e.g. a PPO skill's `--policy-out`) instead of from scratch;
    /// the report's `maml.warm_start` names it. Not the paper's method: a labelled option.
    #[arg(long)]
    pub maml_warm_start: Option<PathBuf>,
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

fn bench_learn(a: &LearnBenchArgs) -> Result<()> {
    use metahrl_coordinator::bench_learn::{LearnSetup, train_maml, train_ppo};
    let job = load_job(&a.job)?;
    let skill = metahrl_core::SkillDirection::from_name(&a.skill)
        .ok_or_else(|| anyhow::anyhow!("--skill: expected +x, -x, +y or -y, got {:?}", a.skill))?;
    let distribution = learn_distribution(&job, &a.config)?;
    let (ppo, maml) = match a.method.as_str() {
        "ppo" => (true, false),
        "maml" => (false, true),
        "both" => (true, true),
        other => bail!("--method: expected ppo, maml or both, got {other:?}"),
    };
    let setup = LearnSetup {
        skill,
        reward: job.skill_reward,
        distribution,
        episode_length: job.budget.episode_length,
        seed: a.seed,
        eval_episodes: a.eval_episodes.max(1),
        threads: a.threads.unwrap_or_else(cores),
    };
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
        move |r: &metahrl_coordinator::bench_learn::CurveRow| {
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
    // With --all-skills every skill is trained once; `skill`'s run is also the `ppo` entry.
    let skills = if a.all_skills { metahrl_core::SkillDirection::ALL.to_vec() } else { vec![skill] };
    let mut per_skill = serde_json::Map::new();
    for s in skills.into_iter().filter(|_| ppo) {
        let setup = LearnSetup { skill: s, ..setup.clone() };
        let r = train_ppo(&setup, ppo_cfg.clone(), a.ppo_env_steps, progress("ppo"))?;
        let tag = if s == skill { String::new() } else { format!("-{}", s.name()) };
        if let Some(p) = &a.curve {
            let path = with_suffix(p, &format!("{tag}-ppo.csv"));
            metahrl_coordinator::bench_learn::write_curve(&path, &r.curve)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        if let (Some(p), Some(b)) = (&a.policy_out, &r.policy) {
            metahrl_coordinator::policy_file::save(&with_suffix(p, &format!("{tag}-ppo.safetensors")), b)?;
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
        // "After adaptation": Algorithm 1's own inner step (alpha, K episodes), as in training.
        let mt = metahrl_learner::MetaTestConfig {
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
                metahrl_coordinator::policy_file::load(p)
                    .with_context(|| format!("--maml-warm-start: loading {}", p.display()))?,
            ),
            None => None,
        };
        let r = train_maml(&setup, maml_cfg, a.maml_env_steps, mt, a.adapt_configs, warm.as_ref(), progress("maml"))?;
        if let Some(p) = &a.curve {
            let path = with_suffix(p, "-maml.csv");
            metahrl_coordinator::bench_learn::write_curve(&path, &r.curve)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        if let (Some(p), Some(b)) = (&a.policy_out, &r.policy) {
            metahrl_coordinator::policy_file::save(&with_suffix(p, "-maml.safetensors"), b)?;
        }
        let mut report = serde_json::to_value(&r)?;
        report["warm_start"] = match &a.maml_warm_start {
            Some(p) => p.display().to_string().into(),
            None => serde_json::Value::Null,
        };
        out.insert("maml".into(), report);
    }
    out.insert("targets".into(), metahrl_coordinator::bench_learn::targets(&out).into());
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
    /// `training` or `nominal`.
    #[arg(long, value_parser = ["training", "nominal"], default_value = "training")]
    pub config: String,
    /// Step sizes, comma-separated (default: the job's `inner_lr`).
    #[arg(long, value_delimiter = ',')]
    pub lrs: Vec<f64>,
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

fn learn_distribution(
    job: &metahrl_coordinator::JobSpec,
    config: &str,
) -> Result<Option<metahrl_core::config::TrainingDistribution>> {
    match config {
        "training" => Ok(Some(job.training_distribution)),
        "nominal" => Ok(None),
        other => bail!("--config: expected training or nominal, got {other:?}"),
    }
}

fn bench_adapt(a: &AdaptBenchArgs) -> Result<()> {
    use metahrl_coordinator::bench_learn::{LearnSetup, paired_adaptation};
    let job = load_job(&a.job)?;
    let skill = metahrl_core::SkillDirection::from_name(&a.skill)
        .ok_or_else(|| anyhow::anyhow!("--skill: expected +x, -x, +y or -y, got {:?}", a.skill))?;
    let init =
        metahrl_coordinator::policy_file::load(&a.policy).with_context(|| format!("loading {}", a.policy.display()))?;
    let b = &job.budget;
    let setup = LearnSetup {
        skill,
        reward: job.skill_reward,
        distribution: learn_distribution(&job, &a.config)?,
        episode_length: b.episode_length,
        seed: a.seed,
        eval_episodes: a.eval_episodes.max(1),
        threads: a.threads.unwrap_or_else(cores),
    };
    let maml = &job.hyperparameters.maml;
    let (k, updates) = (a.k.unwrap_or(b.k), a.updates.unwrap_or(b.inner_steps as usize));
    let lrs = if a.lrs.is_empty() { vec![b.inner_lr] } else { a.lrs.clone() };
    let mut sampler = metahrl_coordinator::ant::LocalSampler::new(setup.threads);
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
            ..job.hyperparameters.meta_test.clone()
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
    /// Actor processes (one worker each); the in-process comparison uses as many threads.
    #[arg(long, default_value_t = 2)]
    pub actors: usize,
    /// Timed runs; the report gives medians.
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// PPO updates per run (each on `max(actors, 2)` episodes of 1000 steps).
    #[arg(long, default_value_t = 10)]
    pub updates: usize,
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

pub fn init_tracing(json: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    // Colour only for a person at a terminal: redirected logs (`run.log`, `docker logs`, CI)
    // stay plain text. NO_COLOR (no-color.org) turns it off at a terminal too.
    use std::io::IsTerminal as _;
    let ansi = std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi);
    if json {
        builder.json().init();
    } else {
        builder.init();
    }
}

fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// A preset name, or a job file in any of the forms `examples/` and `presets/` use.
fn load_job(job: &str) -> Result<metahrl_coordinator::JobSpec> {
    if !job.ends_with(".json") && !std::path::Path::new(job).exists() {
        return metahrl_coordinator::builtin_preset(job).map_err(|e| anyhow::anyhow!("--job: {e}"));
    }
    let text = std::fs::read_to_string(job).with_context(|| format!("reading {job}"))?;
    let value: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("parsing {job}"))?;
    let spec_text = match (value.get("spec"), value.get("preset")) {
        (Some(spec), None) => spec.to_string(),
        (None, Some(serde_json::Value::String(name))) => {
            return metahrl_coordinator::builtin_preset(name).map_err(|e| anyhow::anyhow!("{job}: {e}"));
        }
        (None, None) => text,
        _ => bail!("{job}: give either `spec` or `preset`, not both"),
    };
    metahrl_coordinator::JobSpec::from_json(&spec_text).map_err(|e| anyhow::anyhow!("{job}: {e}"))
}

/// `spec` with `--set path=value` overrides applied to its JSON form, then parsed and validated
/// as a job file is (unknown fields and bad values are errors naming them).
fn apply_sets(spec: metahrl_coordinator::JobSpec, sets: &[String]) -> Result<metahrl_coordinator::JobSpec> {
    use serde_json::Value;
    if sets.is_empty() {
        return Ok(spec);
    }
    let mut v = serde_json::to_value(&spec).context("the job as JSON")?;
    for set in sets {
        let (path, raw) = set
            .split_once('=')
            .ok_or_else(|| anyhow::anyhow!("--set {set}: expected PATH=VALUE, e.g. budget.meta_iterations=50"))?;
        let value = serde_json::from_str(raw).unwrap_or_else(|_| Value::String(raw.to_owned()));
        let mut node = &mut v;
        for key in path.split('.') {
            let Some(obj) = node.as_object_mut() else {
                bail!("--set {set}: `{key}` is inside a value that is not an object");
            };
            // A key the job does not have is created here and refused by the parse below.
            node = obj.entry(key).or_insert_with(|| Value::Object(Default::default()));
        }
        *node = value;
    }
    metahrl_coordinator::JobSpec::from_json(&v.to_string())
        .map_err(|e| anyhow::anyhow!("--set {}: {e}", sets.join(" ")))
}

pub fn run(args: RunArgs) -> Result<()> {
    let mut spec = apply_sets(load_job(&args.job)?, &args.set)?;
    if let Some(seed) = args.seed {
        spec.seed = seed;
    }
    let threads = args.threads.unwrap_or_else(cores).max(1);
    let trainer = AntTrainer::new(LocalSampler::new(threads), args.artifacts.join("scratch"));
    let run = embedded::run_in_terminal(spec, args.artifacts, trainer, threads, shutdown_signal());
    let record = runtime()?.block_on(run)?;
    match record.status {
        JobStatus::Succeeded => Ok(()),
        s => bail!("job {} ended {}: {}", record.id, s.name(), record.error.as_deref().unwrap_or("no error recorded")),
    }
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Runtime::new().context("starting the tokio runtime")
}

pub fn learner(args: LearnerArgs) -> Result<()> {
    let auth = Auth::new(args.token.as_deref(), args.no_auth).context("--token / --no-auth")?;
    runtime()?.block_on(async move {
        let listener = bind(args.listen).await?;
        let sampling = if args.local_workers > 0 {
            Sampling::Local { threads: args.local_workers }
        } else {
            let token = if args.no_auth { None } else { args.actor_token.or(args.token) };
            let pool = PoolConfig { token, no_auth: args.no_auth, ..Default::default() };
            Sampling::Actors { pool, listener: bind(args.actor_listen).await? }
        };
        let metrics = match args.metrics_listen {
            Some(a) => Some(bind(a).await?),
            None => None,
        };
        let config = LearnerConfig { auth, scratch: args.data_dir, sampling, metrics };
        Ok(metahrl_trainer::run(config, listener, shutdown_signal()).await?)
    })
}

async fn bind(addr: std::net::SocketAddr) -> Result<tokio::net::TcpListener> {
    tokio::net::TcpListener::bind(addr).await.with_context(|| format!("binding {addr}"))
}

/// Resolves when SIGINT or SIGTERM arrives.
async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = ctrl_c => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = ctrl_c.await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = ctrl_c.await;
    }
}

pub fn coordinator(args: CoordinatorArgs) -> Result<()> {
    let mut config = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?
        }
        None => metahrl_coordinator::CoordinatorConfig::default(),
    };
    if let Some(l) = args.listen {
        config.listen = l;
    }
    if args.metrics_listen.is_some() {
        config.metrics_listen = args.metrics_listen;
    }
    if let Some(d) = args.data_dir {
        config.data_dir = d;
    }
    if args.token.is_some() {
        config.token = args.token;
    }
    config.no_auth |= args.no_auth;
    config.auth()?;
    runtime()?.block_on(async move {
        let listener = bind(config.listen).await?;
        let metrics = match config.metrics_listen {
            Some(a) => Some(bind(a).await?),
            None => None,
        };
        let trainer: std::sync::Arc<dyn metahrl_coordinator::Trainer> = match args.learner {
            Some(url) => {
                let token = args.learner_token.or(config.token.clone());
                std::sync::Arc::new(RemoteTrainer::new(url, token, tokio::runtime::Handle::current()))
            }
            None => {
                let threads = args.local_workers.unwrap_or_else(cores).max(1);
                AntTrainer::new(LocalSampler::new(threads), config.data_dir.join("scratch"))
            }
        };
        Ok(metahrl_coordinator::run(config, listener, metrics, trainer, shutdown_signal()).await?)
    })
}

#[derive(Args, Debug)]
pub struct MjcfArgs {
    /// Environment preset (`low_friction_big_torso`, `difficult`, ...); the nominal ant if
    /// neither this nor `--config` is given.
    #[arg(long, conflicts_with = "config", value_parser = parse_preset)]
    pub preset: Option<Preset>,
    /// An inline configuration as JSON (or a file holding it), e.g.
    /// `{"friction":[0.6,0.2],"torso_scale":0.9,"ankle_scale":[1,1,1,0.5],"ctrl_range":50}`.
    #[arg(long)]
    pub config: Option<String>,
    /// Add a maze's walls (`maze1` or `maze2`), as the maze task compiles it.
    #[arg(long, value_parser = parse_maze)]
    pub maze: Option<MazeId>,
}

/// An environment configuration from `--preset NAME` or `--config JSON|FILE` (nominal if neither).
fn env_config_arg(preset: Option<Preset>, config: Option<&str>) -> Result<metahrl_core::EnvConfig> {
    let c = match (preset, config) {
        (Some(p), _) => p.config(),
        (None, Some(text)) => {
            let text = if text.trim_start().starts_with('{') {
                text.to_owned()
            } else {
                std::fs::read_to_string(text).with_context(|| format!("--config: reading {text}"))?
            };
            serde_json::from_str(&text).context("--config")?
        }
        (None, None) => metahrl_core::EnvConfig::default(),
    };
    c.validate().context("--config")?;
    Ok(c)
}

/// `--skill`: `+x`, `-x`, `+y` or `-y`.
fn parse_skill(s: &str) -> Result<SkillDirection, String> {
    SkillDirection::from_name(s).ok_or_else(|| format!("expected +x, -x, +y or -y, got {s:?}"))
}

/// `--preset`: one of the paper's named configurations.
fn parse_preset(s: &str) -> Result<Preset, String> {
    Preset::from_name(s).ok_or_else(|| {
        let names: Vec<&str> = Preset::ALL.iter().map(|p| p.name()).collect();
        format!("unknown preset {s:?}; expected one of {names:?}")
    })
}

/// `--maze`: `maze1` or `maze2`.
fn parse_maze(s: &str) -> Result<MazeId, String> {
    match s {
        "maze1" => Ok(MazeId::Maze1),
        "maze2" => Ok(MazeId::Maze2),
        other => Err(format!("expected maze1 or maze2, got {other:?}")),
    }
}

/// `metahrl mjcf`: the generated model of a configuration on stdout (for `python -m
/// mujoco.viewer`, the SB3 reference, or any other MuJoCo tool).
pub fn mjcf(args: MjcfArgs) -> Result<()> {
    use metahrl_actor::env::{EnvParams, Maze, mjcf};
    let config = env_config_arg(args.preset, args.config.as_deref())?;
    let params = EnvParams::default();
    let walls = match args.maze {
        None => Vec::new(),
        Some(id) => Maze::named(id, params.maze.scaling)?.walls(params.maze.wall_height),
    };
    print!("{}", mjcf::ant_xml(&config, &params.ant, &walls));
    Ok(())
}

pub fn render(args: RenderArgs) -> Result<()> {
    use metahrl_actor::render;
    let config = args.preset.map_or_else(metahrl_core::EnvConfig::default, |p| p.config());
    if args.width == 0 || args.height == 0 || args.width > 1280 || args.height > 960 {
        bail!("--width/--height: {}x{} is outside 1x1..1280x960", args.width, args.height);
    }
    if args.skill_horizon == 0 || args.steps == 0 {
        bail!("--skill-horizon and --steps must be positive");
    }
    if let Some(dir) = &args.master_dir {
        let files = metahrl_job::MasterFiles::of(dir);
        let [px, mx, py, my] = files.skills().map(|p| load_policy(&p).map(std::sync::Arc::new));
        let trained = render::TrainedEpisodes {
            config,
            maze: args.maze,
            skills: [px?, mx?, py?, my?],
            master: std::sync::Arc::new(load_policy(&files.master)?),
            seed: args.seed,
            episodes: args.episodes,
            max_steps: args.steps,
            skill_horizon: args.skill_horizon,
            oracle: args.oracle,
            out: args.maze_out,
        };
        let (successes, run) = render::draw_trained_episodes(&trained, |line| println!("{line}"))?;
        println!("{successes} of {run} episodes reached the goal");
        return Ok(());
    }
    let (grid, path) = render::random_hierarchy_path(&config, args.maze, args.seed, args.steps, args.skill_horizon)?;
    render::render_maze_path(&grid, &path, &args.maze_out)?;
    println!("wrote {} (top-down {:?}, {} path points)", args.maze_out.display(), args.maze, path.len());
    render::render_ant(&config, args.width, args.height, 25, &args.out)?;
    let name = args.preset.map_or("nominal config", |p| p.name());
    println!("wrote {} (the ant, {name})", args.out.display());
    Ok(())
}

type JsonObject = serde_json::Map<String, serde_json::Value>;

/// The PyTorch reference of `metahrl bench learner` (CleanRL-style PPO update, autograd MAML).
const TORCH_BASELINE: &str = include_str!("../scripts/torch_learner_baseline.py");

/// One run of the PyTorch reference (`--repeats 1`, one thread) as a JSON object.
fn torch_round(python: &std::path::Path, dtype: &str) -> Result<JsonObject> {
    use std::io::Write;
    let mut child = std::process::Command::new(python)
        .args(["-", "--repeats", "1", "--threads", "1", "--dtype", dtype])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .with_context(|| format!("--torch: cannot run {}", python.display()))?;
    child
        .stdin
        .take()
        .context("stdin was piped")?
        .write_all(TORCH_BASELINE.as_bytes())
        .context("--torch: writing the baseline script")?;
    let out = child.wait_with_output().context("--torch: waiting for the baseline")?;
    if !out.status.success() {
        bail!("--torch: the PyTorch baseline failed ({}); is torch installed (scripts/setup_torch.sh)?", out.status);
    }
    let text = String::from_utf8_lossy(&out.stdout);
    match serde_json::from_str(text.trim()).context("--torch: the baseline printed no JSON line")? {
        serde_json::Value::Object(m) => Ok(m),
        other => bail!("--torch: expected a JSON object, got {other}"),
    }
}

/// Median of each numeric key over the rounds.
fn median_keys(rounds: &[JsonObject]) -> JsonObject {
    let mut out = serde_json::Map::new();
    for key in rounds[0].keys() {
        let mut v: Vec<f64> = rounds.iter().filter_map(|r| r.get(key).and_then(|x| x.as_f64())).collect();
        if v.len() == rounds.len() {
            v.sort_by(f64::total_cmp);
            out.insert(key.clone(), v[v.len() / 2].into());
        } else if let Some(x) = rounds[0].get(key) {
            out.insert(key.clone(), x.clone());
        }
    }
    out
}

/// `metahrl bench learner --torch PY`: `rounds` rounds, each one run of the PyTorch reference
/// (f32 and f64) and one of ours, back to back, so that every ratio compares runs that shared
/// the machine's state of the moment; the ratios' medians over the rounds are the figures. All
/// times are single-thread CPU seconds on both sides.
fn bench_learner_vs_torch(python: &std::path::Path, rounds: usize) -> Result<()> {
    let as_map = |v: serde_json::Value| match v {
        serde_json::Value::Object(m) => m,
        _ => unreachable!("a struct serialises as an object"),
    };
    let (mut ours, mut t32, mut t64) = (Vec::new(), Vec::new(), Vec::new());
    let mut ratios: Vec<JsonObject> = Vec::new();
    for round in 0..rounds {
        tracing::info!(round, rounds, "learner bench round");
        let a = torch_round(python, "float32")?;
        let b = torch_round(python, "float64")?;
        let r = metahrl_learner::bench::run(1)?;
        let f = |m: &JsonObject, k: &str| -> Result<f64> {
            m.get(k).and_then(|x| x.as_f64()).with_context(|| format!("the PyTorch baseline has no {k}"))
        };
        let mut q = serde_json::Map::new();
        q.insert("ppo_update_speedup".into(), (f(&a, "ppo_update_cpu_s")? / r.ppo_update_s).into());
        let so32 = r.maml_meta_step_s_second_order / f(&a, "maml_meta_step_cpu_s_second_order")?;
        let fo32 = r.maml_meta_step_s_first_order / f(&a, "maml_meta_step_cpu_s_first_order")?;
        let so64 = r.maml_meta_step_s_second_order_f64 / f(&b, "maml_meta_step_cpu_s_second_order")?;
        let fo64 = r.maml_meta_step_s_first_order_f64 / f(&b, "maml_meta_step_cpu_s_first_order")?;
        q.insert("maml_second_order_f32_time_fraction".into(), so32.into());
        q.insert("maml_first_order_f32_time_fraction".into(), fo32.into());
        q.insert("maml_second_order_f64_time_fraction".into(), so64.into());
        q.insert("maml_first_order_f64_time_fraction".into(), fo64.into());
        ratios.push(q);
        ours.push(as_map(serde_json::to_value(&r)?));
        t32.push(a);
        t64.push(b);
    }
    let ratios = median_keys(&ratios);
    let get = |k: &str| ratios.get(k).and_then(|x| x.as_f64()).unwrap_or(f64::NAN);
    let report = serde_json::json!({
        "rounds": rounds,
        "ratios": ratios,
        "targets": {
            "ppo_update_speedup_at_least_10": get("ppo_update_speedup") >= 10.0,
            "maml_second_order_f32_time_fraction_at_most_0.2": get("maml_second_order_f32_time_fraction") <= 0.2,
        },
        "metahrl": median_keys(&ours),
        "torch_float32": median_keys(&t32),
        "torch_float64": median_keys(&t64),
    });
    println!("{report}");
    Ok(())
}

pub fn bench(args: BenchArgs) -> Result<()> {
    match args.bench {
        Bench::Env(_) => {
            let report = metahrl_actor::bench::env_bench(&Default::default())?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
        Bench::Learner(a) => match &a.torch {
            None => {
                let report = metahrl_learner::bench::run(a.repeats)?;
                println!("{}", serde_json::to_string(&report)?);
                Ok(())
            }
            Some(python) => bench_learner_vs_torch(python, a.repeats.max(1)),
        },
        Bench::Transport(a) => bench_transport(a),
        Bench::Rollout(a) => {
            let transport = TransportKind::from_name(&a.transport)
                .ok_or_else(|| anyhow::anyhow!("--transport: expected grpc or iceoryx2, got {:?}", a.transport))?;
            let exe = std::env::current_exe()?;
            let report = metahrl_actor::bench_transport::bench_rollout(&exe, transport, a.actors.max(1), a.runs)?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
        Bench::Learn(a) => bench_learn(&a),
        Bench::Adapt(a) => bench_adapt(&a),
        Bench::Train(a) => {
            let exe = std::env::current_exe()?;
            let report = metahrl_coordinator::bench_train::run(&exe, a.actors.max(1), a.runs, a.updates.max(1))?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
    }
}
