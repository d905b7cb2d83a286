//! The learner's side of rollouts: [`Pool::run`] takes a batch of tasks and returns their
//! trajectories in task order, whoever ran them and whatever died on the way.
//!
//! The pool serves `metahrl.v1.ActorGateway`. Actors register (with the shared token), pull
//! tasks one at a time, and send chunks back over their transport. The pool remembers which
//! actor holds which attempt at which task. An actor that stops heartbeating loses its
//! attempts and their tasks go back to the front of the queue; a task whose newest attempt
//! outlives the deadline is issued again while the old attempt stays valid (the first complete
//! result wins: rollouts are pure, so both would be identical). Chunks are assembled per
//! attempt, never across attempts, and a result joins the batch only once it is complete and
//! valid. Everything else (unknown actor or task, stale policy version, wrong lengths, oversized,
//! duplicates, late arrivals) is rejected and counted in [`PoolCounters`].
//!
//! Several batches may run at once (units of a job running concurrently, each with its own
//! sampler): actors take the oldest batch's queued tasks first, so one unit's straggling
//! episode does not leave the other actors idle while another unit waits. Task ids must be
//! unique across the batches running together ([`crate::PoolSampler`] numbers them so).

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use metahrl_core::layout::{ACT_DIM, MASTER_OBS_DIM, SKILL_OBS_DIM};
use metahrl_core::task::{PolicyBundle, TaskKind};
use metahrl_core::{RolloutTask, Trajectory};
use metahrl_proto::pb;
use metahrl_proto::pb::actor_gateway_server::{ActorGateway, ActorGatewayServer};
use metahrl_proto::rollout as wire;
use metahrl_serve::content_type::GrpcOnlyLayer;
use metahrl_serve::listen::{Connection, Connections, DecodeErrorsAreInvalid, Fairness, Limits};
use metahrl_serve::one_message::OneMessageLayer;
use metahrl_serve::{Auth, AuthError};
use prost::Message;
use serde::{Deserialize, Serialize};
use tokio::sync::Notify;
use tonic::{Request, Response, Status};

use metahrl_actor::transport::grpc::{TOKEN_KEY, WINDOW};
use metahrl_actor::transport::shm::{self, ShmOptions};
use metahrl_actor::transport::{self, Attachment, ChunkSink, TransportKind};

/// How the pool treats actors. Every default is the spec's or a safe choice; all are config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PoolConfig {
    /// Shared token actors must present; required unless `no_auth`.
    pub token: Option<String>,
    /// Accept actors without a token. Only for closed test setups; never the default.
    pub no_auth: bool,
    pub heartbeat_interval_ms: u32,
    /// An actor silent this long is declared dead and its tasks are re-issued.
    pub heartbeat_timeout_ms: u64,
    /// A task whose newest attempt is older than this is issued again.
    pub task_deadline_ms: u64,
    /// Largest encoded chunk accepted (and the iceoryx2 max slice length).
    pub max_chunk_bytes: usize,
    /// A task that fails this often (the rollout itself reports an error) fails the batch.
    pub max_task_failures: u32,
    pub shm: ShmOptions,
    /// Most open connections to the gateway; past it new ones wait in the kernel's backlog.
    /// Each actor holds one or two, so this bounds descriptors, not the useful pool size.
    pub max_connections: usize,
    /// Time a new connection has to start speaking HTTP/2 before it is closed (ms), so that
    /// silent, unauthenticated connections cannot hold descriptors the learner needs.
    pub handshake_timeout_ms: u64,
    /// Time a gateway connection may stay open with no call in progress before it is closed
    /// (ms): one that sent the HTTP/2 preface and then nothing would otherwise hold its place
    /// for ever. Actors call every heartbeat, so theirs never idle; keepalive pings are no call.
    pub idle_timeout_ms: u64,
    /// Most gateway connections of one IP address, those that presented the token too (one
    /// host's actors share it); past it the peer's oldest idle one is closed to make room, or
    /// the new one refused.
    pub max_connections_per_peer: usize,
    /// Gateway connections kept for actors that presented the token (at most half of
    /// `max_connections`): connections without it never hold them.
    pub reserved_connections: usize,
}

impl Default for PoolConfig {
    fn default() -> Self {
        PoolConfig {
            token: None,
            no_auth: false,
            heartbeat_interval_ms: 500,
            heartbeat_timeout_ms: 3000,
            task_deadline_ms: 300_000,
            max_chunk_bytes: 1 << 20,
            max_task_failures: 3,
            shm: ShmOptions::default(),
            max_connections: 256,
            handshake_timeout_ms: 10_000,
            idle_timeout_ms: 300_000,
            max_connections_per_peer: 32,
            reserved_connections: 16,
        }
    }
}

impl PoolConfig {
    /// The token rule of every server (`metahrl_serve::auth`).
    pub fn auth(&self) -> Result<Auth, AuthError> {
        Auth::new(self.token.as_deref(), self.no_auth)
    }

    pub fn validate(&self) -> Result<(), PoolError> {
        let bad = |field, reason: &str| Err(PoolError::Config { field, reason: reason.to_string() });
        if let Err(e) = self.auth() {
            return bad("token", &e.to_string());
        }
        if self.heartbeat_interval_ms == 0 {
            return bad("heartbeat_interval_ms", "must be positive");
        }
        if self.heartbeat_timeout_ms <= 2 * self.heartbeat_interval_ms as u64 {
            return bad("heartbeat_timeout_ms", "must exceed two heartbeat intervals");
        }
        if self.task_deadline_ms == 0 {
            return bad("task_deadline_ms", "must be positive");
        }
        if !(4096..=(256 << 20)).contains(&self.max_chunk_bytes) {
            return bad("max_chunk_bytes", "must be between 4 KiB and 256 MiB");
        }
        if self.max_task_failures == 0 {
            return bad("max_task_failures", "must be positive");
        }
        if self.shm.buffer == 0 {
            return bad("shm.buffer", "must be positive");
        }
        if self.max_connections == 0 {
            return bad("max_connections", "must be positive");
        }
        if self.handshake_timeout_ms == 0 {
            return bad("handshake_timeout_ms", "must be positive");
        }
        if self.idle_timeout_ms == 0 {
            return bad("idle_timeout_ms", "must be positive");
        }
        if self.max_connections_per_peer == 0 {
            return bad("max_connections_per_peer", "must be positive");
        }
        Ok(())
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PoolError {
    #[error("config.{field}: {reason}")]
    Config { field: &'static str, reason: String },
    #[error("tasks: task id {0} appears more than once")]
    DuplicateTask(u64),
    #[error("task {task_id} failed {failures} times; last: {reason}")]
    TaskFailed { task_id: u64, failures: u32, reason: String },
    #[error("serving the actor gateway: {0}")]
    Serve(String),
}

/// What the pool accepted, rejected and re-issued since it started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PoolCounters {
    pub actors_registered: u64,
    pub actors_lost: u64,
    pub auth_refused: u64,
    pub chunks_accepted: u64,
    pub tasks_completed: u64,
    pub tasks_reissued: u64,
    pub task_failures: u64,
    pub rejected_unknown_actor: u64,
    pub rejected_unknown_task: u64,
    pub rejected_stale_version: u64,
    pub rejected_oversized: u64,
    pub rejected_malformed: u64,
    pub dropped_duplicate: u64,
    pub dropped_late: u64,
}

impl PoolCounters {
    /// Every chunk turned away, for any reason.
    pub fn rejected(&self) -> u64 {
        self.rejected_unknown_actor
            + self.rejected_unknown_task
            + self.rejected_stale_version
            + self.rejected_oversized
            + self.rejected_malformed
            + self.dropped_duplicate
            + self.dropped_late
    }
}

struct ActorEntry {
    name: String,
    last_seen: Instant,
    /// Stops the actor's receiver (iceoryx2) when the entry goes.
    _attachment: Attachment,
}

struct Attempt {
    attempt: u64,
    actor_id: u64,
    issued: Instant,
}

struct Slot {
    task: RolloutTask,
    attempts: Vec<Attempt>,
    queued: bool,
    failures: u32,
}

struct Batch {
    slots: Vec<Slot>,
    index: HashMap<u64, usize>,
    queue: VecDeque<usize>,
    results: Vec<Option<Trajectory>>,
    remaining: usize,
    /// Wire form and digest of every distinct bundle (by allocation), computed once.
    bundles: HashMap<usize, (pb::PolicyBundle, [u8; 32])>,
    failed: Option<PoolError>,
}

/// Steps of one attempt received so far.
struct Assembly {
    traj: Trajectory,
    dones: Vec<u8>,
}

#[derive(Default)]
struct State {
    actors: HashMap<u64, ActorEntry>,
    next_actor: u64,
    next_attempt: u64,
    /// Running batches by submission order (see [`Pool::run`]).
    batches: BTreeMap<u64, Batch>,
    next_batch: u64,
    assemblies: HashMap<(u64, u64), Assembly>,
    counters: PoolCounters,
}

impl State {
    /// Takes batch `id` out of the pool, with its attempts' partial trajectories; `None` when
    /// it is gone already.
    fn remove_batch(&mut self, id: u64) -> Option<Batch> {
        let batch = self.batches.remove(&id)?;
        self.assemblies.retain(|(t, _), _| !batch.index.contains_key(t));
        Some(batch)
    }
}

struct Shared {
    config: PoolConfig,
    /// The config's token rule, resolved once.
    auth: Auth,
    /// Unique per pool, so concurrent pools on one host never share iceoryx2 services.
    shm_prefix: String,
    state: Mutex<State>,
    task_ready: Notify,
    progress: Notify,
}

/// The rollout pool; cheap to clone (all clones are the same pool).
#[derive(Clone)]
pub struct Pool {
    shared: Arc<Shared>,
}

/// The running batch that holds `task_id`, and the task's slot in it.
fn find_task(batches: &mut BTreeMap<u64, Batch>, task_id: u64) -> Option<(&mut Batch, usize)> {
    batches.values_mut().find_map(|b| b.index.get(&task_id).copied().map(|i| (b, i)))
}

fn bundle_key(b: &Arc<PolicyBundle>) -> usize {
    Arc::as_ptr(b) as usize
}

fn task_bundles(t: &RolloutTask) -> Vec<&Arc<PolicyBundle>> {
    let mut v = vec![&t.policy];
    if let TaskKind::Maze { skills, .. } = &t.kind {
        v.extend(skills.iter());
    }
    v
}

fn dims(t: &RolloutTask) -> (usize, usize) {
    match t.kind {
        TaskKind::Skill { .. } => (SKILL_OBS_DIM, ACT_DIM),
        TaskKind::Maze { .. } => (MASTER_OBS_DIM, 1),
    }
}

/// A name part no other process or pool on the host has: the pid (containers often share
/// one), the time, and a random number.
pub fn process_tag() -> String {
    use std::hash::{BuildHasher, Hasher};
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    // std's hasher keys are random per instance: 64 random bits without a dependency.
    let random = std::collections::hash_map::RandomState::new().build_hasher().finish();
    format!("{}-{nanos}-{random:016x}", std::process::id())
}

impl Pool {
    pub fn new(config: PoolConfig) -> Result<Self, PoolError> {
        config.validate()?;
        let auth = config.auth().map_err(|e| PoolError::Config { field: "token", reason: e.to_string() })?;
        // Two pools on one host (scaled learners sharing /dev/shm and /tmp/iceoryx2, or two
        // pools in one process) must never name a service alike.
        let shm_prefix = format!("p{}", process_tag());
        Ok(Pool {
            shared: Arc::new(Shared {
                config,
                auth,
                shm_prefix,
                state: Mutex::new(State { next_actor: 1, next_attempt: 1, ..Default::default() }),
                task_ready: Notify::new(),
                progress: Notify::new(),
            }),
        })
    }

    pub fn config(&self) -> &PoolConfig {
        &self.shared.config
    }

    pub fn counters(&self) -> PoolCounters {
        self.shared.lock().counters
    }

    /// Names of the registered actors (alive as far as the pool knows).
    pub fn actors(&self) -> Vec<(u64, String)> {
        let st = self.shared.lock();
        let mut v: Vec<_> = st.actors.iter().map(|(id, a)| (*id, a.name.clone())).collect();
        v.sort();
        v
    }

    /// Task ids currently held (an attempt in progress) by the named actor.
    pub fn tasks_held_by(&self, actor_name: &str) -> Vec<u64> {
        let st = self.shared.lock();
        let ids: HashSet<u64> = st.actors.iter().filter(|(_, a)| a.name == actor_name).map(|(id, _)| *id).collect();
        st.batches
            .values()
            .flat_map(|batch| batch.slots.iter().zip(&batch.results))
            .filter(|(s, r)| r.is_none() && s.attempts.iter().any(|a| ids.contains(&a.actor_id)))
            .map(|(s, _)| s.task.task_id)
            .collect()
    }

    /// The tonic service, for callers that assemble their own server.
    pub fn service(&self) -> ActorGatewayServer<Gateway> {
        let limit = 2 * self.shared.config.max_chunk_bytes + (64 << 20);
        ActorGatewayServer::new(Gateway { shared: self.shared.clone() }).max_decoding_message_size(limit)
    }

    /// Serves the gateway on `listener` until `shutdown` resolves, under the config's
    /// connection limits: at most `max_connections` open, a silent one closed after
    /// `handshake_timeout_ms`, one with no call in progress after `idle_timeout_ms`, at most
    /// `max_connections_per_peer` of one address before it presents the token, and
    /// `reserved_connections` kept for actors that did (see `metahrl_serve::listen`); dead
    /// peers found by HTTP/2 and TCP keepalives.
    pub async fn serve(
        &self,
        listener: tokio::net::TcpListener,
        shutdown: impl Future<Output = ()> + Send,
    ) -> Result<(), PoolError> {
        let limits = Limits {
            max_connections: self.shared.config.max_connections,
            handshake_timeout: Duration::from_millis(self.shared.config.handshake_timeout_ms),
            tcp_keepalive: Duration::from_secs(60),
        };
        let fairness = Fairness {
            idle_timeout: Duration::from_millis(self.shared.config.idle_timeout_ms),
            max_connections_per_peer: self.shared.config.max_connections_per_peer,
            reserved_connections: self.shared.config.reserved_connections,
            // As long as a new connection has for its preface.
            first_request_grace: Duration::from_millis(self.shared.config.handshake_timeout_ms),
        };
        let connections = Connections::new(limits, fairness, "actor gateway");
        // grpc.health.v1 without a token, as the coordinator's and the learner's: SERVING for
        // "" and the gateway while it serves.
        let (health, health_service) = tonic_health::server::health_reporter();
        health.set_serving::<ActorGatewayServer<Gateway>>().await;
        // The accept loop sets TCP_NODELAY: without it, Nagle and delayed ACKs hold small
        // replies (task pulls) back by up to 40 ms each.
        let served = tonic::transport::Server::builder()
            .initial_stream_window_size(Some(WINDOW))
            .initial_connection_window_size(Some(WINDOW))
            .http2_keepalive_interval(Some(Duration::from_secs(30)))
            .http2_keepalive_timeout(Some(Duration::from_secs(10)))
            .http2_max_header_list_size(Some(16 * 1024))
            // Counts each connection's open streams; the token check marks it authenticated.
            .layer(connections.layer())
            // As the job API: a unary call's request is one message (PushChunks' is a stream
            // by design), and a request that is not gRPC (not a POST, or another
            // content-type) is HTTP 405 or 415 before anything decodes it.
            .layer(OneMessageLayer::new().except(&["/metahrl.v1.ActorGateway/PushChunks"]))
            .layer(GrpcOnlyLayer)
            // A request the actor got wrong is `InvalidArgument`, not `Internal` (the
            // gateway's fault).
            .add_service(DecodeErrorsAreInvalid(health_service))
            .add_service(DecodeErrorsAreInvalid(self.service()))
            .serve_with_incoming_shutdown(connections.incoming(listener), shutdown);
        // run() reaps silent actors only while a batch runs; between batches (while the
        // learner waits for the coordinator's next unit) a dead actor would otherwise stay
        // registered, and `actors_alive` on /metrics would count it.
        let reaper = async {
            let mut tick = tokio::time::interval(self.shared.reap_tick());
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tick.tick().await;
                self.shared.reap_now();
            }
        };
        tokio::select! {
            r = served => r.map_err(|e| PoolError::Serve(e.to_string())),
            _ = reaper => unreachable!("the reaper loops until the server ends"),
        }
    }

    /// Runs a batch to completion: one trajectory per task, in the order of `tasks`. Batches
    /// run concurrently share the actors, the oldest first.
    pub async fn run(&self, tasks: Vec<RolloutTask>) -> Result<Vec<Trajectory>, PoolError> {
        let n = tasks.len();
        let mut index = HashMap::with_capacity(n);
        let mut bundles = HashMap::new();
        for (i, t) in tasks.iter().enumerate() {
            if index.insert(t.task_id, i).is_some() {
                return Err(PoolError::DuplicateTask(t.task_id));
            }
            for b in task_bundles(t) {
                bundles.entry(bundle_key(b)).or_insert_with(|| {
                    let m = pb::PolicyBundle::from(b.as_ref());
                    let d = wire::bundle_digest(&m);
                    (m, d)
                });
            }
        }
        let slots =
            tasks.into_iter().map(|task| Slot { task, attempts: Vec::new(), queued: true, failures: 0 }).collect();
        let id = {
            let mut st = self.shared.lock();
            if let Some(&task) = index.keys().find(|t| st.batches.values().any(|b| b.index.contains_key(t))) {
                return Err(PoolError::DuplicateTask(task));
            }
            // Steps of an earlier batch's attempt at a reused id can never complete.
            st.assemblies.retain(|(t, _), _| !index.contains_key(t));
            let id = st.next_batch;
            st.next_batch += 1;
            st.batches.insert(
                id,
                Batch {
                    slots,
                    index,
                    queue: (0..n).collect(),
                    results: (0..n).map(|_| None).collect(),
                    remaining: n,
                    bundles,
                    failed: None,
                },
            );
            id
        };
        // Whatever happens to this future, the batch does not outlive it.
        struct ClearOnDrop<'a>(&'a Shared, u64);
        impl Drop for ClearOnDrop<'_> {
            fn drop(&mut self) {
                self.0.lock().remove_batch(self.1);
            }
        }
        let _clear = ClearOnDrop(&self.shared, id);
        self.shared.task_ready.notify_waiters();
        let tick = self.shared.reap_tick();
        loop {
            let progressed = self.shared.progress.notified();
            {
                let mut st = self.shared.lock();
                let requeued = self.shared.reap(&mut st, Instant::now());
                let batch = st.batches.get_mut(&id).expect("only this run() removes its batch");
                if let Some(e) = batch.failed.take() {
                    return Err(e);
                }
                if batch.remaining == 0 {
                    // Out of the pool under this same lock: the reaper and the other batches'
                    // runs walk every batch, so none may be seen emptied.
                    let batch = st.remove_batch(id).expect("looked up under this lock");
                    return Ok(batch
                        .results
                        .into_iter()
                        .map(|r| r.expect("remaining == 0 means every slot is filled"))
                        .collect());
                }
                if requeued {
                    self.shared.task_ready.notify_waiters();
                }
            }
            tokio::select! {
                _ = progressed => {}
                _ = tokio::time::sleep(tick) => {}
            }
        }
    }
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock would be a bug in this file; the state is still
        // consistent enough to keep counting and to let run() report.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// How often silent actors and overdue tasks are looked for: half a heartbeat interval,
    /// so a death is noticed within about `heartbeat_timeout_ms` plus that.
    fn reap_tick(&self) -> Duration {
        Duration::from_millis((self.config.heartbeat_interval_ms as u64 / 2).clamp(10, 200))
    }

    /// [`Shared::reap`] under the lock, waking actors waiting for tasks if any were re-queued.
    fn reap_now(&self) {
        let mut st = self.lock();
        let requeued = self.reap(&mut st, Instant::now());
        drop(st);
        if requeued {
            self.task_ready.notify_waiters();
        }
    }

    /// Declares silent actors dead and re-queues their tasks and overdue ones. True when
    /// anything was re-queued.
    fn reap(&self, st: &mut State, now: Instant) -> bool {
        let timeout = Duration::from_millis(self.config.heartbeat_timeout_ms);
        let deadline = Duration::from_millis(self.config.task_deadline_ms);
        let dead: Vec<u64> =
            st.actors.iter().filter(|(_, a)| now.duration_since(a.last_seen) > timeout).map(|(id, _)| *id).collect();
        for id in &dead {
            if let Some(a) = st.actors.remove(id) {
                let silent_ms = now.duration_since(a.last_seen).as_millis() as u64;
                tracing::warn!(
                    actor_id = id,
                    name = a.name,
                    silent_ms,
                    batches_running = st.batches.len(),
                    "actor stopped heartbeating; declared dead and its tasks re-issued"
                );
            }
            st.counters.actors_lost += 1;
        }
        let dead: HashSet<u64> = dead.into_iter().collect();
        let State { batches, assemblies, counters, .. } = st;
        let mut requeued = false;
        for batch in batches.values_mut() {
            for (i, slot) in batch.slots.iter_mut().enumerate() {
                if batch.results[i].is_some() || slot.queued {
                    continue;
                }
                let task_id = slot.task.task_id;
                slot.attempts.retain(|a| {
                    let keep = !dead.contains(&a.actor_id);
                    if !keep {
                        assemblies.remove(&(task_id, a.attempt));
                    }
                    keep
                });
                let overdue =
                    slot.attempts.iter().map(|a| a.issued).max().is_none_or(|t| now.duration_since(t) > deadline);
                if overdue {
                    slot.queued = true;
                    batch.queue.push_front(i);
                    counters.tasks_reissued += 1;
                    requeued = true;
                }
            }
        }
        requeued
    }

    /// Hands the next queued task to `actor_id`, with policies it already has sent by digest.
    fn issue(&self, st: &mut State, actor_id: u64, cached: &HashSet<[u8; 32]>) -> Option<(pb::RolloutTask, u64)> {
        let attempt = st.next_attempt;
        // The oldest batch with a queued task.
        let (batch, i) = st.batches.values_mut().find_map(|batch| {
            let i = loop {
                let i = batch.queue.pop_front()?;
                batch.slots[i].queued = false;
                if batch.results[i].is_none() {
                    break i;
                }
            };
            Some((batch, i))
        })?;
        let slot = &mut batch.slots[i];
        slot.attempts.push(Attempt { attempt, actor_id, issued: Instant::now() });
        let bundles = &batch.bundles;
        let m = wire::task_to_wire(&slot.task, &mut |b: &PolicyBundle| {
            let (m, d) = bundles
                .get(&(b as *const PolicyBundle as usize))
                .expect("every bundle of every task was encoded when the batch started");
            let slot = if cached.contains(d) {
                pb::policy_slot::Slot::CachedDigest(bytes::Bytes::copy_from_slice(d))
            } else {
                pb::policy_slot::Slot::Bundle(m.clone())
            };
            pb::PolicySlot { slot: Some(slot) }
        });
        st.next_attempt += 1;
        Some((m, attempt))
    }

    /// One chunk from any transport.
    fn ingest(&self, chunk: Result<pb::TrajectoryChunk, String>) {
        let mut st = self.lock();
        let outcome = self.ingest_locked(&mut st, chunk);
        let done = matches!(outcome, Ingest::Completed);
        let c = &mut st.counters;
        match outcome {
            Ingest::Accepted => c.chunks_accepted += 1,
            Ingest::Completed => {
                c.chunks_accepted += 1;
                c.tasks_completed += 1;
            }
            Ingest::UnknownActor => c.rejected_unknown_actor += 1,
            Ingest::UnknownTask => c.rejected_unknown_task += 1,
            Ingest::StaleVersion => c.rejected_stale_version += 1,
            Ingest::Oversized => c.rejected_oversized += 1,
            Ingest::Malformed(why) => {
                tracing::warn!(reason = why, "rejected a malformed trajectory chunk");
                c.rejected_malformed += 1;
            }
            Ingest::Duplicate => c.dropped_duplicate += 1,
            Ingest::Late => c.dropped_late += 1,
        }
        drop(st);
        if done {
            self.progress.notify_waiters();
        }
    }

    fn ingest_locked(&self, st: &mut State, chunk: Result<pb::TrajectoryChunk, String>) -> Ingest {
        let c = match chunk {
            Ok(c) => c,
            Err(why) => return Ingest::Malformed(format!("undecodable: {why}")),
        };
        if c.encoded_len() > self.config.max_chunk_bytes {
            return Ingest::Oversized;
        }
        let Some(actor) = st.actors.get_mut(&c.actor_id) else { return Ingest::UnknownActor };
        // Data is as good as a heartbeat: a busy actor on a congested link stays alive.
        actor.last_seen = Instant::now();
        let State { batches, assemblies, .. } = st;
        let Some((batch, i)) = find_task(batches, c.task_id) else { return Ingest::UnknownTask };
        if batch.results[i].is_some() {
            return Ingest::Duplicate;
        }
        let slot = &batch.slots[i];
        if !slot.attempts.iter().any(|a| a.attempt == c.attempt && a.actor_id == c.actor_id) {
            return Ingest::Late;
        }
        if c.policy_version != slot.task.policy.version {
            return Ingest::StaleVersion;
        }
        let (od, ad) = dims(&slot.task);
        if (c.obs_dim as usize, c.act_dim as usize) != (od, ad) {
            return Ingest::Malformed(format!("dims {}x{}, task wants {od}x{ad}", c.obs_dim, c.act_dim));
        }
        let arrays = match wire::chunk_arrays(&c) {
            Ok(a) => a,
            Err(e) => return Ingest::Malformed(e.to_string()),
        };
        let key = (c.task_id, c.attempt);
        let asm =
            assemblies.entry(key).or_insert_with(|| Assembly { traj: Trajectory::new(od, ad), dones: Vec::new() });
        if c.first_step as usize != asm.traj.len() {
            return Ingest::Malformed(format!("first_step {} but {} steps received", c.first_step, asm.traj.len()));
        }
        if c.last && c.total_steps as usize != asm.traj.len() + c.steps as usize {
            return Ingest::Malformed(format!("total_steps {} does not match the chunks", c.total_steps));
        }
        let episodes = if c.last {
            match wire::episodes_from_wire(&c.episodes) {
                Ok(e) => Some(e),
                Err(e) => return Ingest::Malformed(e.to_string()),
            }
        } else {
            None
        };
        asm.traj.obs.extend(arrays.obs);
        asm.traj.actions.extend(arrays.actions);
        asm.traj.rewards.extend(arrays.rewards);
        asm.traj.log_probs.extend(arrays.log_probs);
        asm.traj.values.extend(arrays.values);
        asm.dones.extend(arrays.dones);
        let Some(episodes) = episodes else { return Ingest::Accepted };
        let Assembly { mut traj, dones } = assemblies.remove(&key).expect("inserted above");
        traj.episodes = episodes;
        if let Err(e) = traj.validate() {
            return Ingest::Malformed(format!("assembled trajectory: {e}"));
        }
        if traj.dones() != dones {
            return Ingest::Malformed("dones disagree with the episode summaries".into());
        }
        let task_id = c.task_id;
        batch.results[i] = Some(traj);
        batch.remaining -= 1;
        batch.slots[i].attempts.clear();
        assemblies.retain(|(t, _), _| *t != task_id);
        Ingest::Completed
    }

    fn check_token<T>(&self, req: &Request<T>, call: &'static str) -> Result<(), Status> {
        let presented = req.metadata().get(TOKEN_KEY).map(|v| v.as_bytes());
        if self.auth.accepts(presented) {
            // An actor's connection may use the places kept for authenticated clients, and when
            // idle it is closed to make room only after every idle anonymous one.
            if let Some(c) = req.extensions().get::<Connection>() {
                c.authenticated();
            }
            return Ok(());
        }
        self.lock().counters.auth_refused += 1;
        // A refused actor never gets far enough to log anything useful itself; the operator
        // needs to know who knocked (a misconfigured actor, or a scan) and why it was turned
        // away. The token itself is never logged.
        let reason = if presented.is_some() { "wrong shared token" } else { "missing shared token" };
        let peer = req.remote_addr().map_or_else(|| "unknown".to_owned(), |a| a.to_string());
        tracing::warn!(%peer, call, reason, "refused an actor");
        Err(Status::unauthenticated(format!("{TOKEN_KEY}: missing or wrong shared token")))
    }
}

enum Ingest {
    Accepted,
    Completed,
    UnknownActor,
    UnknownTask,
    StaleVersion,
    Oversized,
    Malformed(String),
    Duplicate,
    Late,
}

/// The gRPC face of the pool.
pub struct Gateway {
    shared: Arc<Shared>,
}

#[tonic::async_trait]
impl ActorGateway for Gateway {
    async fn register(&self, req: Request<pb::RegisterRequest>) -> Result<Response<pb::RegisterReply>, Status> {
        self.shared.check_token(&req, "Register")?;
        let m = req.into_inner();
        let kind = TransportKind::from_wire(m.transport)
            .ok_or_else(|| Status::invalid_argument(format!("transport: unknown value {}", m.transport)))?;
        let actor_id = {
            let mut st = self.shared.lock();
            st.next_actor += 1;
            st.next_actor - 1
        };
        let service = match kind {
            TransportKind::Grpc => String::new(),
            TransportKind::Iceoryx2 => shm::service_name(&self.shared.shm_prefix, actor_id),
        };
        let weak = Arc::downgrade(&self.shared);
        let sink: ChunkSink = Arc::new(move |chunk| {
            if let Some(shared) = weak.upgrade() {
                shared.ingest(chunk);
            }
        });
        let attachment = transport::receiver(kind, &self.shared.config.shm)
            .attach(actor_id, &service, sink)
            .map_err(|e| Status::unavailable(format!("transport: {e}")))?;
        let mut st = self.shared.lock();
        st.actors.insert(
            actor_id,
            ActorEntry { name: m.actor_name.clone(), last_seen: Instant::now(), _attachment: attachment },
        );
        st.counters.actors_registered += 1;
        tracing::info!(actor_id, name = m.actor_name, transport = kind.name(), "actor registered");
        Ok(Response::new(pb::RegisterReply {
            actor_id,
            heartbeat_interval_ms: self.shared.config.heartbeat_interval_ms,
            shm_service: service,
            max_chunk_bytes: self.shared.config.max_chunk_bytes as u64,
        }))
    }

    async fn heartbeat(&self, req: Request<pb::HeartbeatRequest>) -> Result<Response<pb::HeartbeatReply>, Status> {
        self.shared.check_token(&req, "Heartbeat")?;
        let id = req.into_inner().actor_id;
        let mut st = self.shared.lock();
        let known = match st.actors.get_mut(&id) {
            Some(a) => {
                a.last_seen = Instant::now();
                true
            }
            None => false,
        };
        Ok(Response::new(pb::HeartbeatReply { known }))
    }

    async fn pull_task(&self, req: Request<pb::PullTaskRequest>) -> Result<Response<pb::PullTaskReply>, Status> {
        self.shared.check_token(&req, "PullTask")?;
        let m = req.into_inner();
        let cached: HashSet<[u8; 32]> = m.cached_policies.iter().filter_map(|d| d[..].try_into().ok()).collect();
        let until = Instant::now() + Duration::from_millis(m.wait_ms.min(30_000) as u64);
        loop {
            let ready = self.shared.task_ready.notified();
            {
                let mut st = self.shared.lock();
                match st.actors.get_mut(&m.actor_id) {
                    Some(a) => a.last_seen = Instant::now(),
                    None => return Err(Status::not_found(format!("actor_id: {} is not registered", m.actor_id))),
                }
                if let Some((task, attempt)) = self.shared.issue(&mut st, m.actor_id, &cached) {
                    return Ok(Response::new(pb::PullTaskReply { task: Some(task), attempt }));
                }
            }
            tokio::select! {
                _ = ready => {}
                _ = tokio::time::sleep_until(until.into()) => {
                    return Ok(Response::new(pb::PullTaskReply { task: None, attempt: 0 }));
                }
            }
        }
    }

    async fn push_chunks(
        &self,
        req: Request<tonic::Streaming<pb::TrajectoryChunk>>,
    ) -> Result<Response<pb::PushReply>, Status> {
        self.shared.check_token(&req, "PushChunks")?;
        let mut stream = req.into_inner();
        let before = self.shared.lock().counters;
        loop {
            match stream.message().await {
                Ok(Some(chunk)) => self.shared.ingest(Ok(chunk)),
                Ok(None) => break,
                Err(status) => {
                    // Beyond tonic's own limit a message never reaches us; count it anyway.
                    if status.code() == tonic::Code::OutOfRange || status.message().contains("too large") {
                        self.shared.lock().counters.rejected_oversized += 1;
                    }
                    return Err(status);
                }
            }
        }
        let after = self.shared.lock().counters;
        Ok(Response::new(pb::PushReply {
            accepted: after.chunks_accepted - before.chunks_accepted,
            rejected: after.rejected() - before.rejected(),
        }))
    }

    async fn report_failure(&self, req: Request<pb::TaskFailure>) -> Result<Response<pb::PushReply>, Status> {
        self.shared.check_token(&req, "ReportFailure")?;
        let m = req.into_inner();
        let mut st = self.shared.lock();
        let max = self.shared.config.max_task_failures;
        let State { batches, counters, assemblies, .. } = &mut *st;
        let Some((batch, i)) = find_task(batches, m.task_id) else {
            return Ok(Response::new(pb::PushReply::default()));
        };
        let slot = &mut batch.slots[i];
        let before = slot.attempts.len();
        slot.attempts.retain(|a| !(a.attempt == m.attempt && a.actor_id == m.actor_id));
        if slot.attempts.len() == before || batch.results[i].is_some() {
            return Ok(Response::new(pb::PushReply::default()));
        }
        // The attempt may have streamed some steps before failing; they can never complete.
        assemblies.remove(&(m.task_id, m.attempt));
        counters.task_failures += 1;
        slot.failures += 1;
        tracing::warn!(actor_id = m.actor_id, task_id = m.task_id, reason = m.reason, "rollout failed");
        if slot.failures >= max {
            batch.failed =
                Some(PoolError::TaskFailed { task_id: m.task_id, failures: slot.failures, reason: m.reason.clone() });
            drop(st);
            self.shared.progress.notify_waiters();
        } else if slot.attempts.is_empty() && !slot.queued {
            slot.queued = true;
            batch.queue.push_front(i);
            drop(st);
            self.shared.task_ready.notify_waiters();
        }
        Ok(Response::new(pb::PushReply::default()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_needs_a_token_unless_disabled() {
        let err = PoolConfig::default().validate().unwrap_err();
        assert!(matches!(err, PoolError::Config { field: "token", .. }), "{err}");
        PoolConfig { no_auth: true, ..Default::default() }.validate().unwrap();
        PoolConfig { token: Some("s3cret".into()), ..Default::default() }.validate().unwrap();
        let err = PoolConfig { token: Some(String::new()), ..Default::default() }.validate().unwrap_err();
        assert!(matches!(err, PoolError::Config { field: "token", .. }));
        let err =
            PoolConfig { token: Some("t".into()), max_chunk_bytes: 10, ..Default::default() }.validate().unwrap_err();
        assert!(matches!(err, PoolError::Config { field: "max_chunk_bytes", .. }));
    }
}
