//! `metahrl bench transport` and `metahrl bench rollout`.
//!
//! Transport: the parent process receives, a child process (the same binary, role `sender`)
//! sends; 1 MiB `TrajectoryChunk`s for throughput (the receiver decodes every message and
//! folds every payload byte into a checksum), then small chunks spaced apart for one-way
//! latency (send time in the message; one host, one monotonic-enough clock).
//!
//! Rollout: a [`Pool`] in this process, N `metahrl actor` processes with one worker each, and
//! skill tasks with a 3x64 policy; env steps/s over whole batches after a warm-up batch, next
//! to the single-thread in-process rollout rate (the `bench env` policy figure).

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use metahrl_actor::fixtures::{skill_tasks, spawn_actors};
use metahrl_actor::transport::grpc::GrpcSender;
use metahrl_actor::transport::grpc::WINDOW;
use metahrl_actor::transport::shm::{ShmOptions, ShmReceiver, ShmSender};
use metahrl_actor::transport::{ChunkReceiver, ChunkSender, ChunkSink, TransportKind};
use metahrl_core::layout::{ACT_DIM, SKILL_OBS_DIM};
use metahrl_core::rng::Rng;
use metahrl_proto::pb;
use metahrl_proto::pb::actor_gateway_server::{ActorGateway, ActorGatewayServer};
use metahrl_trainer::pool::{Pool, PoolConfig};
use prost::Message;
use serde::Serialize;
use tonic::{Request, Response, Status};

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() { f64::NAN } else { v[v.len() / 2] }
}

fn now_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error("{0}")]
    Setup(String),
}

fn setup(e: impl std::fmt::Display) -> BenchError {
    BenchError::Setup(e.to_string())
}

/// One throughput chunk: about `bytes` of encoded payload (skill-shaped steps).
fn big_chunk(bytes: usize) -> pb::TrajectoryChunk {
    let steps = bytes / metahrl_proto::rollout::step_bytes(SKILL_OBS_DIM, ACT_DIM);
    let mut rng = Rng::new(7);
    let mut f = |n: usize| {
        let mut v = vec![0f32; n];
        rng.fill_normal(&mut v);
        metahrl_proto::rollout::pack_f32(&v)
    };
    pb::TrajectoryChunk {
        steps: steps as u32,
        obs_dim: SKILL_OBS_DIM as u32,
        act_dim: ACT_DIM as u32,
        obs: f(steps * SKILL_OBS_DIM),
        actions: f(steps * ACT_DIM),
        rewards: f(steps),
        dones: vec![0u8; steps].into(),
        log_probs: f(steps),
        values: f(steps),
        ..Default::default()
    }
}

/// Reads every payload byte of a chunk (so a lazy receiver cannot look fast).
fn fold_bytes(c: &pb::TrajectoryChunk) -> u64 {
    let mut acc = 0u64;
    for b in [&c.obs, &c.actions, &c.rewards, &c.dones, &c.log_probs, &c.values] {
        let words = b.chunks_exact(8);
        let tail: u64 = words.remainder().iter().map(|&x| x as u64).sum();
        acc = words.fold(acc.wrapping_add(tail), |a, w| {
            a.wrapping_add(u64::from_le_bytes(w.try_into().expect("chunks_exact(8) yields 8 bytes")))
        });
    }
    acc
}

/// What the receiver saw.
#[derive(Default)]
struct Tally {
    messages: AtomicU64,
    bytes: AtomicU64,
    checksum: AtomicU64,
    first_ns: AtomicU64,
    last_ns: AtomicU64,
    latencies: std::sync::Mutex<Vec<f64>>,
}

impl Tally {
    fn sink(self: &Arc<Self>) -> ChunkSink {
        let t = self.clone();
        Arc::new(move |c| {
            let Ok(c) = c else { return };
            let now = now_ns();
            // Small messages carry their send time in `task_id` and `first_step == 1`.
            if c.first_step == 1 {
                t.latencies.lock().unwrap_or_else(|p| p.into_inner()).push(now.saturating_sub(c.task_id) as f64 / 1e3);
                return;
            }
            let _ = t.first_ns.compare_exchange(0, now, Ordering::Relaxed, Ordering::Relaxed);
            t.checksum.fetch_add(fold_bytes(&c), Ordering::Relaxed);
            t.bytes.fetch_add(c.encoded_len() as u64, Ordering::Relaxed);
            t.messages.fetch_add(1, Ordering::Relaxed);
            t.last_ns.store(now, Ordering::Relaxed);
        })
    }
}

struct SinkGateway {
    sink: ChunkSink,
}

#[tonic::async_trait]
impl ActorGateway for SinkGateway {
    async fn register(&self, _: Request<pb::RegisterRequest>) -> Result<Response<pb::RegisterReply>, Status> {
        Err(Status::unimplemented("bench sink"))
    }
    async fn heartbeat(&self, _: Request<pb::HeartbeatRequest>) -> Result<Response<pb::HeartbeatReply>, Status> {
        Err(Status::unimplemented("bench sink"))
    }
    async fn pull_task(&self, _: Request<pb::PullTaskRequest>) -> Result<Response<pb::PullTaskReply>, Status> {
        Err(Status::unimplemented("bench sink"))
    }
    async fn push_chunks(
        &self,
        req: Request<tonic::Streaming<pb::TrajectoryChunk>>,
    ) -> Result<Response<pb::PushReply>, Status> {
        let mut s = req.into_inner();
        while let Some(c) = s.message().await? {
            (self.sink)(Ok(c));
        }
        Ok(Response::new(pb::PushReply::default()))
    }
    async fn report_failure(&self, _: Request<pb::TaskFailure>) -> Result<Response<pb::PushReply>, Status> {
        Err(Status::unimplemented("bench sink"))
    }
}

/// One JSON line of `metahrl bench transport`.
#[derive(Debug, Clone, Serialize)]
pub struct TransportReport {
    pub bench: &'static str,
    pub chunk_bytes: usize,
    pub messages: u64,
    pub runs: usize,
    /// Medians over `runs`.
    pub grpc_gb_per_s: f64,
    pub iceoryx2_gb_per_s: f64,
    pub grpc_latency_us_p50: f64,
    pub iceoryx2_latency_us_p50: f64,
    pub grpc_gb_per_s_runs: Vec<f64>,
    pub iceoryx2_gb_per_s_runs: Vec<f64>,
}

/// Sender-side parameters, passed to the child process.
#[derive(Debug, Clone)]
pub struct SenderSpec {
    pub transport: TransportKind,
    /// gRPC address or iceoryx2 service name.
    pub target: String,
    pub messages: u64,
    pub chunk_bytes: usize,
    pub small_messages: u64,
}

const MAX_CHUNK: usize = (1 << 20) + (64 << 10);

/// The child's side of the transport bench.
pub fn run_sender(spec: &SenderSpec) -> Result<(), BenchError> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().map_err(setup)?;
    let sender: Box<dyn ChunkSender> = match spec.transport {
        TransportKind::Grpc => {
            let client = rt.block_on(async {
                let ch = tonic::transport::Endpoint::from_shared(spec.target.clone())
                    .map_err(setup)?
                    .tcp_nodelay(true)
                    .initial_stream_window_size(Some(WINDOW))
                    .initial_connection_window_size(Some(WINDOW))
                    .connect()
                    .await
                    .map_err(setup)?;
                Ok::<_, BenchError>(pb::actor_gateway_client::ActorGatewayClient::new(ch))
            })?;
            Box::new(GrpcSender::connect(rt.handle(), client, None, MAX_CHUNK).map_err(setup)?)
        }
        TransportKind::Iceoryx2 => {
            Box::new(ShmSender::connect(&spec.target, MAX_CHUNK, &ShmOptions::default()).map_err(setup)?)
        }
    };
    let big = big_chunk(spec.chunk_bytes);
    for _ in 0..spec.messages {
        sender.send(&big).map_err(setup)?;
    }
    for _ in 0..spec.small_messages {
        std::thread::sleep(Duration::from_micros(500));
        let small = pb::TrajectoryChunk { task_id: now_ns(), first_step: 1, steps: 1, ..Default::default() };
        sender.send(&small).map_err(setup)?;
    }
    // Let the gRPC stream drain before the runtime goes.
    drop(sender);
    std::thread::sleep(Duration::from_millis(200));
    Ok(())
}

fn wait_child(mut child: Child, what: &str) -> Result<(), BenchError> {
    let status = child.wait().map_err(setup)?;
    if !status.success() {
        return Err(BenchError::Setup(format!("{what} sender exited with {status}")));
    }
    Ok(())
}

/// One transport run: (GB/s, p50 latency in µs).
fn transport_once(
    exe: &Path,
    kind: TransportKind,
    messages: u64,
    chunk_bytes: usize,
) -> Result<(f64, f64), BenchError> {
    let tally = Arc::new(Tally::default());
    let small = 400;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().map_err(setup)?;
    let (target, _keep): (String, Box<dyn std::any::Any>) = match kind {
        TransportKind::Grpc => {
            let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).map_err(setup)?;
            let addr = listener.local_addr().map_err(setup)?;
            let svc =
                ActorGatewayServer::new(SinkGateway { sink: tally.sink() }).max_decoding_message_size(2 * MAX_CHUNK);
            rt.spawn(
                tonic::transport::Server::builder()
                    .initial_stream_window_size(Some(WINDOW))
                    .initial_connection_window_size(Some(WINDOW))
                    .add_service(svc)
                    .serve_with_incoming(
                        tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true)),
                    ),
            );
            (format!("http://{addr}"), Box::new(()))
        }
        TransportKind::Iceoryx2 => {
            let name =
                metahrl_actor::transport::shm::service_name(&format!("bench{}-{}", std::process::id(), now_ns()), 1);
            let att = ShmReceiver::new(ShmOptions::default()).attach(1, &name, tally.sink()).map_err(setup)?;
            (name, Box::new(att))
        }
    };
    let child = Command::new(exe)
        .args(["bench", "transport", "--role", "sender", "--transport", kind.name(), "--target", &target])
        .args(["--messages", &messages.to_string(), "--chunk-bytes", &chunk_bytes.to_string()])
        .args(["--small-messages", &small.to_string()])
        .stdin(Stdio::null())
        .spawn()
        .map_err(setup)?;
    wait_child(child, kind.name())?;
    let deadline = Instant::now() + Duration::from_secs(30);
    while (tally.messages.load(Ordering::Relaxed) < messages
        || (tally.latencies.lock().unwrap_or_else(|p| p.into_inner()).len() as u64) < small)
        && Instant::now() < deadline
    {
        std::thread::sleep(Duration::from_millis(5));
    }
    let got = tally.messages.load(Ordering::Relaxed);
    if got != messages {
        return Err(BenchError::Setup(format!("{}: received {got} of {messages} chunks", kind.name())));
    }
    // The first message's arrival starts the clock, so count the bytes after it.
    let secs = (tally.last_ns.load(Ordering::Relaxed) - tally.first_ns.load(Ordering::Relaxed)) as f64 / 1e9;
    let bytes = tally.bytes.load(Ordering::Relaxed) as f64 * (messages - 1) as f64 / messages as f64;
    std::hint::black_box(tally.checksum.load(Ordering::Relaxed));
    let mut lat = std::mem::take(&mut *tally.latencies.lock().unwrap_or_else(|p| p.into_inner()));
    Ok((bytes / secs / 1e9, median(&mut lat)))
}

/// `metahrl bench transport`.
pub fn bench_transport(exe: &Path, runs: usize, messages: u64) -> Result<TransportReport, BenchError> {
    let chunk_bytes = 1 << 20;
    let (mut g, mut i, mut gl, mut il) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..runs.max(1) {
        let (t, l) = transport_once(exe, TransportKind::Grpc, messages, chunk_bytes)?;
        g.push(t);
        gl.push(l);
        let (t, l) = transport_once(exe, TransportKind::Iceoryx2, messages, chunk_bytes)?;
        i.push(t);
        il.push(l);
    }
    Ok(TransportReport {
        bench: "transport",
        chunk_bytes,
        messages,
        runs: runs.max(1),
        grpc_gb_per_s: median(&mut g.clone()),
        iceoryx2_gb_per_s: median(&mut i.clone()),
        grpc_latency_us_p50: median(&mut gl),
        iceoryx2_latency_us_p50: median(&mut il),
        grpc_gb_per_s_runs: g,
        iceoryx2_gb_per_s_runs: i,
    })
}

/// One JSON line of `metahrl bench rollout`.
#[derive(Debug, Clone, Serialize)]
pub struct RolloutReport {
    pub bench: &'static str,
    pub transport: &'static str,
    pub actors: usize,
    pub tasks_per_batch: usize,
    pub steps_per_task: u32,
    pub runs: usize,
    /// Median over `runs` batches.
    pub env_steps_per_s: f64,
    pub env_steps_per_s_runs: Vec<f64>,
    /// In-process, one thread, same policy and task (the `bench env` policy figure).
    pub single_thread_env_steps_per_s: f64,
    /// Cores the pool can use: min(actors, available cores).
    pub cores_used: usize,
    /// env_steps_per_s / (single_thread x cores_used); the issue asks for >= 0.85.
    pub efficiency: f64,
}

/// `metahrl bench rollout`.
pub fn bench_rollout(
    exe: &Path,
    transport: TransportKind,
    actors: usize,
    runs: usize,
) -> Result<RolloutReport, BenchError> {
    let (steps, tasks_per_batch) = (1000u32, (4 * actors).max(16));
    // Baseline: one thread, in process, the same kind of task.
    let base_tasks = skill_tasks(2, steps, 1000, 99);
    let rollout = metahrl_actor::worker::ant_rollout();
    let mut cache = metahrl_actor::rollout::ModelCache::default();
    rollout(&base_tasks[0], &mut cache, &mut |_, _| {}).map_err(setup)?;
    let t0 = Instant::now();
    let traj = rollout(&base_tasks[1], &mut cache, &mut |_, _| {}).map_err(setup)?;
    let single = traj.env_steps() as f64 / t0.elapsed().as_secs_f64();

    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().map_err(setup)?;
    let token = format!("bench-{}", now_ns());
    let pool = Pool::new(PoolConfig { token: Some(token.clone()), ..Default::default() }).map_err(setup)?;
    let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).map_err(setup)?;
    let addr = listener.local_addr().map_err(setup)?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = {
        let pool = pool.clone();
        rt.spawn(async move {
            pool.serve(listener, async {
                let _ = stop_rx.await;
            })
            .await
        })
    };
    let _procs = spawn_actors(exe, &format!("http://{addr}"), &token, transport, actors, 1, &[]).map_err(setup)?;
    let mut rates = Vec::new();
    for run in 0..=runs.max(1) {
        let tasks = skill_tasks(tasks_per_batch, steps, 1000, 1000 + run as u64);
        let t0 = Instant::now();
        let out = rt
            .block_on(async { tokio::time::timeout(Duration::from_secs(600), pool.run(tasks)).await })
            .map_err(|_| BenchError::Setup("batch timed out".into()))?
            .map_err(setup)?;
        let secs = t0.elapsed().as_secs_f64();
        // Run 0 warms up: processes start, connect and compile their models.
        if run > 0 {
            rates.push(out.iter().map(|t| t.env_steps()).sum::<u64>() as f64 / secs);
        }
    }
    let _ = stop_tx.send(());
    drop(_procs);
    let _ = rt.block_on(server);
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()).min(actors);
    let rate = median(&mut rates.clone());
    Ok(RolloutReport {
        bench: "rollout",
        transport: transport.name(),
        actors,
        tasks_per_batch,
        steps_per_task: steps,
        runs: rates.len(),
        env_steps_per_s: rate,
        env_steps_per_s_runs: rates,
        single_thread_env_steps_per_s: single,
        cores_used: cores,
        efficiency: rate / (single * cores as f64),
    })
}
