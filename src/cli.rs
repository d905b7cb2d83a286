//! Subcommand arguments and their dispatch to the library crates.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::{Args, Subcommand};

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
pub struct RenderArgs {
    /// Output PNG.
    #[arg(long, default_value = "ant.png")]
    pub out: PathBuf,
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
    Transport(BenchCommon),
    /// End-to-end env steps/s of the rollout pool with N actors.
    Rollout(BenchCommon),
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

pub fn render(args: RenderArgs) -> Result<()> {
    not_yet("render", "the environments issue (#3)", &args)
}

pub fn bench(args: BenchArgs) -> Result<()> {
    match args.bench {
        Bench::Env(_) => not_yet("bench env", "the environments issue (#3)", &()),
        Bench::Learner(_) => not_yet("bench learner", "the learner issue (#4)", &()),
        Bench::Transport(_) => not_yet("bench transport", "the actors and transport issue (#5)", &()),
        Bench::Rollout(_) => not_yet("bench rollout", "the actors and transport issue (#5)", &()),
        Bench::Train(_) => not_yet("bench train", "the coordinator issue (#6)", &()),
    }
}
