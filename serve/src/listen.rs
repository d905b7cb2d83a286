//! Listener hardening: a bounded number of connections, a deadline for a connection's first
//! bytes, TCP keepalive, accept errors that back off instead of spinning, and (with
//! [`Connections`]) places that idle or anonymous connections cannot hoard.
//!
//! Why: connections that never speak were never closed and needed no token; 300 of them with a
//! descriptor limit of 256 made the coordinator stop answering, spin at 100% CPU on `accept`
//! (EMFILE, retried at once) and fail the running job (`Too many open files`). Now at most
//! `max_connections` are open at once (past it, new ones wait in the kernel's backlog and use
//! no descriptor of ours, or under [`Connections`] are given room or refused), a connection that has not sent the HTTP/2 preface within
//! `handshake_timeout` is closed, and a failed accept waits before the next try. Dead peers of
//! established connections are found by HTTP/2 and TCP keepalives (see `metahrl_coordinator::run`).
//!
//! A peer that sends the preface and then nothing passes all of that, and 257 of them held every
//! place of the job API for as long as they liked. [`Connections`] adds what etcd, grpc-go and
//! Postgres promise their users:
//!
//! - an idle timeout: a connection with no open stream for [`Fairness::idle_timeout`] is closed
//!   (grpc-go's `MaxConnectionIdle`; keepalive pings do not count as use);
//! - a per-peer cap: at most [`Fairness::max_connections_per_peer`] connections of one IP
//!   address, authenticated ones too: a client holding the token once kept every place with
//!   request bodies that never finished, reconnecting as each was cut, and a fresh client
//!   waited 7-9 s. A client that shares its address with a flood (the same host, the same
//!   NAT) shares its cap: no rule can tell the two apart;
//! - places kept for authenticated clients: anonymous connections hold at most
//!   `max_connections - reserved_connections` places (Postgres'
//!   `superuser_reserved_connections`).
//!
//! A `grpc.health.v1.Health/Watch` stream is not use: it needs no token and never ends by
//! itself, so a connection whose only open streams are watches is idle, closed after the idle
//! timeout (the watcher reconnects, as after grpc-go's GOAWAY) or to make room. A health probe
//! that must not be closed uses `Health/Check`.
//!
//! A connection counts as authenticated from its first request that passed the token check
//! ([`Connection::authenticated`], called by [`crate::auth::Interceptor`]). When a new connection
//! would go past a bound, another is closed to make room if one may be: its client reconnects
//! on its next call, as after grpc-go's GOAWAY or `MaxConnectionIdle`. What a connection costs
//! its client if closed decides which (`Standing`):
//!
//! - **idle**: no open stream, and past [`Fairness::first_request_grace`] or served once.
//!   Closing it loses nothing; it may be closed for any newcomer.
//! - **owed**: the server is waiting on its client: a new connection within its grace (it has
//!   not begun its first request; the grace is the request body deadline), or one whose every
//!   open stream still waits for its first request message. Nothing the server has started is
//!   lost, but the client may be about to send. It is closed only for a newcomer from an
//!   address that holds at least two fewer connections: a place then moves from a richer
//!   address to a poorer one, never the other way, so a client whose address holds one
//!   connection is never closed before its request, whatever arrives after it (closing fresh
//!   connections between their connect and their request once failed 8-20% of the calls made
//!   during a flood), while a flood from a few addresses yields its new connections and its
//!   stalled calls to everyone else. Protecting every owed connection from every newcomer
//!   was what let a flood that reconnects at once keep all places: 300 preface-only
//!   connections from ten addresses locked fresh clients out, and 160 stalled SubmitJob bodies
//!   from eight made every ListJobs wait 7-9 s for one of them to reach its deadline.
//! - **working**: a stream whose request has arrived. Never closed to make room; a request in
//!   progress is bounded by the server's own deadlines instead.
//!
//! Among those that may be closed: anonymous ones first (past the per-peer cap and the
//! anonymous share only they would bring the count down; past `max_connections`, sparing
//! authenticated ones once let 127 connections that had each made one call lock every new
//! client out for the idle timeout), then idle before owed, then the address that holds most,
//! then the oldest.
//!
//! When nothing may be closed: past the per-peer cap the newcomer is refused (closed at once;
//! the address competes with itself). Past the other bounds it waits for room, off the accept
//! loop, for at most the handshake timeout, one connection per address and one per 32 places
//! in all (`MAX_WAITING`); the rest are refused, as Postgres refuses a connection past `max_connections`. Waiting
//! in the accept loop itself, as it once did, kept a queue of the flood's own reconnects in
//! front of every fresh client. Refusals are logged at `warn` at most once a second.

use std::collections::HashMap;
use std::io;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, Waker};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Notify, OwnedSemaphorePermit, Semaphore};
use tokio::time::Instant;
use tokio_stream::StreamExt as _;
use tonic::transport::server::{Connected, TcpConnectInfo, TcpIncoming};

/// The HTTP/2 client preface; a connection that has sent as many bytes has begun to speak.
const PREFACE: &[u8; PREFACE_LEN] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";
const PREFACE_LEN: usize = 24;
/// `grpc.health.v1.Health/Watch`: a stream that does not count as use of its connection (see
/// [`Streams`]).
pub const HEALTH_WATCH_PATH: &str = "/grpc.health.v1.Health/Watch";
/// Pause after a failed accept (e.g. EMFILE), so that it is not retried in a busy loop.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(100);

/// A connection bound that leaves descriptors to the work: `wanted`, or half the process's
/// open-file limit (`ulimit -n`) if that is lower, and never under 8. Under a limit of 256,
/// 256 connections would take every descriptor the running job needs.
pub fn connections_within_descriptors(wanted: usize) -> usize {
    let soft = rustix::process::getrlimit(rustix::process::Resource::Nofile).current;
    let half = soft.map_or(usize::MAX, |n| usize::try_from(n / 2).unwrap_or(usize::MAX));
    wanted.min(half).max(8)
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Most connections open at once.
    pub max_connections: usize,
    /// Time a new connection has to send its first bytes (the HTTP/2 preface).
    pub handshake_timeout: Duration,
    /// TCP keepalive idle time on accepted sockets.
    pub tcp_keepalive: Duration,
}

/// How [`Connections`] shares its places (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fairness {
    /// A connection with no open stream for this long is closed.
    pub idle_timeout: Duration,
    /// Most connections of one IP address, authenticated or not.
    pub max_connections_per_peer: usize,
    /// Places that only authenticated connections may take; at most half of
    /// [`Limits::max_connections`] is kept, so that a new client always has a place to
    /// authenticate in.
    pub reserved_connections: usize,
    /// A new connection that has not begun its first request is owed (see the module
    /// documentation) for this long after it was accepted: the time it has to send that
    /// request (the server's request body deadline).
    pub first_request_grace: Duration,
}

/// One open connection as the accept loop and the server's layers see it.
#[derive(Debug)]
struct Conn {
    /// In accept order: the smallest is the oldest.
    id: u64,
    peer: IpAddr,
    /// When it was accepted, for [`Fairness::first_request_grace`].
    accepted: Instant,
    /// It has begun a request (opened a stream, health watches included).
    served: AtomicBool,
    streams: AtomicUsize,
    /// Open streams whose first request message has not arrived whole yet (see [`Standing`]).
    receiving: AtomicUsize,
    authenticated: AtomicBool,
    /// Closed to make room; its next read fails.
    evicted: AtomicBool,
    /// When its last stream ended (or it was accepted): the start of its idle time.
    idle_since: Mutex<Instant>,
    /// The connection's reader, woken when the conditions of its reads change.
    reader: Mutex<Option<Waker>>,
    /// The registry's [`Registry::changed`].
    changed: Arc<Notify>,
}

/// How long a connection whose last stream has ended still counts as owed (see
/// [`Standing::Owed`]): its last response may still be on its way, and closing a socket with
/// the client's bytes unread resets the connection and loses that response. Closed at once, a
/// health check answered a moment before failed with a broken pipe during a flood.
const IDLE_LINGER: Duration = Duration::from_secs(1);

/// What closing a connection to make room would cost its client, from least to most.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Standing {
    /// No open stream, and it has had its chance to send a request: nothing is lost.
    Idle,
    /// The server is waiting on its client, or has just answered it: a new connection within
    /// its first-request grace, one whose every open stream still waits for its first request
    /// message, or one whose last stream ended less than [`IDLE_LINGER`] ago. Nothing the
    /// server does is lost, but a client may be about to send or to read; only a newcomer from
    /// an address that holds at least two fewer connections takes its place.
    Owed,
    /// A stream whose request has arrived: the server is working for it.
    Working,
}

impl Conn {
    fn wake(&self) {
        if let Some(w) = self.reader.lock().unwrap_or_else(|p| p.into_inner()).take() {
            w.wake();
        }
    }

    fn idle(&self) -> bool {
        self.streams.load(Ordering::SeqCst) == 0
    }

    fn is_authenticated(&self) -> bool {
        self.authenticated.load(Ordering::SeqCst)
    }

    /// When a connection with no open stream stops being owed, if it is owed at `now`: the end
    /// of its first-request grace if it has not begun a request, else of its [`IDLE_LINGER`].
    fn owed_until(&self, grace: Duration, now: Instant) -> Option<Instant> {
        let until = match self.served.load(Ordering::SeqCst) {
            false => self.accepted + grace,
            true => *self.idle_since.lock().unwrap_or_else(|p| p.into_inner()) + IDLE_LINGER,
        };
        (now < until).then_some(until)
    }

    fn standing(&self, grace: Duration, now: Instant) -> Standing {
        // `receiving` first: a stream is counted in `streams` before `receiving`, so a stream
        // that opens in between reads as working, never the other way round.
        let receiving = self.receiving.load(Ordering::SeqCst);
        let streams = self.streams.load(Ordering::SeqCst);
        match streams {
            0 if self.owed_until(grace, now).is_some() => Standing::Owed,
            0 => Standing::Idle,
            _ if receiving >= streams => Standing::Owed,
            _ => Standing::Working,
        }
    }
}

/// Most connections that wait for room at once (see [`Registry::try_admit`]), one per address:
/// one for every 32 places of [`Limits::max_connections`], at least one and at most 16. Each
/// holds a descriptor beyond `max_connections`, which is half the descriptor limit by default
/// ([`connections_within_descriptors`]): 16 for each of the job API and the metrics port ran a
/// coordinator under `ulimit -n 256` out of descriptors during a flood.
///
/// An address's newest connection takes its waiting place from an older one, which is refused
/// (the "adaptive LIFO" of overloaded servers): a client that gave up on a connection that
/// hung has opened a new one, and the new one is the one still wanted.
const MAX_WAITING: usize = 16;

/// How often a refused connection is logged at `warn` (the others at `debug`): a flood that
/// reconnects at once is refused thousands of times a second.
const REFUSAL_LOG_EVERY: Duration = Duration::from_secs(1);

/// The open connections of one listener, by remote address.
#[derive(Debug)]
struct Registry {
    name: &'static str,
    limits: Limits,
    fairness: Fairness,
    next_id: AtomicU64,
    open: Mutex<HashMap<SocketAddr, Arc<Conn>>>,
    /// The addresses with a connection waiting for room, at most one each, and its ticket.
    waiting: Mutex<HashMap<IpAddr, u64>>,
    next_ticket: AtomicU64,
    /// Told whenever a connection's last stream ends, a connection authenticates or one is
    /// removed: a connection waiting for room looks again.
    changed: Arc<Notify>,
    /// When a refusal was last logged at `warn`, and how many were logged at `debug` since.
    refusals: Mutex<(Option<Instant>, u64)>,
}

/// What [`Registry::try_admit`] found.
#[derive(Debug)]
enum Admission {
    In(Arc<Conn>),
    /// Closed at once, for this reason.
    Refused(&'static str),
    /// No room now: the connections that could make room are working, or may not be closed
    /// for this newcomer; at this instant (if any) a new one's grace ends.
    Blocked(Option<Instant>),
}

/// Which idle connections [`Registry::make_room`] may close.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Victims {
    /// Under the anonymous share, which counts anonymous connections: closing an
    /// authenticated one would not bring the count down.
    Anonymous,
    /// Under the per-peer cap and [`Limits::max_connections`], which count every connection.
    Any,
}

/// Connections held by each address.
fn held_by_peer(open: &HashMap<SocketAddr, Arc<Conn>>) -> HashMap<IpAddr, usize> {
    let mut held = HashMap::new();
    for c in open.values() {
        *held.entry(c.peer).or_insert(0) += 1;
    }
    held
}

impl Registry {
    fn new(name: &'static str, limits: Limits, fairness: Fairness) -> Self {
        Registry {
            name,
            limits,
            fairness,
            next_id: AtomicU64::new(0),
            open: Mutex::new(HashMap::new()),
            waiting: Mutex::new(HashMap::new()),
            next_ticket: AtomicU64::new(0),
            changed: Arc::new(Notify::new()),
            refusals: Mutex::new((None, 0)),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<SocketAddr, Arc<Conn>>> {
        self.open.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Places anonymous connections may hold together.
    fn anonymous_share(&self) -> usize {
        let max = self.limits.max_connections.max(1);
        max - self.fairness.reserved_connections.min(max / 2)
    }

    /// Closes one connection that `which` and `victims` select, to make room for a newcomer
    /// from an address that holds `held_by_newcomer` connections; false if none may be closed.
    ///
    /// Idle ones may be closed for anyone; owed ones (see [`Standing::Owed`]) only for a
    /// newcomer from an address holding at least two fewer, which moves a place from a richer
    /// address to a poorer one and never the other way: a client whose address holds one
    /// connection is never closed before its first request, whatever arrives after it, while
    /// a flood that holds many new connections from a few addresses yields them to everyone
    /// else. Anonymous ones go first, then idle before owed, then those of the address that
    /// holds most, then the oldest.
    fn make_room(
        &self,
        open: &mut HashMap<SocketAddr, Arc<Conn>>,
        held_by_newcomer: usize,
        which: impl Fn(&Conn) -> bool,
        victims: Victims,
        why: &'static str,
    ) -> bool {
        let (grace, now) = (self.fairness.first_request_grace, Instant::now());
        let held = held_by_peer(open);
        let held_by = |c: &Conn| held.get(&c.peer).copied().unwrap_or(0);
        let victim = open
            .iter()
            .filter(|(_, c)| which(c) && (victims == Victims::Any || !c.is_authenticated()))
            .filter_map(|(a, c)| {
                let standing = c.standing(grace, now);
                let may = match standing {
                    Standing::Idle => true,
                    Standing::Owed => held_by(c) >= held_by_newcomer + 2,
                    Standing::Working => false,
                };
                may.then(|| ((c.is_authenticated(), standing, std::cmp::Reverse(held_by(c)), c.id), *a))
            })
            .min_by_key(|(key, _)| *key)
            .map(|(_, a)| a);
        let Some(addr) = victim else { return false };
        let conn = open.remove(&addr).expect("the victim was just found in the map");
        // Debug: a flood closes one per connection it opens.
        tracing::debug!(
            listener = self.name,
            peer = %addr,
            authenticated = conn.is_authenticated(),
            why,
            "closed a connection to make room"
        );
        conn.evicted.store(true, Ordering::SeqCst);
        conn.wake();
        true
    }

    /// Registers a new connection from `addr`, first making room under the per-peer cap, the
    /// anonymous share and [`Limits::max_connections`] (see [`Registry::make_room`]).
    ///
    /// Past the per-peer cap with none of the peer's own connections idle, the newcomer is
    /// refused: the peer is competing with itself. Past the other two bounds with nothing
    /// that may be closed for it, it is [`Admission::Blocked`]: the accept loop lets it wait
    /// for room on its own (one per address, [`MAX_WAITING`] in all) and refuses the rest, so
    /// that a connection that must wait never holds up the ones behind it. Waiting in the
    /// accept loop itself let a flood that reconnects at once keep a queue of its own
    /// connections in front of every fresh client.
    fn try_admit(&self, addr: SocketAddr) -> Admission {
        let mut open = self.lock();
        let ip = addr.ip();
        let of_peer = |open: &HashMap<SocketAddr, Arc<Conn>>| open.values().filter(|c| c.peer == ip).count();
        // Every connection of the peer counts, authenticated ones too: a client holding the
        // token once kept every place with stalled requests.
        let held = of_peer(&open);
        if held >= self.fairness.max_connections_per_peer.max(1)
            && !self.make_room(&mut open, held, |c| c.peer == ip, Victims::Any, "per-peer connection cap")
        {
            return Admission::Refused("the peer holds its share of connections");
        }
        // The peer's own connection closed to make room, if any, no longer counts.
        let held = of_peer(&open);
        let anonymous = open.values().filter(|c| !c.is_authenticated()).count();
        if anonymous >= self.anonymous_share()
            && !self.make_room(&mut open, held, |_| true, Victims::Anonymous, "places kept for authenticated clients")
        {
            return self.blocked(&open, |c| !c.is_authenticated());
        }
        if open.len() >= self.limits.max_connections.max(1)
            && !self.make_room(&mut open, held, |_| true, Victims::Any, "connection limit reached")
        {
            return self.blocked(&open, |_| true);
        }
        let now = Instant::now();
        let conn = Arc::new(Conn {
            id: self.next_id.fetch_add(1, Ordering::SeqCst),
            peer: ip,
            accepted: now,
            served: AtomicBool::new(false),
            streams: AtomicUsize::new(0),
            receiving: AtomicUsize::new(0),
            authenticated: AtomicBool::new(false),
            evicted: AtomicBool::new(false),
            idle_since: Mutex::new(now),
            reader: Mutex::new(None),
            changed: self.changed.clone(),
        });
        open.insert(addr, conn.clone());
        Admission::In(conn)
    }

    /// [`Admission::Blocked`], with the first instant at which one of the connections `which`
    /// selects stops being owed and may be closed for anyone.
    fn blocked(&self, open: &HashMap<SocketAddr, Arc<Conn>>, which: impl Fn(&Conn) -> bool) -> Admission {
        let (grace, now) = (self.fairness.first_request_grace, Instant::now());
        let next = open.values().filter(|c| which(c) && c.idle()).filter_map(|c| c.owed_until(grace, now)).min();
        Admission::Blocked(next)
    }

    /// Takes the waiting place of `ip`, from its older waiting connection if it has one (see
    /// [`MAX_WAITING`]); the ticket to hold it by, or `None` if every place is taken.
    fn start_waiting(&self, ip: IpAddr) -> Option<u64> {
        let mut waiting = self.waiting.lock().unwrap_or_else(|p| p.into_inner());
        let full = waiting.len() >= (self.limits.max_connections / 32).clamp(1, MAX_WAITING);
        if full && !waiting.contains_key(&ip) {
            return None;
        }
        let ticket = self.next_ticket.fetch_add(1, Ordering::SeqCst);
        if waiting.insert(ip, ticket).is_some() {
            // The older one gives up when it next looks.
            self.changed.notify_waiters();
        }
        Some(ticket)
    }

    /// Whether `ticket` still holds the waiting place of `ip`.
    fn still_waiting(&self, ip: IpAddr, ticket: u64) -> bool {
        self.waiting.lock().unwrap_or_else(|p| p.into_inner()).get(&ip) == Some(&ticket)
    }

    fn stop_waiting(&self, ip: IpAddr, ticket: u64) {
        let mut waiting = self.waiting.lock().unwrap_or_else(|p| p.into_inner());
        if waiting.get(&ip) == Some(&ticket) {
            waiting.remove(&ip);
        }
    }

    /// Logs a refused connection: at `warn` once per [`REFUSAL_LOG_EVERY`], with the number
    /// refused since, and otherwise at `debug`.
    fn refused(&self, addr: SocketAddr, why: &'static str) {
        let mut log = self.refusals.lock().unwrap_or_else(|p| p.into_inner());
        let now = Instant::now();
        if log.0.is_some_and(|t| now < t + REFUSAL_LOG_EVERY) {
            log.1 += 1;
            tracing::debug!(listener = self.name, peer = %addr, why, "connection refused");
            return;
        }
        let since = std::mem::take(&mut log.1);
        log.0 = Some(now);
        tracing::warn!(listener = self.name, peer = %addr, why, refused_since_last_warning = since, "connection refused");
    }

    fn remove(&self, addr: SocketAddr, conn: &Arc<Conn>) {
        let mut open = self.lock();
        if open.get(&addr).is_some_and(|c| Arc::ptr_eq(c, conn)) {
            open.remove(&addr);
        }
        drop(open);
        self.changed.notify_waiters();
    }
}

/// The connection a request came on, in the request's extensions (put there by
/// [`Connections::layer`]).
#[derive(Debug, Clone)]
pub struct Connection(Arc<Conn>);

impl Connection {
    /// The connection's client passed the token check: it may use the reserved places, and it
    /// is closed to make room only after every idle anonymous one.
    pub fn authenticated(&self) {
        if !self.0.authenticated.swap(true, Ordering::SeqCst) {
            // It no longer counts against the anonymous share.
            self.0.changed.notify_waiters();
        }
    }

    /// An open stream whose request has arrived: the connection is working, not idle, until
    /// the returned guard is dropped.
    pub fn open_stream(&self) -> OpenStream {
        self.0.served.store(true, Ordering::SeqCst);
        self.0.streams.fetch_add(1, Ordering::SeqCst);
        OpenStream(self.0.clone())
    }

    /// An open stream whose first request message has not arrived yet: the connection is owed
    /// (see [`Standing::Owed`]) until the returned [`Receiving`] is dropped.
    fn open_receiving_stream(&self) -> (OpenStream, Receiving) {
        let open = self.open_stream();
        // After `streams` (see `Conn::standing`).
        self.0.receiving.fetch_add(1, Ordering::SeqCst);
        (open, Receiving(Some(self.0.clone())))
    }
}

/// A stream of a [`Connection`], open until dropped.
#[derive(Debug)]
pub struct OpenStream(Arc<Conn>);

impl Drop for OpenStream {
    fn drop(&mut self) {
        if self.0.streams.fetch_sub(1, Ordering::SeqCst) == 1 {
            *self.0.idle_since.lock().unwrap_or_else(|p| p.into_inner()) = Instant::now();
            // The reader may be waiting with no idle timer armed; it arms one now.
            self.0.wake();
            self.0.changed.notify_waiters();
        }
    }
}

/// A stream still waiting for its first request message, until [`Receiving::done`] or drop.
#[derive(Debug)]
struct Receiving(Option<Arc<Conn>>);

impl Receiving {
    fn done(&mut self) {
        if let Some(c) = self.0.take() {
            c.receiving.fetch_sub(1, Ordering::SeqCst);
        }
    }
}

impl Drop for Receiving {
    fn drop(&mut self) {
        self.done();
    }
}

/// One accepted connection: holds its place under [`Limits::max_connections`] until dropped,
/// and fails its reads if the peer has not spoken within the handshake timeout, or (under
/// [`Connections`]) has had no open stream for the idle timeout, or was closed to make room.
///
/// A connection closed under [`Connections`] is first sent an HTTP/2 GOAWAY (`NO_ERROR`),
/// as grpc-go's `MaxConnectionIdle` and a server's graceful shutdown do: a client whose
/// connection vanished with no word saw a reset, and a gRPC client one it may not retry on
/// (`Unavailable`, "transport is closing"), where GOAWAY tells it the connection is going away
/// and which of its streams the server never acted on (those above its last stream id), so
/// that it opens a new connection for its next call and retries those streams there. The
/// frame is written only between the server's own frames (after its SETTINGS, and where the
/// bytes it has written end a frame, followed by the frames' lengths as the client's are),
/// never into the middle of one.
pub struct Guarded {
    inner: TcpStream,
    deadline: Option<Pin<Box<tokio::time::Sleep>>>,
    read: usize,
    tracked: Option<Tracked>,
    /// The client's frames as they arrive, for the streams it has opened.
    frames: ClientFrames,
    /// The server's frames as it writes them: whether the bytes on the wire end a frame, so
    /// that a frame of ours may follow. Followed by their lengths rather than trusted to the
    /// write calls, which need not end where frames do (h2 writes a large DATA frame's header
    /// and its payload in two calls when the socket is not written vectored).
    server: Frames,
    /// The GOAWAY being written before the connection is closed, if it is closing.
    closing: Option<Closing>,
    _permit: OwnedSemaphorePermit,
}

/// Length of an HTTP/2 frame header.
const FRAME_HEADER_LEN: usize = 9;
/// A GOAWAY frame with no debug data: the header, the last stream id and the error code.
const GOAWAY_LEN: usize = FRAME_HEADER_LEN + 8;
/// HTTP/2 frame types.
const FRAME_HEADERS: u8 = 0x1;
const FRAME_GOAWAY: u8 = 0x7;

/// A GOAWAY (`NO_ERROR`) that names `last_stream` as the last stream the server acted on.
fn goaway(last_stream: u32) -> [u8; GOAWAY_LEN] {
    let mut f = [0; GOAWAY_LEN];
    f[2] = 8;
    f[3] = FRAME_GOAWAY;
    f[FRAME_HEADER_LEN..FRAME_HEADER_LEN + 4].copy_from_slice(&(last_stream & 0x7fff_ffff).to_be_bytes());
    f
}

/// One direction of an HTTP/2 connection, frame by frame: each frame's header as it completes,
/// and whether the bytes so far end a frame.
#[derive(Debug, Default)]
struct Frames {
    header: [u8; FRAME_HEADER_LEN],
    header_seen: usize,
    payload_left: usize,
    /// A whole frame header has been seen.
    started: bool,
}

impl Frames {
    /// Follows `data`, the next bytes of the direction, calling `on_header` with each frame
    /// header that completes in it.
    fn follow(&mut self, mut data: &[u8], mut on_header: impl FnMut(&[u8; FRAME_HEADER_LEN])) {
        while !data.is_empty() {
            if self.payload_left > 0 {
                let n = data.len().min(self.payload_left);
                self.payload_left -= n;
                data = &data[n..];
                continue;
            }
            let n = data.len().min(FRAME_HEADER_LEN - self.header_seen);
            self.header[self.header_seen..self.header_seen + n].copy_from_slice(&data[..n]);
            self.header_seen += n;
            data = &data[n..];
            if self.header_seen == FRAME_HEADER_LEN {
                self.header_seen = 0;
                self.started = true;
                let h = self.header;
                self.payload_left = usize::from(h[0]) << 16 | usize::from(h[1]) << 8 | usize::from(h[2]);
                on_header(&h);
            }
        }
    }

    /// At least one frame has been followed, and the bytes so far end one.
    fn between_frames(&self) -> bool {
        self.started && self.header_seen == 0 && self.payload_left == 0
    }
}

/// Follows the client's side of a connection: its preface, then its frames, for the highest
/// stream it has opened (its HEADERS).
#[derive(Debug, Default)]
struct ClientFrames {
    /// Bytes of the preface passed, and whether one of them was not the preface's: the
    /// connection is not HTTP/2 (the metrics port's HTTP/1.1), and no GOAWAY is written to it.
    preface_seen: usize,
    not_http2: bool,
    frames: Frames,
    /// The highest stream id the client opened.
    opened: u32,
}

impl ClientFrames {
    fn follow(&mut self, data: &[u8]) {
        let n = data.len().min(PREFACE_LEN - self.preface_seen);
        self.not_http2 |= data[..n] != PREFACE[self.preface_seen..self.preface_seen + n];
        self.preface_seen += n;
        let opened = &mut self.opened;
        self.frames.follow(&data[n..], |h| {
            let stream = u32::from_be_bytes([h[5], h[6], h[7], h[8]]) & 0x7fff_ffff;
            if h[3] == FRAME_HEADERS {
                *opened = (*opened).max(stream);
            }
        });
    }

    /// The client spoke HTTP/2: it sent the whole preface.
    fn http2(&self) -> bool {
        self.preface_seen == PREFACE_LEN && !self.not_http2
    }
}

/// A connection being closed: its GOAWAY, how much of it is written, and why it closes.
struct Closing {
    frame: [u8; GOAWAY_LEN],
    written: usize,
    why: Option<io::Error>,
}

struct Tracked {
    conn: Arc<Conn>,
    addr: SocketAddr,
    registry: Arc<Registry>,
    idle: Pin<Box<tokio::time::Sleep>>,
}

impl Drop for Guarded {
    fn drop(&mut self) {
        if let Some(t) = &self.tracked {
            t.registry.remove(t.addr, &t.conn);
        }
    }
}

impl Guarded {
    fn new(inner: TcpStream, limits: Limits, tracked: Option<Tracked>, permit: OwnedSemaphorePermit) -> Self {
        Guarded {
            inner,
            deadline: Some(Box::pin(tokio::time::sleep(limits.handshake_timeout))),
            read: 0,
            tracked,
            frames: ClientFrames::default(),
            server: Frames::default(),
            closing: None,
            _permit: permit,
        }
    }

    /// Begins closing the connection for `why`: with a GOAWAY if the client speaks HTTP/2 and
    /// one can be written whole between the server's frames (it has sent its own first, its
    /// SETTINGS, and no frame of its is half written), else at once.
    fn close(&mut self, why: io::Error) {
        if self.closing.is_some() {
            return;
        }
        // The last stream id is the newest stream the client opened: the server may have
        // acted on any of them (which open stream still waits for its request is not known
        // here), so that is never a lie, and every stream the client opens once the GOAWAY is
        // on its way is above it: one sent in the moment the connection closes is one a gRPC
        // client knows it may retry elsewhere.
        let frame = goaway(self.frames.opened);
        let written = if self.server.between_frames() && self.frames.http2() { 0 } else { GOAWAY_LEN };
        self.closing = Some(Closing { frame, written, why: Some(why) });
    }

    /// Writes the closing GOAWAY as far as the socket takes it now, and the error the
    /// connection's reads and writes then fail with. It is not waited for: a client that
    /// reads nothing, whose socket buffer is full, would otherwise keep its place for as long
    /// as it liked; its connection closes without the frame, as before there was one.
    fn closed(&mut self, cx: &mut Context<'_>) -> io::Error {
        let c = self.closing.as_mut().expect("closed() is called on a closing connection only");
        while c.written < GOAWAY_LEN {
            match Pin::new(&mut self.inner).poll_write(cx, &c.frame[c.written..]) {
                Poll::Ready(Ok(n)) if n > 0 => c.written += n,
                _ => c.written = GOAWAY_LEN,
            }
        }
        c.why.take().unwrap_or_else(|| io::Error::new(io::ErrorKind::ConnectionAborted, "connection closed"))
    }

    /// Follows the bytes a write of `bufs` that returned `r` put on the wire. Only a connection
    /// that is tracked (that a GOAWAY can be sent on) needs it.
    fn wrote<'a>(&mut self, r: &Poll<io::Result<usize>>, bufs: impl IntoIterator<Item = &'a [u8]>) {
        let (Poll::Ready(Ok(n)), Some(_)) = (r, &self.tracked) else { return };
        let mut left = *n;
        for b in bufs {
            let taken = left.min(b.len());
            self.server.follow(&b[..taken], |_| {});
            left -= taken;
            if left == 0 {
                break;
            }
        }
    }

    /// The connection as a [`Connection`] (for a server that is not tonic's); `None` when it
    /// came from the plain [`incoming`].
    pub fn connection(&self) -> Option<Connection> {
        self.tracked.as_ref().map(|t| Connection(t.conn.clone()))
    }

    /// Whether the connection must be closed now: evicted, or idle past its timeout.
    fn must_close(&mut self, cx: &mut Context<'_>) -> Option<io::Error> {
        let t = self.tracked.as_mut()?;
        *t.conn.reader.lock().unwrap_or_else(|p| p.into_inner()) = Some(cx.waker().clone());
        if t.conn.evicted.load(Ordering::SeqCst) {
            return Some(io::Error::new(io::ErrorKind::ConnectionAborted, "closed to make room for a new connection"));
        }
        if !t.conn.idle() {
            return None;
        }
        let due = *t.conn.idle_since.lock().unwrap_or_else(|p| p.into_inner()) + t.registry.fairness.idle_timeout;
        if t.idle.deadline() != due {
            t.idle.as_mut().reset(due);
        }
        t.idle
            .as_mut()
            .poll(cx)
            .is_ready()
            .then(|| io::Error::new(io::ErrorKind::TimedOut, "no open stream within the idle timeout"))
    }
}

impl Connected for Guarded {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.inner.connect_info()
    }
}

impl AsyncRead for Guarded {
    fn poll_read(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        if this.closing.is_some() {
            return Poll::Ready(Err(this.closed(cx)));
        }
        let before = buf.filled().len();
        match Pin::new(&mut this.inner).poll_read(cx, buf) {
            Poll::Ready(r) => {
                let got = &buf.filled()[before..];
                this.read += got.len();
                if this.tracked.is_some() {
                    this.frames.follow(got);
                }
                if this.read >= PREFACE_LEN {
                    this.deadline = None;
                }
                Poll::Ready(r)
            }
            Poll::Pending => {
                let expired = this.deadline.as_mut().is_some_and(|d| d.as_mut().poll(cx).is_ready());
                if expired {
                    return Poll::Ready(Err(io::Error::new(
                        io::ErrorKind::TimedOut,
                        "the peer sent no HTTP/2 preface within the handshake timeout",
                    )));
                }
                match this.must_close(cx) {
                    Some(e) => {
                        this.close(e);
                        Poll::Ready(Err(this.closed(cx)))
                    }
                    None => Poll::Pending,
                }
            }
        }
    }
}

impl AsyncWrite for Guarded {
    fn poll_write(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        if this.closing.is_some() {
            return Poll::Ready(Err(this.closed(cx)));
        }
        let r = Pin::new(&mut this.inner).poll_write(cx, buf);
        this.wrote(&r, [buf]);
        r
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        if this.closing.is_some() {
            return Poll::Ready(Err(this.closed(cx)));
        }
        Pin::new(&mut this.inner).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        if this.closing.is_some() {
            return Poll::Ready(Err(this.closed(cx)));
        }
        let r = Pin::new(&mut this.inner).poll_write_vectored(cx, bufs);
        this.wrote(&r, bufs.iter().map(|b| &**b));
        r
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

/// The stream of accepted connections, for `serve_with_incoming_shutdown`.
pub type Incoming = tokio_stream::wrappers::ReceiverStream<Result<Guarded, io::Error>>;

/// The connections of `listener` under `limits`, for `serve_with_incoming_shutdown`. The
/// accept loop ends (and closes the listener) when the stream is dropped. No idle timeout,
/// per-peer cap or reserved places: those need to know a connection's streams, see
/// [`Connections`].
pub fn incoming(listener: TcpListener, limits: Limits, name: &'static str) -> Incoming {
    accept_loop(listener, limits, None, name)
}

/// A listener's connections under [`Limits`] and [`Fairness`]. A tonic server adds
/// [`Connections::layer`], which counts each connection's open streams and puts its
/// [`Connection`] into each request, and serves [`Connections::incoming`].
#[derive(Debug, Clone)]
pub struct Connections {
    registry: Arc<Registry>,
}

impl Connections {
    pub fn new(limits: Limits, fairness: Fairness, name: &'static str) -> Self {
        Connections { registry: Arc::new(Registry::new(name, limits, fairness)) }
    }

    /// The tower layer of the server that serves [`Connections::incoming`]: without it every
    /// connection looks idle.
    pub fn layer(&self) -> StreamsLayer {
        StreamsLayer { registry: self.registry.clone() }
    }

    pub fn incoming(&self, listener: TcpListener) -> Incoming {
        accept_loop(listener, self.registry.limits, Some(self.registry.clone()), self.registry.name)
    }
}

fn accept_loop(listener: TcpListener, limits: Limits, registry: Option<Arc<Registry>>, name: &'static str) -> Incoming {
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let places = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    tokio::spawn(async move {
        let mut accepted =
            TcpIncoming::from(listener).with_nodelay(Some(true)).with_keepalive(Some(limits.tcp_keepalive));
        loop {
            // Without a registry no connection can be closed to make room: a place is taken
            // before accepting, so that past the limit new connections wait in the kernel's
            // backlog and use no descriptor of ours. With one, a connection is accepted first
            // and the registry makes room for it (see `Registry::try_admit`): a connection is
            // closed only for a new one that is actually there.
            let permit = match &registry {
                Some(_) => None,
                None => Some(match places.clone().try_acquire_owned() {
                    Ok(p) => p,
                    Err(_) => {
                        tracing::warn!(
                            listener = name,
                            max_connections = limits.max_connections,
                            "connection limit reached; new connections wait until one closes"
                        );
                        tokio::select! {
                            p = places.clone().acquire_owned() => p.expect("the semaphore is never closed"),
                            _ = tx.closed() => return,
                        }
                    }
                }),
            };
            let next = tokio::select! {
                next = accepted.next() => next,
                _ = tx.closed() => return,
            };
            let inner = match next {
                None => return,
                Some(Ok(inner)) => inner,
                Some(Err(e)) => {
                    tracing::warn!(listener = name, error = %e, "accept failed; retrying shortly");
                    tokio::time::sleep(ACCEPT_BACKOFF).await;
                    continue;
                }
            };
            let Some(r) = &registry else {
                let permit = permit.expect("a place is taken before accepting when there is no registry");
                if tx.send(Ok(Guarded::new(inner, limits, None, permit))).await.is_err() {
                    return;
                }
                continue;
            };
            let Ok(addr) = inner.peer_addr() else { continue };
            match r.try_admit(addr) {
                Admission::In(conn) => {
                    if !hand_over(inner, addr, conn, r.clone(), &places, &tx).await {
                        return;
                    }
                }
                Admission::Refused(why) => r.refused(addr, why),
                Admission::Blocked(_) => match r.start_waiting(addr.ip()) {
                    Some(ticket) => {
                        tokio::spawn(wait_for_room(inner, addr, ticket, r.clone(), places.clone(), tx.clone()));
                    }
                    None => r.refused(addr, "no room, and every waiting place is taken"),
                },
            }
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(rx)
}

/// Gives an admitted connection to the server once it has a descriptor place, which a
/// connection closed to make room gives back as soon as its task ends; false if the server is
/// gone.
async fn hand_over(
    inner: TcpStream,
    addr: SocketAddr,
    conn: Arc<Conn>,
    registry: Arc<Registry>,
    places: &Arc<Semaphore>,
    tx: &tokio::sync::mpsc::Sender<Result<Guarded, io::Error>>,
) -> bool {
    let permit = tokio::select! {
        p = places.clone().acquire_owned() => p.expect("the semaphore is never closed"),
        _ = tx.closed() => return false,
    };
    let idle = Box::pin(tokio::time::sleep(registry.fairness.idle_timeout));
    let limits = registry.limits;
    let tracked = Tracked { conn, addr, registry, idle };
    tx.send(Ok(Guarded::new(inner, limits, Some(tracked), permit))).await.is_ok()
}

/// A connection that found no room ([`Admission::Blocked`]) waits for some, off the accept
/// loop, holding its address's waiting place by `ticket`, for at most the handshake timeout
/// (the time it would have had to send its preface); then, or when a newer connection of its
/// address takes the place, it is refused.
async fn wait_for_room(
    inner: TcpStream,
    addr: SocketAddr,
    ticket: u64,
    registry: Arc<Registry>,
    places: Arc<Semaphore>,
    tx: tokio::sync::mpsc::Sender<Result<Guarded, io::Error>>,
) {
    /// Gives the address's waiting place back however the wait ends.
    struct Waiting<'a>(&'a Registry, IpAddr, u64);
    impl Drop for Waiting<'_> {
        fn drop(&mut self) {
            self.0.stop_waiting(self.1, self.2);
        }
    }
    let waiting = Waiting(&registry, addr.ip(), ticket);
    let give_up = Instant::now() + registry.limits.handshake_timeout;
    loop {
        // Enabled before looking, so that a change in between is not missed.
        let changed = registry.changed.notified();
        tokio::pin!(changed);
        changed.as_mut().enable();
        if !registry.still_waiting(addr.ip(), ticket) {
            return registry.refused(addr, "a newer connection of the peer waits in its place");
        }
        match registry.try_admit(addr) {
            Admission::In(conn) => {
                drop(waiting);
                hand_over(inner, addr, conn, registry.clone(), &places, &tx).await;
                return;
            }
            Admission::Refused(why) => return registry.refused(addr, why),
            Admission::Blocked(_) if Instant::now() >= give_up => {
                return registry.refused(addr, "no room within the handshake timeout");
            }
            Admission::Blocked(next) => {
                let until = next.map_or(give_up, |t| t.min(give_up));
                tokio::select! {
                    _ = changed => {}
                    _ = tokio::time::sleep_until(until) => {}
                    _ = tx.closed() => return,
                }
            }
        }
    }
}

/// See [`Connections::layer`].
#[derive(Debug, Clone)]
pub struct StreamsLayer {
    registry: Arc<Registry>,
}

impl<S> tower_layer::Layer<S> for StreamsLayer {
    type Service = Streams<S>;

    fn layer(&self, inner: S) -> Streams<S> {
        Streams { inner, registry: self.registry.clone() }
    }
}

/// Counts each request as an open stream of its connection until its response body ends (a
/// health watch excepted, see [`HEALTH_WATCH_PATH`]), and as waiting on its client until its
/// first request message has arrived whole.
#[derive(Debug, Clone)]
pub struct Streams<S> {
    inner: S,
    registry: Arc<Registry>,
}

type HttpRequest<B> = tonic::codegen::http::Request<B>;
type HttpResponse<B> = tonic::codegen::http::Response<B>;

impl<S, R> tonic::codegen::Service<HttpRequest<tonic::body::Body>> for Streams<S>
where
    S: tonic::codegen::Service<HttpRequest<tonic::body::Body>, Response = HttpResponse<R>>,
    S::Future: Send + 'static,
{
    type Response = HttpResponse<StreamBody<R>>;
    type Error = S::Error;
    type Future = Pin<Box<dyn std::future::Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: HttpRequest<tonic::body::Body>) -> Self::Future {
        let remote = req.extensions().get::<TcpConnectInfo>().and_then(|i| i.remote_addr());
        let conn = remote.and_then(|a| self.registry.lock().get(&a).cloned()).map(Connection);
        // A health watch needs no token and never ends by itself: counted as use, 32 of them
        // per peer held every place anonymous clients may take, and the job API and health
        // checks were refused behind them. It does not count as use, so a connection whose
        // only open streams are watches is idle: it is closed after the idle timeout (the
        // watcher reconnects and is told the current status at once) or to make room.
        let counted = conn.as_ref().filter(|_| req.uri().path() != HEALTH_WATCH_PATH);
        let (open, receiving) = counted.map(Connection::open_receiving_stream).unzip();
        if let Some(receiving) = receiving {
            // Until its first message has arrived, the stream is the client's to finish: 160
            // stalled SubmitJob bodies from 8 addresses held every place as "busy" and each
            // fresh client waited for one to reach its body deadline (7-9 s).
            req = req.map(|body| tonic::body::Body::new(FirstMessage::new(body, receiving)));
        }
        if let Some(c) = conn {
            // Any request, a health watch too, ends the connection's first-request grace.
            c.0.served.store(true, Ordering::SeqCst);
            req.extensions_mut().insert(c);
        }
        let fut = self.inner.call(req);
        Box::pin(async move {
            let res = fut.await?;
            Ok(res.map(|body| StreamBody { body: Box::pin(body), _open: open }))
        })
    }
}

/// Length of a gRPC message's frame header: a compressed flag and a 4-byte length.
const GRPC_FRAME_HEADER: usize = 5;

/// A request body that ends its stream's [`Receiving`] once its first gRPC message has
/// arrived whole, or the body has ended or failed.
struct FirstMessage {
    body: tonic::body::Body,
    receiving: Receiving,
    /// The first frame header, as far as it has arrived.
    header: [u8; GRPC_FRAME_HEADER],
    /// Bytes of the first message (its header included) seen so far.
    seen: u64,
}

impl FirstMessage {
    fn new(body: tonic::body::Body, receiving: Receiving) -> Self {
        FirstMessage { body, receiving, header: [0; GRPC_FRAME_HEADER], seen: 0 }
    }

    fn count(&mut self, data: &[u8]) {
        let header = GRPC_FRAME_HEADER as u64;
        for (i, b) in data.iter().take(GRPC_FRAME_HEADER.saturating_sub(self.seen as usize)).enumerate() {
            self.header[self.seen as usize + i] = *b;
        }
        self.seen += data.len() as u64;
        if self.seen >= header {
            let [_, len @ ..] = self.header;
            if self.seen >= header + u64::from(u32::from_be_bytes(len)) {
                self.receiving.done();
            }
        }
    }
}

impl http_body::Body for FirstMessage {
    type Data = tonic::codegen::Bytes;
    type Error = tonic::Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        let polled = Pin::new(&mut self.body).poll_frame(cx);
        match &polled {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(data) = frame.data_ref().filter(|_| self.receiving.0.is_some()) {
                    let data = data.clone();
                    self.count(&data);
                }
            }
            Poll::Ready(_) => self.receiving.done(),
            Poll::Pending => {}
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.body.size_hint()
    }
}

/// A response body that keeps its stream open until it ends (is dropped).
pub struct StreamBody<B> {
    body: Pin<Box<B>>,
    _open: Option<OpenStream>,
}

impl<B: http_body::Body> http_body::Body for StreamBody<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<B::Data>, B::Error>>> {
        self.body.as_mut().poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.body.size_hint()
    }
}

/// tonic answers a request body that is not valid protobuf, a body cut off inside its gRPC
/// frame (or shorter than a frame header), a unary call with no message and a frame with an
/// unknown compression flag with `Internal`; each is the client's error, so the job API says
/// `InvalidArgument` (the message stays tonic's). Internal errors of the server's own, and a
/// compressed flag without `grpc-encoding` (which the gRPC spec says must be `Internal`), are
/// left as they are. A request past the decoder's size limit stays `OutOfRange`, with a message
/// that says which limit and that the whole request was refused (`too_large_message`).
#[derive(Debug, Clone)]
pub struct DecodeErrorsAreInvalid<S>(pub S);

/// The starts of tonic's `grpc-message` for a request the client got wrong (see
/// [`DecodeErrorsAreInvalid`]).
const CLIENT_FAULTS: [&str; 4] = [
    // prost's DecodeError.
    "failed to decode",
    // The body ended inside a frame.
    "Unexpected EOF decoding stream",
    // A unary call whose body held no message.
    "Missing request message",
    "protocol error: received message with invalid compression flag",
];

/// Whether a `grpc-message` value (percent-encoded by tonic) is one of [`CLIENT_FAULTS`].
fn is_client_fault(message: &[u8]) -> bool {
    let text = percent_decoded(message);
    CLIENT_FAULTS.iter().any(|f| text.starts_with(f.as_bytes()))
}

/// prost's nesting limit: messages (a `google.protobuf.Value` list or object counts as two)
/// nested deeper than this are refused.
const DECODER_NESTING_LIMIT: u32 = 100;

/// For prost's "recursion limit reached", which lists every level it passed (a hundred
/// `Value.kind: ListValue.values:`), a message that names the field of the request it is in,
/// as the spec's own checks do (`table1_presets: ...`), and the limit.
fn nesting_message(message: &[u8]) -> Option<String> {
    let text = String::from_utf8(percent_decoded(message)).ok()?;
    let levels = text.strip_prefix("failed to decode Protobuf message: ")?.strip_suffix("recursion limit reached")?;
    // Innermost first: the request's own fields are the last ones, up to the first
    // well-known type, where the user's nested value begins.
    let fields: Vec<&str> = levels
        .rsplit(": ")
        .filter(|l| !l.is_empty())
        .take_while(|l| !["Value.", "ListValue.", "Struct."].iter().any(|t| l.starts_with(t)))
        .filter_map(|l| l.split_once('.').map(|(_, field)| field))
        .collect();
    // The spec's fields are named as in the spec, as every other refusal of a job names them.
    let path = fields.join(".");
    let path = path.strip_prefix("spec.").unwrap_or(&path);
    let field = if path.is_empty() { "request" } else { path };
    Some(format!(
        "{field}: nested more than {DECODER_NESTING_LIMIT} levels deep (each list or object in it counts as two), \
         past the request decoder's limit"
    ))
}

/// For tonic's "decoded message length too large: found N bytes, the limit is: M bytes", which
/// names neither the limit nor what was refused, a message that does. It names no field: a
/// request past the limit is refused before it is decoded, so which of its fields made it that
/// large is not known.
fn too_large_message(message: &[u8]) -> Option<String> {
    let text = String::from_utf8(percent_decoded(message)).ok()?;
    let rest = text.strip_prefix("Error, decoded message length too large: found ")?;
    let (found, limit) = rest.strip_suffix(" bytes")?.split_once(" bytes, the limit is: ")?;
    let (found, limit): (u64, u64) = (found.parse().ok()?, limit.parse().ok()?);
    Some(format!(
        "request: {found} bytes, over the server's limit of {limit} bytes for a whole request; \
         the request was refused whole, before it was decoded, so no field of it can be named"
    ))
}

/// `message` with its `%XX` escapes decoded (tonic percent-encodes `grpc-message`).
fn percent_decoded(message: &[u8]) -> Vec<u8> {
    let mut text = Vec::with_capacity(message.len());
    let mut i = 0;
    while i < message.len() {
        let hex = |b: u8| char::from(b).to_digit(16);
        match (message[i], message.get(i + 1).copied().and_then(hex), message.get(i + 2).copied().and_then(hex)) {
            (b'%', Some(hi), Some(lo)) => {
                // Two hex digits make one byte.
                text.push((hi * 16 + lo) as u8);
                i += 3;
            }
            (b, _, _) => {
                text.push(b);
                i += 1;
            }
        }
    }
    text
}

impl<S: tonic::server::NamedService> tonic::server::NamedService for DecodeErrorsAreInvalid<S> {
    const NAME: &'static str = S::NAME;
}

impl<S, Req, B> tonic::codegen::Service<Req> for DecodeErrorsAreInvalid<S>
where
    S: tonic::codegen::Service<Req, Response = tonic::codegen::http::Response<B>>,
    S::Future: Send + 'static,
    B: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Pin<Box<dyn std::future::Future<Output = Result<S::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.0.poll_ready(cx)
    }

    fn call(&mut self, req: Req) -> Self::Future {
        let fut = self.0.call(req);
        Box::pin(async move {
            let mut res = fut.await?;
            let headers = res.headers_mut();
            let client_fault = headers.get("grpc-message").is_some_and(|m| is_client_fault(m.as_bytes()));
            if client_fault && headers.get("grpc-status").is_some_and(|s| s.as_bytes() == b"13") {
                headers.insert("grpc-status", tonic::codegen::http::HeaderValue::from_static("3"));
                let nesting = headers.get("grpc-message").and_then(|m| nesting_message(m.as_bytes()));
                // Plain ASCII without `%`, which reads the same percent-decoded.
                if let Some(v) = nesting.and_then(|m| tonic::codegen::http::HeaderValue::from_str(&m).ok()) {
                    headers.insert("grpc-message", v);
                }
            }
            if headers.get("grpc-status").is_some_and(|s| s.as_bytes() == b"11") {
                let too_large = headers.get("grpc-message").and_then(|m| too_large_message(m.as_bytes()));
                // Plain ASCII without `%`, as above.
                if let Some(v) = too_large.and_then(|m| tonic::codegen::http::HeaderValue::from_str(&m).ok()) {
                    headers.insert("grpc-message", v);
                }
            }
            Ok(res)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A registry with no first-request grace: a connection may be closed as soon as it is in.
    fn registry(max_connections: usize, per_peer: usize, reserved: usize) -> Registry {
        registry_with_grace(max_connections, per_peer, reserved, Duration::ZERO)
    }

    fn registry_with_grace(max_connections: usize, per_peer: usize, reserved: usize, grace: Duration) -> Registry {
        let limits = Limits {
            max_connections,
            handshake_timeout: Duration::from_secs(1),
            tcp_keepalive: Duration::from_secs(1),
        };
        let fairness = Fairness {
            idle_timeout: Duration::from_secs(1),
            max_connections_per_peer: per_peer,
            reserved_connections: reserved,
            first_request_grace: grace,
        };
        Registry::new("test", limits, fairness)
    }

    /// [`Registry::try_admit`], where waiting counts as not admitted.
    fn admit(r: &Registry, addr: SocketAddr) -> Option<Arc<Conn>> {
        match r.try_admit(addr) {
            Admission::In(c) => Some(c),
            Admission::Refused(_) | Admission::Blocked(_) => None,
        }
    }

    fn addr(host: u8, port: u16) -> SocketAddr {
        SocketAddr::from(([127, 0, 0, host], port))
    }

    /// `c` as if its last stream had ended [`IDLE_LINGER`] ago.
    fn linger_over(c: &Conn) {
        *c.idle_since.lock().unwrap() = Instant::now() - IDLE_LINGER;
    }

    /// A server's end of a real loopback connection under `registry`, its client's end, and
    /// its entry in the registry.
    async fn guarded_pair(r: Arc<Registry>) -> (Guarded, TcpStream, Arc<Conn>) {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let client = TcpStream::connect(listener.local_addr().unwrap()).await.unwrap();
        let (server, peer) = listener.accept().await.unwrap();
        let conn = admit(&r, peer).unwrap();
        let permit = Arc::new(Semaphore::new(1)).try_acquire_owned().unwrap();
        let idle = Box::pin(tokio::time::sleep(r.fairness.idle_timeout));
        let tracked = Tracked { conn: conn.clone(), addr: peer, registry: r.clone(), idle };
        (Guarded::new(server, r.limits, Some(tracked), permit), client, conn)
    }

    /// An HTTP/2 frame header.
    fn frame_header(len: usize, kind: u8, stream: u32) -> Vec<u8> {
        let mut h = (len as u32).to_be_bytes()[1..].to_vec();
        h.extend_from_slice(&[kind, 0]);
        h.extend_from_slice(&stream.to_be_bytes());
        h
    }

    /// Everything the server sent `client` until it closed.
    async fn sent_until_closed(mut client: TcpStream) -> Vec<u8> {
        use tokio::io::AsyncReadExt as _;
        let mut got = Vec::new();
        let _ = tokio::time::timeout(Duration::from_secs(5), client.read_to_end(&mut got)).await.expect("closed");
        got
    }

    /// A connection closed to make room vanished without a word: its client saw a reset, and
    /// a call it was about to make failed. It is sent a GOAWAY first, naming the newest stream
    /// the client opened, so that what it opens next goes to a new connection.
    #[tokio::test]
    async fn a_connection_closed_to_make_room_is_sent_a_goaway_first() {
        use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
        let r = Arc::new(registry(100, 100, 0));
        let (mut server, mut client, conn) = guarded_pair(r.clone()).await;
        let settings = frame_header(0, 0x4, 0);
        server.write_all(&settings).await.unwrap();
        // The preface, then HEADERS of streams 1 and 3 (their payloads are not read as HPACK
        // here), in pieces that cut the frames anywhere.
        let mut sent = PREFACE.to_vec();
        for stream in [1, 3] {
            sent.extend(frame_header(2, FRAME_HEADERS, stream));
            sent.extend_from_slice(b"ab");
        }
        for piece in sent.chunks(7) {
            client.write_all(piece).await.unwrap();
        }
        let mut buf = vec![0; sent.len()];
        let mut read = 0;
        while read < sent.len() {
            read += server.read(&mut buf[read..]).await.unwrap();
        }
        conn.evicted.store(true, Ordering::SeqCst);
        conn.wake();
        let err = server.read(&mut buf).await.unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::ConnectionAborted);
        drop(server);
        let got = sent_until_closed(client).await;
        assert_eq!(got, [settings, goaway(3).to_vec()].concat(), "the server's SETTINGS, then GOAWAY(last stream 3)");
        assert_eq!(&goaway(3)[..9], &frame_header(8, FRAME_GOAWAY, 0)[..], "a GOAWAY of 8 bytes on stream 0");
        assert_eq!(&goaway(3)[9..], &[0, 0, 0, 3, 0, 0, 0, 0], "last stream 3, NO_ERROR");
    }

    /// A GOAWAY is never written into a frame of the server's own: before the server's
    /// SETTINGS, or while a frame it began is not whole on the wire, the connection closes
    /// without one; once the frame is whole, it gets one.
    #[tokio::test]
    async fn no_goaway_is_written_into_a_frame_half_sent() {
        use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
        let r = Arc::new(registry(100, 100, 0));
        let (mut server, client, conn) = guarded_pair(r.clone()).await;
        conn.evicted.store(true, Ordering::SeqCst);
        assert!(server.read(&mut [0; 8]).await.is_err());
        drop(server);
        assert_eq!(sent_until_closed(client).await, b"", "nothing before the server's own first frame");

        // A client that has sent its preface and been sent the server's SETTINGS would be sent
        // a GOAWAY (the test above); here a frame of 10 bytes is cut after its header and 3 of
        // its bytes, in one write call and then in two (as h2 writes a DATA frame's header and
        // its payload when it does not write vectored).
        let settings = frame_header(0, 0x4, 0);
        let data = [frame_header(10, 0x0, 1), b"0123456789".to_vec()].concat();
        for calls in [vec![&data[..12]], vec![&data[..9], &data[9..12]]] {
            let (mut server, mut client, conn) = guarded_pair(r.clone()).await;
            client.write_all(PREFACE).await.unwrap();
            let mut preface = vec![0; PREFACE.len()];
            server.read_exact(&mut preface).await.unwrap();
            server.write_all(&settings).await.unwrap();
            for c in &calls {
                server.write_all(c).await.unwrap();
            }
            conn.evicted.store(true, Ordering::SeqCst);
            assert!(server.read(&mut [0; 8]).await.is_err());
            drop(server);
            let got = sent_until_closed(client).await;
            assert_eq!(got, [&settings[..], &data[..12]].concat(), "no GOAWAY inside a frame ({} calls)", calls.len());
        }

        let (mut server, mut client, conn) = guarded_pair(r).await;
        client.write_all(PREFACE).await.unwrap();
        let mut preface = vec![0; PREFACE.len()];
        server.read_exact(&mut preface).await.unwrap();
        server.write_all(&settings).await.unwrap();
        server.write_all(&data[..12]).await.unwrap();
        server.write_all(&data[12..]).await.unwrap();
        conn.evicted.store(true, Ordering::SeqCst);
        assert!(server.read(&mut [0; 8]).await.is_err());
        drop(server);
        let got = sent_until_closed(client).await;
        assert_eq!(got, [&settings[..], &data[..], &goaway(0)[..]].concat(), "a GOAWAY once the frame is whole");
    }

    /// The metrics port speaks HTTP/1.1 under the same rules: a GOAWAY there would be junk
    /// after the answer.
    #[tokio::test]
    async fn no_goaway_is_written_to_a_client_that_does_not_speak_http2() {
        use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
        let r = Arc::new(registry(100, 100, 0));
        let (mut server, mut client, conn) = guarded_pair(r).await;
        let request = b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n";
        client.write_all(request).await.unwrap();
        let mut buf = vec![0; request.len()];
        server.read_exact(&mut buf).await.unwrap();
        server.write_all(b"HTTP/1.1 200 OK\r\n\r\n").await.unwrap();
        conn.evicted.store(true, Ordering::SeqCst);
        assert!(server.read(&mut buf).await.is_err());
        drop(server);
        assert_eq!(sent_until_closed(client).await, b"HTTP/1.1 200 OK\r\n\r\n");
    }

    #[test]
    fn the_client_s_streams_are_followed_through_its_frames() {
        let mut f = ClientFrames::default();
        let mut bytes = PREFACE.to_vec();
        // HEADERS of stream 5 with a payload that looks like a HEADERS header of stream 99,
        // DATA of stream 7, a HEADERS of stream 9 with the reserved bit set.
        bytes.extend(frame_header(9, FRAME_HEADERS, 5));
        bytes.extend(frame_header(0, FRAME_HEADERS, 99));
        bytes.extend(frame_header(3, 0x0, 7));
        bytes.extend_from_slice(b"xyz");
        bytes.extend(frame_header(0, FRAME_HEADERS, 0x8000_0009));
        for piece in bytes.chunks(5) {
            f.follow(piece);
        }
        assert_eq!(f.opened, 9, "a payload is skipped, DATA opens nothing, the reserved bit is not the id");
        assert!(f.http2());
        let mut http1 = ClientFrames::default();
        http1.follow(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n");
        assert!(!http1.http2());
    }

    #[tokio::test]
    async fn a_peer_past_its_cap_closes_its_own_oldest_idle_connection() {
        let r = registry(100, 2, 0);
        let first = admit(&r, addr(1, 1)).unwrap();
        let second = admit(&r, addr(1, 2)).unwrap();
        let other = admit(&r, addr(2, 1)).unwrap();
        let _third = admit(&r, addr(1, 3)).unwrap();
        assert!(first.evicted.load(Ordering::SeqCst), "the peer's oldest makes room");
        assert!(!second.evicted.load(Ordering::SeqCst) && !other.evicted.load(Ordering::SeqCst));
        // Busy connections are never closed to make room: a new one is refused instead.
        let _busy = Connection(second.clone()).open_stream();
        let third = r.lock()[&addr(1, 3)].clone();
        Connection(third.clone()).authenticated();
        let _third_busy = Connection(third.clone()).open_stream();
        assert!(admit(&r, addr(1, 4)).is_none(), "every connection of the peer is busy");
        assert!(!second.evicted.load(Ordering::SeqCst) && !third.evicted.load(Ordering::SeqCst));
    }

    /// A client holding the token kept every place with stalled requests, reconnecting as
    /// each was cut; its authenticated connections count against its cap now, busy or idle.
    #[tokio::test]
    async fn authenticated_connections_count_against_their_peers_cap() {
        let r = registry(100, 2, 0);
        let a = admit(&r, addr(1, 1)).unwrap();
        let b = admit(&r, addr(1, 2)).unwrap();
        for c in [&a, &b] {
            Connection(c.clone()).authenticated();
        }
        let a_busy = Connection(a.clone()).open_stream();
        let _b_busy = Connection(b.clone()).open_stream();
        assert!(admit(&r, addr(1, 3)).is_none(), "a third connection of the peer is refused");
        assert!(admit(&r, addr(2, 1)).is_some(), "another peer is not");
        // An idle one of the peer's own, authenticated or not, makes room for its new one, once
        // its last response has had the time to reach its client.
        drop(a_busy);
        assert!(admit(&r, addr(1, 4)).is_none(), "a has just answered");
        linger_over(&a);
        assert!(admit(&r, addr(1, 4)).is_some());
        assert!(a.evicted.load(Ordering::SeqCst) && !b.evicted.load(Ordering::SeqCst));
    }

    /// Fresh connections of clients that connected during a flood were closed to make room
    /// before they had sent their first request; a client's lone new connection never is now,
    /// whatever arrives after it.
    #[tokio::test]
    async fn a_new_connection_is_not_closed_before_it_could_send_its_first_request() {
        let grace = Duration::from_millis(300);
        let r = registry_with_grace(100, 2, 0, grace);
        let fresh = admit(&r, addr(1, 1)).unwrap();
        let served = admit(&r, addr(1, 2)).unwrap();
        // `served` made a request, which has ended: it is idle, and it has had its chance.
        drop(Connection(served.clone()).open_stream());
        linger_over(&served);
        assert!(admit(&r, addr(1, 3)).is_some());
        assert!(served.evicted.load(Ordering::SeqCst), "an idle connection that made its request makes room");
        assert!(!fresh.evicted.load(Ordering::SeqCst), "the fresh one is kept though it is older");
        assert!(admit(&r, addr(1, 4)).is_none(), "with only its own fresh ones left, the peer is refused");
        assert!(!fresh.evicted.load(Ordering::SeqCst));
        // Past max_connections, with every address holding one new connection, a newcomer
        // waits until the oldest one's grace has ended, and then takes its place.
        let r = registry_with_grace(2, 100, 0, grace);
        let fresh = admit(&r, addr(1, 1)).unwrap();
        let other = admit(&r, addr(2, 1)).unwrap();
        let Admission::Blocked(Some(until)) = r.try_admit(addr(3, 1)) else { panic!("the newcomer must wait") };
        assert!(!fresh.evicted.load(Ordering::SeqCst) && !other.evicted.load(Ordering::SeqCst));
        tokio::time::sleep_until(until).await;
        assert!(admit(&r, addr(3, 1)).is_some(), "admitted once the grace ended");
        assert!(fresh.evicted.load(Ordering::SeqCst) && !other.evicted.load(Ordering::SeqCst));
        // Under the anonymous share (one place here) too; a fresh connection that
        // authenticates leaves the share at once.
        let r = registry_with_grace(2, 100, 1, Duration::from_secs(3600));
        let fresh = admit(&r, addr(1, 1)).unwrap();
        assert!(matches!(r.try_admit(addr(2, 1)), Admission::Blocked(_)));
        Connection(fresh.clone()).authenticated();
        assert!(admit(&r, addr(2, 1)).is_some(), "admitted once the fresh one authenticated");
        assert!(!fresh.evicted.load(Ordering::SeqCst));
    }

    /// A flood of new connections from a few addresses (instant reconnects included) held
    /// every place within its first-request grace, and fresh clients waited behind it. A
    /// connection the server is waiting on yields now to a newcomer from an address holding
    /// at least two fewer: places move from the addresses that hold most to those that hold
    /// least, and never away from an address that holds one.
    #[tokio::test]
    async fn owed_connections_yield_to_addresses_that_hold_fewer() {
        let r = registry_with_grace(4, 100, 0, Duration::from_secs(3600));
        let flood: Vec<_> = (1..=3).map(|port| admit(&r, addr(2, port)).unwrap()).collect();
        let lone = admit(&r, addr(3, 1)).unwrap();
        let evicted = |c: &Conn| c.evicted.load(Ordering::SeqCst);
        // The flood's own newcomers find no room, and wait.
        assert!(matches!(r.try_admit(addr(2, 9)), Admission::Blocked(_)));
        // A fresh client takes a place of the address that holds most, its oldest.
        let fresh = admit(&r, addr(1, 1)).expect("a fresh client gets in at once");
        assert!(evicted(&flood[0]) && !evicted(&flood[1]) && !evicted(&lone));
        // 127.0.0.3, holding one, is no poorer than the flood (two now) by two: it waits.
        assert!(matches!(r.try_admit(addr(3, 2)), Admission::Blocked(_)));
        assert!(admit(&r, addr(4, 1)).is_some());
        assert!(evicted(&flood[1]) && !evicted(&flood[2]));
        // Every address holds one: nobody's new connection is closed for another's.
        assert!(matches!(r.try_admit(addr(5, 1)), Admission::Blocked(_)));
        assert!(!evicted(&lone) && !evicted(&fresh) && !evicted(&flood[2]));
        // A stream still waiting for its first message is owed too, and yields the same way;
        // once the message has arrived the connection is working and never closed.
        let r = registry_with_grace(3, 100, 0, Duration::from_secs(3600));
        let stalled: Vec<_> = (1..=2).map(|port| admit(&r, addr(2, port)).unwrap()).collect();
        let streams: Vec<_> = stalled.iter().map(|c| Connection(c.clone()).open_receiving_stream()).collect();
        let (_working, mut arrived) = Connection(admit(&r, addr(3, 1)).unwrap()).open_receiving_stream();
        arrived.done();
        assert!(admit(&r, addr(1, 1)).is_some(), "a stalled connection of the richer address makes room");
        assert!(evicted(&stalled[0]) && !evicted(&stalled[1]));
        assert!(matches!(r.try_admit(addr(4, 1)), Admission::Blocked(_)), "nobody holds two more now");
        drop(streams);
    }

    /// The first request message is counted as it arrives, in pieces.
    #[tokio::test]
    async fn a_stream_waits_on_its_client_until_its_first_message_is_whole() {
        let r = registry(4, 4, 0);
        let conn = Connection(admit(&r, addr(1, 1)).unwrap());
        let (first, receiving) = conn.open_receiving_stream();
        let mut body = FirstMessage::new(tonic::body::Body::empty(), receiving);
        let waiting = |c: &Connection| c.0.standing(Duration::ZERO, Instant::now()) == Standing::Owed;
        // A header that promises 100 bytes, in two pieces, and 3 of them.
        body.count(&[0, 0]);
        body.count(&[0, 0, 100, b'a', b'b', b'c']);
        assert!(waiting(&conn));
        body.count(&[b'x'; 96]);
        assert!(waiting(&conn), "one byte short");
        body.count(&[b'x'; 10]);
        assert!(!waiting(&conn), "the message is whole; more of the stream does not matter");
        drop(first);
        // A stream whose body ends (or fails) before its message is no longer waited on.
        let (_open, receiving) = conn.open_receiving_stream();
        let mut body = std::pin::pin!(FirstMessage::new(tonic::body::Body::empty(), receiving));
        assert!(waiting(&conn));
        assert!(std::future::poll_fn(|cx| http_body::Body::poll_frame(body.as_mut(), cx)).await.is_none());
        assert!(!waiting(&conn));
    }

    #[tokio::test]
    async fn anonymous_connections_never_take_the_reserved_places() {
        // 4 places, 2 kept for authenticated clients.
        let r = registry(4, 100, 2);
        let a = admit(&r, addr(1, 1)).unwrap();
        let b = admit(&r, addr(2, 1)).unwrap();
        let c = admit(&r, addr(3, 1)).unwrap();
        assert!(a.evicted.load(Ordering::SeqCst), "a third anonymous one closes the oldest");
        Connection(b.clone()).authenticated();
        Connection(c.clone()).authenticated();
        let d = admit(&r, addr(4, 1)).unwrap();
        let e = admit(&r, addr(5, 1)).unwrap();
        assert!(!d.evicted.load(Ordering::SeqCst) && !e.evicted.load(Ordering::SeqCst));
        let _f = admit(&r, addr(6, 1)).unwrap();
        assert!(d.evicted.load(Ordering::SeqCst), "anonymous ones share what is not reserved");
        assert!(!b.evicted.load(Ordering::SeqCst) && !c.evicted.load(Ordering::SeqCst));
        // Never more than half is reserved: a new client always has a place to authenticate in.
        assert_eq!(registry(4, 100, 100).anonymous_share(), 2);
    }

    #[tokio::test]
    async fn past_the_connection_limit_idle_connections_make_room_anonymous_ones_first() {
        let r = registry(100, 100, 0);
        let old = admit(&r, addr(1, 1)).unwrap();
        Connection(old.clone()).authenticated();
        let young = admit(&r, addr(2, 1)).unwrap();
        Connection(young.clone()).authenticated();
        let anonymous = admit(&r, addr(3, 1)).unwrap();
        let busy = admit(&r, addr(4, 1)).unwrap();
        Connection(busy.clone()).authenticated();
        let _open = Connection(busy.clone()).open_stream();
        let newcomer = admit(&r, addr(5, 1)).unwrap();
        let evict = || r.make_room(&mut r.lock(), 0, |c| c.id != newcomer.id, Victims::Any, "test");
        let evicted = |c: &Conn| c.evicted.load(Ordering::SeqCst);
        assert!(evict() && evicted(&anonymous), "the anonymous one goes first, though it is younger");
        assert!(evict() && evicted(&old) && !evicted(&young), "then the oldest authenticated one");
        assert!(evict() && evicted(&young));
        assert!(!evict(), "one with an open stream, and the newcomer itself, are never closed");
        assert!(!evicted(&busy) && !evicted(&newcomer));
    }

    #[tokio::test]
    async fn a_waiting_connection_takes_the_place_of_one_that_becomes_idle() {
        let r = registry(2, 100, 0);
        let a = admit(&r, addr(1, 1)).unwrap();
        let b = admit(&r, addr(2, 1)).unwrap();
        Connection(a.clone()).authenticated();
        Connection(b.clone()).authenticated();
        let a_stream = Connection(a.clone()).open_stream();
        let _b_stream = Connection(b.clone()).open_stream();
        assert!(matches!(r.try_admit(addr(3, 1)), Admission::Blocked(None)), "every other connection is busy");
        drop(a_stream);
        let Admission::Blocked(Some(until)) = r.try_admit(addr(3, 1)) else { panic!("a has just answered") };
        tokio::time::sleep_until(until).await;
        assert!(admit(&r, addr(3, 1)).is_some(), "a's place goes to the newcomer once a is idle");
        assert!(a.evicted.load(Ordering::SeqCst) && !b.evicted.load(Ordering::SeqCst));
        // One connection of an address waits at a time, the newest, and here (2 places) one in
        // all.
        let ip = |host| addr(host, 1).ip();
        let older = r.start_waiting(ip(4)).unwrap();
        let newer = r.start_waiting(ip(4)).expect("the newer one takes the place");
        assert!(!r.still_waiting(ip(4), older) && r.still_waiting(ip(4), newer));
        r.stop_waiting(ip(4), older);
        assert!(r.still_waiting(ip(4), newer), "the older one's end does not end the newer's wait");
        assert!(r.start_waiting(ip(5)).is_none(), "one waiting place for 2 connection places");
        r.stop_waiting(ip(4), newer);
        assert!(r.start_waiting(ip(5)).is_some());
        // One for every 32 connection places.
        let r = registry(128, 32, 0);
        assert_eq!((1..=10).filter(|h| r.start_waiting(ip(*h)).is_some()).count(), 4);
    }

    #[test]
    fn client_faults_are_told_from_the_servers_own_errors() {
        assert!(is_client_fault(b"failed%20to%20decode%20Protobuf%20message"));
        assert!(is_client_fault(b"Unexpected%20EOF%20decoding%20stream."));
        assert!(is_client_fault(b"Missing request message."));
        assert!(!is_client_fault(b"protocol%20error:%20received%20message%20with%20compressed-flag%20but%20no%20grpc-encoding%20was%20specified"));
        assert!(!is_client_fault(b"recording%20progress:%20database%20full"));
        // A stray percent sign is kept as it is.
        assert!(!is_client_fault(b"100%"));
    }

    #[test]
    fn a_nesting_refusal_names_the_field_of_the_request() {
        let prost = "failed to decode Protobuf message: ListValue.values: Value.kind: ListValue.values: Value.kind: \
                     JobSpec.table1_presets: SubmitJobRequest.spec: recursion limit reached";
        let got = nesting_message(prost.replace(' ', "%20").as_bytes()).unwrap();
        assert!(got.starts_with("table1_presets: nested more than 100 levels deep"), "{got}");
        let got = nesting_message(b"failed to decode Protobuf message: Value.kind: recursion limit reached").unwrap();
        assert!(got.starts_with("request: "), "{got}");
        assert_eq!(nesting_message(b"failed to decode Protobuf message: invalid varint"), None);
    }

    #[test]
    fn a_request_past_the_size_limit_is_told_with_the_limit_and_no_field() {
        let tonic = "Error, decoded message length too large: found 65614 bytes, the limit is: 65536 bytes";
        let got = too_large_message(tonic.replace(' ', "%20").as_bytes()).unwrap();
        assert!(got.starts_with("request: 65614 bytes, over the server's limit of 65536 bytes"), "{got}");
        assert!(got.contains("refused whole"), "{got}");
        assert_eq!(too_large_message(b"Error, encoded message length too large"), None);
        assert_eq!(too_large_message(b"out of range"), None);
    }

    #[test]
    fn the_connection_bound_leaves_half_the_descriptors() {
        let soft = rustix::process::getrlimit(rustix::process::Resource::Nofile).current;
        let got = connections_within_descriptors(256);
        assert!((8..=256).contains(&got), "{got}");
        if let Some(n) = soft {
            assert!(got as u64 <= (n / 2).max(8), "{got} connections under a limit of {n}");
        }
        assert_eq!(connections_within_descriptors(1), 8, "never below 8");
    }
}
