//! `metahrl bench train`: skill training end to end as a job runs it, against the two-core
//! bound computed from this run's own single-thread costs.
//!
//! Two kinds of unit, with a job's budget and hyperparameters (`--job`, by default `quick`'s:
//! PPO, the pre-trained skill, on updates of 2 episodes of 1000 steps, and second-order MAML on
//! meta-iterations of 8 tasks, K = K' = 1). For each:
//!
//! 1. **Costs.** One thread in this process, nothing else running: the CPU per env step of a
//!    rollout (`rollout_us_per_env_step`) and of the learner (`learner_us_per_env_step`: the
//!    PPO update, or MAML's adaptation and meta-step, per env step sampled), on the thread's
//!    CPU clock, so that time the scheduler gives to other threads is not counted as cost.
//!    Two cores can do no better than `2 / (rollout + learner)` env steps/s:
//!    `two_core_bound_env_steps_per_s`.
//! 2. **One unit**: the trainer's unit (`AntTrainer`, checkpoints included) sampling through
//!    the pool from actor processes, as a learner runs it alone.
//! 3. **Concurrent units**: `units` of them at once on the same trainer and actors, as the
//!    pipeline runs independent units: one unit's update overlaps another's rollouts.
//!
//! 4. **Contended costs**: the costs of step 1 on two threads at once, one per core. With both
//!    cores busy each may run slower than one alone (shared cache and memory, and on a shared
//!    host whatever the hypervisor does with the other guests), so `2 / contended cost` is what
//!    the machine can give when both cores work: `contended_two_core_bound_env_steps_per_s`.
//!    Against it, the concurrent units' rate says how much of the gap to the bound of step 1
//!    is ours (scheduling, transport, waiting) and how much is the machine.
//!
//! A run measures costs, one unit, costs, contended costs, concurrent units, contended costs,
//! costs, and sets each rate against the mean of the measurements of each kind on either side
//! of it: on these machines the same single-thread work on the same CPU clock varies by tens
//! of percent from one minute to the next, and a bound measured minutes away from its rate
//! made the ratio swing by as much. `*_fraction_of_2core_bound` is 2 or 3 over its bracketing
//! bound (the target is on this one), `*_fraction_of_contended_bound` is 3 over the
//! bound of 4; the medians over the runs are reported, each run's figures beside them, with
//! what the whole machine did meanwhile (`/proc/stat`: a busy share near 1 says the cores did
//! not wait). Read the ratios, not the absolute rates.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use metahrl_actor::fixtures::spawn_actors;
use metahrl_actor::transport::TransportKind;
use metahrl_core::config::TrainingDistribution;
use metahrl_core::layout::{ACT_DIM, SKILL_OBS_DIM};
use metahrl_core::policy::Head;
use metahrl_core::rng::Rng;
use metahrl_core::task::{RolloutLength, TaskKind};
use metahrl_core::{SkillDirection, Trajectory};
use metahrl_job::{Budget, Context, JobSpec, Progress, SkillMethod, SkillTraining, TrainError, Trainer, Variant};
use metahrl_learner::sampler::{RolloutRequest, SampleError, Sampler};
use metahrl_learner::{Maml, MamlConfig, MamlOrder, Ppo, PpoConfig};
use metahrl_trainer::pool::{Pool, PoolConfig};
use metahrl_trainer::sampler::{AntEnv, LocalSampler, PoolSampler};
use metahrl_trainer::{AntSampler, AntTrainer};
use serde::Serialize;

#[derive(Debug, thiserror::Error)]
#[error("bench train: {0}")]
pub struct BenchError(String);

fn err(e: impl std::fmt::Display) -> BenchError {
    BenchError(e.to_string())
}

/// The cores the bound is stated for.
const CORES: f64 = 2.0;

/// What the bench runs.
#[derive(Debug, Clone)]
pub struct TrainBenchConfig {
    /// Actor processes, one rollout thread each.
    pub actors: usize,
    pub transport: TransportKind,
    /// Timed runs; medians are reported.
    pub runs: usize,
    /// Units at once in the concurrent measurement.
    pub units: usize,
    /// PPO updates per unit.
    pub ppo_updates: u64,
    /// MAML meta-iterations per unit.
    pub maml_iterations: u64,
}

/// One run's figures for one kind of unit.
#[derive(Debug, Clone, Serialize)]
pub struct UnitRun {
    /// The means of the run's three cost measurements.
    pub rollout_us_per_env_step: f64,
    pub learner_us_per_env_step: f64,
    /// Rollout plus learner CPU per env step as measured before the one unit, between it and
    /// the concurrent units, and after them: the same work each time, so their spread is the
    /// machine's speed drifting, which the brackets keep out of the ratios.
    pub costs_us_per_env_step: [f64; 3],
    /// The lowest CPU over wall time of the three (near 1: the costs ran undisturbed).
    pub costs_cpu_over_wall: f64,
    /// The same costs on two threads at once (the mean of the two), just before and just after
    /// the concurrent units.
    pub contended_costs_us_per_env_step: [f64; 2],
    /// Contended over single-thread costs around the concurrent units: how much slower each
    /// core works when both do (1 = not at all).
    pub both_cores_slowdown: f64,
    /// Bounds from the costs on either side of the measurement they are used for.
    pub one_unit_two_core_bound_env_steps_per_s: f64,
    pub two_core_bound_env_steps_per_s: f64,
    pub one_unit_env_steps_per_s: f64,
    pub concurrent_env_steps_per_s: f64,
    pub one_unit_fraction_of_2core_bound: f64,
    pub concurrent_fraction_of_2core_bound: f64,
    /// `2 / contended cost`, from the contended costs on either side of the concurrent units.
    pub contended_two_core_bound_env_steps_per_s: f64,
    pub concurrent_fraction_of_contended_bound: f64,
    /// The whole machine while one unit ran, and while the units ran at once (`/proc/stat`;
    /// absent where unreadable).
    pub one_unit_cpu: Option<CpuShares>,
    pub concurrent_cpu: Option<CpuShares>,
}

/// Shares of the machine's CPU time over an interval, from `/proc/stat`'s first line: what the
/// cores did while the units ran. `idle` is cores waiting for work (idle and iowait);
/// `steal` is time the hypervisor gave to other guests, which no code here can win back.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct CpuShares {
    pub busy: f64,
    pub idle: f64,
    pub steal: f64,
}

/// Cumulative jiffies of the machine: (busy, idle + iowait, steal).
fn cpu_jiffies() -> Option<[u64; 3]> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let line = stat.lines().next()?.strip_prefix("cpu ")?;
    // user nice system idle iowait irq softirq steal (guest time is already in user).
    let f: Vec<u64> = line.split_whitespace().take(8).map(str::parse).collect::<Result<_, _>>().ok()?;
    let [user, nice, system, idle, iowait, irq, softirq, steal] = f[..] else { return None };
    Some([user + nice + system + irq + softirq, idle + iowait, steal])
}

fn cpu_shares(before: Option<[u64; 3]>, after: Option<[u64; 3]>) -> Option<CpuShares> {
    let (b, a) = (before?, after?);
    let d: Vec<f64> = (0..3).map(|i| a[i].saturating_sub(b[i]) as f64).collect();
    let total = d.iter().sum::<f64>();
    (total > 0.0).then(|| CpuShares { busy: d[0] / total, idle: d[1] / total, steal: d[2] / total })
}

/// Medians over the runs, and the runs.
#[derive(Debug, Clone, Serialize)]
pub struct UnitBench {
    /// Env steps of one unit.
    pub env_steps_per_unit: u64,
    pub rollout_us_per_env_step: f64,
    pub learner_us_per_env_step: f64,
    pub two_core_bound_env_steps_per_s: f64,
    pub one_unit_env_steps_per_s: f64,
    pub one_unit_fraction_of_2core_bound: f64,
    pub concurrent_env_steps_per_s: f64,
    pub concurrent_fraction_of_2core_bound: f64,
    pub both_cores_slowdown: f64,
    pub contended_two_core_bound_env_steps_per_s: f64,
    pub concurrent_fraction_of_contended_bound: f64,
    pub runs: Vec<UnitRun>,
}

#[derive(Debug, Clone, Serialize)]
pub struct TrainBench {
    pub actors: usize,
    pub transport: String,
    pub concurrent_units: usize,
    pub ppo_updates_per_unit: u64,
    pub ppo_episodes_per_update: u32,
    pub maml_iterations_per_unit: u64,
    pub maml_meta_batch: u32,
    pub episode_length: u32,
    /// The targets, with concurrent units: at least 0.85 and 0.8.
    pub ppo_fraction_of_2core_bound: f64,
    pub maml_fraction_of_2core_bound: f64,
    /// The same rates against what the machine gives with both cores busy (module docs).
    pub ppo_fraction_of_contended_bound: f64,
    pub maml_fraction_of_contended_bound: f64,
    pub ppo: UnitBench,
    pub maml: UnitBench,
    /// The reference the issue gives: stable-baselines3 PPO on Ant, these machines.
    pub sb3_env_steps_per_s: f64,
}

/// CPU seconds of the calling thread, from the kernel's thread CPU clock. The costs run on one
/// thread (a one-thread sampler rolls out on its caller, and the learner is given one thread),
/// and the pool's own threads, which poll its transports, are not theirs to count.
fn thread_cpu_seconds() -> f64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::ThreadCPUTime);
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}

/// Times what passes through a sampler, in CPU seconds of the calling thread.
struct Timed<'a, S> {
    inner: &'a mut S,
    cpu_seconds: f64,
    env_steps: u64,
}

impl<S: Sampler> Sampler for Timed<'_, S> {
    type Env = S::Env;

    fn sample(&mut self, requests: &[RolloutRequest<S::Env>]) -> Result<Vec<Trajectory>, SampleError> {
        let t = thread_cpu_seconds();
        let out = self.inner.sample(requests)?;
        self.cpu_seconds += thread_cpu_seconds() - t;
        self.env_steps += out.iter().map(Trajectory::env_steps).sum::<u64>();
        Ok(out)
    }
}

/// A unit's context that keeps the last checkpoint in memory and counts env steps.
#[derive(Default)]
struct BenchContext {
    env_steps: u64,
    checkpoint: Option<(u64, Vec<u8>)>,
}

impl Context for BenchContext {
    fn report(&mut self, p: Progress) -> Result<(), TrainError> {
        self.env_steps = p.env_steps;
        Ok(())
    }
    fn stop_requested(&self) -> bool {
        false
    }
    fn save_checkpoint(&mut self, iteration: u64, state: &[u8]) -> Result<(), TrainError> {
        self.checkpoint = Some((iteration, state.to_vec()));
        Ok(())
    }
    fn load_checkpoint(&mut self) -> Result<Option<(u64, Vec<u8>)>, TrainError> {
        Ok(None)
    }
}

#[derive(Clone, Copy, PartialEq)]
enum Kind {
    Ppo,
    Maml,
}

/// The job the units come from (`quick` by default), checkpointing at least once per unit.
fn job(spec: &JobSpec, cfg: &TrainBenchConfig) -> JobSpec {
    let mut spec = spec.clone();
    spec.budget.checkpoint_every = spec.budget.checkpoint_every.min(cfg.ppo_updates.max(1) as u32);
    spec
}

fn unit(spec: &JobSpec, kind: Kind, cfg: &TrainBenchConfig, i: usize, output: PathBuf) -> SkillTraining {
    let (method, iterations) = match kind {
        Kind::Ppo => (SkillMethod::Pretrain, cfg.ppo_updates),
        Kind::Maml => (SkillMethod::Maml(Variant::SecondOrder), cfg.maml_iterations),
    };
    SkillTraining {
        skill: SkillDirection::ALL[i % 4],
        method,
        seed: 100 + i as u64,
        distribution: spec.training_distribution,
        reward: spec.skill_reward,
        budget: spec.budget,
        hyper: spec.hyperparameters.clone(),
        iterations,
        output,
    }
}

/// Step 1: single-thread costs per env step (rollout, learner), in microseconds.
fn costs(spec: &JobSpec, kind: Kind, cfg: &TrainBenchConfig) -> Result<(f64, f64, u64), BenchError> {
    let b: Budget = spec.budget;
    let distribution: TrainingDistribution = spec.training_distribution;
    let envs = |seed: u64| AntEnv {
        config: distribution.sample(&mut Rng::new(seed)),
        kind: TaskKind::Skill {
            direction: SkillDirection::PlusX,
            reward: spec.skill_reward,
            start: metahrl_core::task::SkillStart::RESET,
            takeover: None,
            arena: None,
        },
        max_episode_steps: b.episode_length,
    };
    let mut local = LocalSampler::new(1);
    let mut timed = Timed { inner: &mut local, cpu_seconds: 0.0, env_steps: 0 };
    let start = thread_cpu_seconds();
    match kind {
        Kind::Ppo => {
            let ppo_cfg = PpoConfig {
                seed: 7,
                rollouts_per_update: b.pretrain_episodes_per_update as usize,
                rollout_length: RolloutLength::Episodes(1),
                ..spec.hyperparameters.skill_ppo.clone()
            };
            let mut ppo = Ppo::<f32>::new(ppo_cfg, SKILL_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM }).map_err(err)?;
            for _ in 0..cfg.ppo_updates {
                ppo.step(&mut timed, &envs).map_err(err)?;
            }
        }
        Kind::Maml => {
            let maml_cfg = MamlConfig {
                seed: 7,
                meta_batch: b.meta_batch as usize,
                inner_length: RolloutLength::Episodes(b.k),
                outer_length: RolloutLength::Episodes(b.k_prime),
                inner_lr: b.inner_lr,
                inner_steps: b.inner_steps as usize,
                order: MamlOrder::SecondOrder,
                threads: 1,
                ..spec.hyperparameters.maml.clone()
            };
            let mut maml =
                Maml::<f32>::new(maml_cfg, SKILL_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM }).map_err(err)?;
            for _ in 0..cfg.maml_iterations {
                maml.step(&mut timed, &envs).map_err(err)?;
            }
        }
    }
    let cpu = thread_cpu_seconds() - start;
    let steps = timed.env_steps.max(1) as f64;
    Ok((timed.cpu_seconds / steps * 1e6, (cpu - timed.cpu_seconds) / steps * 1e6, timed.env_steps))
}

/// Steps 2 and 3: `n` units at once on `trainer`; env steps/s of them all.
fn units_at_once<S: AntSampler>(
    trainer: &Arc<AntTrainer<S>>,
    spec: &JobSpec,
    kind: Kind,
    cfg: &TrainBenchConfig,
    n: usize,
    dir: &Path,
) -> Result<f64, BenchError> {
    let start = Instant::now();
    let results: Vec<Result<u64, BenchError>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..n)
            .map(|i| {
                let job = unit(spec, kind, cfg, i, dir.join(format!("unit-{i}.safetensors")));
                s.spawn(move || {
                    let mut ctx = BenchContext::default();
                    trainer.train_skill(&job, &mut ctx).map_err(err)?;
                    Ok(ctx.env_steps)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap_or_else(|_| Err(BenchError("a unit panicked".into())))).collect()
    });
    let wall = start.elapsed().as_secs_f64();
    let mut steps = 0;
    for r in results {
        steps += r?;
    }
    Ok(steps as f64 / wall)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn summarise(env_steps_per_unit: u64, runs: Vec<UnitRun>) -> UnitBench {
    let m = |f: fn(&UnitRun) -> f64| median(runs.iter().map(f).collect());
    UnitBench {
        env_steps_per_unit,
        rollout_us_per_env_step: m(|r| r.rollout_us_per_env_step),
        learner_us_per_env_step: m(|r| r.learner_us_per_env_step),
        two_core_bound_env_steps_per_s: m(|r| r.two_core_bound_env_steps_per_s),
        one_unit_env_steps_per_s: m(|r| r.one_unit_env_steps_per_s),
        one_unit_fraction_of_2core_bound: m(|r| r.one_unit_fraction_of_2core_bound),
        concurrent_env_steps_per_s: m(|r| r.concurrent_env_steps_per_s),
        concurrent_fraction_of_2core_bound: m(|r| r.concurrent_fraction_of_2core_bound),
        both_cores_slowdown: m(|r| r.both_cores_slowdown),
        contended_two_core_bound_env_steps_per_s: m(|r| r.contended_two_core_bound_env_steps_per_s),
        concurrent_fraction_of_contended_bound: m(|r| r.concurrent_fraction_of_contended_bound),
        runs,
    }
}

/// `exe` is the `metahrl` binary (actor processes are started from it); the units come from
/// `spec` (`bench train --job`, `quick` by default).
pub fn run(exe: &Path, spec: &JobSpec, cfg: &TrainBenchConfig) -> Result<TrainBench, BenchError> {
    let spec = job(spec, cfg);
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
        spawn_actors(exe, &format!("http://{addr}"), token, cfg.transport, cfg.actors.max(1), 1, &[]).map_err(err)?;
    let trainer = AntTrainer::new(PoolSampler::new(pool, rt.handle().clone()), scratch.join("trainer"));
    // Warm-up: actors register and load MuJoCo models before any clock starts.
    let warm = TrainBenchConfig { ppo_updates: 1, ..cfg.clone() };
    units_at_once(&trainer, &spec, Kind::Ppo, &warm, 1, &scratch)?;

    let mut per_kind = Vec::new();
    for kind in [Kind::Ppo, Kind::Maml] {
        let mut runs = Vec::new();
        let mut steps_per_unit = 0;
        for _ in 0..cfg.runs.max(1) {
            // Costs, one unit, costs, concurrent units, costs: each rate is set against the
            // costs measured just before and just after it, because this machine's speed
            // drifts by tens of percent over minutes (same work, same CPU clock).
            let mut timed_costs = || -> Result<(f64, f64, f64), BenchError> {
                let t = Instant::now();
                let (rollout, learner, steps) = costs(&spec, kind, cfg)?;
                steps_per_unit = steps;
                Ok((rollout, learner, (rollout + learner) * steps as f64 * 1e-6 / t.elapsed().as_secs_f64()))
            };
            // Step 4: the same costs on one thread per core at once; their mean.
            let contended_costs = || -> Result<f64, BenchError> {
                let per_thread: Vec<f64> = std::thread::scope(|s| {
                    let handles: Vec<_> = (0..CORES as usize)
                        .map(|_| s.spawn(|| costs(&spec, kind, cfg).map(|(rollout, learner, _)| rollout + learner)))
                        .collect();
                    handles
                        .into_iter()
                        .map(|h| h.join().unwrap_or_else(|_| Err(BenchError("a cost thread panicked".into()))))
                        .collect::<Result<_, _>>()
                })?;
                Ok(per_thread.iter().sum::<f64>() / per_thread.len() as f64)
            };
            let measured = |n: usize| -> Result<(f64, Option<CpuShares>), BenchError> {
                let before = cpu_jiffies();
                let rate = units_at_once(&trainer, &spec, kind, cfg, n, &scratch)?;
                Ok((rate, cpu_shares(before, cpu_jiffies())))
            };
            let c0 = timed_costs()?;
            let (one, one_unit_cpu) = measured(1)?;
            let c1 = timed_costs()?;
            let k1 = contended_costs()?;
            let (many, concurrent_cpu) = measured(cfg.units.max(1))?;
            let k2 = contended_costs()?;
            let c2 = timed_costs()?;
            let c = [c0, c1, c2];
            let total = |i: usize| c[i].0 + c[i].1;
            let one_bound = CORES / ((total(0) + total(1)) / 2.0) * 1e6;
            let bound = CORES / ((total(1) + total(2)) / 2.0) * 1e6;
            let contended_bound = CORES / ((k1 + k2) / 2.0) * 1e6;
            runs.push(UnitRun {
                rollout_us_per_env_step: c.iter().map(|x| x.0).sum::<f64>() / 3.0,
                learner_us_per_env_step: c.iter().map(|x| x.1).sum::<f64>() / 3.0,
                costs_us_per_env_step: [total(0), total(1), total(2)],
                costs_cpu_over_wall: c.iter().map(|x| x.2).fold(f64::INFINITY, f64::min),
                contended_costs_us_per_env_step: [k1, k2],
                both_cores_slowdown: bound / contended_bound,
                one_unit_two_core_bound_env_steps_per_s: one_bound,
                two_core_bound_env_steps_per_s: bound,
                one_unit_env_steps_per_s: one,
                concurrent_env_steps_per_s: many,
                one_unit_fraction_of_2core_bound: one / one_bound,
                concurrent_fraction_of_2core_bound: many / bound,
                contended_two_core_bound_env_steps_per_s: contended_bound,
                concurrent_fraction_of_contended_bound: many / contended_bound,
                one_unit_cpu,
                concurrent_cpu,
            });
        }
        per_kind.push(summarise(steps_per_unit, runs));
    }
    let _ = stop_tx.send(());
    let _ = std::fs::remove_dir_all(&scratch);
    let maml = per_kind.pop().expect("two kinds were run");
    let ppo = per_kind.pop().expect("two kinds were run");
    Ok(TrainBench {
        actors: cfg.actors,
        transport: cfg.transport.name().to_owned(),
        concurrent_units: cfg.units,
        ppo_updates_per_unit: cfg.ppo_updates,
        ppo_episodes_per_update: spec.budget.pretrain_episodes_per_update,
        maml_iterations_per_unit: cfg.maml_iterations,
        maml_meta_batch: spec.budget.meta_batch,
        episode_length: spec.budget.episode_length,
        ppo_fraction_of_2core_bound: ppo.concurrent_fraction_of_2core_bound,
        maml_fraction_of_2core_bound: maml.concurrent_fraction_of_2core_bound,
        ppo_fraction_of_contended_bound: ppo.concurrent_fraction_of_contended_bound,
        maml_fraction_of_contended_bound: maml.concurrent_fraction_of_contended_bound,
        ppo,
        maml,
        sb3_env_steps_per_s: 1000.0,
    })
}

fn tempdir() -> Result<PathBuf, BenchError> {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    let dir = std::env::temp_dir().join(format!("metahrl-bench-train-{}-{nanos}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(err)?;
    Ok(dir)
}
