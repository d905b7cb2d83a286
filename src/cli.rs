//! Subcommand arguments and their dispatch to the library crates.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::{Args, Subcommand};
use metahrl_actor::transport::TransportKind;

#[derive(Args, Debug)]
pub struct RunArgs {
    /// Job file (JSON JobSpec) or the name of a preset under `presets/` (`quick`, `paper`).
    #[arg(long, default_value = "quick")]
    pub job: String,
    /// Where the job's artifacts (checkpoints, metrics, plots, report) go.
    #[arg(long, default_value = "artifacts")]
    pub artifacts: PathBuf,
}

#[derive(Args, Debug)]
pub struct ServiceArgs {
    /// Service configuration file (TOML).
    #[arg(long)]
    pub config: Option<PathBuf>,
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
    #[arg(long)]
    pub transport: Option<String>,
    /// `ant` (MuJoCo) or `synthetic` (deterministic stand-in without physics, for transport tests).
    #[arg(long, default_value = "ant")]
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
    #[arg(long, hide = true, default_value = "grpc")]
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
    #[arg(long, default_value = "grpc")]
    pub transport: String,
    /// Actor processes (one worker each).
    #[arg(long, default_value_t = 2)]
    pub actors: usize,
    /// Timed batches after the warm-up; the report gives the median.
    #[arg(long, default_value_t = 5)]
    pub runs: usize,
}

pub fn actor(args: ActorArgs) -> Result<()> {
    use anyhow::Context as _;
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
    #[arg(long)]
    pub preset: Option<String>,
    /// Output PNG of the top-down maze picture with the ant's path.
    #[arg(long, default_value = "maze.png")]
    pub maze_out: PathBuf,
    /// Which maze: `maze1` or `maze2`.
    #[arg(long, default_value = "maze1")]
    pub maze: String,
    /// Seed of the path's (untrained, random) policies and reset noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Env steps of the path.
    #[arg(long, default_value_t = 2000)]
    pub steps: u32,
    /// Image size of the ant picture, width x height pixels (at most 1280 x 960).
    #[arg(long, default_value_t = 640)]
    pub width: usize,
    #[arg(long, default_value_t = 480)]
    pub height: usize,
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
    /// PPO update samples/s and MAML meta-step seconds (second and first order).
    Learner(BenchCommon),
    /// gRPC and iceoryx2 throughput (1 MiB chunks) and small-message latency.
    Transport(TransportBenchArgs),
    /// End-to-end env steps/s of the rollout pool with N actors.
    Rollout(RolloutBenchArgs),
    /// PPO training of the +x skill end to end: env steps/s and where the time goes.
    Train(BenchCommon),
}

#[derive(Args, Debug)]
pub struct BenchCommon {
    /// Print JSON (the only format; accepted for scripts that pass it).
    #[arg(long)]
    pub json: bool,
}

pub fn init_tracing(json: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    if json {
        builder.json().init();
    } else {
        builder.init();
    }
}

/// A subcommand that does not work yet says so and fails; it never pretends.
pub fn not_yet(what: &str, arrives_with: &str, _args: &impl std::fmt::Debug) -> Result<()> {
    bail!("`metahrl {what}` is not implemented yet: it arrives with {arrives_with}")
}

pub fn run(args: RunArgs) -> Result<()> {
    not_yet("run", "the coordinator issue (#6)", &args)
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
    use anyhow::Context as _;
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
        // Until the learner and actors plug in, jobs are accepted and stored but every unit
        // fails with a message saying so.
        let trainer = std::sync::Arc::new(metahrl_coordinator::UnavailableTrainer);
        metahrl_coordinator::run(config, listener, metrics, trainer, shutdown_signal()).await?;
        Ok(())
    })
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
    let (grid, path) = render::random_hierarchy_path(&config, maze, args.seed, args.steps, 200)?;
    render::render_maze_path(&grid, &path, &args.maze_out)?;
    println!("wrote {} (top-down {maze:?}, {} path points)", args.maze_out.display(), path.len());
    render::render_ant(&config, args.width, args.height, 25, &args.out)?;
    println!("wrote {} (the ant, {})", args.out.display(), args.preset.as_deref().unwrap_or("nominal config"));
    Ok(())
}

pub fn bench(args: BenchArgs) -> Result<()> {
    match args.bench {
        Bench::Env(_) => {
            let report = metahrl_actor::bench::env_bench(&Default::default())?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
        Bench::Learner(_) => {
            let report = metahrl_learner::bench::run(3)?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
        Bench::Transport(a) => bench_transport(a),
        Bench::Rollout(a) => {
            let transport = TransportKind::from_name(&a.transport)
                .ok_or_else(|| anyhow::anyhow!("--transport: expected grpc or iceoryx2, got {:?}", a.transport))?;
            let exe = std::env::current_exe()?;
            let report = metahrl_actor::bench_transport::bench_rollout(&exe, transport, a.actors.max(1), a.runs)?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
        Bench::Train(_) => not_yet("bench train", "the coordinator issue (#6)", &()),
    }
}
