//! `metahrl-coordinator`: takes jobs, plans them into units, runs the units in order through a
//! [`Trainer`] (in this process, or the learner service over gRPC), keeps every step durable,
//! and writes the reports. It does no training itself: the trainer it is handed does.
//!
//! - `pipeline.rs`: plans a job into units and runs them in order, durably, cancellable and
//!   resumable after a restart.
//! - [`store`]: the embedded redb database of jobs, stage state, results and metric rows;
//!   [`job_files`]: what binds a job directory and its checkpoints to the job's spec.
//! - [`results`]: the tables as data, the paper's numbers, `metrics.csv` and `report.md`;
//!   `report.rs` and `plot.rs`: the job directory's files and PNG plots; [`tensorboard`]: its
//!   TensorBoard event files, one run per unit.
//! - `admit.rs`: what a job must pass at submit beyond its own validation: a name, a cost
//!   within [`CoordinatorConfig::max_job_memory_bytes`] and `max_job_compute_flop`, and a
//!   MuJoCo model that compiles for each of the user's own configurations.
//! - [`service`]: the gRPC job API `metahrl.v1.Coordinator` (auth, limits and health from
//!   `metahrl-serve`); `hub.rs`: live progress for `WatchJob`.
//! - [`learner_client`]: [`learner_client::RemoteTrainer`], the trainer whose units run in the
//!   learner service (`metahrl learner`).
//! - [`run`]: the coordinator as a server on a listener you pass in, until a shutdown future
//!   resolves; [`embedded`]: `metahrl run`, the same coordinator without the network API.
//!
//! The job itself ([`JobSpec`]) and the unit types live in `metahrl-job`.

mod admit;
pub mod embedded;
mod hub;
pub mod job_files;
pub mod learner_client;
mod pipeline;
mod plot;
mod report;
pub mod results;
pub mod service;
pub mod store;
pub mod tensorboard;

use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use metahrl_job::FieldError;
pub use metahrl_job::{Budget, Init, JobSpec, PRESETS, Stage, Trainer, Variant, builtin_preset};
use metahrl_serve::{Api, Telemetry, auth, deadline, listen, serve_metrics};
pub use pipeline::{DEFAULT_CONCURRENT_UNITS, SET_ASIDE_DIR, SkillClip, SkillFilm};
use serde::{Deserialize, Serialize};
use tokio::net::TcpListener;
use tokio::sync::Notify;
use tracing::{error, info};

use crate::hub::ProgressHub;
use crate::pipeline::{Pipeline, StopFlags};
use crate::store::{JobRecord, JobStatus, Store, StoreError};

/// The coordinator's configuration (a JSON file and/or flags).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CoordinatorConfig {
    /// gRPC listen address.
    #[serde(default = "default_listen")]
    pub listen: SocketAddr,
    /// Prometheus `/metrics` listen address; none = no endpoint.
    #[serde(default)]
    pub metrics_listen: Option<SocketAddr>,
    /// Database and job directories.
    #[serde(default = "default_data_dir")]
    pub data_dir: PathBuf,
    /// Bearer token of the job API. Required unless `no_auth`.
    #[serde(default)]
    pub token: Option<String>,
    /// Serve the job API without authentication (explicit opt-out).
    #[serde(default)]
    pub no_auth: bool,
    /// Most unfinished (queued or running) jobs; a submission past it is refused with
    /// `ResourceExhausted`, so the database and `ListJobs` cannot grow without bound.
    #[serde(default = "default_max_queued_jobs")]
    pub max_queued_jobs: usize,
    /// Most open connections to the job API; past it the oldest idle one is closed for a new
    /// one (see `metahrl_serve::listen`), and while every one has a call in progress new ones
    /// wait in the kernel's backlog. Keep it well under the descriptor limit: the running job
    /// needs descriptors too.
    #[serde(default = "default_max_connections")]
    pub max_connections: usize,
    /// Most units of the running job that run at once: independent units (the skills, the
    /// initialisations, the settings) overlap one's update with another's rollouts. The
    /// results do not depend on it.
    #[serde(default = "default_concurrent_units")]
    pub concurrent_units: usize,
    /// Seconds a job's runner may keep failing on transient errors (a full disk, a database
    /// that cannot commit) before the job fails with that error, so that the queue behind it
    /// moves and the failure is reported instead of a job that stays `running` forever.
    #[serde(default = "default_retry_limit_s")]
    pub retry_limit_s: u64,
    /// Time a new connection has to start speaking HTTP/2 before it is closed (ms).
    #[serde(default = "default_handshake_timeout_ms")]
    pub handshake_timeout_ms: u64,
    /// Time a job API connection may stay open with no call in progress before it is closed
    /// (ms); clients reconnect on their next call. Keepalive pings are no call.
    #[serde(default = "default_idle_timeout_ms")]
    pub idle_timeout_ms: u64,
    /// Time a call's request body has to arrive whole, from the call's start (ms); a call
    /// whose body has not is answered `DeadlineExceeded`, so that a client that sends part of
    /// a request and then nothing holds neither the stream nor, through it, a connection. A
    /// new connection is not closed to make room for this long either, unless it has begun a
    /// request: the time it has to send its first one.
    #[serde(default = "default_request_body_timeout_ms")]
    pub request_body_timeout_ms: u64,
    /// Most job API connections of one IP address, authenticated ones too (a client with the
    /// token cannot hold more whatever it sends; clients behind one address share it); past
    /// it the peer's oldest idle one is closed to make room, or the new one refused.
    #[serde(default = "default_max_connections_per_peer")]
    pub max_connections_per_peer: usize,
    /// Job API connections kept for clients that authenticated (at most half of
    /// `max_connections`): connections without a valid token never hold them.
    #[serde(default = "default_reserved_connections")]
    pub reserved_connections: usize,
    /// Largest estimated peak memory of a job (bytes), its concurrent units together; a job
    /// over it is refused at submit (see `metahrl_job::limits`), since a unit that runs out of
    /// memory aborts the process that runs it.
    #[serde(default = "default_max_job_memory_bytes")]
    pub max_job_memory_bytes: u64,
    /// Largest estimated compute of a job (floating-point operations, simulation included).
    #[serde(default = "default_max_job_compute_flop")]
    pub max_job_compute_flop: f64,
    /// Least time between two WatchJob messages that only move env steps, iterations or
    /// metrics (ms); a change of a job's status or units is sent at once. 0 = every recorded
    /// step, as many as the units report (thousands for a small job).
    #[serde(default = "default_watch_interval_ms")]
    pub watch_interval_ms: u64,
    /// Seconds between two progress lines in the log while a job runs (fields job_id,
    /// units_done, units, env_steps); 0 = none.
    #[serde(default = "default_progress_log_s")]
    pub progress_log_s: u64,
    /// The trainer runs in this process (no learner service): `/metrics` then exports the
    /// training metrics too (env steps, updates, the pool), which a learner owns otherwise
    /// (see `metahrl_serve::telemetry`). Set by whoever builds the trainer, not by the file.
    #[serde(skip)]
    pub trains_here: bool,
}

fn default_max_connections() -> usize {
    listen::connections_within_descriptors(DEFAULT_MAX_CONNECTIONS)
}

fn default_max_job_memory_bytes() -> u64 {
    metahrl_job::limits::DEFAULT_MAX_MEMORY_BYTES
}

fn default_max_job_compute_flop() -> f64 {
    metahrl_job::limits::DEFAULT_MAX_COMPUTE_FLOP
}

fn default_watch_interval_ms() -> u64 {
    DEFAULT_WATCH_INTERVAL_MS
}

fn default_progress_log_s() -> u64 {
    DEFAULT_PROGRESS_LOG_S
}

/// Default [`CoordinatorConfig::watch_interval_ms`]: a second, as often as a person reads a
/// progress line; the tiny job's watch went from some two thousand messages to a few hundred.
pub const DEFAULT_WATCH_INTERVAL_MS: u64 = 1000;
/// Default [`CoordinatorConfig::progress_log_s`]: a line every half minute says a long job
/// moves without filling the log.
pub const DEFAULT_PROGRESS_LOG_S: u64 = 30;

fn default_retry_limit_s() -> u64 {
    DEFAULT_RETRY_LIMIT_S
}

/// Default [`CoordinatorConfig::retry_limit_s`]: half an hour, long enough for an operator to
/// free space, short enough that a queue does not wait a night for nothing.
pub const DEFAULT_RETRY_LIMIT_S: u64 = 1800;

fn default_concurrent_units() -> usize {
    pipeline::DEFAULT_CONCURRENT_UNITS
}

fn default_handshake_timeout_ms() -> u64 {
    DEFAULT_HANDSHAKE_TIMEOUT_MS
}

fn default_idle_timeout_ms() -> u64 {
    DEFAULT_IDLE_TIMEOUT_MS
}

fn default_request_body_timeout_ms() -> u64 {
    DEFAULT_REQUEST_BODY_TIMEOUT_MS
}

fn default_max_connections_per_peer() -> usize {
    DEFAULT_MAX_CONNECTIONS_PER_PEER
}

fn default_reserved_connections() -> usize {
    DEFAULT_RESERVED_CONNECTIONS
}

/// Default [`CoordinatorConfig::idle_timeout_ms`]: five minutes, long past a client's pause
/// between calls, short enough that forgotten connections give their places back.
pub const DEFAULT_IDLE_TIMEOUT_MS: u64 = 300_000;
/// Default [`CoordinatorConfig::request_body_timeout_ms`]: the largest request (64 KiB, see
/// [`MAX_REQUEST_BYTES`]) takes about 5 s at 100 kbit/s, and every call of the job API sends
/// its one message at once; as long as a new connection has for its preface
/// ([`DEFAULT_HANDSHAKE_TIMEOUT_MS`]), the other wait for a client that has begun and stopped.
pub const DEFAULT_REQUEST_BODY_TIMEOUT_MS: u64 = 10_000;
/// Default [`CoordinatorConfig::max_connections_per_peer`]: a machine's clients need a few
/// connections; a flood from one address holds at most this many places.
pub const DEFAULT_MAX_CONNECTIONS_PER_PEER: usize = 32;
/// Default [`CoordinatorConfig::reserved_connections`], as Postgres keeps a few places for its
/// superusers.
pub const DEFAULT_RESERVED_CONNECTIONS: usize = 16;

/// Default [`CoordinatorConfig::max_connections`]: a quarter of the usual 1024 descriptors, or
/// half the process's own limit when that is lower
/// ([`metahrl_serve::listen::connections_within_descriptors`]).
pub const DEFAULT_MAX_CONNECTIONS: usize = 256;
/// Default [`CoordinatorConfig::handshake_timeout_ms`].
pub const DEFAULT_HANDSHAKE_TIMEOUT_MS: u64 = 10_000;
/// A unary call that takes longer than this is answered `Cancelled` (a WatchJob stream is
/// not a long call: its handler returns the stream at once).
pub const REQUEST_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(30);

fn default_max_queued_jobs() -> usize {
    DEFAULT_MAX_QUEUED_JOBS
}

/// Default [`CoordinatorConfig::max_queued_jobs`]: far more than one machine runs in a month.
pub const DEFAULT_MAX_QUEUED_JOBS: usize = 1000;

fn default_listen() -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], 50051))
}

fn default_data_dir() -> PathBuf {
    PathBuf::from("artifacts")
}

impl Default for CoordinatorConfig {
    fn default() -> Self {
        CoordinatorConfig {
            listen: default_listen(),
            metrics_listen: None,
            data_dir: default_data_dir(),
            token: None,
            no_auth: false,
            max_queued_jobs: DEFAULT_MAX_QUEUED_JOBS,
            max_connections: default_max_connections(),
            concurrent_units: pipeline::DEFAULT_CONCURRENT_UNITS,
            retry_limit_s: DEFAULT_RETRY_LIMIT_S,
            handshake_timeout_ms: DEFAULT_HANDSHAKE_TIMEOUT_MS,
            idle_timeout_ms: DEFAULT_IDLE_TIMEOUT_MS,
            request_body_timeout_ms: DEFAULT_REQUEST_BODY_TIMEOUT_MS,
            max_connections_per_peer: DEFAULT_MAX_CONNECTIONS_PER_PEER,
            reserved_connections: DEFAULT_RESERVED_CONNECTIONS,
            max_job_memory_bytes: metahrl_job::limits::DEFAULT_MAX_MEMORY_BYTES,
            max_job_compute_flop: metahrl_job::limits::DEFAULT_MAX_COMPUTE_FLOP,
            watch_interval_ms: DEFAULT_WATCH_INTERVAL_MS,
            progress_log_s: DEFAULT_PROGRESS_LOG_S,
            trains_here: false,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CoordinatorError {
    #[error("config: {0}")]
    Config(String),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
    #[error("{0}: {1}")]
    Path(String, std::io::Error),
    #[error("{0}: {1}")]
    Database(String, StoreError),
    #[error(transparent)]
    JobFile(#[from] job_files::JobFileError),
    #[error(
        "{dir}: job directory not in the database {db} ({count} such directories): the database was lost, \
         emptied or replaced, and new jobs would reuse these ids; restore the database, or move the \
         directories out of the data directory"
    )]
    StaleDataDir { dir: String, count: usize, db: String },
    #[error("gRPC server: {0}")]
    Transport(#[from] tonic::transport::Error),
}

impl CoordinatorConfig {
    /// The auth mode this config asks for; exactly one of a token and `no_auth` must be set.
    pub fn auth(&self) -> Result<auth::Auth, CoordinatorError> {
        auth::Auth::new(self.token.as_deref(), self.no_auth)
            .map_err(|e| CoordinatorError::Config(format!("token: {e}")))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SubmitError {
    #[error("{0}")]
    Invalid(FieldError),
    #[error("the queue is full: {unfinished} jobs are queued or running (at most {limit}); retry when some finish")]
    QueueFull { unfinished: usize, limit: usize },
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// One coordinator: its database, runner and live state. Shared by the gRPC service and the
/// scheduler task.
pub struct Coordinator {
    pub store: Arc<Store>,
    pub hub: Arc<ProgressHub>,
    pub telemetry: Arc<Telemetry>,
    pipeline: Pipeline,
    data_dir: PathBuf,
    cancels: Mutex<HashMap<String, Arc<AtomicBool>>>,
    shutdown: Arc<AtomicBool>,
    wake: Notify,
    /// [`CoordinatorConfig::max_queued_jobs`]; submissions hold `submit_lock` so that two
    /// concurrent ones cannot both pass the check.
    max_queued: std::sync::atomic::AtomicUsize,
    submit_lock: Mutex<()>,
    /// [`CoordinatorConfig::retry_limit_s`].
    retry_limit_s: std::sync::atomic::AtomicU64,
    /// [`CoordinatorConfig::max_job_memory_bytes`] and `max_job_compute_flop`.
    cost_limits: Mutex<metahrl_job::limits::CostLimits>,
    /// Jobs the scheduler is running now (0 or 1; a job may run several units), for `metahrl_jobs{state="running"}`.
    running: Arc<std::sync::atomic::AtomicU64>,
    /// The id of the job the scheduler runs now, for its units on `/metrics`.
    running_job: Arc<Mutex<Option<String>>>,
    /// [`CoordinatorConfig::watch_interval_ms`].
    watch_interval_ms: std::sync::atomic::AtomicU64,
    /// [`CoordinatorConfig::progress_log_s`]; 0 (none) unless set: `metahrl run` shows its own
    /// progress.
    progress_log_s: std::sync::atomic::AtomicU64,
}

impl std::fmt::Debug for Coordinator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Coordinator").field("data_dir", &self.data_dir).finish_non_exhaustive()
    }
}

fn now_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

impl Coordinator {
    /// Opens (or creates) the database under `data_dir`, with the coordinator's metrics of a
    /// coordinator whose trainer runs elsewhere ([`Telemetry::coordinator`]).
    pub fn open(data_dir: PathBuf, trainer: Arc<dyn Trainer>) -> Result<Arc<Coordinator>, CoordinatorError> {
        Self::open_with(data_dir, trainer, Arc::new(Telemetry::coordinator(false)))
    }

    /// [`Coordinator::open`], feeding `telemetry`.
    pub fn open_with(
        data_dir: PathBuf,
        trainer: Arc<dyn Trainer>,
        telemetry: Arc<Telemetry>,
    ) -> Result<Arc<Coordinator>, CoordinatorError> {
        std::fs::create_dir_all(&data_dir).map_err(|e| CoordinatorError::Path(data_dir.display().to_string(), e))?;
        let db_path = data_dir.join("coordinator.redb");
        let store =
            Arc::new(Store::open(&db_path).map_err(|e| CoordinatorError::Database(db_path.display().to_string(), e))?);
        // Job ids are unique only within one database: a job directory the database does not
        // know means the database was lost, truncated or replaced, and a new job would reuse the
        // id and resume the old job's checkpoints. Refuse to start rather than guess.
        let known: std::collections::HashSet<String> = store.list()?.into_iter().map(|j| j.id).collect();
        let unknown = job_files::unknown_job_dirs(&data_dir, |id| known.contains(id))?;
        if let Some(first) = unknown.first() {
            return Err(CoordinatorError::StaleDataDir {
                dir: first.display().to_string(),
                count: unknown.len(),
                db: db_path.display().to_string(),
            });
        }
        let hub = Arc::new(ProgressHub::default());
        // Job states at each scrape: unfinished jobs are the database's (one counted read),
        // running ones the scheduler's; the rest of the unfinished wait.
        let running = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let running_job: Arc<Mutex<Option<String>>> = Arc::default();
        let (s, r, job) = (store.clone(), running.clone(), running_job.clone());
        telemetry.on_scrape(move |t| {
            if let Ok(unfinished) = s.count_unfinished() {
                let running = r.load(Ordering::SeqCst);
                t.set_jobs((unfinished as u64).saturating_sub(running), running);
            }
            // The running job's units from its record (one read a scrape); none when no job
            // runs, so that a finished job's series go.
            let id = job.lock().unwrap_or_else(|p| p.into_inner()).clone();
            let units = id
                .and_then(|id| s.get(&id).ok().flatten())
                .map(|r| (r.id.clone(), u64::from(r.units_done()), u64::from(r.progress.units_total)));
            t.set_running_job_units(units.as_ref().map(|(id, done, total)| (id.as_str(), *done, *total)));
        });
        let pipeline = Pipeline {
            store: store.clone(),
            trainer,
            data_dir: data_dir.clone(),
            hub: hub.clone(),
            telemetry: telemetry.clone(),
            concurrent_units: Arc::new(std::sync::atomic::AtomicUsize::new(pipeline::DEFAULT_CONCURRENT_UNITS)),
            film: Arc::new(std::sync::OnceLock::new()),
            blocked: Arc::new(Mutex::new(HashMap::new())),
        };
        Ok(Arc::new(Coordinator {
            store,
            hub,
            telemetry,
            pipeline,
            data_dir,
            cancels: Mutex::new(HashMap::new()),
            shutdown: Arc::new(AtomicBool::new(false)),
            wake: Notify::new(),
            max_queued: std::sync::atomic::AtomicUsize::new(DEFAULT_MAX_QUEUED_JOBS),
            submit_lock: Mutex::new(()),
            retry_limit_s: std::sync::atomic::AtomicU64::new(DEFAULT_RETRY_LIMIT_S),
            cost_limits: Mutex::new(metahrl_job::limits::CostLimits::default()),
            running,
            running_job,
            watch_interval_ms: std::sync::atomic::AtomicU64::new(DEFAULT_WATCH_INTERVAL_MS),
            progress_log_s: std::sync::atomic::AtomicU64::new(0),
        }))
    }

    /// What keeps job `id` from proceeding now (a transient fault it is retrying), if anything.
    pub fn blocked(&self, id: &str) -> Option<String> {
        self.pipeline.blocked(id)
    }

    /// The job's artifacts directory.
    pub fn job_dir(&self, id: &str) -> PathBuf {
        pipeline::JobDirs::new(&self.data_dir, id).root
    }

    fn cancel_flag(&self, id: &str) -> Arc<AtomicBool> {
        let mut map = self.cancels.lock().unwrap_or_else(|p| p.into_inner());
        map.entry(id.to_owned()).or_default().clone()
    }

    /// Sets the most unfinished jobs [`Coordinator::submit`] accepts.
    pub fn set_queue_limit(&self, limit: usize) {
        self.max_queued.store(limit, Ordering::SeqCst);
    }

    /// Films each trained skill for the report (see [`SkillFilm`]); the first one set stays.
    pub fn set_skill_film(&self, film: SkillFilm) {
        let _ = self.pipeline.film.set(film);
    }

    /// Sets how long a job's runner may keep failing (a full disk) before the job fails.
    pub fn set_retry_limit(&self, seconds: u64) {
        self.retry_limit_s.store(seconds, Ordering::SeqCst);
    }

    /// Sets the largest estimated peak memory (bytes) and compute (flop) of a job
    /// [`Coordinator::submit`] accepts.
    pub fn set_cost_limits(&self, max_memory_bytes: u64, max_compute_flop: f64) {
        let mut l = self.cost_limits.lock().unwrap_or_else(|p| p.into_inner());
        l.max_memory_bytes = max_memory_bytes;
        l.max_compute_flop = max_compute_flop;
    }

    /// Sets the least time between two WatchJob messages that only move steps or metrics.
    pub fn set_watch_interval(&self, ms: u64) {
        self.watch_interval_ms.store(ms, Ordering::SeqCst);
    }

    /// [`CoordinatorConfig::watch_interval_ms`] as a duration.
    pub fn watch_interval(&self) -> std::time::Duration {
        std::time::Duration::from_millis(self.watch_interval_ms.load(Ordering::SeqCst))
    }

    /// Sets the seconds between two progress lines in the log while a job runs (0: none).
    pub fn set_progress_log(&self, seconds: u64) {
        self.progress_log_s.store(seconds, Ordering::SeqCst);
    }

    /// One progress line of job `id` in the log.
    fn log_progress(&self, id: &str) {
        // A failed read is the runner's to report; the next line comes at the next tick.
        if let Ok(Some(r)) = self.store.get(id) {
            let p = &r.progress;
            let running: Vec<&str> = p.running.iter().map(|u| u.unit.as_str()).collect();
            info!(
                job_id = %r.id,
                units_done = r.units_done(),
                units = p.units_total,
                env_steps = p.env_steps,
                running = %running.join(","),
                "job progress"
            );
        }
    }

    /// Sets the most units of a job that run at once (at least one).
    pub fn set_concurrent_units(&self, units: usize) {
        self.pipeline.concurrent_units.store(units.max(1), Ordering::SeqCst);
    }

    /// Validates and stores a job (queued); the scheduler picks it up. A job whose estimated
    /// memory or compute is over the coordinator's limits is refused here, naming the field.
    pub fn submit(&self, spec: JobSpec) -> Result<JobRecord, SubmitError> {
        spec.validate().map_err(SubmitError::Invalid)?;
        let limits = metahrl_job::limits::CostLimits {
            concurrent_units: self.pipeline.concurrent_units(),
            ..*self.cost_limits.lock().unwrap_or_else(|p| p.into_inner())
        };
        admit::check_name(&spec).map_err(SubmitError::Invalid)?;
        admit::check_trainer_owned(&spec).map_err(SubmitError::Invalid)?;
        metahrl_job::limits::check_cost(&spec, &limits).map_err(SubmitError::Invalid)?;
        admit::check_models(&spec).map_err(SubmitError::Invalid)?;
        let units = pipeline::plan(&spec).len() as u32;
        let _one_at_a_time = self.submit_lock.lock().unwrap_or_else(|p| p.into_inner());
        let limit = self.max_queued.load(Ordering::SeqCst);
        let unfinished = self.store.count_unfinished()?;
        if unfinished >= limit {
            return Err(SubmitError::QueueFull { unfinished, limit });
        }
        let record = self.store.create_job(spec, now_ms(), units)?;
        info!(job_id = %record.id, units, "job submitted");
        self.link_run_dir(&record);
        self.hub.publish(&record);
        self.wake.notify_one();
        Ok(record)
    }

    /// `runs/<name>-s<seed>-<id>` -> `../jobs/<id>`: a directory a person can find a run by, while
    /// `jobs/<id>` stays the one place the files live (and what the database and checkpoints
    /// name). Only a convenience, so a failure is logged and the job goes on.
    fn link_run_dir(&self, record: &JobRecord) {
        let runs = self.data_dir.join("runs");
        let link = runs.join(run_link_name(&record.spec, &record.id));
        let made = std::fs::create_dir_all(&runs).and_then(|()| {
            // A link left by a lost database (whose job directories were moved away) is stale.
            if link.symlink_metadata().is_ok() {
                std::fs::remove_file(&link)?;
            }
            #[cfg(unix)]
            return std::os::unix::fs::symlink(PathBuf::from("../jobs").join(&record.id), &link);
            #[cfg(not(unix))]
            return Ok(());
        });
        if let Err(e) = made {
            tracing::warn!(job_id = %record.id, link = %link.display(), error = %e, "cannot link the run directory");
        }
    }

    /// Cancels a job: a queued job at once, a running one at its next recorded step.
    /// Cancelling a finished job changes nothing.
    pub fn cancel(&self, id: &str) -> Result<JobRecord, StoreError> {
        self.cancel_flag(id).store(true, Ordering::SeqCst);
        let record = self.store.update(id, None, |r| {
            if r.status == JobStatus::Queued {
                r.status = JobStatus::Cancelled;
                r.updated_unix_ms = now_ms();
            } else if r.status == JobStatus::Running {
                r.cancel_requested = true;
            }
        })?;
        self.hub.publish(&record);
        if record.status == JobStatus::Cancelled {
            self.pipeline.write_reports(&record);
        }
        Ok(record)
    }

    /// Cancels a job with no coordinator serving the data directory (`metahrl coordinator
    /// --cancel JOB`): for a job that cannot be cancelled through the API because every start
    /// of the coordinator dies running it. A running job is cancelled at once, since nothing
    /// runs it now; its checkpoints stay, as after any cancel.
    pub fn cancel_offline(&self, id: &str) -> Result<JobRecord, CoordinatorError> {
        if self.store.get(id)?.is_none() {
            return Err(CoordinatorError::Config(format!("no job {id} in {}", self.data_dir.display())));
        }
        let record = self.cancel(id)?;
        if record.status != JobStatus::Running {
            return Ok(record);
        }
        self.pipeline.cancel_now(id).map_err(|e| CoordinatorError::Config(e.to_string()))
    }

    /// The next job to run: a running one (resumed after a restart) first, else the oldest queued;
    /// with `only`, that job while it is unfinished and no other.
    fn next_job(&self, only: Option<&str>) -> Result<Option<String>, StoreError> {
        let jobs = self.store.list()?;
        let candidates = || jobs.iter().filter(|j| only.is_none_or(|id| j.id == id));
        let next = candidates()
            .find(|j| j.status == JobStatus::Running)
            .or_else(|| candidates().find(|j| j.status == JobStatus::Queued));
        Ok(next.map(|j| j.id.clone()))
    }

    /// Runs jobs one at a time (the machine's cores belong to one job's actors) until shutdown.
    pub async fn scheduler(self: Arc<Self>) {
        self.schedule(None).await
    }

    /// Runs job `id` alone until it finishes or shutdown, leaving every other unfinished job as
    /// it is: `metahrl run --job B` runs B even when an interrupted A shares the data directory,
    /// and A resumes when it is asked for.
    pub async fn scheduler_of(self: Arc<Self>, id: String) {
        self.schedule(Some(&id)).await
    }

    async fn schedule(self: Arc<Self>, only: Option<&str>) {
        // The job whose runner keeps failing (a disk that stays full), and since when.
        let mut failing: Option<(String, std::time::Instant)> = None;
        loop {
            if self.shutdown.load(Ordering::SeqCst) {
                return;
            }
            let notified = self.wake.notified();
            match self.next_job(only) {
                Ok(Some(id)) => {
                    let (me, job_id) = (self.clone(), id.clone());
                    let stop = StopFlags { cancel: self.cancel_flag(&id), shutdown: self.shutdown.clone() };
                    self.running.store(1, Ordering::SeqCst);
                    *self.running_job.lock().unwrap_or_else(|p| p.into_inner()) = Some(id.clone());
                    let mut runner = tokio::task::spawn_blocking(move || me.pipeline.run_job(&job_id, &stop));
                    // The progress lines come from this task, not one of their own: a task
                    // holding the coordinator would keep the database open past `run`'s return.
                    let every = self.progress_log_s.load(Ordering::SeqCst);
                    let period = std::time::Duration::from_secs(every.max(1));
                    let mut tick = tokio::time::interval_at(tokio::time::Instant::now() + period, period);
                    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
                    let result = loop {
                        tokio::select! {
                            result = &mut runner => break result,
                            _ = tick.tick(), if every > 0 => self.log_progress(&id),
                        }
                    };
                    *self.running_job.lock().unwrap_or_else(|p| p.into_inner()) = None;
                    self.running.store(0, Ordering::SeqCst);
                    match result {
                        Ok(Ok(status)) => {
                            self.pipeline.clear_blocked(&id);
                            failing = None;
                            info!(status = status.name(), "runner returned");
                        }
                        Ok(Err(e)) => {
                            let since = match &failing {
                                Some((j, t)) if *j == id => *t,
                                _ => std::time::Instant::now(),
                            };
                            let limit = std::time::Duration::from_secs(self.retry_limit_s.load(Ordering::SeqCst));
                            if since.elapsed() >= limit && !self.shutdown.load(Ordering::SeqCst) {
                                // Retrying forever would hold every queued job behind this one
                                // and tell nobody: the job fails, saying why, and the queue moves.
                                error!(job_id = %id, error = %e, limit_s = limit.as_secs(), "the runner kept failing; the job fails");
                                let msg = format!("gave up after {} s of failures: {e}", since.elapsed().as_secs());
                                if let Err(e) = self.pipeline.fail(&id, msg) {
                                    error!(job_id = %id, error = %e, "cannot record the failure either");
                                }
                                failing = None;
                                self.pipeline.clear_blocked(&id);
                            } else {
                                let left = limit.saturating_sub(since.elapsed()).as_secs();
                                self.pipeline.set_blocked(
                                    &id,
                                    format!(
                                        "blocked: {e}; retrying every 1 s, the job fails if this lasts {left} s more"
                                    ),
                                );
                                failing = Some((id, since));
                                error!(error = %e, "runner failed; retrying in 1 s");
                                tokio::time::sleep(std::time::Duration::from_secs(1)).await;
                            }
                        }
                        Err(e) => {
                            error!(error = %e, "runner panicked; retrying in 1 s");
                            tokio::time::sleep(std::time::Duration::from_secs(1)).await;
                        }
                    }
                }
                Ok(None) => notified.await,
                Err(e) => {
                    error!(error = %e, "cannot list jobs; retrying in 1 s");
                    tokio::time::sleep(std::time::Duration::from_secs(1)).await;
                }
            }
        }
    }

    /// Asks the scheduler and the running unit to stop (the job stays `running`, to resume).
    pub fn begin_shutdown(&self) {
        self.shutdown.store(true, Ordering::SeqCst);
        self.wake.notify_one();
    }
}

/// The name of a job's link under `<data dir>/runs/`: `<job name>-s<seed>-<job id>`, the name
/// kept to letters, digits and `_-.` (others become `_`, at most 64 of them) so any job name
/// is one safe path component.
pub fn run_link_name(spec: &JobSpec, id: &str) -> String {
    let name: String = spec
        .name
        .chars()
        .take(64)
        .map(|c| if c.is_ascii_alphanumeric() || "_-.".contains(c) { c } else { '_' })
        .collect();
    let name = if name.is_empty() { "job".to_owned() } else { name };
    format!("{name}-s{}-{id}", spec.seed)
}

/// `metahrl coordinator --cancel JOB`: opens the data directory's database (which fails if
/// a coordinator holds it: then use `CancelJob`), cancels the job, and closes it again.
pub fn cancel_offline(data_dir: PathBuf, id: &str) -> Result<JobRecord, CoordinatorError> {
    let coordinator = Coordinator::open(data_dir, Arc::new(NoTrainer))?;
    coordinator.cancel_offline(id)
}

/// The trainer of a coordinator that runs nothing (an offline command).
struct NoTrainer;

impl Trainer for NoTrainer {
    fn train_skill(
        &self,
        _: &metahrl_job::SkillTraining,
        _: &mut dyn metahrl_job::Context,
    ) -> Result<(), metahrl_job::TrainError> {
        Err(metahrl_job::TrainError::Stopped)
    }
    fn meta_test(
        &self,
        _: &metahrl_job::MetaTest,
        _: &mut dyn metahrl_job::Context,
    ) -> Result<metahrl_job::MetaTestOutcome, metahrl_job::TrainError> {
        Err(metahrl_job::TrainError::Stopped)
    }
    fn train_master(
        &self,
        _: &metahrl_job::MasterTraining,
        _: &mut dyn metahrl_job::Context,
    ) -> Result<(), metahrl_job::TrainError> {
        Err(metahrl_job::TrainError::Stopped)
    }
    fn evaluate_master(
        &self,
        _: &metahrl_job::EvaluateMaster,
        _: &mut dyn metahrl_job::Context,
    ) -> Result<metahrl_job::EvaluationOutcome, metahrl_job::TrainError> {
        Err(metahrl_job::TrainError::Stopped)
    }
}

/// The job API's full gRPC service name.
pub const SERVICE_NAME: &str = "metahrl.v1.Coordinator";
/// The standard health service every server here also answers (`metahrl health`).
pub const HEALTH_SERVICE_NAME: &str = "grpc.health.v1.Health";

/// Largest accepted request (bytes): a JobSpec is a few hundred bytes.
pub const MAX_REQUEST_BYTES: usize = 64 * 1024;

/// Most open streams (calls in progress, WatchJob streams included) of one job API connection.
pub const MAX_STREAMS_PER_CONNECTION: u32 = 64;

/// gRPC reflection's request streams, each message checked with its own decoder
/// (`metahrl_serve::streamed`): reflection itself answers `OK` to a stream that does not decode.
const REFLECTION_REQUESTS: &[(&str, metahrl_serve::streamed::Check)] = &[
    ("/grpc.reflection.v1.ServerReflection/ServerReflectionInfo", decodes_as_v1_reflection),
    ("/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo", decodes_as_v1alpha_reflection),
];

fn decodes_as_v1_reflection(message: &[u8]) -> bool {
    <tonic_reflection::pb::v1::ServerReflectionRequest as prost::Message>::decode(message).is_ok()
}

fn decodes_as_v1alpha_reflection(message: &[u8]) -> bool {
    <tonic_reflection::pb::v1alpha::ServerReflectionRequest as prost::Message>::decode(message).is_ok()
}

/// Serves the job API on `listener` (and `/metrics` on `metrics_listener`) and runs jobs, until
/// `shutdown` resolves; then stops the running unit at its next step, waits for it, and returns
/// with the database closed.
pub async fn run(
    config: CoordinatorConfig,
    listener: TcpListener,
    metrics_listener: Option<TcpListener>,
    trainer: Arc<dyn Trainer>,
    film: Option<SkillFilm>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), CoordinatorError> {
    let auth = config.auth()?;
    if config.idle_timeout_ms == 0 {
        return Err(CoordinatorError::Config("idle_timeout_ms must be positive".into()));
    }
    if config.request_body_timeout_ms == 0 {
        return Err(CoordinatorError::Config("request_body_timeout_ms must be positive".into()));
    }
    let telemetry = Arc::new(Telemetry::coordinator(config.trains_here));
    let coordinator = Coordinator::open_with(config.data_dir.clone(), trainer, telemetry)?;
    coordinator.set_queue_limit(config.max_queued_jobs);
    coordinator.set_concurrent_units(config.concurrent_units);
    coordinator.set_retry_limit(config.retry_limit_s);
    coordinator.set_cost_limits(config.max_job_memory_bytes, config.max_job_compute_flop);
    coordinator.set_watch_interval(config.watch_interval_ms);
    coordinator.set_progress_log(config.progress_log_s);
    if let Some(film) = film {
        coordinator.set_skill_film(film);
    }
    let addr = listener.local_addr()?;
    info!(%addr, data_dir = %config.data_dir.display(), auth = auth.describe(), "coordinator listening");

    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let scheduler = tokio::spawn(coordinator.clone().scheduler());
    let metrics = metrics_listener.map(|l| {
        let mut rx = stop_rx.clone();
        tokio::spawn(serve_metrics(l, coordinator.telemetry.clone(), async move {
            let _ = rx.wait_for(|s| *s).await;
        }))
    });

    // The descriptor set also holds the learner's and actors' services; list only ours (and
    // grpc.health.v1, so `grpcurl ... grpc.health.v1.Health/Check` needs no .proto either).
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(metahrl_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .with_service_name(SERVICE_NAME)
        .with_service_name(HEALTH_SERVICE_NAME)
        .build_v1()
        .map_err(|e| CoordinatorError::Config(format!("reflection: {e}")))?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(metahrl_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .with_service_name(SERVICE_NAME)
        .with_service_name(HEALTH_SERVICE_NAME)
        .build_v1alpha()
        .map_err(|e| CoordinatorError::Config(format!("reflection: {e}")))?;
    // grpc.health.v1, without a token as health probes are (compose, Kubernetes,
    // grpc_health_probe): SERVING for the server ("") and the job API until shutdown begins.
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_service_status(SERVICE_NAME, tonic_health::ServingStatus::Serving).await;
    let api = metahrl_proto::pb::coordinator_server::CoordinatorServer::new(service::CoordinatorService {
        inner: coordinator.clone(),
    })
    .max_decoding_message_size(MAX_REQUEST_BYTES);
    let interceptor = auth::Interceptor::new(auth).with_refusals(coordinator.telemetry.refusals(Api::Jobs));
    let api = tonic::service::interceptor::InterceptedService::new(api, interceptor);
    let api = listen::DecodeErrorsAreInvalid(api);

    let limits = listen::Limits {
        max_connections: config.max_connections,
        handshake_timeout: std::time::Duration::from_millis(config.handshake_timeout_ms),
        tcp_keepalive: std::time::Duration::from_secs(60),
    };
    let fairness = listen::Fairness {
        idle_timeout: std::time::Duration::from_millis(config.idle_timeout_ms),
        max_connections_per_peer: config.max_connections_per_peer,
        reserved_connections: config.reserved_connections,
        // A new connection has as long to send its first request as that request has to
        // arrive whole.
        first_request_grace: std::time::Duration::from_millis(config.request_body_timeout_ms),
    };
    let connections = listen::Connections::new(limits, fairness, "job API");
    let mut server_stop = stop_rx.clone();
    // Every call, reflection's streams too: `grpcurl` sends its few reflection requests and
    // ends the stream within milliseconds, and a reflection stream left open was use of its
    // connection that no deadline bounded, so that anonymous clients could hold places with
    // them for as long as they liked.
    let body_deadline =
        deadline::BodyDeadlineLayer::new(std::time::Duration::from_millis(config.request_body_timeout_ms));
    let served = tonic::transport::Server::builder()
        .timeout(REQUEST_TIMEOUT)
        // Established connections: a peer that stops answering pings is dropped.
        .http2_keepalive_interval(Some(std::time::Duration::from_secs(30)))
        .http2_keepalive_timeout(Some(std::time::Duration::from_secs(10)))
        // The one bound of a connection's streams, and no `concurrency_limit_per_connection`:
        // HTTP/2 tells the client this limit (SETTINGS_MAX_CONCURRENT_STREAMS), so a client
        // queues its further calls itself and one that ignores it has them refused
        // (REFUSED_STREAM). tonic's limit instead queued calls past it in the server, before
        // any deadline starts (`REQUEST_TIMEOUT` and the body deadline both run inside it), so
        // with 64 of them and 128 streams a connection held 64 streams no deadline bounded.
        // 64 is far more than a client of the job API keeps open (a call at a time, a few
        // watches).
        .max_concurrent_streams(Some(MAX_STREAMS_PER_CONNECTION))
        .http2_max_header_list_size(Some(16 * 1024))
        .layer(connections.layer())
        .layer(body_deadline)
        // A unary call's request is one message: tonic served a body of several from the first.
        .layer(metahrl_serve::one_message::OneMessageLayer::new().except(&[
            "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
            "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
        ]))
        // Reflection ends a request stream that does not decode as if the client had finished:
        // the call says so instead of `OK`.
        .layer(metahrl_serve::streamed::StreamedRequestsLayer::new(REFLECTION_REQUESTS))
        // A request that is not gRPC (not a POST, or another content-type) is HTTP 405 or 415,
        // before any service decodes it.
        .layer(metahrl_serve::content_type::GrpcOnlyLayer)
        // Health checks and reflection answer an undecodable request `InvalidArgument` too, as
        // the job API does: `Internal` would say the server failed.
        .add_service(listen::DecodeErrorsAreInvalid(reflection_v1))
        .add_service(listen::DecodeErrorsAreInvalid(reflection_v1alpha))
        .add_service(listen::DecodeErrorsAreInvalid(health_service))
        .add_service(api)
        .serve_with_incoming_shutdown(connections.incoming(listener), async move {
            let _ = server_stop.wait_for(|s| *s).await;
        });
    tokio::pin!(served);
    tokio::pin!(shutdown);
    // A data directory deleted or replaced under the process is found by the next call or
    // commit, and here within a second when nothing else happens: the coordinator stops, and
    // exits non-zero, rather than accept work it cannot keep.
    let watched = coordinator.store.clone();
    let lost = async move {
        loop {
            tokio::time::sleep(std::time::Duration::from_secs(1)).await;
            if let Err(e) = watched.verify() {
                return e;
            }
        }
    };
    tokio::pin!(lost);
    let mut lost_store = None;
    let result = tokio::select! {
        r = &mut served => r,
        e = &mut lost => {
            error!(error = %e, "data directory lost; shutting down");
            lost_store = Some(e);
            for name in ["", SERVICE_NAME] {
                health.set_service_status(name, tonic_health::ServingStatus::NotServing).await;
            }
            let _ = stop_tx.send(true);
            served.await
        }
        _ = &mut shutdown => {
            info!("shutting down");
            for name in ["", SERVICE_NAME] {
                health.set_service_status(name, tonic_health::ServingStatus::NotServing).await;
            }
            let _ = stop_tx.send(true);
            served.await
        }
    };
    let _ = stop_tx.send(true);
    coordinator.begin_shutdown();
    if let Err(e) = scheduler.await {
        error!(error = %e, "scheduler task failed");
    }
    if let Some(m) = metrics {
        let _ = m.await;
    }
    drop(coordinator);
    result.map_err(CoordinatorError::from)?;
    match lost_store {
        Some(e) => Err(CoordinatorError::Store(e)),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_parse_fill_every_table_and_match_their_stated_plan() {
        let quick = builtin_preset("quick").unwrap();
        assert_eq!(quick.stages, Stage::ALL.to_vec());
        assert_eq!(quick.table1_presets.len(), 3);
        assert_eq!(quick.table2_presets.len(), 3);
        // The description states the plan; keep the two in step.
        assert_eq!(quick.planned_env_steps().total, 11_352_000);
        assert!(quick.description.contains("11.35M"));
        let paper = builtin_preset("paper").unwrap();
        let p = paper.planned_env_steps();
        assert_eq!(p.skills, 4_800_000_000);
        assert_eq!(p.total, 5_252_376_000);
        assert!(paper.description.contains("5.25e9"));
        assert_eq!(paper.budget.meta_batch, 20);
        assert_eq!(paper.budget.eval_episodes, 3000);
        let reproduce = builtin_preset("reproduce").unwrap();
        let r = reproduce.planned_env_steps();
        assert_eq!((r.skills, r.meta_test, r.master, r.evaluate), (52_000_000, 6_192_000, 7_392_000, 3_000_000));
        assert_eq!(r.total, 68_584_000);
        assert!(reproduce.description.contains("68.58M"));
        // The paper's sizes where it states them and the run fits a session: 10,000-step mazes,
        // 50 meta-test episodes, meta-batch 20; second-order MAML against the pre-trained baseline.
        assert_eq!(reproduce.budget.maze_episode_length, 10_000);
        assert_eq!(reproduce.budget.meta_test_eval_episodes, 50);
        assert!(reproduce.hyperparameters.meta_test.eval_every_update, "Figure 2 on 50 episodes at every point");
        assert_eq!(reproduce.budget.meta_batch, 20);
        assert_eq!(reproduce.variants, vec![Variant::SecondOrder]);
        // Every skill of both initialisations must walk at the learning issue's 1.0 m/s on the
        // training distribution, or is trained again: the tables are read on walking skills.
        let gate = reproduce.hyperparameters.skill_gate;
        assert_eq!((gate.attempts, gate.min_forward_velocity_m_s, gate.episodes), (3, 1.0, 20));
        assert_eq!(quick.hyperparameters.skill_gate.attempts, 1, "quick trains each skill once");
        // 3M env steps per pre-trained skill: 1500 updates of 2 episodes of 1000 steps.
        assert_eq!(u64::from(reproduce.budget.pretrain_iterations) * 2 * 1000, 3_000_000);
        assert_eq!(builtin_preset("huge").unwrap_err().field, "preset");
        // examples/quick.json is the grpcurl body of the same job.
        let example: serde_json::Value = serde_json::from_str(include_str!("../../examples/quick.json")).unwrap();
        let spec: JobSpec = serde_json::from_value(example["spec"].clone()).unwrap();
        assert_eq!(spec, quick);
    }

    #[test]
    fn auth_needs_a_token_or_an_explicit_opt_out() {
        let c = CoordinatorConfig::default();
        assert!(c.auth().is_err());
        assert_eq!(CoordinatorConfig { no_auth: true, ..c.clone() }.auth().unwrap(), auth::Auth::Disabled);
        assert!(CoordinatorConfig { token: Some("t".into()), no_auth: true, ..c.clone() }.auth().is_err());
        assert!(CoordinatorConfig { token: Some(" ".into()), ..c.clone() }.auth().is_err());
        let err = serde_json::from_str::<CoordinatorConfig>(r#"{"listen":"127.0.0.1:1","tokn":"x"}"#).unwrap_err();
        assert!(err.to_string().contains("tokn"));
    }

    #[test]
    fn plan_orders_units_and_seeds_by_identity() {
        let spec = builtin_preset("quick").unwrap();
        let units = pipeline::plan(&spec);
        assert_eq!(units.len(), 12 + 36 + 9 + 9);
        let stages: Vec<Stage> = units.iter().map(|u| u.stage).collect();
        assert!(stages.windows(2).all(|w| w[0] <= w[1]), "stages run in the fixed order");
        let mut keys: Vec<String> = units.iter().map(|u| u.key()).collect();
        keys.sort();
        keys.dedup();
        assert_eq!(keys.len(), units.len());
        // A smaller job's units keep their seeds.
        let mut small = spec.clone();
        small.table1_presets = vec![metahrl_core::config::Preset::AsymmetricAnkles.into()];
        let seed_of =
            |s: &JobSpec, key: &str| pipeline::plan(s).iter().find(|u| u.key() == key).map(|u| u.seed(s.seed));
        let key = "meta_test/asymmetric_ankles/-y/pretrained";
        assert_eq!(seed_of(&small, key), seed_of(&spec, key));
        assert!(seed_of(&spec, key).is_some());
    }
}
