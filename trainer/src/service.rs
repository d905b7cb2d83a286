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
use metahrl_serve::content_type::GrpcOnlyLayer;
use metahrl_serve::listen::{Connections, DecodeErrorsAreInvalid, Fairness, Limits};
use metahrl_serve::one_message::OneMessageLayer;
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

/// How the learner shares its connection places (see `metahrl_serve::listen::Connections`):
/// a connection that sent the HTTP/2 preface and then nothing passes [`LIMITS`], and 64 of
/// them held every place, locking the coordinator out of its learner. Idle for five minutes
/// (no unit stream open: the coordinator's channel reconnects for its next unit), closed;
/// one address holds at most 16 connections before it authenticates; 16 places are kept for
/// clients that did (the coordinator).
pub const FAIRNESS: Fairness = Fairness {
    idle_timeout: std::time::Duration::from_secs(300),
    max_connections_per_peer: 16,
    reserved_connections: 16,
    first_request_grace: std::time::Duration::from_secs(10),
};

/// Serves `metahrl.v1.Learner` on `listener` until `shutdown` resolves, under [`LIMITS`] and
/// [`FAIRNESS`].
pub async fn serve(
    service: LearnerService,
    auth: Auth,
    listener: TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    serve_with_limits(service, auth, listener, LIMITS, FAIRNESS, shutdown).await
}

/// [`serve`] under other limits. Silent connections need no token, so without a bound and a
/// deadline a few hundred of them exhaust the learner's descriptors and fail the running unit;
/// without `fairness`, idle ones that sent the preface hold every place for as long as they
/// like.
pub async fn serve_with_limits(
    service: LearnerService,
    auth: Auth,
    listener: TcpListener,
    limits: Limits,
    fairness: Fairness,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    info!(
        addr = %listener.local_addr().map(|a| a.to_string()).unwrap_or_default(),
        auth = auth.describe(),
        max_connections = limits.max_connections,
        idle_timeout_s = fairness.idle_timeout.as_secs(),
        "learner listening"
    );
    let connections = Connections::new(limits, fairness, "learner");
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
        // Counts each connection's open streams and hands the token check its connection.
        .layer(connections.layer())
        // As the job API: RunUnit's request is one message, and a request that is not gRPC
        // (not a POST, or another content-type) is HTTP 405 or 415 before anything decodes it.
        .layer(OneMessageLayer::new())
        .layer(GrpcOnlyLayer)
        // A request the client got wrong is `InvalidArgument`, not `Internal` (the server's
        // fault), on the health service too.
        .add_service(DecodeErrorsAreInvalid(health_service))
        .add_service(DecodeErrorsAreInvalid(tonic::service::interceptor::InterceptedService::new(svc, interceptor)))
        .serve_with_incoming_shutdown(connections.incoming(listener), shutdown)
        .await
}

#[cfg(test)]
mod tests {
    use super::*;
    use metahrl_job::{EvaluateMaster, EvaluationOutcome, MasterTraining, MetaTest, MetaTestOutcome, SkillTraining};
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    /// The listener is under test, not the units: none is run.
    struct NoUnits;

    impl Trainer for NoUnits {
        fn train_skill(&self, _: &SkillTraining, _: &mut dyn Context) -> Result<(), TrainError> {
            Err(TrainError::Failed("no units here".into()))
        }
        fn meta_test(&self, _: &MetaTest, _: &mut dyn Context) -> Result<MetaTestOutcome, TrainError> {
            Err(TrainError::Failed("no units here".into()))
        }
        fn train_master(&self, _: &MasterTraining, _: &mut dyn Context) -> Result<(), TrainError> {
            Err(TrainError::Failed("no units here".into()))
        }
        fn evaluate_master(&self, _: &EvaluateMaster, _: &mut dyn Context) -> Result<EvaluationOutcome, TrainError> {
            Err(TrainError::Failed("no units here".into()))
        }
    }

    /// The HTTP/2 client preface: a connection that sent it has passed the handshake deadline.
    const PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";
    /// A liveness bound, not a benchmark.
    const LIVENESS: std::time::Duration = std::time::Duration::from_secs(20);

    /// A learner on 127.0.0.1:0 under `limits` and `fairness`; its address, and what stops it.
    async fn learner(limits: Limits, fairness: Fairness) -> (std::net::SocketAddr, tokio::sync::oneshot::Sender<()>) {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop_units, shutdown) = watch::channel(false);
        let scratch = std::env::temp_dir().join(format!("metahrl-learner-listener-{}", std::process::id()));
        let service = LearnerService::new(Arc::new(NoUnits), scratch, shutdown);
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let auth = Auth::Token("tok".into());
        tokio::spawn(async move {
            // Held while the server runs: a dropped sender is no stop, but say so plainly.
            let _units_run_on = stop_units;
            serve_with_limits(service, auth, listener, limits, fairness, async {
                let _ = rx.await;
            })
            .await
        });
        (addr, tx)
    }

    async fn preface(addr: std::net::SocketAddr) -> tokio::net::TcpStream {
        preface_from(addr, 1).await
    }

    /// [`preface`] from 127.0.0.`host`: connections are capped per address, so a flood that
    /// must not lock out a client comes from another address than the client's.
    async fn preface_from(addr: std::net::SocketAddr, host: u8) -> tokio::net::TcpStream {
        let socket = tokio::net::TcpSocket::new_v4().unwrap();
        socket.bind(std::net::SocketAddr::from(([127, 0, 0, host], 0))).unwrap();
        let mut s = socket.connect(addr).await.unwrap();
        // The server may already have closed it to make room for a later one.
        let _ = s.write_all(PREFACE).await;
        s
    }

    /// Whether the server closes `s` (EOF or reset; it may send its HTTP/2 settings first)
    /// within the liveness bound.
    async fn closed(mut s: tokio::net::TcpStream) -> bool {
        let mut buf = Vec::new();
        tokio::time::timeout(LIVENESS, s.read_to_end(&mut buf)).await.is_ok()
    }

    /// Connections that sent the preface and then nothing passed the learner's handshake
    /// deadline and held all its places for as long as they liked: the coordinator (and a
    /// health check) waited behind them. Now one address holds at most its cap of connections
    /// (its further ones refused while its own are new), so a client from another address is
    /// answered.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_preface_flood_cannot_hold_the_learner() {
        let limits = Limits { max_connections: 16, ..LIMITS };
        let fairness = Fairness { max_connections_per_peer: 4, ..FAIRNESS };
        let (addr, stop) = learner(limits, fairness).await;
        let mut flood = Vec::new();
        for _ in 0..40 {
            flood.push(preface_from(addr, 2).await);
        }
        let status = metahrl_serve::health::check(&format!("http://{addr}"), "", LIVENESS)
            .await
            .expect("a health check is answered through the flood");
        assert_eq!(status, metahrl_serve::health::ServingStatus::Serving);
        assert!(closed(flood.pop().expect("40 connections")).await, "a connection past the peer's cap was let in");
        let _ = stop.send(());
    }

    /// A connection with no open stream is closed after the idle timeout.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn an_idle_connection_to_the_learner_is_closed() {
        let fairness = Fairness { idle_timeout: std::time::Duration::from_millis(300), ..FAIRNESS };
        let (addr, stop) = learner(LIMITS, fairness).await;
        assert!(closed(preface(addr).await).await, "an idle connection that sent the preface is still open");
        let _ = stop.send(());
    }

    /// The HTTP answer to `method` of `path` with `content_type` (none if `None`), the
    /// learner's token and `body`: its HTTP status and its gRPC status, from the headers or the
    /// trailers, if it has one.
    async fn raw(
        addr: std::net::SocketAddr,
        method: &str,
        path: &str,
        content_type: Option<&str>,
        body: Vec<u8>,
    ) -> (tonic::codegen::http::StatusCode, Option<tonic::Code>) {
        use metahrl_serve::fixtures;
        let mut channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}")).unwrap().connect_lazy();
        let uri = format!("http://{addr}{path}");
        let request = fixtures::request(method, &uri, content_type, &[("authorization", "Bearer tok")], body);
        let (code, status) = tokio::time::timeout(LIVENESS, fixtures::call(&mut channel, request))
            .await
            .expect("the learner answers within the liveness bound")
            .expect("the learner answers");
        (code, status.map(|s| s.code()))
    }

    /// The learner answered a request that was not gRPC (a GET, a JSON body, none at all) as
    /// if it were, and a body the client got wrong `Internal`, as if the learner had failed;
    /// the job API says 405, 415 and `InvalidArgument`.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_learner_refuses_what_is_not_grpc_and_malformed_bodies_are_invalid_argument() {
        let (addr, stop) = learner(LIMITS, FAIRNESS).await;
        let run_unit = "/metahrl.v1.Learner/RunUnit";
        let check = "/grpc.health.v1.Health/Check";
        for path in [run_unit, check] {
            for method in ["GET", "PUT", "DELETE"] {
                let (code, _) = raw(addr, method, path, Some("application/grpc"), vec![0; 5]).await;
                assert_eq!(code.as_u16(), 405, "{method} {path}");
            }
            for content_type in [Some("application/json"), None] {
                let (code, _) = raw(addr, "POST", path, content_type, vec![0; 5]).await;
                assert_eq!(code.as_u16(), 415, "{path} {content_type:?}");
            }
            // Field 1 with wire type 7, which does not exist; a frame cut short; two messages.
            for body in [vec![0, 0, 0, 0, 2, 0x0f, 0x01], vec![0, 0, 0, 0, 100, b'a'], vec![0; 10]] {
                let (_, status) = raw(addr, "POST", path, Some("application/grpc"), body.clone()).await;
                assert_eq!(status, Some(tonic::Code::InvalidArgument), "{path} {body:?}");
            }
        }
        let (_, ok) = raw(addr, "POST", check, Some("application/grpc"), vec![0; 5]).await;
        assert_eq!(ok, Some(tonic::Code::Ok), "a well-formed health check still works");
        let _ = stop.send(());
    }
}
