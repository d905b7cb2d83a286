//! The actor process: `metahrl actor`. Connects to a pool, registers with the shared token,
//! then runs `worker_threads` rollout workers, each pulling one task at a time, acting with the
//! task's weights (bundles cached by digest, so a policy version crosses the wire once per
//! actor), and streaming the trajectory back over the configured transport: each chunk leaves
//! as soon as the rollout has filled it, the rest and the episode summaries at the end. A lost
//! connection (learner gone, heartbeat refused, transport closed) ends the session; the actor
//! reconnects with exponential backoff. A refused token ends the actor: retrying cannot help.
//!
//! Several pools: `learner` may list URLs (commas), and a host name may resolve to several
//! addresses (the replicas of a scaled learner service). The actor keeps one session per
//! address, resolving the names again whenever a session ends and every
//! [`RESOLVE_EVERY`], so learners that come and go are served; the sessions share the
//! `worker_threads` rollout slots, so the actor never runs more rollouts at once than that.
//!
//! Actors keep no state that matters: an attempt cut short is simply issued again by the pool.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use metahrl_core::layout::{ACT_DIM, MASTER_OBS_DIM, SKILL_OBS_DIM};
use metahrl_core::rng::Rng;
use metahrl_core::task::{PolicyBundle, RolloutLength, TaskKind};
use metahrl_core::trajectory::{EpisodeEnd, EpisodeSummary};
use metahrl_core::{RolloutTask, Trajectory};
use metahrl_proto::pb;
use metahrl_proto::pb::actor_gateway_client::ActorGatewayClient;
use metahrl_proto::rollout as wire;
use metahrl_serve::resolve::{ServerAddr, ServerUrl, resolve_all, split_urls};
use serde::{Deserialize, Serialize};
use tokio::sync::watch;
use tokio::task::JoinSet;
use tonic::transport::{Channel, Endpoint};

use crate::env::EnvParams;
use crate::rollout::{ModelCache, Progress};
use crate::transport::grpc::{GrpcSender, request};
use crate::transport::shm::{ShmOptions, ShmSender};
use crate::transport::{ChunkSender, TransportKind};

/// A rollout function: a pure function of the task (the model cache only saves compile time).
/// It reports settled steps to the [`Progress`] as it goes, so that the actor can stream full
/// chunks while it simulates; a function that reports nothing is still correct, it only sends
/// everything at the end.
pub type RolloutFn =
    Arc<dyn Fn(&RolloutTask, &mut ModelCache, Progress<'_>) -> Result<Trajectory, String> + Send + Sync>;

/// The real thing: MuJoCo Ant rollouts.
pub fn ant_rollout() -> RolloutFn {
    let params = EnvParams::default();
    Arc::new(move |task, cache, progress| {
        crate::rollout::run_streaming(task, &params, cache, progress).map_err(|e| e.to_string())
    })
}

/// A deterministic stand-in with the real shapes and no physics: for transport tests and the
/// transport benchmark, where the simulator would only add noise. Still a pure function of
/// the task (seed, length, dims, policy version).
pub fn synthetic_rollout() -> RolloutFn {
    Arc::new(|task, _, progress| Ok(synthetic_streaming(task, progress)))
}

pub fn synthetic_trajectory(task: &RolloutTask) -> Trajectory {
    synthetic_streaming(task, &mut |_, _| {})
}

/// [`synthetic_trajectory`], reporting settled steps like a real rollout does.
pub fn synthetic_streaming(task: &RolloutTask, progress: Progress<'_>) -> Trajectory {
    let (od, ad) = match task.kind {
        TaskKind::Skill { .. } => (SKILL_OBS_DIM, ACT_DIM),
        TaskKind::Maze { .. } => (MASTER_OBS_DIM, 1),
    };
    let mut rng = Rng::derived(task.seed, &[task.policy.version]);
    let max = task.max_episode_steps.max(1);
    let (episodes, steps) = match task.length {
        RolloutLength::Episodes(n) => (n, n * max),
        RolloutLength::Steps(n) => (u32::MAX, n),
    };
    let mut t = Trajectory::new(od, ad);
    let (mut done_steps, mut ep) = (0u32, 0u32);
    while done_steps < steps && ep < episodes {
        let len = max.min(steps - done_steps);
        let mut ret = 0.0;
        for _ in 0..len {
            progress(&t, t.len());
            let o0 = t.obs.len();
            t.obs.resize(o0 + od, 0.0);
            rng.fill_normal(&mut t.obs[o0..]);
            let a0 = t.actions.len();
            t.actions.resize(a0 + ad, 0.0);
            rng.fill_normal(&mut t.actions[a0..]);
            let r = rng.uniform(-1.0, 1.0) as f32;
            ret += r as f64;
            t.rewards.push(r);
            t.log_probs.push(-(rng.next_f64() as f32) * 10.0);
            t.values.push(rng.uniform(-5.0, 5.0) as f32);
        }
        let end = if len == max { EpisodeEnd::TimeLimit } else { EpisodeEnd::RolloutEnd };
        t.episodes.push(EpisodeSummary { start: done_steps, len, env_steps: len, ret, end, bootstrap_value: 0.5 });
        done_steps += len;
        ep += 1;
    }
    t
}

/// How an actor connects and works. Every field has a flag in `metahrl actor`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    /// The pool's gRPC address, e.g. `http://127.0.0.1:50061`; several separated by commas.
    /// A host name stands for every address it resolves to: one session per address.
    pub learner: String,
    /// Shared token; required unless `no_auth`.
    pub token: Option<String>,
    pub no_auth: bool,
    /// For logs and for the pool's bookkeeping.
    pub name: String,
    /// Rollout workers (environments) in this process.
    pub worker_threads: usize,
    pub transport: TransportKind,
    /// Long-poll wait for a task.
    pub pull_wait_ms: u32,
    pub reconnect_initial_ms: u64,
    pub reconnect_max_ms: u64,
    /// Policy bundles kept, newest first.
    pub policy_cache: usize,
    pub shm: ShmOptions,
}

impl Default for ActorConfig {
    fn default() -> Self {
        ActorConfig {
            learner: "http://127.0.0.1:50061".into(),
            token: None,
            no_auth: false,
            name: format!("actor-{}", std::process::id()),
            worker_threads: 2,
            transport: TransportKind::Grpc,
            pull_wait_ms: 500,
            reconnect_initial_ms: 100,
            reconnect_max_ms: 5000,
            policy_cache: 32,
            shm: ShmOptions::default(),
        }
    }
}

impl ActorConfig {
    pub fn validate(&self) -> Result<(), ActorError> {
        let bad = |field, reason: &str| Err(ActorError::Config { field, reason: reason.to_string() });
        if let Err(e) = metahrl_serve::Auth::new(self.token.as_deref(), self.no_auth) {
            return bad("token", &e.to_string());
        }
        if let Err(e) = self.learner_urls() {
            return bad("learner", &e.to_string());
        }
        if self.worker_threads == 0 || self.worker_threads > 256 {
            return bad("worker_threads", "must be between 1 and 256");
        }
        if self.reconnect_initial_ms == 0 || self.reconnect_max_ms < self.reconnect_initial_ms {
            return bad("reconnect_initial_ms", "must be positive and at most reconnect_max_ms");
        }
        if self.policy_cache == 0 {
            return bad("policy_cache", "must be positive");
        }
        Ok(())
    }

    /// The pools' URLs, each checked.
    pub fn learner_urls(&self) -> Result<Vec<ServerUrl>, ActorError> {
        let bad = |reason: String| ActorError::Config { field: "learner", reason };
        let urls = split_urls(&[&self.learner]);
        if urls.is_empty() {
            return Err(bad("not a valid URI (e.g. http://127.0.0.1:50061): empty".into()));
        }
        urls.iter()
            .map(|u| {
                Endpoint::from_shared(u.clone())
                    .map_err(|e| bad(format!("{u:?} is not a valid URI (e.g. http://127.0.0.1:50061): {e}")))?;
                ServerUrl::parse(u).map_err(|e| bad(e.to_string()))
            })
            .collect()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error("config.{field}: {reason}")]
    Config { field: &'static str, reason: String },
    #[error("the pool refused this actor: {0}")]
    Refused(String),
}

/// Bundles by digest, bounded, shared by the workers of one process.
struct PolicyCache {
    cap: usize,
    map: HashMap<[u8; 32], Arc<PolicyBundle>>,
    order: VecDeque<[u8; 32]>,
}

impl PolicyCache {
    fn insert(&mut self, d: [u8; 32], b: &Arc<PolicyBundle>) {
        if self.map.insert(d, b.clone()).is_none() {
            self.order.push_back(d);
            while self.order.len() > self.cap {
                if let Some(old) = self.order.pop_front() {
                    self.map.remove(&old);
                }
            }
        }
    }
}

enum SessionEnd {
    Shutdown,
    /// No registration: the pool could not be reached (or would not answer) this time.
    Unreachable(String),
    /// The session was registered and then broke.
    Lost(String),
}

/// How often the pools' names are resolved again while every session runs, to find new
/// learners; a session that ends triggers a resolution at once.
pub const RESOLVE_EVERY: Duration = Duration::from_secs(5);

/// The actor's rollout slots, `worker_threads` of them, shared by the sessions of every pool:
/// a rollout runs only while it holds one.
struct Slots {
    free: Mutex<usize>,
    freed: Condvar,
}

/// A held rollout slot; dropping it gives the slot back.
struct Slot<'a>(&'a Slots);

impl Slots {
    fn new(n: usize) -> Self {
        Slots { free: Mutex::new(n), freed: Condvar::new() }
    }

    /// Waits for a free slot; `None` once `stopped` says so.
    fn take(&self, stopped: impl Fn() -> bool) -> Option<Slot<'_>> {
        let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            if stopped() {
                return None;
            }
            if *free > 0 {
                *free -= 1;
                return Some(Slot(self));
            }
            // Timed, so a session that ends is seen while waiting.
            free = self.freed.wait_timeout(free, Duration::from_millis(50)).unwrap_or_else(|p| p.into_inner()).0;
        }
    }
}

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        *self.0.free.lock().unwrap_or_else(|p| p.into_inner()) += 1;
        self.0.freed.notify_one();
    }
}

/// What the actor shares across its sessions.
struct Shared {
    config: ActorConfig,
    rollout: RolloutFn,
    cache: Arc<Mutex<PolicyCache>>,
    slots: Arc<Slots>,
}

/// One pool address: its session (running or not) and its reconnect backoff.
struct Peer {
    running: bool,
    started: Instant,
    backoff: Duration,
    retry_at: Instant,
}

/// Runs the actor until `shutdown` turns true (or the token is refused).
pub async fn run(config: ActorConfig, rollout: RolloutFn, shutdown: watch::Receiver<bool>) -> Result<(), ActorError> {
    config.validate()?;
    let urls = config.learner_urls()?;
    if *shutdown.borrow() {
        return Ok(());
    }
    let cache =
        Arc::new(Mutex::new(PolicyCache { cap: config.policy_cache, map: HashMap::new(), order: VecDeque::new() }));
    let slots = Arc::new(Slots::new(config.worker_threads));
    let shared = Arc::new(Shared { config, rollout, cache, slots });
    // Everything stops on `stop`: the caller's shutdown (or its sender dropped, as before),
    // or a refused token in any session.
    let (stop_tx, stop) = watch::channel(false);
    let forward = {
        let (mut shutdown, stop_tx) = (shutdown, stop_tx.clone());
        tokio::spawn(async move {
            let _ = shutdown.wait_for(|s| *s).await;
            let _ = stop_tx.send(true);
        })
    };
    let result = supervise(&shared, &urls, &stop_tx, stop).await;
    forward.abort();
    result
}

/// Keeps one session per resolved pool address until shutdown or a refused token.
async fn supervise(
    shared: &Arc<Shared>,
    urls: &[ServerUrl],
    stop_tx: &watch::Sender<bool>,
    stop: watch::Receiver<bool>,
) -> Result<(), ActorError> {
    let mut stopping = stop.clone();
    let config = &shared.config;
    let initial = Duration::from_millis(config.reconnect_initial_ms);
    let max_backoff = Duration::from_millis(config.reconnect_max_ms);
    let mut peers: BTreeMap<SocketAddr, Peer> = BTreeMap::new();
    let mut sessions: JoinSet<(ServerAddr, Result<SessionEnd, ActorError>)> = JoinSet::new();
    let (mut next_resolve, mut resolve_backoff) = (Instant::now(), initial);
    let mut refused = None;
    loop {
        if *stopping.borrow_and_update() || refused.is_some() {
            break;
        }
        let now = Instant::now();
        if now >= next_resolve {
            let (addrs, errors) = resolve_all(urls).await;
            for e in &errors {
                // Said as before the actor resolved names itself: the address or the network.
                tracing::warn!(
                    name = config.name,
                    pool = config.learner,
                    reason = %e,
                    retry_in_ms = resolve_backoff.as_millis() as u64,
                    "could not reach the pool at {}; retrying (the actor never gives up)",
                    config.learner
                );
            }
            // Addresses gone from the names keep their session until it ends by itself.
            peers.retain(|a, p| p.running || addrs.iter().any(|s| s.addr == *a));
            for s in &addrs {
                peers.entry(s.addr).or_insert(Peer { running: false, started: now, backoff: initial, retry_at: now });
            }
            if addrs.is_empty() {
                next_resolve = now + resolve_backoff;
                resolve_backoff = (resolve_backoff * 2).min(max_backoff);
            } else {
                next_resolve = now + RESOLVE_EVERY;
                resolve_backoff = initial;
            }
            if peers.len() > 1 {
                tracing::debug!(name = config.name, pools = peers.len(), "pool addresses resolved");
            }
            for (addr, peer) in peers.iter_mut().filter(|(_, p)| !p.running && p.retry_at <= now) {
                let Some(target) = addrs.iter().find(|s| s.addr == *addr).cloned() else { continue };
                peer.running = true;
                peer.started = now;
                let (shared, stop) = (shared.clone(), stop.clone());
                sessions.spawn(async move {
                    let end = session(&shared, &target, stop).await;
                    (target, end)
                });
            }
        }
        let wake = peers
            .values()
            .filter(|p| !p.running)
            .map(|p| p.retry_at)
            .chain([next_resolve])
            .min()
            .unwrap_or(next_resolve);
        tokio::select! {
            ended = sessions.join_next(), if !sessions.is_empty() => {
                let Some(ended) = ended else { continue };
                let (target, end) = match ended {
                    Ok(x) => x,
                    Err(e) => {
                        tracing::error!(name = config.name, error = %e, "a session task died");
                        next_resolve = Instant::now();
                        continue;
                    }
                };
                let Some(peer) = peers.get_mut(&target.addr) else { continue };
                peer.running = false;
                let pool = &target.url;
                match end {
                    Ok(SessionEnd::Shutdown) => continue,
                    Ok(SessionEnd::Unreachable(reason)) => tracing::warn!(
                        name = config.name,
                        pool,
                        reason,
                        retry_in_ms = peer.backoff.as_millis() as u64,
                        "could not reach the pool at {pool}; retrying (the actor never gives up)"
                    ),
                    Ok(SessionEnd::Lost(reason)) => {
                        // A session that worked for a while resets the backoff.
                        if peer.started.elapsed() > 4 * max_backoff {
                            peer.backoff = initial;
                        }
                        tracing::warn!(
                            name = config.name,
                            pool,
                            reason,
                            retry_in_ms = peer.backoff.as_millis() as u64,
                            "lost the pool; reconnecting"
                        );
                    }
                    Err(e @ ActorError::Refused(_)) => {
                        refused = Some(e);
                        continue;
                    }
                    Err(e) => tracing::warn!(name = config.name, pool, error = %e, "session failed; reconnecting"),
                }
                let now = Instant::now();
                peer.retry_at = now + peer.backoff;
                peer.backoff = (peer.backoff * 2).min(max_backoff);
                // Is the address still one of the pools? Known at the next resolution, which
                // comes no later than the reconnect.
                next_resolve = next_resolve.min(peer.retry_at);
            }
            _ = tokio::time::sleep_until(wake.into()) => {}
            // `stop_tx` lives as long as this loop, so this never fails.
            _ = stopping.changed() => {}
        }
    }
    // Every session sees `stop` and ends; wait for them, so no rollout outlives `run`.
    let _ = stop_tx.send(true);
    while sessions.join_next().await.is_some() {}
    match refused {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// One registration with the pool at `pool`, until it breaks or `shutdown` turns true.
async fn session(
    shared: &Shared,
    pool: &ServerAddr,
    mut shutdown: watch::Receiver<bool>,
) -> Result<SessionEnd, ActorError> {
    let (config, rollout, cache) = (&shared.config, &shared.rollout, &shared.cache);
    let token = config.token.clone();
    let lost = |e: &dyn std::fmt::Display| Ok(SessionEnd::Lost(e.to_string()));
    let unreachable = |e: &dyn std::fmt::Display| Ok(SessionEnd::Unreachable(e.to_string()));
    let endpoint = Endpoint::from_shared(pool.url.clone())
        .map_err(|e| ActorError::Config { field: "learner", reason: e.to_string() })?
        .connect_timeout(Duration::from_secs(2))
        .tcp_nodelay(true)
        .initial_stream_window_size(Some(crate::transport::grpc::WINDOW))
        .initial_connection_window_size(Some(crate::transport::grpc::WINDOW));
    let channel = tokio::select! {
        c = endpoint.connect() => match c { Ok(c) => c, Err(e) => return unreachable(&e) },
        _ = shutdown.changed() => return Ok(SessionEnd::Shutdown),
    };
    let mut client = ActorGatewayClient::new(channel).max_decoding_message_size(256 << 20);
    let reg = pb::RegisterRequest {
        actor_name: config.name.clone(),
        worker_threads: config.worker_threads as u32,
        transport: config.transport.to_wire() as i32,
    };
    let req =
        request(reg, token.as_deref()).map_err(|e| ActorError::Config { field: "token", reason: e.to_string() })?;
    let reply = match client.register(req).await {
        Ok(r) => r.into_inner(),
        Err(s) if s.code() == tonic::Code::Unauthenticated => return Err(ActorError::Refused(s.message().to_string())),
        Err(s) => return unreachable(&s),
    };
    let actor_id = reply.actor_id;
    let max_chunk = reply.max_chunk_bytes as usize;
    tracing::info!(name = config.name, pool = %pool.addr, actor_id, transport = config.transport.name(), "registered");
    let rt = tokio::runtime::Handle::current();
    let sender: Arc<dyn ChunkSender> = match config.transport {
        TransportKind::Grpc => match GrpcSender::connect(&rt, client.clone(), token.as_deref(), max_chunk) {
            Ok(s) => Arc::new(s),
            Err(e) => return lost(&e),
        },
        TransportKind::Iceoryx2 => match ShmSender::connect(&reply.shm_service, max_chunk, &config.shm) {
            Ok(s) => Arc::new(s),
            Err(e) => return lost(&e),
        },
    };
    let dead: Arc<Mutex<Option<String>>> = Arc::default();
    let is_dead = Arc::new(AtomicBool::new(false));
    let die = {
        let (dead, is_dead) = (dead.clone(), is_dead.clone());
        move |why: String| {
            let mut d = dead.lock().unwrap_or_else(|p| p.into_inner());
            d.get_or_insert(why);
            is_dead.store(true, Ordering::Relaxed);
        }
    };
    let heartbeat = {
        let (mut client, token, die, mut shutdown, is_dead) =
            (client.clone(), token.clone(), die.clone(), shutdown.clone(), is_dead.clone());
        let every = Duration::from_millis(reply.heartbeat_interval_ms.max(10) as u64);
        tokio::spawn(async move {
            while !is_dead.load(Ordering::Relaxed) {
                tokio::select! {
                    _ = tokio::time::sleep(every) => {}
                    _ = shutdown.changed() => return,
                }
                let Ok(req) = request(pb::HeartbeatRequest { actor_id }, token.as_deref()) else { return };
                match client.heartbeat(req).await {
                    Ok(r) if r.get_ref().known => {}
                    Ok(_) => return die("the pool no longer knows this actor".into()),
                    Err(s) => return die(format!("heartbeat: {s}")),
                }
            }
        })
    };
    let workers = {
        let ctx = WorkerCtx {
            rt: rt.clone(),
            client,
            token,
            actor_id,
            max_chunk,
            wait_ms: config.pull_wait_ms,
            sender,
            cache: cache.clone(),
            rollout: rollout.clone(),
            slots: shared.slots.clone(),
            is_dead: is_dead.clone(),
            shutdown: shutdown.clone(),
        };
        let n = config.worker_threads;
        let die = die.clone();
        tokio::task::spawn_blocking(move || {
            std::thread::scope(|s| {
                for w in 0..n {
                    let (ctx, die) = (&ctx, die.clone());
                    std::thread::Builder::new()
                        .name(format!("rollout-{w}"))
                        .spawn_scoped(s, move || {
                            if let Err(why) = ctx.work() {
                                die(why);
                            }
                        })
                        .expect("spawning a worker thread only fails when the OS is out of threads");
                }
            })
        })
    };
    let _ = workers.await;
    heartbeat.abort();
    if *shutdown.borrow_and_update() {
        return Ok(SessionEnd::Shutdown);
    }
    let why = dead.lock().unwrap_or_else(|p| p.into_inner()).take().unwrap_or_else(|| "workers stopped".into());
    Ok(SessionEnd::Lost(why))
}

struct WorkerCtx {
    rt: tokio::runtime::Handle,
    client: ActorGatewayClient<Channel>,
    token: Option<String>,
    actor_id: u64,
    max_chunk: usize,
    wait_ms: u32,
    sender: Arc<dyn ChunkSender>,
    cache: Arc<Mutex<PolicyCache>>,
    rollout: RolloutFn,
    /// Shared with the sessions of the other pools.
    slots: Arc<Slots>,
    is_dead: Arc<AtomicBool>,
    shutdown: watch::Receiver<bool>,
}

impl WorkerCtx {
    fn stopped(&self) -> bool {
        self.is_dead.load(Ordering::Relaxed) || *self.shutdown.borrow()
    }

    fn cache(&self) -> std::sync::MutexGuard<'_, PolicyCache> {
        self.cache.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn report_failure(&self, task_id: u64, attempt: u64, reason: String) -> Result<(), String> {
        tracing::warn!(actor_id = self.actor_id, task_id, reason, "task failed");
        let f = pb::TaskFailure { actor_id: self.actor_id, task_id, attempt, reason };
        let req = request(f, self.token.as_deref()).map_err(|e| e.to_string())?;
        let mut client = self.client.clone();
        self.rt.block_on(client.report_failure(req)).map_err(|s| format!("report: {s}"))?;
        Ok(())
    }

    /// Pulls and runs tasks until the session ends; `Err` says why it was lost.
    fn work(&self) -> Result<(), String> {
        let mut models = ModelCache::default();
        while !self.stopped() {
            let cached: Vec<bytes::Bytes> =
                self.cache().order.iter().map(|d| bytes::Bytes::copy_from_slice(d)).collect();
            let pull = pb::PullTaskRequest { actor_id: self.actor_id, cached_policies: cached, wait_ms: self.wait_ms };
            let req = request(pull, self.token.as_deref()).map_err(|e| e.to_string())?;
            let mut client = self.client.clone();
            let mut shutdown = self.shutdown.clone();
            let reply = self.rt.block_on(async move {
                tokio::select! {
                    r = client.pull_task(req) => Some(r),
                    _ = shutdown.changed() => None,
                }
            });
            let reply = match reply {
                None => return Ok(()),
                Some(Ok(r)) => r.into_inner(),
                Some(Err(s)) => return Err(format!("pull: {s}")),
            };
            let Some(m) = reply.task else { continue };
            // Held until the trajectory is sent: at most `worker_threads` rollouts run at
            // once over every pool's session. A session that ends meanwhile drops the task,
            // which its pool issues again.
            let Some(_slot) = self.slots.take(|| self.stopped()) else { return Ok(()) };
            let task = {
                let mut cache = self.cache();
                let mut fresh = Vec::new();
                let t = wire::task_from_wire(&m, &mut |d| cache.map.get(d).cloned(), &mut |d, b| {
                    fresh.push((d, b.clone()))
                });
                for (d, b) in fresh {
                    cache.insert(d, &b);
                }
                t
            };
            let task = match task {
                Ok(t) => t,
                Err(e) => {
                    self.report_failure(m.task_id, reply.attempt, e.to_string())?;
                    continue;
                }
            };
            let header = wire::ChunkHeader {
                actor_id: self.actor_id,
                task_id: task.task_id,
                attempt: reply.attempt,
                policy_version: task.policy.version,
            };
            let mut stream = wire::ChunkStream::new(header, self.max_chunk);
            let mut lost: Option<String> = None;
            // Full chunks leave from inside the rollout, so the pool receives while we
            // simulate. A full transport blocks the send and with it the simulation
            // (backpressure); a broken one stops the sending, and the session ends below.
            let result = (self.rollout)(&task, &mut models, &mut |traj, settled| {
                while lost.is_none() {
                    let Some(chunk) = stream.next_full(traj, settled) else { break };
                    if let Err(e) = self.sender.send(&chunk) {
                        lost = Some(e.to_string());
                    }
                }
            });
            if let Some(why) = lost {
                return Err(why);
            }
            let traj = match result {
                Ok(t) => t,
                Err(reason) => {
                    // Chunks already sent stay an incomplete attempt, which the pool drops.
                    self.report_failure(task.task_id, reply.attempt, reason)?;
                    continue;
                }
            };
            for chunk in stream.finish(&traj) {
                self.sender.send(&chunk).map_err(|e| e.to_string())?;
            }
        }
        Ok(())
    }
}
