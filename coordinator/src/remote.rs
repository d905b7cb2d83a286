//! The learner as a service (`metahrl.v1.Learner`), and the coordinator's [`RemoteTrainer`]
//! that drives it.
//!
//! The coordinator keeps every piece of state that matters; the learner keeps none. For each
//! unit the coordinator sends the unit's request, the files it reads and its last checkpoint;
//! the learner streams back progress, checkpoints, the files the unit writes and the outcome.
//! When the stream breaks (the learner restarted, the network dropped), the coordinator sends
//! the unit again with the newest checkpoint it holds. A unit is a pure function of its request
//! and checkpoint, so the results do not depend on how often that happens.
//!
//! Paths inside the request are the coordinator's; the learner maps each to a file of its own
//! scratch directory and names outputs by the coordinator's path, so the two processes share no
//! file system.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use metahrl_proto::pb;
use metahrl_proto::pb::learner_server::{Learner, LearnerServer};
use tokio::net::TcpListener;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};
use tracing::{info, warn};

use crate::auth::{Auth, Interceptor};
use crate::telemetry::Telemetry;
use crate::trainer::{Context, PoolStats, Progress, TrainError, Trainer, UnitOutcome, UnitRequest};

/// Policies are ~100 KB and checkpoints ~1 MB; this leaves room for much larger networks.
pub const MAX_MESSAGE_BYTES: usize = 256 << 20;

fn to_wire_progress(p: &Progress) -> pb::UnitProgress {
    pb::UnitProgress {
        iteration: p.iteration,
        env_steps: p.env_steps,
        metrics: p.metrics.iter().map(|(name, value)| pb::Metric { name: name.clone(), value: *value }).collect(),
        pool: p.pool.map(|s| pb::PoolStats {
            queue_depth: s.queue_depth,
            actors_alive: s.actors_alive,
            tasks_reissued: s.tasks_reissued,
            policy_version_lag: s.policy_version_lag,
        }),
    }
}

fn from_wire_progress(p: pb::UnitProgress) -> Progress {
    Progress {
        iteration: p.iteration,
        env_steps: p.env_steps,
        metrics: p.metrics.into_iter().map(|m| (m.name, m.value)).collect(),
        pool: p.pool.map(|s| PoolStats {
            queue_depth: s.queue_depth,
            actors_alive: s.actors_alive,
            tasks_reissued: s.tasks_reissued,
            policy_version_lag: s.policy_version_lag,
        }),
    }
}

type EventResult = Result<pb::UnitEvent, Status>;

fn event(e: pb::unit_event::Event) -> EventResult {
    Ok(pb::UnitEvent { event: Some(e) })
}

/// The learner side of one unit: everything goes down the stream; a closed stream stops it.
struct StreamContext {
    tx: mpsc::Sender<EventResult>,
    checkpoint: Option<pb::UnitCheckpoint>,
    telemetry: Arc<Telemetry>,
    /// The previous report's time and counters, for the rate and the deltas.
    last: (Instant, u64, u64),
    shutdown: watch::Receiver<bool>,
}

impl StreamContext {
    fn send(&self, e: pb::unit_event::Event) -> Result<(), TrainError> {
        if *self.shutdown.borrow() {
            return Err(TrainError::Stopped);
        }
        self.tx.blocking_send(event(e)).map_err(|_| TrainError::Stopped)
    }
}

impl Context for StreamContext {
    fn report(&mut self, progress: Progress) -> Result<(), TrainError> {
        let (t, steps, reissued) = self.last;
        let now = Instant::now();
        let delta = progress.env_steps.saturating_sub(steps);
        self.telemetry.add_env_steps(delta);
        let dt = now.duration_since(t).as_secs_f64();
        if dt > 0.0 {
            self.telemetry.set_env_steps_per_s(delta as f64 / dt);
        }
        let mut now_reissued = reissued;
        if let Some(pool) = &progress.pool {
            self.telemetry.set_pool(pool);
            self.telemetry.add_tasks_reissued(pool.tasks_reissued.saturating_sub(reissued));
            now_reissued = pool.tasks_reissued;
        }
        self.last = (now, progress.env_steps, now_reissued);
        self.send(pb::unit_event::Event::Progress(to_wire_progress(&progress)))
    }

    fn stop_requested(&self) -> bool {
        self.tx.is_closed() || *self.shutdown.borrow()
    }

    fn save_checkpoint(&mut self, iteration: u64, state: &[u8]) -> Result<(), TrainError> {
        self.send(pb::unit_event::Event::Checkpoint(pb::UnitCheckpoint { iteration, state: state.to_vec().into() }))
    }

    fn load_checkpoint(&mut self) -> Result<Option<(u64, Vec<u8>)>, TrainError> {
        Ok(self.checkpoint.take().map(|c| (c.iteration, c.state.to_vec())))
    }
}

/// Serves units to a coordinator, running them on `trainer`.
pub struct LearnerService {
    trainer: Arc<dyn Trainer>,
    scratch: PathBuf,
    units: AtomicU64,
    /// Fed from the units' progress, for the learner's `/metrics`.
    pub telemetry: Arc<Telemetry>,
    shutdown: watch::Receiver<bool>,
}

impl LearnerService {
    /// When `shutdown` reads true, the running unit stops at its next step and its stream ends
    /// with `Unavailable`, so the coordinator runs it again (elsewhere, or after a restart)
    /// from its last checkpoint. Give the sampler the same signal, so a unit waiting for
    /// rollouts stops too.
    pub fn new(trainer: Arc<dyn Trainer>, scratch: PathBuf, shutdown: watch::Receiver<bool>) -> Self {
        LearnerService { trainer, scratch, units: AtomicU64::new(0), telemetry: Arc::default(), shutdown }
    }

    /// Rewrites the request's paths into `dir` and writes its inputs there; returns the local
    /// path and coordinator name of every output.
    fn localise(
        unit: &mut UnitRequest,
        inputs: Vec<pb::UnitFile>,
        dir: &Path,
    ) -> Result<Vec<(PathBuf, String)>, Status> {
        let mut inputs: HashMap<String, _> = inputs.into_iter().map(|f| (f.name, f.data)).collect();
        let wanted: Vec<String> = unit.inputs().iter().map(|p| p.display().to_string()).collect();
        let produced: Vec<String> = unit.outputs().iter().map(|p| p.display().to_string()).collect();
        std::fs::create_dir_all(dir).map_err(|e| Status::internal(format!("scratch {}: {e}", dir.display())))?;
        let mut outputs = Vec::new();
        for (i, path) in unit.paths_mut().into_iter().enumerate() {
            let name = path.display().to_string();
            let local = dir.join(format!("file-{i}.safetensors"));
            if wanted.contains(&name) {
                let data = inputs.remove(&name).ok_or_else(|| {
                    Status::invalid_argument(format!("inputs: the unit reads {name}, which is missing"))
                })?;
                std::fs::write(&local, data).map_err(|e| Status::internal(format!("{}: {e}", local.display())))?;
            }
            if produced.contains(&name) {
                outputs.push((local.clone(), name));
            }
            *path = local;
        }
        Ok(outputs)
    }
}

#[tonic::async_trait]
impl Learner for LearnerService {
    type RunUnitStream = ReceiverStream<EventResult>;

    async fn run_unit(&self, request: Request<pb::RunUnitRequest>) -> Result<Response<Self::RunUnitStream>, Status> {
        let r = request.into_inner();
        let mut unit: UnitRequest = serde_json::from_str(&r.request_json)
            .map_err(|e| Status::invalid_argument(format!("request_json: {e}")))?;
        let n = self.units.fetch_add(1, Ordering::Relaxed);
        let dir = self.scratch.join(format!("unit-{}-{n}", std::process::id()));
        let outputs = Self::localise(&mut unit, r.inputs, &dir)?;
        info!(job_id = %r.job_id, unit = %r.unit, resumed = r.checkpoint.is_some(), "unit starts");
        let (tx, rx) = mpsc::channel(64);
        if *self.shutdown.borrow() {
            return Err(Status::unavailable("the learner is shutting down"));
        }
        let (trainer, telemetry, shutdown) = (self.trainer.clone(), self.telemetry.clone(), self.shutdown.clone());
        let (job_id, unit_key) = (r.job_id, r.unit);
        tokio::task::spawn_blocking(move || {
            let last = (Instant::now(), 0, 0);
            let mut ctx =
                StreamContext { tx: tx.clone(), checkpoint: r.checkpoint, telemetry, last, shutdown: shutdown.clone() };
            let result = unit.run(&*trainer, &mut ctx);
            let sent = match result {
                Ok(outcome) => (|| {
                    for (local, name) in &outputs {
                        let data = std::fs::read(local).map_err(|e| format!("output {}: {e}", local.display()))?;
                        ctx.send(pb::unit_event::Event::Output(pb::UnitFile { name: name.clone(), data: data.into() }))
                            .map_err(|_| "stream closed".to_owned())?;
                    }
                    let json = serde_json::to_string(&outcome).map_err(|e| e.to_string())?;
                    ctx.send(pb::unit_event::Event::OutcomeJson(json)).map_err(|_| "stream closed".to_owned())
                })(),
                // Whatever the unit died of while the learner shuts down (a withdrawn batch, a
                // refused report), the coordinator must retry it, not fail the job.
                Err(e) if *shutdown.borrow() => {
                    let _ = tx.blocking_send(Err(Status::unavailable("the learner is shutting down; retry the unit")));
                    Err(format!("shutdown: {e}"))
                }
                Err(TrainError::Stopped) => Err("stopped: the coordinator closed the stream".to_owned()),
                Err(e) => {
                    let _ = tx.blocking_send(Err(Status::aborted(format!("unit failed: {e}"))));
                    Err(e.to_string())
                }
            };
            match sent {
                Ok(()) => info!(%job_id, unit = %unit_key, "unit done"),
                Err(reason) => warn!(%job_id, unit = %unit_key, %reason, "unit ended early"),
            }
            let _ = std::fs::remove_dir_all(&dir);
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }
}

/// Serves `metahrl.v1.Learner` on `listener` until `shutdown` resolves.
pub async fn serve_learner(
    service: LearnerService,
    auth: Auth,
    listener: TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    info!(addr = %listener.local_addr().map(|a| a.to_string()).unwrap_or_default(), auth = auth.describe(), "learner listening");
    let svc = LearnerServer::new(service)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    // grpc.health.v1 without a token (as the coordinator's): SERVING for "" and the learner.
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<LearnerServer<LearnerService>>().await;
    tonic::transport::Server::builder()
        .add_service(health_service)
        .add_service(tonic::service::interceptor::InterceptedService::new(svc, Interceptor::new(auth)))
        .serve_with_incoming_shutdown(tokio_stream::wrappers::TcpListenerStream::new(listener), shutdown)
        .await
}

/// Why one attempt at a unit ended without an outcome.
enum Attempt {
    /// The unit itself failed, or the request is bad: retrying would fail the same way.
    Fatal(TrainError),
    /// The learner went away; retry from the newest checkpoint.
    Retry(String),
}

/// A [`Trainer`] in another process: the coordinator's side of `metahrl.v1.Learner`.
pub struct RemoteTrainer {
    endpoint: String,
    token: Option<String>,
    runtime: tokio::runtime::Handle,
    /// Pause between attempts when the learner is unreachable.
    pub retry_delay: Duration,
}

impl RemoteTrainer {
    /// `runtime` runs the gRPC client; units run on blocking threads, which wait on it.
    pub fn new(endpoint: String, token: Option<String>, runtime: tokio::runtime::Handle) -> Self {
        RemoteTrainer { endpoint, token, runtime, retry_delay: Duration::from_secs(1) }
    }

    fn run(&self, unit: UnitRequest, ctx: &mut dyn Context) -> Result<UnitOutcome, TrainError> {
        let mut inputs = Vec::new();
        for path in unit.inputs() {
            let data = std::fs::read(path).map_err(|e| TrainError::Failed(format!("input {}: {e}", path.display())))?;
            inputs.push(pb::UnitFile { name: path.display().to_string(), data: data.into() });
        }
        let outputs: HashMap<String, PathBuf> =
            unit.outputs().into_iter().map(|p| (p.display().to_string(), p.clone())).collect();
        let json = serde_json::to_string(&unit).map_err(|e| TrainError::Failed(format!("encoding the unit: {e}")))?;
        let mut attempts = 0u32;
        loop {
            if ctx.stop_requested() {
                return Err(TrainError::Stopped);
            }
            let checkpoint =
                ctx.load_checkpoint()?.map(|(iteration, state)| pb::UnitCheckpoint { iteration, state: state.into() });
            let request = pb::RunUnitRequest {
                job_id: String::new(),
                unit: unit_name(&unit),
                request_json: json.clone(),
                inputs: inputs.clone(),
                checkpoint,
            };
            match self.runtime.block_on(self.attempt(request, &outputs, ctx)) {
                Ok(outcome) => return Ok(outcome),
                Err(Attempt::Fatal(e)) => return Err(e),
                Err(Attempt::Retry(reason)) => {
                    attempts += 1;
                    warn!(endpoint = %self.endpoint, attempts, %reason, "learner unavailable; retrying the unit from its last checkpoint");
                    // Sleep in short slices so a cancel or shutdown is seen promptly.
                    let slices = (self.retry_delay.as_millis() / 50).max(1);
                    for _ in 0..slices {
                        if ctx.stop_requested() {
                            return Err(TrainError::Stopped);
                        }
                        std::thread::sleep(self.retry_delay / slices as u32);
                    }
                }
            }
        }
    }

    async fn attempt(
        &self,
        request: pb::RunUnitRequest,
        outputs: &HashMap<String, PathBuf>,
        ctx: &mut dyn Context,
    ) -> Result<UnitOutcome, Attempt> {
        let channel = tonic::transport::Endpoint::from_shared(self.endpoint.clone())
            .map_err(|e| Attempt::Fatal(TrainError::Failed(format!("learner endpoint {}: {e}", self.endpoint))))?
            .connect_timeout(Duration::from_secs(5))
            .connect()
            .await
            .map_err(|e| Attempt::Retry(format!("connecting: {e}")))?;
        let mut client = pb::learner_client::LearnerClient::new(channel)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let mut req = Request::new(request);
        if let Some(t) = &self.token {
            let value = format!("Bearer {t}")
                .parse()
                .map_err(|_| Attempt::Fatal(TrainError::Failed("the learner token is not valid header text".into())))?;
            req.metadata_mut().insert("authorization", value);
        }
        let status = |s: Status| match s.code() {
            tonic::Code::Aborted | tonic::Code::InvalidArgument | tonic::Code::Unauthenticated => {
                Attempt::Fatal(TrainError::Failed(format!("learner: {}", s.message())))
            }
            _ => Attempt::Retry(format!("{}: {}", s.code(), s.message())),
        };
        let mut stream = client.run_unit(req).await.map_err(status)?.into_inner();
        let fatal = |e: TrainError| match e {
            TrainError::Stopped => Attempt::Fatal(TrainError::Stopped),
            e => Attempt::Fatal(e),
        };
        loop {
            // Dropping `stream` on an early return closes it, which stops the unit remotely.
            let Some(ev) = stream.message().await.map_err(status)? else {
                return Err(Attempt::Retry("the stream ended without an outcome".into()));
            };
            match ev.event {
                Some(pb::unit_event::Event::Progress(p)) => ctx.report(from_wire_progress(p)).map_err(fatal)?,
                Some(pb::unit_event::Event::Checkpoint(c)) => {
                    ctx.save_checkpoint(c.iteration, &c.state).map_err(fatal)?
                }
                Some(pb::unit_event::Event::Output(f)) => {
                    let path = outputs.get(&f.name).ok_or_else(|| {
                        Attempt::Fatal(TrainError::Failed(format!("learner sent an unexpected output {}", f.name)))
                    })?;
                    write_atomic(path, &f.data).map_err(|e| Attempt::Fatal(e.into()))?;
                }
                Some(pb::unit_event::Event::OutcomeJson(json)) => {
                    return serde_json::from_str(&json)
                        .map_err(|e| Attempt::Fatal(TrainError::Failed(format!("learner outcome: {e}"))));
                }
                None => return Err(Attempt::Fatal(TrainError::Failed("learner sent an empty event".into()))),
            }
        }
    }
}

fn unit_name(unit: &UnitRequest) -> String {
    match unit {
        UnitRequest::TrainSkill(j) => format!("train_skill/{}", j.skill.name()),
        UnitRequest::MetaTest(j) => format!("meta_test/{}/{}", j.preset.name(), j.skill.name()),
        UnitRequest::Master(j) => format!("master/{}", j.setting.name()),
        UnitRequest::Evaluate(j) => format!("evaluate/{}", j.setting.name()),
    }
}

fn write_atomic(path: &Path, data: &[u8]) -> std::io::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let tmp = path.with_extension("part");
    std::fs::write(&tmp, data)?;
    std::fs::rename(&tmp, path)
}

impl Trainer for RemoteTrainer {
    fn train_skill(&self, job: &crate::trainer::SkillTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        self.run(UnitRequest::TrainSkill(job.clone()), ctx).map(|_| ())
    }

    fn meta_test(
        &self,
        job: &crate::trainer::MetaTest,
        ctx: &mut dyn Context,
    ) -> Result<crate::trainer::MetaTestOutcome, TrainError> {
        match self.run(UnitRequest::MetaTest(job.clone()), ctx)? {
            UnitOutcome::MetaTest(o) => Ok(o),
            other => Err(TrainError::Failed(format!("learner returned {other:?} for a meta-test"))),
        }
    }

    fn train_master(&self, job: &crate::trainer::MasterTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        self.run(UnitRequest::Master(job.clone()), ctx).map(|_| ())
    }

    fn evaluate_master(
        &self,
        job: &crate::trainer::EvaluateMaster,
        ctx: &mut dyn Context,
    ) -> Result<crate::trainer::EvaluationOutcome, TrainError> {
        match self.run(UnitRequest::Evaluate(job.clone()), ctx)? {
            UnitOutcome::Evaluate(o) => Ok(o),
            other => Err(TrainError::Failed(format!("learner returned {other:?} for an evaluation"))),
        }
    }
}
