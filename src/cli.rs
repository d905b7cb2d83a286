//! Subcommand arguments and their dispatch to the library crates.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use metahrl_actor::transport::TransportKind;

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
    let status = rt.block_on(metahrl_coordinator::health::check(&args.addr, &args.service, timeout))?;
    println!("{}", status.as_str_name());
    if status != metahrl_coordinator::health::ServingStatus::Serving {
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
    #[arg(long)]
    pub auth_disabled: bool,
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
    config.auth_disabled |= args.auth_disabled;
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

#[derive(Args, Debug)]
pub struct RenderArgs {
    /// Output PNG of the ant (MuJoCo offscreen rendering through EGL).
    #[arg(long, default_value = "ant.png")]
    pub out: PathBuf,
    /// Environment preset (`low_friction_big_torso`, `difficult`, ...); the nominal ant if absent.
    #[arg(long)]
    pub preset: Option<String>,
    /// Output PNG of the top-down maze picture with the ant's path.
    #[arg(long, default_value = "maze.png")]
    pub maze_out: PathBuf,
    /// Which maze: `maze1` or `maze2`.
    #[arg(long, value_parser = ["maze1", "maze2"], default_value = "maze1")]
    pub maze: String,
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
    #[arg(long, value_parser = ["+x", "-x", "+y", "-y"], allow_hyphen_values = true)]
    pub skill: String,
    /// The Table 1 preset to adapt to.
    #[arg(long)]
    pub preset: String,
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
    #[arg(long, value_parser = ["+x", "-x", "+y", "-y"], allow_hyphen_values = true)]
    pub skill: String,
    /// A preset to run in; absent: a new configuration from the training distribution each
    /// episode, as the skills train.
    #[arg(long)]
    pub preset: Option<String>,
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

/// `metahrl episodes`: how a policy's episodes end. The loop is the skill rollout's (reset
/// from the episode's seeded RNG, sampled actions), watched from outside so that the torso's
/// height at the end is seen: the trajectory only says "fell".
pub fn episodes(args: EpisodesArgs) -> Result<()> {
    use metahrl_actor::env::{Env, EnvParams, SkillEnv};
    use metahrl_core::layout::{ACT_DIM, SKILL_OBS_DIM};
    use metahrl_core::policy::{Actor, Mlp, PolicyNet};
    use metahrl_core::rng::{Rng, derive_seed};
    use metahrl_core::trajectory::EpisodeEnd;

    let skill = metahrl_core::SkillDirection::from_name(&args.skill)
        .ok_or_else(|| anyhow::anyhow!("--skill: expected +x, -x, +y or -y, got {:?}", args.skill))?;
    let preset = match &args.preset {
        None => None,
        Some(name) => Some(
            metahrl_core::config::Preset::from_name(name)
                .ok_or_else(|| anyhow::anyhow!("--preset: unknown preset {name:?}"))?,
        ),
    };
    if args.episodes == 0 || args.steps == 0 {
        bail!("--episodes and --steps must be positive");
    }
    let b = metahrl_coordinator::policy_file::load(&args.policy)
        .with_context(|| format!("loading {}", args.policy.display()))?;
    let policy = PolicyNet::new(b.policy.shape.clone(), b.policy.head, b.policy.params.clone())?;
    let critic = Mlp::new(b.critic.shape.clone(), b.critic.params.clone())?;
    let mut actor = Actor::new(policy, critic, b.normalizer.clone())?;
    let reward = match &args.job {
        Some(job) => load_job(job)?.skill_reward,
        None => Default::default(),
    };
    let params = EnvParams::default();
    let band = params.termination.z_range;
    let distribution = metahrl_core::config::TrainingDistribution::default();
    let (mut time_limit, mut above, mut below, mut flipped, mut unstable) = (0u32, 0u32, 0u32, 0u32, 0u32);
    let (mut steps, mut returns) = (Vec::new(), Vec::new());
    for e in 0..args.episodes {
        let mut rng = Rng::new(derive_seed(args.seed, &[u64::from(e)]));
        let config = preset.map_or_else(|| distribution.sample(&mut rng), |p| p.config());
        let mut env = SkillEnv::new(&config, &params, skill, reward, args.steps)?;
        env.reset(&mut rng);
        let (mut obs, mut action, mut ret) = ([0f32; SKILL_OBS_DIM], [0f32; ACT_DIM], 0.0);
        env.observe(&mut obs);
        let end = loop {
            actor.act_gaussian(&obs, &mut rng, false, &mut action);
            let step = env.step(&action);
            ret += step.reward;
            env.observe(&mut obs);
            if let Some(end) = step.end {
                break end;
            }
        };
        let z = env.ant.torso_position()[2];
        match end {
            EpisodeEnd::Fell if z > band[1] => above += 1,
            EpisodeEnd::Fell if z < band[0] => below += 1,
            EpisodeEnd::Fell => flipped += 1,
            EpisodeEnd::Unstable => unstable += 1,
            _ => time_limit += 1,
        }
        steps.push(f64::from(env.steps()));
        returns.push(ret);
    }
    let (mean_steps, _) = metahrl_coordinator::results::mean_std(&steps);
    let (mean_return, std_return) = metahrl_coordinator::results::mean_std(&returns);
    let line = serde_json::json!({
        "policy": args.policy,
        "skill": skill.name(),
        "preset": preset.map_or("training_distribution", |p| p.name()),
        "episodes": args.episodes,
        "time_limit": args.steps,
        "ends": {
            "time_limit": time_limit,
            "torso_above_band": above,
            "torso_below_band": below,
            "upside_down": flipped,
            "unstable": unstable,
        },
        "mean_episode_steps": mean_steps,
        "mean_return": mean_return,
        "std_return": std_return,
    });
    println!("{line}");
    Ok(())
}

/// Accepts every report and keeps no checkpoint: a meta-test that runs once, for a person.
struct Detached;

impl metahrl_coordinator::trainer::Context for Detached {
    fn report(
        &mut self,
        _: metahrl_coordinator::trainer::Progress,
    ) -> Result<(), metahrl_coordinator::trainer::TrainError> {
        Ok(())
    }
    fn stop_requested(&self) -> bool {
        false
    }
    fn save_checkpoint(&mut self, _: u64, _: &[u8]) -> Result<(), metahrl_coordinator::trainer::TrainError> {
        Ok(())
    }
    fn load_checkpoint(&mut self) -> Result<Option<(u64, Vec<u8>)>, metahrl_coordinator::trainer::TrainError> {
        Ok(None)
    }
}

pub fn meta_test(args: MetaTestArgs) -> Result<()> {
    use metahrl_coordinator::Trainer as _;
    use metahrl_core::config::Preset;

    let mut spec = load_job(&args.job)?;
    if let Some(lr) = args.lr {
        if !(lr.is_finite() && lr >= 0.0) {
            bail!("--lr: must be a finite number >= 0, got {lr}");
        }
        spec.budget.meta_test_lr = lr;
    }
    let skill = metahrl_core::SkillDirection::from_name(&args.skill)
        .ok_or_else(|| anyhow::anyhow!("--skill: expected +x, -x, +y or -y, got {:?}", args.skill))?;
    let preset = Preset::from_name(&args.preset).ok_or_else(|| {
        let names: Vec<&str> = Preset::ALL.iter().map(|p| p.name()).collect();
        anyhow::anyhow!("--preset: unknown preset {:?}; expected one of {names:?}", args.preset)
    })?;
    let sampler = metahrl_coordinator::ant::LocalSampler::new(args.threads.unwrap_or_else(cores).max(1));
    // Meta-test keeps no checkpoint, so the trainer's scratch directory is never created.
    let trainer = metahrl_coordinator::ant_trainer::AntTrainer::new(sampler, std::env::temp_dir().join("metahrl"));
    let job = metahrl_coordinator::trainer::MetaTest {
        skill,
        // Only the file matters to the trainer; the name is for reports.
        init: metahrl_coordinator::Init::Pretrained,
        preset,
        env: preset.config(),
        seed: args.seed,
        reward: spec.skill_reward,
        budget: spec.budget,
        hyper: spec.hyperparameters.clone(),
        initial: args.policy.clone(),
    };
    let outcome = trainer
        .meta_test(&job, &mut Detached)
        .map_err(|e| anyhow::anyhow!("meta-test of {}: {e}", args.policy.display()))?;
    let line = serde_json::json!({
        "policy": args.policy,
        "skill": skill.name(),
        "preset": preset.name(),
        "lr": spec.budget.meta_test_lr,
        "seed": args.seed,
        "outcome": outcome,
    });
    println!("{line}");
    Ok(())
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

/// The terminal progress line of `metahrl run`: stage, unit, iterations, env steps/s, ETA.
struct ProgressLine {
    planned: u64,
    started: std::time::Instant,
    first_steps: Option<u64>,
    last_draw: Option<std::time::Instant>,
    tty: bool,
}

fn human(n: f64) -> String {
    match n {
        n if n >= 1e6 => format!("{:.2}M", n / 1e6),
        n if n >= 1e3 => format!("{:.1}k", n / 1e3),
        n => format!("{n:.0}"),
    }
}

fn clock(s: f64) -> String {
    let s = s.max(0.0) as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

impl ProgressLine {
    fn update(&mut self, r: &metahrl_coordinator::store::JobRecord) {
        use std::io::Write as _;
        let now = std::time::Instant::now();
        // A terminal gets 5 redraws a second; a log file one line every 15 s.
        let every = if self.tty { 0.2 } else { 15.0 };
        if self.last_draw.is_some_and(|t| now.duration_since(t).as_secs_f64() < every) && !r.status.is_terminal() {
            return;
        }
        self.last_draw = Some(now);
        let p = &r.progress;
        let first = *self.first_steps.get_or_insert(p.env_steps);
        let elapsed = now.duration_since(self.started).as_secs_f64();
        let rate = if elapsed > 1.0 { p.env_steps.saturating_sub(first) as f64 / elapsed } else { 0.0 };
        let eta = if rate > 0.0 { clock(self.planned.saturating_sub(p.env_steps) as f64 / rate) } else { "-".into() };
        let line = format!(
            "[{}] unit {}/{} {} | iter {}/{} | {}/{} env steps | {} steps/s | elapsed {} | ETA {}",
            if p.stage.is_empty() { r.status.name() } else { &p.stage },
            (p.unit_index + 1).min(p.units_total.max(1)),
            p.units_total,
            p.unit,
            p.iteration,
            p.iterations_total,
            human(p.env_steps as f64),
            human(self.planned as f64),
            human(rate),
            clock(elapsed),
            eta,
        );
        let mut err = std::io::stderr().lock();
        if self.tty {
            let _ = write!(err, "\r\x1b[2K{line}");
        } else {
            let _ = writeln!(err, "{line}");
        }
        let _ = err.flush();
    }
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
    use std::io::IsTerminal as _;
    let mut spec = apply_sets(load_job(&args.job)?, &args.set)?;
    if let Some(seed) = args.seed {
        spec.seed = seed;
    }
    let threads = args.threads.unwrap_or_else(cores).max(1);
    let planned = spec.planned_env_steps().total;
    let sampler = metahrl_coordinator::ant::LocalSampler::new(threads);
    let trainer = metahrl_coordinator::ant_trainer::AntTrainer::new(sampler, args.artifacts.join("scratch"));
    eprintln!(
        "metahrl run: job {:?}, {} units, {} planned env steps, {threads} rollout threads, artifacts in {}",
        spec.name,
        metahrl_coordinator::pipeline::plan(&spec).len(),
        human(planned as f64),
        args.artifacts.display()
    );
    let started = std::time::Instant::now();
    let mut line =
        ProgressLine { planned, started, first_steps: None, last_draw: None, tty: std::io::stderr().is_terminal() };
    let rt = tokio::runtime::Runtime::new().context("starting the tokio runtime")?;
    let result = rt.block_on(metahrl_coordinator::embedded::run(
        spec,
        args.artifacts.clone(),
        trainer,
        shutdown_signal(),
        |r| line.update(r),
    ));
    eprintln!();
    let (record, dir) = result?;
    let wall = started.elapsed().as_secs_f64();
    println!("job {} {} in {} (wall {wall:.0} s)", record.id, record.status.name(), clock(wall));
    println!("results_digest: {}", metahrl_coordinator::service::results_message(&record).results_digest);
    println!("report: {}", dir.join("report.md").display());
    if let Ok(report) = std::fs::read_to_string(dir.join("report.md")) {
        println!("\n{report}");
    }
    match record.status {
        metahrl_coordinator::store::JobStatus::Succeeded => Ok(()),
        s => bail!("job {} ended {}: {}", record.id, s.name(), record.error.as_deref().unwrap_or("no error recorded")),
    }
}

pub fn learner(args: LearnerArgs) -> Result<()> {
    use metahrl_coordinator::ant_trainer::AntTrainer;
    use metahrl_coordinator::auth::Auth;
    let auth = match (&args.token, args.no_auth) {
        (Some(t), false) if !t.trim().is_empty() => Auth::Token(t.clone()),
        (None, true) => Auth::Disabled,
        (Some(_), true) => bail!("--token and --no-auth: choose one"),
        _ => bail!("--token (or METAHRL_TOKEN) is required unless --no-auth"),
    };
    let rt = tokio::runtime::Runtime::new().context("starting the tokio runtime")?;
    rt.block_on(async move {
        let listener =
            tokio::net::TcpListener::bind(args.listen).await.with_context(|| format!("binding {}", args.listen))?;
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let stopped = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
            let _ = rx.wait_for(|s| *s).await;
        };
        let scratch = args.data_dir.clone();
        let mut tasks = Vec::new();
        let trainer: std::sync::Arc<dyn metahrl_coordinator::Trainer> = if args.local_workers > 0 {
            AntTrainer::new(metahrl_coordinator::ant::LocalSampler::new(args.local_workers), scratch.clone())
        } else {
            let pool_config = metahrl_actor::pool::PoolConfig {
                token: if args.no_auth { None } else { args.actor_token.clone().or(args.token.clone()) },
                auth_disabled: args.no_auth,
                ..Default::default()
            };
            let pool = metahrl_actor::pool::Pool::new(pool_config)?;
            let actor_listener = tokio::net::TcpListener::bind(args.actor_listen)
                .await
                .with_context(|| format!("binding {}", args.actor_listen))?;
            tracing::info!(addr = %args.actor_listen, "actor gateway listening");
            let (p, rx) = (pool.clone(), stop_rx.clone());
            tasks.push(tokio::spawn(async move {
                if let Err(e) = p.serve(actor_listener, stopped(rx)).await {
                    tracing::error!(error = %e, "actor gateway stopped");
                }
            }));
            let sampler = metahrl_coordinator::ant::PoolSampler::new(pool, tokio::runtime::Handle::current())
                .with_shutdown(stop_rx.clone());
            AntTrainer::new(sampler, scratch.clone())
        };
        let service = metahrl_coordinator::remote::LearnerService::new(trainer, scratch, stop_rx.clone());
        if let Some(addr) = args.metrics_listen {
            let l = tokio::net::TcpListener::bind(addr).await.with_context(|| format!("binding {addr}"))?;
            let (t, rx) = (service.telemetry.clone(), stop_rx.clone());
            tasks.push(tokio::spawn(metahrl_coordinator::telemetry::serve_metrics(l, t, stopped(rx))));
        }
        let shutdown = async move {
            shutdown_signal().await;
            tracing::info!("shutdown signal: stopping");
            let _ = stop_tx.send(true);
        };
        metahrl_coordinator::remote::serve_learner(service, auth, listener, shutdown).await?;
        for t in tasks {
            let _ = t.await;
        }
        Ok(())
    })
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
    let rt = tokio::runtime::Runtime::new().context("starting the tokio runtime")?;
    rt.block_on(async move {
        let listener =
            tokio::net::TcpListener::bind(config.listen).await.with_context(|| format!("binding {}", config.listen))?;
        let metrics = match config.metrics_listen {
            Some(a) => Some(tokio::net::TcpListener::bind(a).await.with_context(|| format!("binding {a}"))?),
            None => None,
        };
        let trainer: std::sync::Arc<dyn metahrl_coordinator::Trainer> = match &args.learner {
            Some(url) => {
                let token = args.learner_token.clone().or(config.token.clone());
                let remote = metahrl_coordinator::remote::RemoteTrainer::new(
                    url.clone(),
                    token,
                    tokio::runtime::Handle::current(),
                );
                std::sync::Arc::new(remote)
            }
            None => {
                let threads = args.local_workers.unwrap_or_else(cores).max(1);
                let sampler = metahrl_coordinator::ant::LocalSampler::new(threads);
                metahrl_coordinator::ant_trainer::AntTrainer::new(sampler, config.data_dir.join("scratch"))
            }
        };
        metahrl_coordinator::run(config, listener, metrics, trainer, shutdown_signal()).await?;
        Ok(())
    })
}

#[derive(Args, Debug)]
pub struct MjcfArgs {
    /// Environment preset (`low_friction_big_torso`, `difficult`, ...); the nominal ant if
    /// neither this nor `--config` is given.
    #[arg(long, conflicts_with = "config")]
    pub preset: Option<String>,
    /// An inline configuration as JSON (or a file holding it), e.g.
    /// `{"friction":[0.6,0.2],"torso_scale":0.9,"ankle_scale":[1,1,1,0.5],"ctrl_range":50}`.
    #[arg(long)]
    pub config: Option<String>,
    /// Add a maze's walls (`maze1` or `maze2`), as the maze task compiles it.
    #[arg(long, value_parser = ["maze1", "maze2"])]
    pub maze: Option<String>,
}

/// An environment configuration from `--preset NAME` or `--config JSON|FILE` (nominal if neither).
fn env_config_arg(preset: Option<&str>, config: Option<&str>) -> Result<metahrl_core::EnvConfig> {
    use metahrl_core::config::Preset;
    let c = match (preset, config) {
        (Some(name), _) => Preset::from_name(name)
            .ok_or_else(|| {
                let names: Vec<&str> = Preset::ALL.iter().map(|p| p.name()).collect();
                anyhow::anyhow!("--preset: unknown preset {name:?}; expected one of {names:?}")
            })?
            .config(),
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

/// `metahrl mjcf`: the generated model of a configuration on stdout (for `python -m
/// mujoco.viewer`, the SB3 reference, or any other MuJoCo tool).
pub fn mjcf(args: MjcfArgs) -> Result<()> {
    use metahrl_actor::env::{EnvParams, Maze, mjcf};
    use metahrl_core::task::MazeId;
    let config = env_config_arg(args.preset.as_deref(), args.config.as_deref())?;
    let params = EnvParams::default();
    let walls = match args.maze.as_deref() {
        None => Vec::new(),
        Some(name) => {
            let id = match name {
                "maze1" => MazeId::Maze1,
                "maze2" => MazeId::Maze2,
                other => bail!("--maze: expected maze1 or maze2, got {other:?}"),
            };
            Maze::named(id, params.maze.scaling)?.walls(params.maze.wall_height)
        }
    };
    print!("{}", mjcf::ant_xml(&config, &params.ant, &walls));
    Ok(())
}

pub fn render(args: RenderArgs) -> Result<()> {
    use metahrl_actor::render;
    use metahrl_core::config::Preset;
    use metahrl_core::task::MazeId;

    let config = match &args.preset {
        None => metahrl_core::EnvConfig::default(),
        Some(name) => Preset::from_name(name)
            .ok_or_else(|| {
                let names: Vec<&str> = Preset::ALL.iter().map(|p| p.name()).collect();
                anyhow::anyhow!("--preset: unknown preset {name:?}; expected one of {names:?}")
            })?
            .config(),
    };
    let maze = match args.maze.as_str() {
        "maze1" => MazeId::Maze1,
        "maze2" => MazeId::Maze2,
        other => bail!("--maze: expected maze1 or maze2, got {other:?}"),
    };
    if args.width == 0 || args.height == 0 || args.width > 1280 || args.height > 960 {
        bail!("--width/--height: {}x{} is outside 1x1..1280x960", args.width, args.height);
    }
    if let Some(dir) = &args.master_dir {
        return render_trained(&args, dir, config, maze);
    }
    let (grid, path) = render::random_hierarchy_path(&config, maze, args.seed, args.steps, args.skill_horizon)?;
    render::render_maze_path(&grid, &path, &args.maze_out)?;
    println!("wrote {} (top-down {maze:?}, {} path points)", args.maze_out.display(), path.len());
    render::render_ant(&config, args.width, args.height, 25, &args.out)?;
    println!("wrote {} (the ant, {})", args.out.display(), args.preset.as_deref().unwrap_or("nominal config"));
    Ok(())
}

/// `metahrl render --master-dir`: episodes of a trained hierarchy, the first success and the
/// first failure drawn from above.
fn render_trained(
    args: &RenderArgs,
    dir: &std::path::Path,
    config: metahrl_core::EnvConfig,
    maze: metahrl_core::task::MazeId,
) -> Result<()> {
    use metahrl_core::task::{RolloutLength, RolloutTask, TaskKind};
    use metahrl_core::trajectory::EpisodeEnd;
    use std::sync::Arc;

    if args.skill_horizon == 0 || args.steps == 0 {
        bail!("--skill-horizon and --steps must be positive");
    }
    let files = metahrl_coordinator::pipeline::MasterFiles::of(dir);
    let load = |p: &std::path::Path| {
        metahrl_coordinator::policy_file::load(p).map(Arc::new).with_context(|| format!("loading {}", p.display()))
    };
    let [px, mx, py, my] = files.skills();
    let skills = [load(&px)?, load(&mx)?, load(&py)?, load(&my)?];
    let master = load(&files.master)?;
    let out = |what: &str| {
        let stem = args.maze_out.file_stem().map_or("maze".into(), |s| s.to_string_lossy().into_owned());
        let oracle = if args.oracle { "-oracle" } else { "" };
        args.maze_out.with_file_name(format!("{stem}{oracle}-{what}.png"))
    };
    let (mut drawn_success, mut drawn_failure, mut successes) = (false, false, 0);
    let mut run = 0;
    while run < args.episodes && !(drawn_success && drawn_failure) {
        let task = RolloutTask {
            task_id: u64::from(run),
            seed: metahrl_core::rng::derive_seed(args.seed, &[u64::from(run)]),
            env: config,
            kind: TaskKind::Maze {
                maze,
                skill_horizon: args.skill_horizon,
                skills: skills.clone(),
                deterministic_skills: false,
            },
            policy: master.clone(),
            length: RolloutLength::Episodes(1),
            max_episode_steps: args.steps,
            deterministic: false,
        };
        let (success, env_steps, grid, path, choices) = if args.oracle {
            let r = metahrl_actor::render::oracle_hierarchy_path(
                &config,
                maze,
                &skills,
                task.seed,
                args.steps,
                args.skill_horizon,
            )?;
            (r.reached_goal, r.env_steps, r.maze, r.path, r.choices)
        } else {
            let (traj, grid, path) = metahrl_actor::rollout::trace_maze(&task)?;
            let episode = traj.episodes.first().context("a one-episode task returns its episode")?;
            let choices = traj.actions.iter().map(|&a| a as usize).collect();
            (episode.end == EpisodeEnd::Goal, episode.env_steps, grid, path, choices)
        };
        successes += usize::from(success);
        let choices: Vec<String> = choices.iter().map(|c: &usize| c.to_string()).collect();
        println!(
            "episode {run}: {} after {env_steps} env steps; skills chosen (0 +x, 1 -x, 2 +y, 3 -y): {}",
            if success { "goal" } else { "no goal" },
            choices.join(" ")
        );
        let drawn = if success { &mut drawn_success } else { &mut drawn_failure };
        if !*drawn {
            let file = out(if success { "success" } else { "failure" });
            metahrl_actor::render::render_maze_path(&grid, &path, &file)?;
            println!("wrote {} (episode {run}, {} path points)", file.display(), path.len());
            *drawn = true;
        }
        run += 1;
    }
    println!("{successes} of {run} episodes reached the goal");
    Ok(())
}
