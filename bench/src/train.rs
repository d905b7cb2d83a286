//! `metahrl bench train`: PPO training of the +x skill end to end, as a job runs it: actor
//! processes pulling tasks from the pool over gRPC, the learner updating after every
//! `rollouts_per_update` episodes of 1000 steps, and a checkpoint written after every update.
//!
//! The learner is synchronous (the paper's on-policy PPO): while it updates, the actors wait,
//! and while they roll out, it waits. The report splits the learner's wall time into those
//! parts, so the end-to-end rate reads against its two ceilings: the pool's rate alone
//! (`rollout`), and the update's (`update`).
//!
//! Beside it, the same training with rollouts on threads in this process (`LocalSampler`), so
//! the cost of distribution shows in the same command on the same (noisy) machine.

use std::path::Path;
use std::time::Instant;

use metahrl_actor::fixtures::spawn_actors;
use metahrl_actor::transport::TransportKind;
use metahrl_core::config::TrainingDistribution;
use metahrl_core::layout::{ACT_DIM, SKILL_OBS_DIM};
use metahrl_core::policy::Head;
use metahrl_core::rng::Rng;
use metahrl_core::task::{RolloutLength, SkillRewardOptions, TaskKind};
use metahrl_core::{SkillDirection, Trajectory};
use metahrl_learner::sampler::{RolloutRequest, SampleError, Sampler};
use metahrl_learner::{Ppo, PpoConfig};
use metahrl_trainer::pool::{Pool, PoolConfig};
use metahrl_trainer::sampler::{AntEnv, LocalSampler, PoolSampler};
use serde::Serialize;

#[derive(Debug, thiserror::Error)]
#[error("bench train: {0}")]
pub struct BenchError(String);

fn err(e: impl std::fmt::Display) -> BenchError {
    BenchError(e.to_string())
}

/// One measured training run.
#[derive(Debug, Clone, Serialize)]
pub struct TrainRun {
    pub env_steps: u64,
    pub wall_s: f64,
    pub env_steps_per_s: f64,
    /// Shares of wall time: the learner waiting for rollouts, updating, checkpointing.
    pub rollout_share: f64,
    pub update_share: f64,
    pub checkpoint_share: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct TrainBench {
    pub actors: usize,
    pub updates: usize,
    pub rollouts_per_update: usize,
    pub episode_length: u32,
    /// Medians over the runs, through the pool.
    pub env_steps_per_s: f64,
    pub rollout_share: f64,
    pub update_share: f64,
    pub checkpoint_share: f64,
    /// The same training on `actors` threads in this process (no pool, no processes).
    pub in_process_env_steps_per_s: f64,
    /// The reference the issue gives: stable-baselines3 PPO on Ant, these machines.
    pub sb3_env_steps_per_s: f64,
    pub runs: Vec<TrainRun>,
    pub in_process_runs: Vec<TrainRun>,
}

/// Times what passes through a sampler.
struct Timed<'a, S> {
    inner: &'a mut S,
    seconds: f64,
    env_steps: u64,
}

impl<S: Sampler> Sampler for Timed<'_, S> {
    type Env = S::Env;

    fn sample(&mut self, requests: &[RolloutRequest<S::Env>]) -> Result<Vec<Trajectory>, SampleError> {
        let t = Instant::now();
        let out = self.inner.sample(requests)?;
        self.seconds += t.elapsed().as_secs_f64();
        self.env_steps += out.iter().map(Trajectory::env_steps).sum::<u64>();
        Ok(out)
    }
}

fn train<S: Sampler<Env = AntEnv>>(
    sampler: &mut S,
    updates: usize,
    rollouts_per_update: usize,
    episode_length: u32,
    checkpoint_dir: &Path,
) -> Result<TrainRun, BenchError> {
    let cfg =
        PpoConfig { seed: 3, rollouts_per_update, rollout_length: RolloutLength::Episodes(1), ..PpoConfig::default() };
    let mut ppo = Ppo::<f32>::new(cfg, SKILL_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM }).map_err(err)?;
    let distribution = TrainingDistribution::default();
    let envs = |seed: u64| AntEnv {
        config: distribution.sample(&mut Rng::new(seed)),
        kind: TaskKind::Skill { direction: SkillDirection::PlusX, reward: SkillRewardOptions::default() },
        max_episode_steps: episode_length,
    };
    let mut timed = Timed { inner: sampler, seconds: 0.0, env_steps: 0 };
    let mut checkpoint_s = 0.0;
    let start = Instant::now();
    for _ in 0..updates {
        ppo.step(&mut timed, &envs).map_err(err)?;
        let t = Instant::now();
        ppo.save(checkpoint_dir).map_err(err)?;
        checkpoint_s += t.elapsed().as_secs_f64();
    }
    let wall_s = start.elapsed().as_secs_f64();
    Ok(TrainRun {
        env_steps: timed.env_steps,
        wall_s,
        env_steps_per_s: timed.env_steps as f64 / wall_s,
        rollout_share: timed.seconds / wall_s,
        update_share: (wall_s - timed.seconds - checkpoint_s) / wall_s,
        checkpoint_share: checkpoint_s / wall_s,
    })
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// `exe` is the `metahrl` binary (actor processes are started from it).
pub fn run(exe: &Path, actors: usize, runs: usize, updates: usize) -> Result<TrainBench, BenchError> {
    let (rollouts_per_update, episode_length) = (actors.max(2), 1000);
    let scratch = tempdir()?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().map_err(err)?;
    let token = "bench-train-token";
    let pool = Pool::new(PoolConfig { token: Some(token.into()), ..Default::default() }).map_err(err)?;
    let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).map_err(err)?;
    let addr = listener.local_addr().map_err(err)?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let p = pool.clone();
    rt.spawn(async move {
        let _ = p
            .serve(listener, async {
                let _ = stop_rx.await;
            })
            .await;
    });
    let _procs =
        spawn_actors(exe, &format!("http://{addr}"), token, TransportKind::Grpc, actors, 1, &[]).map_err(err)?;
    let mut pooled = PoolSampler::new(pool, rt.handle().clone());
    // Warm-up: actors register and load MuJoCo models before the clock starts.
    train(&mut pooled, 1, rollouts_per_update, episode_length, &scratch.join("warmup"))?;
    let mut pool_runs = Vec::new();
    let mut local_runs = Vec::new();
    for i in 0..runs.max(1) {
        pool_runs.push(train(
            &mut pooled,
            updates,
            rollouts_per_update,
            episode_length,
            &scratch.join(format!("p{i}")),
        )?);
        let mut local = LocalSampler::new(actors);
        local_runs.push(train(
            &mut local,
            updates,
            rollouts_per_update,
            episode_length,
            &scratch.join(format!("l{i}")),
        )?);
    }
    let _ = stop_tx.send(());
    let _ = std::fs::remove_dir_all(&scratch);
    let m = |runs: &[TrainRun], f: fn(&TrainRun) -> f64| median(runs.iter().map(f).collect());
    Ok(TrainBench {
        actors,
        updates,
        rollouts_per_update,
        episode_length,
        env_steps_per_s: m(&pool_runs, |r| r.env_steps_per_s),
        rollout_share: m(&pool_runs, |r| r.rollout_share),
        update_share: m(&pool_runs, |r| r.update_share),
        checkpoint_share: m(&pool_runs, |r| r.checkpoint_share),
        in_process_env_steps_per_s: m(&local_runs, |r| r.env_steps_per_s),
        sb3_env_steps_per_s: 1000.0,
        runs: pool_runs,
        in_process_runs: local_runs,
    })
}

fn tempdir() -> Result<std::path::PathBuf, BenchError> {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    let dir = std::env::temp_dir().join(format!("metahrl-bench-train-{}-{nanos}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(err)?;
    Ok(dir)
}
