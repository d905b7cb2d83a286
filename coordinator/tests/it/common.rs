//! Test-only helpers: a small deterministic fake [`Trainer`] and a server on an ephemeral port.
//!
//! The fake's outputs depend on its request (seed, files written by earlier units) and on the
//! state it checkpoints, exactly as the real trainer's must: a unit resumed from a checkpoint
//! whose RNG or weights were lost would produce different numbers, and the restart test would
//! see it.

#![allow(dead_code)]

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use metahrl_coordinator::{Budget, CoordinatorConfig, CoordinatorError, JobSpec, Stage, Variant};
use metahrl_core::SkillDirection;
use metahrl_core::config::{Preset, TrainingDistribution};
use metahrl_core::rng::Rng;
use metahrl_job::{
    Context, EvaluateMaster, EvaluationOutcome, MasterTraining, MetaTest, MetaTestOutcome, PoolStats, Progress,
    SkillMethod, SkillTraining, TrainError, Trainer,
};
use metahrl_proto::pb;
use metahrl_proto::pb::coordinator_client::CoordinatorClient;
use serde::{Deserialize, Serialize};
use tokio::net::TcpListener;
use tonic::transport::Channel;

#[derive(Debug, Default)]
pub struct FakeTrainer {
    /// Iterations actually executed (a resumed unit does not repeat checkpointed ones).
    pub iterations_run: AtomicU64,
    pub delay: Duration,
}

#[derive(Serialize, Deserialize)]
struct State {
    /// As bit patterns: serde_json's float parser can be one ulp off (without its
    /// `float_roundtrip` feature), and a resumed unit must continue from the exact weights.
    #[serde(with = "bits")]
    w: Vec<f64>,
    rng: [u64; 4],
    env_steps: u64,
}

mod bits {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(w: &[f64], s: S) -> Result<S::Ok, S::Error> {
        w.iter().map(|x| x.to_bits()).collect::<Vec<u64>>().serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        Ok(Vec::<u64>::deserialize(d)?.into_iter().map(f64::from_bits).collect())
    }
}

fn read_weights(path: &Path) -> Result<Vec<f64>, TrainError> {
    let bytes = std::fs::read(path)?;
    serde_json::from_slice(&bytes).map_err(|e| TrainError::Failed(format!("{}: {e}", path.display())))
}

fn write_weights(path: &Path, w: &[f64]) -> Result<(), TrainError> {
    std::fs::write(path, serde_json::to_vec(w).expect("a Vec<f64> always serialises"))?;
    Ok(())
}

impl FakeTrainer {
    pub fn new(delay: Duration) -> Self {
        FakeTrainer { iterations_run: AtomicU64::new(0), delay }
    }

    /// The common loop: `iterations` steps of w <- 0.9 w + noise, checkpointed and reported.
    fn train(
        &self,
        ctx: &mut dyn Context,
        mut state: State,
        iterations: u64,
        steps_per_iteration: u64,
        every: u64,
    ) -> Result<State, TrainError> {
        let start = match ctx.load_checkpoint()? {
            Some((it, bytes)) => {
                state = serde_json::from_slice(&bytes).map_err(|e| TrainError::Failed(e.to_string()))?;
                it
            }
            None => 0,
        };
        let mut rng = Rng::from_state(state.rng);
        for it in start..iterations {
            for w in &mut state.w {
                *w = 0.9 * *w + rng.normal();
            }
            state.env_steps += steps_per_iteration;
            state.rng = rng.state();
            self.iterations_run.fetch_add(1, Ordering::SeqCst);
            std::thread::sleep(self.delay);
            if (it + 1) % every == 0 {
                ctx.save_checkpoint(it + 1, &serde_json::to_vec(&state).expect("state serialises"))?;
            }
            let ret = 100.0 + state.w.iter().sum::<f64>() * 10.0 + it as f64;
            ctx.report(Progress {
                iteration: it + 1,
                env_steps: state.env_steps,
                metrics: vec![
                    ("charts/episodic_return".into(), ret),
                    ("losses/approx_kl".into(), state.w[0].abs() * 1e-3),
                ],
                pool: Some(PoolStats {
                    queue_depth: 1,
                    actors_alive: 2,
                    tasks_reissued: it / 3,
                    policy_version_lag: 0,
                }),
            })?;
        }
        Ok(state)
    }
}

fn fresh(seed: u64, n: usize) -> State {
    let mut rng = Rng::new(seed);
    let w = (0..n).map(|_| rng.normal()).collect();
    State { w, rng: rng.state(), env_steps: 0 }
}

impl Trainer for FakeTrainer {
    fn train_skill(&self, job: &SkillTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        let b = &job.budget;
        let steps = match job.method {
            SkillMethod::Maml(_) => b.maml_iteration_env_steps(),
            SkillMethod::Pretrain => u64::from(b.pretrain_episodes_per_update) * u64::from(b.episode_length),
        };
        let state = self.train(ctx, fresh(job.seed, 4), job.iterations, steps, b.checkpoint_every.into())?;
        write_weights(&job.output, &state.w)
    }

    fn meta_test(&self, job: &MetaTest, ctx: &mut dyn Context) -> Result<MetaTestOutcome, TrainError> {
        let w = read_weights(&job.initial)?;
        let b = &job.budget;
        let mut rng = Rng::new(job.seed);
        let base = w.iter().sum::<f64>() * 10.0 + job.preset.config().friction[0] * 100.0;
        let mut rewards = Vec::new();
        for u in 0..=b.meta_test_updates {
            rewards.push(base + 20.0 * f64::from(u) + rng.normal());
            ctx.report(Progress {
                iteration: u64::from(u) + 1,
                env_steps: u64::from(u) * u64::from(b.meta_test_episodes_per_update * b.episode_length),
                metrics: vec![("charts/episodic_return".into(), rewards[u as usize])],
                pool: None,
            })?;
        }
        let episodes: Vec<f64> =
            (0..b.meta_test_eval_episodes).map(|_| rewards[rewards.len() - 1] + 5.0 * rng.normal()).collect();
        let (eval_mean, eval_std) = metahrl_coordinator::results::mean_std(&episodes);
        Ok(MetaTestOutcome {
            reward_after_update: rewards,
            eval_mean,
            eval_std,
            eval_episodes: b.meta_test_eval_episodes,
        })
    }

    fn train_master(&self, job: &MasterTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        let mut total = 0.0;
        for (src, dst) in job.skills.iter().zip(&job.fine_tuned) {
            let w: Vec<f64> = read_weights(src)?.iter().map(|x| x + job.setting.config().friction[1]).collect();
            total += w.iter().sum::<f64>();
            write_weights(dst, &w)?;
        }
        let b = &job.budget;
        let steps = u64::from(b.master_episodes_per_update) * u64::from(b.maze_episode_length);
        let mut init = fresh(job.seed, 2);
        init.w[1] = total;
        let state = self.train(ctx, init, b.master_iterations.into(), steps, b.checkpoint_every.into())?;
        write_weights(&job.master, &state.w)
    }

    fn evaluate_master(&self, job: &EvaluateMaster, ctx: &mut dyn Context) -> Result<EvaluationOutcome, TrainError> {
        let master = read_weights(&job.master)?;
        let skill_sum: f64 =
            job.skills.iter().map(|p| read_weights(p).map(|w| w.iter().sum::<f64>())).sum::<Result<f64, _>>()?;
        let b = &job.budget;
        let mut rng = Rng::new(job.seed ^ (master[0].to_bits() ^ skill_sum.to_bits()));
        let p = 0.3 + 0.4 * (master[0].tanh() * 0.5 + 0.5);
        let mut success_steps = Vec::new();
        for e in 0..b.eval_episodes {
            let steps = 1 + rng.below(u64::from(b.maze_episode_length));
            if rng.next_f64() < p {
                success_steps.push(steps);
            }
            ctx.report(Progress {
                iteration: u64::from(e) + 1,
                env_steps: (u64::from(e) + 1) * u64::from(b.maze_episode_length),
                metrics: vec![("eval/success_fraction".into(), success_steps.len() as f64 / f64::from(e + 1))],
                pool: None,
            })?;
        }
        Ok(EvaluationOutcome { episodes: b.eval_episodes, success_steps })
    }
}

/// A job that runs every stage in well under a second with the fake.
pub fn tiny_spec(seed: u64) -> JobSpec {
    JobSpec {
        name: "tiny".into(),
        description: String::new(),
        seed,
        stages: Stage::ALL.to_vec(),
        skills: SkillDirection::ALL.to_vec(),
        table1_presets: vec![Preset::LowFrictionBigTorso.into(), Preset::AsymmetricAnkles.into()],
        table2_presets: vec![Preset::LowFriction.into(), Preset::Difficult.into()],
        variants: Variant::ALL.to_vec(),
        budget: Budget {
            meta_iterations: 6,
            meta_batch: 2,
            k: 2,
            k_prime: 2,
            episode_length: 20,
            inner_steps: 1,
            inner_lr: 0.1,
            pretrain_iterations: 0,
            pretrain_episodes_per_update: 2,
            meta_test_updates: 4,
            meta_test_lr: 0.01,
            meta_test_episodes_per_update: 2,
            meta_test_eval_episodes: 5,
            master_iterations: 5,
            master_episodes_per_update: 4,
            skill_horizon: 10,
            maze_episode_length: 100,
            eval_episodes: 8,
            checkpoint_every: 2,
        },
        training_distribution: TrainingDistribution::default(),
        skill_reward: Default::default(),
        hyperparameters: Default::default(),
        maze: Default::default(),
    }
}

pub struct TestServer {
    pub addr: SocketAddr,
    pub metrics_addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    handle: tokio::task::JoinHandle<Result<(), CoordinatorError>>,
}

impl TestServer {
    pub async fn start(dir: &Path, trainer: Arc<dyn Trainer>, token: Option<&str>) -> TestServer {
        Self::start_with(dir, trainer, token, |_| {}).await
    }

    /// [`TestServer::start`] with a changed configuration.
    pub async fn start_with(
        dir: &Path,
        trainer: Arc<dyn Trainer>,
        token: Option<&str>,
        edit: impl FnOnce(&mut CoordinatorConfig),
    ) -> TestServer {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let metrics = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let (addr, metrics_addr) = (listener.local_addr().unwrap(), metrics.local_addr().unwrap());
        let config = CoordinatorConfig {
            listen: addr,
            metrics_listen: Some(metrics_addr),
            data_dir: PathBuf::from(dir),
            token: token.map(str::to_owned),
            no_auth: token.is_none(),
            ..CoordinatorConfig::default()
        };
        let mut config = config;
        edit(&mut config);
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let handle =
            tokio::spawn(metahrl_coordinator::run(config, listener, Some(metrics), trainer, None, async move {
                let _ = rx.await;
            }));
        TestServer { addr, metrics_addr, stop: Some(tx), handle }
    }

    pub async fn client(&self) -> CoordinatorClient<Channel> {
        let url = format!("http://{}", self.addr);
        for _ in 0..100 {
            if let Ok(c) = CoordinatorClient::connect(url.clone()).await {
                return c;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        panic!("server at {url} did not come up");
    }

    /// Stops the server (the running unit stops at its next step) and waits until the
    /// database is closed.
    pub async fn stop(mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        tokio::time::timeout(Duration::from_secs(30), self.handle).await.expect("server stops").unwrap().unwrap();
    }
}

impl TestServer {
    /// Waits (at most `within`) for the server to end by itself, and returns how it ended.
    pub async fn ended_by_itself(self, within: Duration) -> Result<(), CoordinatorError> {
        tokio::time::timeout(within, self.handle).await.expect("the server ends by itself").unwrap()
    }
}

pub fn authed<T>(msg: T, token: &str) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    r.metadata_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
    r
}

/// Follows a job to its end; returns every progress message.
pub async fn watch_to_end(client: &mut CoordinatorClient<Channel>, job_id: &str, token: &str) -> Vec<pb::JobProgress> {
    let mut stream =
        client.watch_job(authed(pb::WatchJobRequest { job_id: job_id.into() }, token)).await.unwrap().into_inner();
    let mut out = Vec::new();
    while let Some(m) =
        tokio::time::timeout(Duration::from_secs(60), stream.message()).await.expect("progress within 60 s").unwrap()
    {
        out.push(m);
    }
    out
}

pub async fn http_get(addr: SocketAddr, path: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes()).await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    out
}

/// `submit` run to the end on a fresh server in a directory of its own: the results a
/// disturbed run of the same job (killed, corrupted, restarted) must equal.
pub async fn undisturbed_results(submit: pb::SubmitJobRequest, token: &str) -> pb::JobResults {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(token)).await;
    let mut c = server.client().await;
    let id = c.submit_job(authed(submit, token)).await.unwrap().into_inner().job_id;
    assert_eq!(watch_to_end(&mut c, &id, token).await.last().unwrap().status, "succeeded");
    let results = c.get_results(authed(pb::GetResultsRequest { job_id: id }, token)).await.unwrap().into_inner();
    drop(c);
    server.stop().await;
    results
}
