//! `metahrl`: one binary, one subcommand per role. This file only parses arguments, sets up
//! logging and the shutdown signal, and hands over to a library's `run`.

use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};

mod cli;
mod job_client;

#[derive(Parser, Debug)]
#[command(
    name = "metahrl",
    version,
    about = "Meta-learned locomotion skills and a master policy for sparse-reward mazes"
)]
struct Args {
    /// Log as JSON lines instead of human-readable text.
    #[arg(long, global = true)]
    log_json: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the whole pipeline embedded in one process (coordinator, learner and actors).
    Run(cli::RunArgs),
    /// Serve the job API (gRPC `metahrl.v1.Coordinator`).
    Coordinator(cli::CoordinatorArgs),
    /// Serve the learner, driven by a coordinator.
    Learner(cli::LearnerArgs),
    /// Run an actor: pull rollout tasks, stream trajectories back.
    Actor(cli::ActorArgs),
    /// Rewrite the reports (report.md, results.json, plots) of every job under a data directory.
    Report(cli::ReportArgs),
    /// Render the ant in a configuration, or a maze with a path, to PNG.
    Render(cli::RenderArgs),
    /// Meta-test one trained skill policy on a preset, as the pipeline does, with the job's
    /// budget and any step size: prints the outcome as one JSON line.
    MetaTest(cli::MetaTestArgs),
    /// Run a skill policy for some episodes and say how they end (time limit, or the torso
    /// leaving its height band: above or below), as one JSON line.
    Episodes(cli::EpisodesArgs),
    /// Print the generated MJCF of a configuration (a preset or an inline JSON one).
    Mjcf(cli::MjcfArgs),
    /// Ask a coordinator or learner for its grpc.health.v1 status; exits 0 only if SERVING
    /// (the compose healthchecks).
    Health(cli::HealthArgs),
    /// Benchmarks; each prints one JSON line.
    Bench(metahrl_bench::BenchArgs),
    /// A client of a coordinator's job API: submit, watch, results, fetch, list, cancel.
    Job(job_client::JobArgs),
}

fn main() -> Result<ExitCode> {
    let args = Args::parse();
    // `metahrl run`'s progress bars, which log lines are written around.
    let bars = indicatif::MultiProgress::new();
    cli::init_tracing(args.log_json, &bars);
    let done = match args.command {
        // Its exit status says how the job ended (see `metahrl job watch --help`).
        Command::Job(a) => return Ok(job_client::run(a)),
        Command::Run(a) => cli::run(a, bars),
        Command::Coordinator(a) => cli::coordinator(a),
        Command::Learner(a) => cli::learner(a),
        Command::Actor(a) => cli::actor(a),
        Command::Report(a) => cli::report(a),
        Command::Render(a) => cli::render(a),
        Command::MetaTest(a) => cli::meta_test(a),
        Command::Episodes(a) => cli::episodes(a),
        Command::Mjcf(a) => cli::mjcf(a),
        Command::Health(a) => cli::health(a),
        Command::Bench(a) => metahrl_bench::run(a, cli::load_job),
    };
    done.map(|()| ExitCode::SUCCESS)
}
