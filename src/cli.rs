//! Subcommand arguments and their dispatch to the library crates.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use metahrl_actor::transport::TransportKind;
use metahrl_coordinator::embedded;
use metahrl_coordinator::learner_client::RemoteTrainer;
use metahrl_coordinator::store::JobStatus;
use metahrl_core::SkillDirection;
use metahrl_core::config::{Preset, TestConfig};
use metahrl_core::maze::{MazeLayout, MazeSpec, SkillStall};
use metahrl_serve::Auth;
use metahrl_trainer::{AntTrainer, LearnerConfig, LocalSampler, PoolConfig, Sampling};

#[derive(Args, Debug)]
pub struct RunArgs {
    /// A built-in job preset (`quick`, `reproduce`, `paper`) or a job file: a JSON JobSpec, or a SubmitJob
    /// body (`{"spec": {...}}` or `{"preset": "quick"}`) as in `examples/`.
    #[arg(long, default_value = "quick")]
    pub job: String,
    /// Database and per-job artifacts (checkpoints, metrics, plots, report), as the
    /// coordinator's. Running again on the same directory resumes the unfinished job of the
    /// same spec. (`--artifacts`, its old name, still works.)
    #[arg(long, alias = "artifacts", default_value = "artifacts")]
    pub data_dir: PathBuf,
    /// Rollout worker threads [default: the number of cores].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Units of the job that run at once, sharing the rollout threads, so that one unit's
    /// update overlaps another's rollouts; the results do not depend on it.
    #[arg(long, default_value_t = metahrl_coordinator::DEFAULT_CONCURRENT_UNITS)]
    pub concurrent_units: usize,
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
    /// The data directory of `metahrl run` or the coordinator (old name `--artifacts`).
    #[arg(long, alias = "artifacts", default_value = "artifacts")]
    pub data_dir: PathBuf,
}

pub fn report(args: ReportArgs) -> Result<()> {
    for dir in metahrl_coordinator::embedded::rewrite_reports(&args.data_dir)? {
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
    /// Rollout threads: sample on this many in this process instead of through actors (0, the
    /// default: actors). (`--local-workers`, its old name, still works.)
    #[arg(long, alias = "local-workers", default_value_t = 0)]
    pub threads: usize,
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
    /// The learner service (`http://host:50052`); absent = train in this process. Repeat the
    /// flag or separate URLs by commas for several learners; a host name that resolves to
    /// several addresses (a scaled compose service) counts as one learner per address.
    #[arg(long)]
    pub learner: Vec<String>,
    /// Token for the learner [default: the job API's token].
    #[arg(long, env = "METAHRL_LEARNER_TOKEN", hide_env_values = true)]
    pub learner_token: Option<String>,
    /// Rollout threads when training in this process [default: the number of cores]
    /// (`--local-workers`, its old name, still works).
    #[arg(long, alias = "local-workers")]
    pub threads: Option<usize>,
    /// Units of the running job that run at once [default: the config's, 2].
    #[arg(long)]
    pub concurrent_units: Option<usize>,
    /// Cancel job JOB in the data directory and exit, without serving: for a job that takes
    /// the coordinator down every time it starts. Refused while a coordinator holds the
    /// directory (use the API's CancelJob then).
    #[arg(long, value_name = "JOB")]
    pub cancel: Option<String>,
}

#[derive(Args, Debug)]
pub struct ActorArgs {
    /// Configuration file (JSON `ActorConfig`, unknown fields refused). Flags override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The rollout pool's gRPC address [default: http://127.0.0.1:50061]. Repeat the flag or
    /// separate URLs by commas for several learners; a host name that resolves to several
    /// addresses (a scaled compose service) means a session with each.
    #[arg(long)]
    pub learner: Vec<String>,
    /// Shared token the pool requires.
    #[arg(long, env = "METAHRL_ACTOR_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Connect without a token (only to a pool that has authentication disabled).
    #[arg(long, alias = "auth-disabled")]
    pub no_auth: bool,
    /// Name in the pool's logs [default: actor-PID, the process id].
    #[arg(long)]
    pub name: Option<String>,
    /// Rollout threads (environments) [default: 2] (`--workers`, its old name, still works).
    #[arg(long, alias = "workers")]
    pub threads: Option<usize>,
    /// Trajectory transport: grpc or iceoryx2 (same host as the pool) [default: grpc].
    #[arg(long, value_parser = ["grpc", "iceoryx2"])]
    pub transport: Option<String>,
    /// `ant` (MuJoCo) or `synthetic` (deterministic stand-in without physics, for transport tests).
    #[arg(long, value_parser = ["ant", "synthetic"], default_value = "ant")]
    pub rollout: String,
}

pub fn actor(args: ActorArgs) -> Result<()> {
    let mut config = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?
        }
        None => metahrl_actor::worker::ActorConfig::default(),
    };
    if !args.learner.is_empty() {
        config.learner = args.learner.join(",");
    }
    if args.token.is_some() {
        config.token = args.token;
    }
    config.no_auth |= args.no_auth;
    if let Some(n) = args.name {
        config.name = n;
    }
    if let Some(w) = args.threads {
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

#[derive(Args, Debug)]
pub struct RenderArgs {
    /// Output PNG of the ant (MuJoCo offscreen rendering through EGL).
    #[arg(long, default_value = "ant.png")]
    pub out: PathBuf,
    /// The body and floor (the nominal ant if neither is given).
    #[command(flatten)]
    pub env: ConfigArgs,
    /// Output PNG of the top-down maze picture with the ant's path.
    #[arg(long, default_value = "maze.png")]
    pub maze_out: PathBuf,
    /// The maze: its layout, cell size and wall height.
    #[command(flatten)]
    pub maze: MazeArgs,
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
    /// Film one episode of a trained skill policy (`--policy`, `--skill`, `--steps`) to this
    /// animated PNG, the camera following the ant, instead of the pictures.
    #[arg(long, value_name = "OUT.png", requires_all = ["policy", "skill"])]
    pub video: Option<PathBuf>,
    /// With `--video`: the skill policy file.
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// With `--video`: the skill the policy was trained for (its reward and direction).
    #[arg(long, value_parser = parse_skill, allow_hyphen_values = true)]
    pub skill: Option<SkillDirection>,
    /// With `--video`: one frame every this many env steps (0.02 s each).
    #[arg(long, default_value_t = 5)]
    pub every: u32,
    /// Image size of the ant picture or the video, width x height pixels (at most 1280 x 960).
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
    /// The configuration to adapt to: a Table 1 preset, or your own (one of the two is required).
    #[command(flatten)]
    pub env: ConfigArgs,
    /// Step size of the updates; the job's `meta_test_lr` if absent.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Seed of the meta-test's rollouts.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Rollout threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Also run the fine-tuned policy for this many episodes of the job's skill episode length
    /// in the same configuration and report how it walks (`walk`: its mean velocity along the
    /// skill's direction and across it, from the centre of mass at every step).
    #[arg(long)]
    pub walk_episodes: Option<u32>,
}

#[derive(Args, Debug)]
pub struct EpisodesArgs {
    /// A skill policy file.
    #[arg(long)]
    pub policy: PathBuf,
    /// The skill the policy was trained for: `+x`, `-x`, `+y` or `-y` (its reward is reported).
    #[arg(long, value_parser = parse_skill, allow_hyphen_values = true)]
    pub skill: metahrl_core::SkillDirection,
    /// The configuration to run in; neither: a new configuration from the training
    /// distribution each episode, as the skills train.
    #[command(flatten)]
    pub env: ConfigArgs,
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
    /// Also run as many episodes again and report how the policy walks (`walk`: its mean
    /// velocity along the skill's direction and across it), e.g. on the training distribution.
    #[arg(long)]
    pub walk: bool,
}

/// `metahrl episodes`: how a policy's episodes end (`metahrl_actor::eval::episode_ends`).
pub fn episodes(args: EpisodesArgs) -> Result<()> {
    if args.episodes == 0 || args.steps == 0 {
        bail!("--episodes and --steps must be positive");
    }
    let reward = args.job.as_deref().map(load_job).transpose()?.map(|j| j.skill_reward).unwrap_or_default();
    let bundle = load_policy(&args.policy)?;
    let fixed = args.env.get()?;
    let distribution = metahrl_core::config::TrainingDistribution::default();
    let config =
        |rng: &mut metahrl_core::rng::Rng| fixed.as_ref().map_or_else(|| distribution.sample(rng), |c| c.config());
    let ends =
        metahrl_actor::eval::episode_ends(&bundle, args.skill, reward, config, args.episodes, args.steps, args.seed)?;
    let walk = if args.walk {
        // Its own stream, configurations included: none of the episodes above.
        let seed = metahrl_core::rng::derive_seed(args.seed, &[WALK_SEED_TAG]);
        let config_of = |e: u64| {
            let mut rng = metahrl_core::rng::Rng::new(metahrl_core::rng::derive_seed(seed, &[1, e]));
            config(&mut rng)
        };
        Some(metahrl_actor::eval::evaluate_skill(
            &bundle,
            args.skill,
            reward,
            config_of,
            args.episodes,
            args.steps,
            seed,
            false,
        )?)
    } else {
        None
    };
    let mut line = serde_json::to_value(ends)?;
    if let Some(walk) = walk {
        line["walk"] = serde_json::to_value(walk)?;
    }
    line["policy"] = serde_json::json!(args.policy);
    line["skill"] = args.skill.name().into();
    line["preset"] = fixed.as_ref().map_or("training_distribution", |c| c.name()).into();
    if let Some(c) = fixed.as_ref().filter(|c| c.preset().is_none()) {
        line["config"] = serde_json::to_value(c)?;
    }
    println!("{line}");
    Ok(())
}

/// `metahrl meta-test`: one meta-test as the pipeline runs it (`metahrl_trainer::meta_test_once`).
pub fn meta_test(args: MetaTestArgs) -> Result<()> {
    if args.walk_episodes == Some(0) {
        bail!("--walk-episodes must be positive");
    }
    let mut spec = load_job(&args.job)?;
    if let Some(lr) = args.lr {
        // 0 is allowed here (no adaptation, a baseline) though a job's meta-test needs lr > 0.
        if !(lr.is_finite() && lr >= 0.0) {
            bail!("--lr: must be a finite number >= 0, got {lr}");
        }
        spec.budget.meta_test_lr = lr;
    }
    let threads = args.threads.unwrap_or_else(cores);
    let config = args.env.get()?.context("--preset or --config: the configuration to adapt to")?;
    let (outcome, tuned) =
        metahrl_trainer::meta_test_once(&spec, &args.policy, args.skill, config.clone(), args.seed, threads)
            .with_context(|| format!("meta-test of {}", args.policy.display()))?;
    let walk = match args.walk_episodes {
        Some(episodes) => {
            // Its own stream: the walk's episodes are none of the meta-test's.
            let seed = metahrl_core::rng::derive_seed(args.seed, &[WALK_SEED_TAG]);
            let (c, length) = (config.config(), spec.budget.episode_length);
            let eval = metahrl_actor::eval::evaluate_skill(
                &tuned,
                args.skill,
                spec.skill_reward,
                |_| c,
                episodes,
                length,
                seed,
                false,
            )
            .context("the walk of the fine-tuned policy")?;
            Some(eval)
        }
        None => None,
    };
    let mut line = serde_json::json!({
        "policy": args.policy,
        "skill": args.skill.name(),
        "preset": config.name(),
        "config": config.config(),
        "lr": spec.budget.meta_test_lr,
        "seed": args.seed,
        "outcome": outcome,
    });
    if let Some(walk) = walk {
        line["walk"] = serde_json::to_value(walk)?;
    }
    println!("{line}");
    Ok(())
}

/// `derive_seed(seed, [WALK_SEED_TAG])` seeds `metahrl meta-test --walk-episodes` and
/// `metahrl episodes --walk` ("walk").
const WALK_SEED_TAG: u64 = 0x7761_6c6b;

/// A policy file, integrity-checked (`metahrl_trainer::policy_file`).
fn load_policy(path: &std::path::Path) -> Result<metahrl_core::task::PolicyBundle> {
    metahrl_trainer::policy_file::load(path).with_context(|| format!("loading {}", path.display()))
}

pub fn init_tracing(json: bool, bars: &indicatif::MultiProgress) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    // Colour only for a person at a terminal: redirected logs (`run.log`, `docker logs`, CI)
    // stay plain text. NO_COLOR (no-color.org) turns it off at a terminal too.
    use std::io::IsTerminal as _;
    let ansi = std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty());
    let writer = AroundBars(bars.clone());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(writer).with_ansi(ansi);
    if json {
        builder.json().init();
    } else {
        builder.init();
    }
}

/// Log lines to stderr around `metahrl run`'s progress bars: each event is written whole with
/// the bars hidden, and they are drawn again below it, so a line never lands inside a bar.
/// Without bars (every other command, or stderr not a terminal) it is plain stderr.
struct AroundBars(indicatif::MultiProgress);

/// One event's bytes, written when tracing drops the writer at the event's end.
struct EventWriter {
    bars: indicatif::MultiProgress,
    line: Vec<u8>,
}

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for AroundBars {
    type Writer = EventWriter;

    fn make_writer(&'a self) -> EventWriter {
        EventWriter { bars: self.0.clone(), line: Vec::new() }
    }
}

impl std::io::Write for EventWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.line.extend_from_slice(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for EventWriter {
    fn drop(&mut self) {
        let line = std::mem::take(&mut self.line);
        // A log line that cannot be written has nowhere else to go.
        self.bars.suspend(|| {
            let _ = std::io::Write::write_all(&mut std::io::stderr().lock(), &line);
        });
    }
}

/// The report's skill videos: `render --video`'s episode, on the nominal ant, small enough to
/// keep (240 x 180, a frame every 10 steps).
fn skill_film() -> metahrl_coordinator::SkillFilm {
    use metahrl_actor::render;
    std::sync::Arc::new(|clip: &metahrl_coordinator::SkillClip| {
        let policy = metahrl_trainer::policy_file::load(&clip.policy).map_err(|e| e.to_string())?;
        let video = render::SkillVideo {
            config: metahrl_core::EnvConfig::default(),
            skill: clip.skill,
            reward: clip.reward,
            policy: std::sync::Arc::new(policy),
            seed: clip.seed,
            max_steps: clip.max_steps,
            every: 10,
            width: 240,
            height: 180,
            out: clip.out.clone(),
        };
        render::render_skill_video(&video).map(|_| ()).map_err(|e| e.to_string())
    })
}

fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// A preset name, or a job file in any of the forms `examples/` and `presets/` use.
pub fn load_job(job: &str) -> Result<metahrl_coordinator::JobSpec> {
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

pub fn run(args: RunArgs, bars: indicatif::MultiProgress) -> Result<()> {
    let mut spec = apply_sets(load_job(&args.job)?, &args.set)?;
    if let Some(seed) = args.seed {
        spec.seed = seed;
    }
    let threads = args.threads.unwrap_or_else(cores).max(1);
    let trainer = AntTrainer::new(LocalSampler::new(threads), args.data_dir.join("scratch"));
    let options = embedded::RunOptions { concurrent_units: args.concurrent_units, film: Some(skill_film()) };
    let run = embedded::run_in_terminal(spec, args.data_dir, trainer, threads, options, bars, shutdown_signal());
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
        let sampling = if args.threads > 0 {
            Sampling::Local { threads: args.threads }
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

/// Resolves at the first SIGINT or SIGTERM: the caller then stops at the unit's next recorded
/// step, which can take a while (a long rollout or update). A second one exits at once, with
/// 128 + the signal's number (130 for Ctrl-C) as a shell does: whoever presses Ctrl-C twice
/// does not want to wait. That is as safe as a SIGKILL, which the job survives: database
/// commits and checkpoint writes are atomic, so the next run resumes from the last checkpoint.
async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{Signal, SignalKind, signal};
        async fn next(int: &mut Signal, term: &mut Signal) -> (&'static str, i32) {
            tokio::select! {
                _ = int.recv() => ("SIGINT", 130),
                _ = term.recv() => ("SIGTERM", 143),
            }
        }
        // Both handlers stay installed after the first signal (tokio never restores the default
        // action), so the second one must be listened for or it would be swallowed.
        let (mut int, mut term) = match (signal(SignalKind::interrupt()), signal(SignalKind::terminate())) {
            (Ok(int), Ok(term)) => (int, term),
            _ => {
                let _ = tokio::signal::ctrl_c().await;
                return;
            }
        };
        let (first, _) = next(&mut int, &mut term).await;
        eprintln!("\nmetahrl: {first}: stopping at the next step; press Ctrl-C again to exit at once");
        tokio::spawn(async move {
            let (second, code) = next(&mut int, &mut term).await;
            eprintln!(
                "\nmetahrl: second signal ({second}): exiting now without waiting for the step; \
                 the next run resumes from the last checkpoint"
            );
            std::process::exit(code);
        });
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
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
    if let Some(n) = args.concurrent_units {
        config.concurrent_units = n;
    }
    if let Some(job) = &args.cancel {
        let record = metahrl_coordinator::cancel_offline(config.data_dir.clone(), job)
            .with_context(|| format!("cancelling {job} in {}", config.data_dir.display()))?;
        println!("{} {}", record.id, record.status.name());
        return Ok(());
    }
    config.auth()?;
    // Without a learner the training happens in this process, which then exports its metrics.
    let learners = metahrl_serve::resolve::split_urls(&args.learner);
    config.trains_here = learners.is_empty();
    runtime()?.block_on(async move {
        let listener = bind(config.listen).await?;
        let metrics = match config.metrics_listen {
            Some(a) => Some(bind(a).await?),
            None => None,
        };
        let trainer: std::sync::Arc<dyn metahrl_coordinator::Trainer> = if learners.is_empty() {
            let threads = args.threads.unwrap_or_else(cores).max(1);
            AntTrainer::new(LocalSampler::new(threads), config.data_dir.join("scratch"))
        } else {
            let token = args.learner_token.or(config.token.clone());
            let remote =
                RemoteTrainer::new(&learners, token, tokio::runtime::Handle::current()).context("--learner")?;
            std::sync::Arc::new(remote)
        };
        Ok(metahrl_coordinator::run(config, listener, metrics, trainer, Some(skill_film()), shutdown_signal()).await?)
    })
}

#[derive(Args, Debug)]
pub struct MjcfArgs {
    /// The body and floor (the nominal ant if neither is given).
    #[command(flatten)]
    pub env: ConfigArgs,
    /// Add the walls of this maze, as the maze task compiles it.
    #[arg(long)]
    pub with_maze: bool,
    #[command(flatten)]
    pub maze: MazeArgs,
}

/// A maze: a layout with its geometry (a job's `maze` section, from flags).
#[derive(Args, Debug, Clone)]
pub struct MazeArgs {
    /// `maze1`, `maze2`, or a file of grid rows (`1` wall, `0` free, `r` start, `g` goal).
    #[arg(long, value_parser = parse_maze, default_value = "maze1")]
    pub maze: MazeLayout,
    /// Side of a cell, m (the authors': 2).
    #[arg(long, default_value_t = 2.0)]
    pub cell_size: f64,
    /// Height of the walls, m (the authors': 1).
    #[arg(long, default_value_t = 1.0)]
    pub wall_height: f64,
    /// The maze's stall rule as `WINDOW,METRES` (`100,0.5`): a skill choice ends once the ant
    /// advanced less than METRES along the skill's direction over the last WINDOW env steps.
    /// None by default: every choice lasts `--skill-horizon` steps.
    #[arg(long, value_parser = parse_stall, value_name = "WINDOW,METRES")]
    pub skill_stall: Option<SkillStall>,
}

fn parse_stall(text: &str) -> Result<SkillStall, String> {
    let (window, metres) = text.split_once(',').ok_or("expected WINDOW,METRES, e.g. 100,0.5")?;
    let window = window.trim().parse().map_err(|e| format!("WINDOW {window:?}: {e}"))?;
    let min_progress_m = metres.trim().parse().map_err(|e| format!("METRES {metres:?}: {e}"))?;
    Ok(SkillStall { window, min_progress_m })
}

impl MazeArgs {
    /// The maze asked for, validated (errors name the flag's field).
    fn spec(&self) -> Result<MazeSpec> {
        let spec = MazeSpec {
            layout: self.maze.clone(),
            cell_size: self.cell_size,
            wall_height: self.wall_height,
            skill_stall: self.skill_stall,
        };
        spec.validate().map_err(|e| anyhow::anyhow!("--maze {e}"))?;
        Ok(spec)
    }
}

/// A body and floor: one of the paper's presets, or your own.
#[derive(Args, Debug, Clone)]
pub struct ConfigArgs {
    /// A preset: `low_friction_big_torso`, `asymmetric_ankles`, `asymmetric_friction_big_torso`
    /// (Table 1), `low_friction`, `asymmetric_friction`, `difficult` (Table 2).
    #[arg(long, conflicts_with = "config", value_parser = parse_preset)]
    pub preset: Option<Preset>,
    /// Your own configuration as JSON, or a file holding it, e.g. `{"name": "my_robot",
    /// "friction": [0.6, 0.2], "torso_scale": 0.9, "ankle_scale": [1, 1, 1, 0.5]}`
    /// (`ctrl_range` optional, default 50; `name` optional here, default `custom`).
    #[arg(long, value_name = "JSON|FILE")]
    pub config: Option<String>,
}

impl ConfigArgs {
    /// The configuration asked for, validated (errors name the field), or None.
    fn get(&self) -> Result<Option<TestConfig>> {
        if let Some(p) = self.preset {
            return Ok(Some(p.into()));
        }
        let Some(text) = &self.config else { return Ok(None) };
        let text = if text.trim_start().starts_with('{') {
            text.to_owned()
        } else {
            std::fs::read_to_string(text).with_context(|| format!("--config: reading {text}"))?
        };
        let mut value: serde_json::Value = serde_json::from_str(&text).context("--config: not JSON")?;
        if let Some(object) = value.as_object_mut() {
            object.entry("name").or_insert_with(|| "custom".into());
        }
        let c: TestConfig = serde_path_to_error::deserialize(value).map_err(|e| {
            let path = e.path().to_string();
            anyhow::anyhow!("--config{}: {}", if path == "." { String::new() } else { format!(" {path}") }, e.inner())
        })?;
        c.validate().map_err(|e| anyhow::anyhow!("--config {}: {e}", e.field))?;
        Ok(Some(c))
    }

    /// The configuration asked for, or the nominal ant.
    fn or_nominal(&self) -> Result<TestConfig> {
        let nominal =
            || TestConfig::custom("nominal", metahrl_core::EnvConfig::default()).expect("the nominal ant is valid");
        Ok(self.get()?.unwrap_or_else(nominal))
    }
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

/// `--maze`: `maze1`, `maze2`, or a file of grid rows.
fn parse_maze(s: &str) -> Result<MazeLayout, String> {
    match s {
        "maze1" => Ok(MazeLayout::Maze1),
        "maze2" => Ok(MazeLayout::Maze2),
        file => {
            let text = std::fs::read_to_string(file)
                .map_err(|e| format!("expected maze1, maze2 or a file of grid rows; reading {file:?}: {e}"))?;
            Ok(MazeLayout::Grid(text.lines().filter(|l| !l.trim().is_empty()).map(str::to_owned).collect()))
        }
    }
}

/// `metahrl mjcf`: the generated model of a configuration on stdout (for `python -m
/// mujoco.viewer`, the SB3 reference, or any other MuJoCo tool).
pub fn mjcf(args: MjcfArgs) -> Result<()> {
    use metahrl_actor::env::{EnvParams, maze, mjcf};
    let config = args.env.or_nominal()?.config();
    let params = EnvParams::default();
    let walls = if args.with_maze {
        let spec = args.maze.spec()?;
        maze::walls(&spec.grid().map_err(|e| anyhow::anyhow!("--maze {e}"))?, spec.wall_height)
    } else {
        Vec::new()
    };
    print!("{}", mjcf::ant_xml(&config, &params.ant, &walls));
    Ok(())
}

pub fn render(args: RenderArgs) -> Result<()> {
    use metahrl_actor::render;
    let chosen = args.env.or_nominal()?;
    let config = chosen.config();
    if args.width == 0 || args.height == 0 || args.width > 1280 || args.height > 960 {
        bail!("--width/--height: {}x{} is outside 1x1..1280x960", args.width, args.height);
    }
    if args.skill_horizon == 0 || args.steps == 0 {
        bail!("--skill-horizon and --steps must be positive");
    }
    if let (Some(out), Some(policy), Some(skill)) = (&args.video, &args.policy, args.skill) {
        let video = render::SkillVideo {
            config,
            skill,
            reward: Default::default(),
            policy: std::sync::Arc::new(load_policy(policy)?),
            seed: args.seed,
            max_steps: args.steps,
            every: args.every,
            width: args.width,
            height: args.height,
            out: out.clone(),
        };
        let (frames, steps) = render::render_skill_video(&video)?;
        println!("wrote {} ({frames} frames of a {steps}-step episode, {})", out.display(), chosen.name());
        return Ok(());
    }
    if let Some(dir) = &args.master_dir {
        let files = metahrl_job::MasterFiles::of(dir);
        let [px, mx, py, my] = files.skills().map(|p| load_policy(&p).map(std::sync::Arc::new));
        let trained = render::TrainedEpisodes {
            config,
            maze: args.maze.spec()?,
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
    let spec = args.maze.spec()?;
    let (grid, path) = render::random_hierarchy_path(&config, &spec, args.seed, args.steps, args.skill_horizon)?;
    render::render_maze_path(&grid, &path, &args.maze_out)?;
    println!("wrote {} (top-down {}, {} path points)", args.maze_out.display(), spec.label(), path.len());
    render::render_ant(&config, args.width, args.height, 25, &args.out)?;
    println!("wrote {} (the ant, {})", args.out.display(), metahrl_coordinator::results::config_label(&chosen));
    Ok(())
}
