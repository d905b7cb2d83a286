//! The learner as a service (`metahrl.v1.Learner`); the coordinator drives it through its
//! `RemoteTrainer` (`metahrl_coordinator::learner_client`).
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

use metahrl_proto::pb;
use metahrl_proto::pb::learner_server::{Learner, LearnerServer};
use tokio::net::TcpListener;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};
use tracing::{info, warn};

use metahrl_job::{Context, FieldError, Progress, TrainError, Trainer, UnitRequest};
use metahrl_proto::unit::MAX_MESSAGE_BYTES;
use metahrl_serve::auth::{Auth, Interceptor};
use metahrl_serve::listen::{Limits, incoming};
use metahrl_serve::{Api, ProgressClock, Telemetry};

type EventResult = Result<pb::UnitEvent, Status>;

fn event(e: pb::unit_event::Event) -> EventResult {
    Ok(pb::UnitEvent { event: Some(e) })
}

/// The learner side of one unit: everything goes down the stream; a closed stream stops it.
struct StreamContext {
    tx: mpsc::Sender<EventResult>,
    checkpoint: Option<pb::UnitCheckpoint>,
    telemetry: Arc<Telemetry>,
    /// The previous report, for the counters' deltas and the update times.
    clock: ProgressClock,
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
        self.telemetry.report_progress(&mut self.clock, &progress);
        self.send(pb::unit_event::Event::Progress(pb::UnitProgress::from(&progress)))
    }

    fn stop_requested(&self) -> bool {
        self.tx.is_closed() || *self.shutdown.borrow()
    }

    fn save_checkpoint(&mut self, iteration: u64, state: &[u8]) -> Result<(), TrainError> {
        self.send(pb::unit_event::Event::Checkpoint(pb::UnitCheckpoint { iteration, state: state.to_vec().into() }))
    }

    fn load_checkpoint(&mut self) -> Result<Option<(u64, Vec<u8>)>, TrainError> {
        let resumed = self.checkpoint.take().map(|c| (c.iteration, c.state.to_vec()));
        if resumed.is_some() {
            // Its steps so far were counted by the attempt that made the checkpoint.
            self.clock.resumed();
        }
        Ok(resumed)
    }
}

/// Serves units to a coordinator, running them on `trainer`.
pub struct LearnerService {
    trainer: Arc<dyn Trainer>,
    scratch: PathBuf,
    units: AtomicU64,
    /// The learner's `/metrics` ([`Telemetry::learner`]), fed from the units' progress.
    pub telemetry: Arc<Telemetry>,
    shutdown: watch::Receiver<bool>,
}

impl LearnerService {
    /// When `shutdown` reads true, the running unit stops at its next step and its stream ends
    /// with `Unavailable`, so the coordinator runs it again (elsewhere, or after a restart)
    /// from its last checkpoint. Give the sampler the same signal, so a unit waiting for
    /// rollouts stops too.
    pub fn new(trainer: Arc<dyn Trainer>, scratch: PathBuf, shutdown: watch::Receiver<bool>) -> Self {
        LearnerService {
            trainer,
            scratch,
            units: AtomicU64::new(0),
            telemetry: Arc::new(Telemetry::learner()),
            shutdown,
        }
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
        let mut unit = r
            .unit_request
            .as_ref()
            .ok_or_else(|| FieldError::new("unit_request", "is required"))
            .and_then(|m| UnitRequest::try_from(m).map_err(|e| e.within("unit_request")))
            .map_err(|e| Status::invalid_argument(e.to_string()))?;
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
            let clock = ProgressClock::start();
            let mut ctx = StreamContext {
                tx: tx.clone(),
                checkpoint: r.checkpoint,
                telemetry,
                clock,
                shutdown: shutdown.clone(),
            };
            let result = unit.run(&*trainer, &mut ctx);
            let sent = match result {
                Ok(outcome) => (|| {
                    for (local, name) in &outputs {
                        let data = std::fs::read(local).map_err(|e| format!("output {}: {e}", local.display()))?;
                        ctx.send(pb::unit_event::Event::Output(pb::UnitFile { name: name.clone(), data: data.into() }))
                            .map_err(|_| "stream closed".to_owned())?;
                    }
                    ctx.send(pb::unit_event::Event::Outcome(pb::UnitOutcome::from(&outcome)))
                        .map_err(|_| "stream closed".to_owned())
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

/// Connection limits of the learner service: it has one client (the coordinator) and a few
/// health checks, so a small bound leaves the descriptors to the running unit.
pub const LIMITS: Limits = Limits {
    max_connections: 64,
    handshake_timeout: std::time::Duration::from_secs(10),
    tcp_keepalive: std::time::Duration::from_secs(60),
};

/// Serves `metahrl.v1.Learner` on `listener` until `shutdown` resolves, under [`LIMITS`].
pub async fn serve(
    service: LearnerService,
    auth: Auth,
    listener: TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    serve_with_limits(service, auth, listener, LIMITS, shutdown).await
}

/// [`serve`] under other limits. Silent connections need no token, so without a bound and a
/// deadline a few hundred of them exhaust the learner's descriptors and fail the running unit.
pub async fn serve_with_limits(
    service: LearnerService,
    auth: Auth,
    listener: TcpListener,
    limits: Limits,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    info!(
        addr = %listener.local_addr().map(|a| a.to_string()).unwrap_or_default(),
        auth = auth.describe(),
        max_connections = limits.max_connections,
        "learner listening"
    );
    let refusals = service.telemetry.refusals(Api::Learner);
    let svc = LearnerServer::new(service)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    // grpc.health.v1 without a token (as the coordinator's): SERVING for "" and the learner.
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<LearnerServer<LearnerService>>().await;
    let interceptor = Interceptor::new(auth).with_refusals(refusals);
    tonic::transport::Server::builder()
        // A coordinator that vanished without closing its stream is found by the pings, and
        // its unit stops instead of running for nobody.
        .http2_keepalive_interval(Some(std::time::Duration::from_secs(30)))
        .http2_keepalive_timeout(Some(std::time::Duration::from_secs(10)))
        .http2_max_header_list_size(Some(16 * 1024))
        .add_service(health_service)
        .add_service(tonic::service::interceptor::InterceptedService::new(svc, interceptor))
        .serve_with_incoming_shutdown(incoming(listener, limits, "learner"), shutdown)
        .await
}
