//! `metahrl-bench`: every benchmark behind `metahrl bench`, kept out of the library crates so
//! that they hold only the domain. Each benchmark prints one JSON line; a figure is a median of
//! several runs, with its baseline measured in the same command.
//!
//! - `cli`: the subcommands' arguments ([`BenchArgs`]) and [`run`], which dispatches to the
//!   modules below and prints the report; the binary only parses and calls it.
//! - `env`: `bench env`: env steps/s with random and policy actions, beside bare `mj_step`.
//! - `learner`: `bench learner`: PPO update and MAML meta-step times on synthetic data of the
//!   paper's shapes, the FLOP counts the targets are read against, this core's FMA peak.
//! - `torch`: `bench learner --torch PY`: the same, in rounds beside the PyTorch reference.
//! - `transport`: `bench transport` (gRPC and iceoryx2 between two processes) and
//!   `bench rollout` (the pool end to end against N actor processes).
//! - `train`: `bench train`: whole PPO updates through the pool, and where the time goes.
//! - `learn`: `bench learn` and `bench adapt`: a skill trained from scratch by PPO and MAML,
//!   evaluated; a saved policy before and after MAML's inner step, paired.
//! - `maze`: `bench maze` (a run's skills in the maze under the oracles and its master) and
//!   `bench switch` (each skill taking over from another on the open floor).
//! - `master`: `bench master`: a master trained on a run's skills in any maze, with its
//!   success curve and PPO diagnostics, written as a job directory `bench maze` reads.
//!
//! The public surface is [`run`] and its arguments, and what the examples need:
//! [`learner_bench`] (`cargo run --release -p metahrl-bench --example bench_learner`), and
//! [`maml_tasks`] and [`synthetic_trajectory`] (`--example maml_step`, a profiling aid).

mod cli;
mod env;
mod learn;
mod learner;
mod master;
mod maze;
mod torch;
mod train;
mod transport;

pub use cli::{BenchArgs, JobLoader, run};
pub use learner::{LearnerBench, maml_tasks, run as learner_bench, synthetic_trajectory};
