//! Listener hardening: a bounded number of connections, a deadline for a connection's first
//! bytes, TCP keepalive, accept errors that back off instead of spinning, and (with
//! [`Connections`]) places that idle or anonymous connections cannot hoard.
//!
//! Why: connections that never speak were never closed and needed no token; 300 of them with a
//! descriptor limit of 256 made the coordinator stop answering, spin at 100% CPU on `accept`
//! (EMFILE, retried at once) and fail the running job (`Too many open files`). Now at most
//! `max_connections` are open at once (past it, new ones wait in the kernel's backlog and use
//! no descriptor of ours), a connection that has not sent the HTTP/2 preface within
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
//! would go past a bound, an idle connection (no open stream) is closed to make room: closing
//! one loses nothing, its client reconnects on its next call as after grpc-go's GOAWAY or
//! `MaxConnectionIdle`. A connection that has not yet begun a request is not closed to make
//! room for [`Fairness::first_request_grace`] after it was accepted (the request body
//! deadline): a new client connects and then sends its request, and closing it in between
//! failed 8-20% of the calls made during a flood.
//!
//! - Past the per-peer cap or the anonymous share, the oldest idle anonymous connection (of
//!   that peer, for the per-peer cap) is closed: closing an authenticated one would not bring
//!   the anonymous count under its bound.
//! - Past `max_connections`, the oldest idle anonymous connection is closed, or if none is
//!   idle, the oldest idle authenticated one. Sparing authenticated ones once let 127 idle
//!   connections that had each made one call lock every new client out for the whole idle
//!   timeout. Only a connection that is actually waiting makes room, and while nothing is idle
//!   it waits (the accept loop with it, so later ones wait in the kernel's backlog) until a
//!   connection closes or becomes idle.
//!
//! When no idle connection of the peer is left to close under the per-peer cap, or every
//! anonymous connection is busy under the anonymous share, the new one is refused (closed at
//! once) rather than left to wait behind them. When the only ones that could make room under
//! the anonymous share are still in their grace, the new one waits until the first grace ends.
//! A connection with an open stream is never closed to make room: a request in progress is
//! bounded by the server's own deadlines instead (the coordinator's request body deadline).
//!
//! Admission is in arrival order: one accept loop admits one connection at a time, and while
//! it waits for room the later ones wait in the kernel's backlog behind it, so a client that
//! reconnects at once after being cut goes to the back. A peer past its cap is refused without
//! waiting, so its flood costs the others one accept each.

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

/// Length of the HTTP/2 client preface; a connection that has sent it has begun to speak.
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
    /// Most connections of one IP address that have not authenticated.
    pub max_connections_per_peer: usize,
    /// Places that only authenticated connections may take; at most half of
    /// [`Limits::max_connections`] is kept, so that a new client always has a place to
    /// authenticate in.
    pub reserved_connections: usize,
    /// A new connection that has not begun its first request is never closed to make room
    /// for this long after it was accepted: the time it has to send that request (the
    /// server's request body deadline).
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

    /// When its first-request grace ends, if it has not begun a request and the grace has not
    /// ended by `now`: until then it is never closed to make room.
    fn protected_until(&self, grace: Duration, now: Instant) -> Option<Instant> {
        let until = self.accepted + grace;
        (!self.served.load(Ordering::SeqCst) && now < until).then_some(until)
    }
}

/// The open connections of one listener, by remote address.
#[derive(Debug)]
struct Registry {
    name: &'static str,
    limits: Limits,
    fairness: Fairness,
    next_id: AtomicU64,
    open: Mutex<HashMap<SocketAddr, Arc<Conn>>>,
    /// Told whenever a connection's last stream ends, a connection authenticates or one is
    /// removed: a new connection waiting for room (see [`Registry::admit`] and
    /// [`Registry::place_for`]) looks again.
    changed: Arc<Notify>,
}

impl Registry {
    fn new(name: &'static str, limits: Limits, fairness: Fairness) -> Self {
        Registry {
            name,
            limits,
            fairness,
            next_id: AtomicU64::new(0),
            open: Mutex::new(HashMap::new()),
            changed: Arc::new(Notify::new()),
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

    /// Closes the oldest idle connection that `which` selects: anonymous ones first and, with
    /// [`Victims::AnyIdle`], authenticated ones when no anonymous one is idle; false if none.
    fn evict_oldest(
        &self,
        open: &mut HashMap<SocketAddr, Arc<Conn>>,
        which: impl Fn(&Conn) -> bool,
        victims: Victims,
        why: &'static str,
    ) -> bool {
        let (grace, now) = (self.fairness.first_request_grace, Instant::now());
        let victim = open
            .iter()
            .filter(|(_, c)| c.idle() && which(c) && (victims == Victims::AnyIdle || !c.is_authenticated()))
            // A connection that has not yet had the time to send its first request is not idle
            // but new: closing it failed 8-20% of the calls of clients that connected during a
            // flood, between their connect and their request.
            .filter(|(_, c)| c.protected_until(grace, now).is_none())
            // `false` (anonymous) sorts before `true`, then the oldest first.
            .min_by_key(|(_, c)| (c.is_authenticated(), c.id))
            .map(|(a, _)| *a);
        let Some(addr) = victim else { return false };
        let conn = open.remove(&addr).expect("the victim was just found in the map");
        // Debug: a flood closes one per connection it opens.
        tracing::debug!(
            listener = self.name,
            peer = %addr,
            authenticated = conn.is_authenticated(),
            why,
            "closed an idle connection to make room"
        );
        conn.evicted.store(true, Ordering::SeqCst);
        conn.wake();
        true
    }

    /// Registers a new connection from `addr`, first making room under the per-peer cap and
    /// the anonymous share; `None`: no room can be made, refuse it. Where the only connections
    /// that could make room under the anonymous share are new ones still in their
    /// first-request grace, it waits until one of them may be closed (or closes, or
    /// authenticates), and the accept loop with it, so that later connections wait behind it
    /// in the kernel's backlog: admission stays in arrival order.
    async fn admit(&self, addr: SocketAddr) -> Option<Arc<Conn>> {
        loop {
            // Enabled before looking, so that a change in between is not missed.
            let changed = self.changed.notified();
            tokio::pin!(changed);
            changed.as_mut().enable();
            match self.try_admit(addr) {
                Admission::In(conn) => return Some(conn),
                Admission::Refused => return None,
                Admission::WaitUntil(t) => {
                    tokio::select! {
                        _ = changed => {}
                        _ = tokio::time::sleep_until(t) => {}
                    }
                }
            }
        }
    }

    /// One try of [`Registry::admit`].
    fn try_admit(&self, addr: SocketAddr) -> Admission {
        let mut open = self.lock();
        let ip = addr.ip();
        // Every connection of the peer counts, authenticated ones too: a client holding the
        // token once kept every place with stalled requests, and one reconnecting at once was
        // let in again each time one was cut, so that a fresh client waited 7-9 s.
        let of_peer = open.values().filter(|c| c.peer == ip).count();
        if of_peer >= self.fairness.max_connections_per_peer.max(1)
            && !self.evict_oldest(&mut open, |c| c.peer == ip, Victims::AnyIdle, "per-peer connection cap")
        {
            tracing::warn!(listener = self.name, peer = %addr, "connection refused: the peer holds its share of connections");
            return Admission::Refused;
        }
        let all = open.values().filter(|c| !c.is_authenticated()).count();
        if all >= self.anonymous_share()
            && !self.evict_oldest(&mut open, |_| true, Victims::Anonymous, "places kept for authenticated clients")
        {
            let now = Instant::now();
            let grace = self.fairness.first_request_grace;
            let fresh = open
                .values()
                .filter(|c| !c.is_authenticated() && c.idle())
                .filter_map(|c| c.protected_until(grace, now))
                .min();
            if let Some(t) = fresh {
                return Admission::WaitUntil(t);
            }
            tracing::warn!(listener = self.name, peer = %addr, "connection refused: every anonymous place is busy");
            return Admission::Refused;
        }
        let conn = Arc::new(Conn {
            id: self.next_id.fetch_add(1, Ordering::SeqCst),
            peer: ip,
            accepted: Instant::now(),
            served: AtomicBool::new(false),
            streams: AtomicUsize::new(0),
            authenticated: AtomicBool::new(false),
            evicted: AtomicBool::new(false),
            idle_since: Mutex::new(Instant::now()),
            reader: Mutex::new(None),
            changed: self.changed.clone(),
        });
        open.insert(addr, conn.clone());
        Admission::In(conn)
    }

    /// A place under [`Limits::max_connections`] for `newcomer`, admitted and waiting: a free
    /// one, or the one of the oldest idle connection (anonymous first, then authenticated),
    /// closed for it. While every other connection has an open stream it waits for one to close
    /// or to become idle.
    async fn place_for(&self, newcomer: &Conn, places: &Arc<Semaphore>) -> OwnedSemaphorePermit {
        let mut warned = false;
        loop {
            if let Ok(p) = places.clone().try_acquire_owned() {
                return p;
            }
            // Enabled before looking, so that a stream that ends in between is not missed.
            let changed = self.changed.notified();
            tokio::pin!(changed);
            changed.as_mut().enable();
            let others = |c: &Conn| c.id != newcomer.id;
            if self.evict_oldest(&mut self.lock(), others, Victims::AnyIdle, "connection limit reached") {
                // The closed connection gives its place back once its task drops it.
                return places.clone().acquire_owned().await.expect("the semaphore is never closed");
            }
            if !warned {
                warned = true;
                tracing::warn!(
                    listener = self.name,
                    max_connections = self.limits.max_connections,
                    "connection limit reached and every connection has an open stream; \
                     the new connection waits until one closes or becomes idle"
                );
            }
            // A connection under its first-request grace may be closed once the grace ends.
            let now = Instant::now();
            let grace = self.fairness.first_request_grace;
            let next_grace_end = self
                .lock()
                .values()
                .filter(|c| c.id != newcomer.id && c.idle())
                .filter_map(|c| c.protected_until(grace, now))
                .min();
            let grace_ends = async {
                match next_grace_end {
                    Some(t) => tokio::time::sleep_until(t).await,
                    None => std::future::pending().await,
                }
            };
            tokio::select! {
                p = places.clone().acquire_owned() => return p.expect("the semaphore is never closed"),
                _ = changed => {}
                _ = grace_ends => {}
            }
        }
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

/// What [`Registry::try_admit`] found.
enum Admission {
    In(Arc<Conn>),
    Refused,
    /// No room now; a connection in its first-request grace may make room at this instant.
    WaitUntil(Instant),
}

/// Which idle connections [`Registry::evict_oldest`] may close.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Victims {
    /// Under the per-peer cap and the anonymous share, which count anonymous connections:
    /// closing an authenticated one would not bring the count down.
    Anonymous,
    /// Under [`Limits::max_connections`], which counts every connection.
    AnyIdle,
}

/// The connection a request came on, in the request's extensions (put there by
/// [`Connections::layer`]).
#[derive(Debug, Clone)]
pub struct Connection(Arc<Conn>);

impl Connection {
    /// The connection's client passed the token check: it may use the reserved places, and it
    /// is never closed to make room.
    pub fn authenticated(&self) {
        if !self.0.authenticated.swap(true, Ordering::SeqCst) {
            // It no longer counts against the anonymous share.
            self.0.changed.notify_waiters();
        }
    }

    /// An open stream: the connection is not idle until the returned guard is dropped.
    pub fn open_stream(&self) -> OpenStream {
        self.0.served.store(true, Ordering::SeqCst);
        self.0.streams.fetch_add(1, Ordering::SeqCst);
        OpenStream(self.0.clone())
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

/// One accepted connection: holds its place under [`Limits::max_connections`] until dropped,
/// and fails its reads if the peer has not spoken within the handshake timeout, or (under
/// [`Connections`]) has had no open stream for the idle timeout, or was closed to make room.
pub struct Guarded {
    inner: TcpStream,
    deadline: Option<Pin<Box<tokio::time::Sleep>>>,
    read: usize,
    tracked: Option<Tracked>,
    _permit: OwnedSemaphorePermit,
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
        let before = buf.filled().len();
        match Pin::new(&mut this.inner).poll_read(cx, buf) {
            Poll::Ready(r) => {
                this.read += buf.filled().len() - before;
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
                    Some(e) => Poll::Ready(Err(e)),
                    None => Poll::Pending,
                }
            }
        }
    }
}

impl AsyncWrite for Guarded {
    fn poll_write(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().inner).poll_write(cx, buf)
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().inner).poll_write_vectored(cx, bufs)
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
            // and makes room (see `Registry::place_for`): an idle connection is closed only
            // for a new one that is actually there.
            // Ok: the place taken; Err: the registry that makes one after the accept.
            let place = match &registry {
                Some(r) => Err(r.clone()),
                None => {
                    let permit = match places.clone().try_acquire_owned() {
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
                    };
                    Ok(permit)
                }
            };
            let next = tokio::select! {
                next = accepted.next() => next,
                _ = tx.closed() => return,
            };
            match next {
                None => return,
                Some(Ok(inner)) => {
                    let (permit, tracked) = match place {
                        Ok(permit) => (permit, None),
                        Err(r) => {
                            let Ok(addr) = inner.peer_addr() else { continue };
                            let admitted = tokio::select! {
                                c = r.admit(addr) => c,
                                _ = tx.closed() => return,
                            };
                            let Some(conn) = admitted else { continue };
                            let permit = tokio::select! {
                                p = r.place_for(&conn, &places) => p,
                                _ = tx.closed() => return,
                            };
                            let idle = Box::pin(tokio::time::sleep(r.fairness.idle_timeout));
                            (permit, Some(Tracked { conn, addr, registry: r, idle }))
                        }
                    };
                    let guarded = Guarded {
                        inner,
                        deadline: Some(Box::pin(tokio::time::sleep(limits.handshake_timeout))),
                        read: 0,
                        tracked,
                        _permit: permit,
                    };
                    if tx.send(Ok(guarded)).await.is_err() {
                        return;
                    }
                }
                Some(Err(e)) => {
                    tracing::warn!(listener = name, error = %e, "accept failed; retrying shortly");
                    tokio::time::sleep(ACCEPT_BACKOFF).await;
                }
            }
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(rx)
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
/// health watch excepted, see [`HEALTH_WATCH_PATH`]).
#[derive(Debug, Clone)]
pub struct Streams<S> {
    inner: S,
    registry: Arc<Registry>,
}

type HttpRequest<B> = tonic::codegen::http::Request<B>;
type HttpResponse<B> = tonic::codegen::http::Response<B>;

impl<S, B, R> tonic::codegen::Service<HttpRequest<B>> for Streams<S>
where
    S: tonic::codegen::Service<HttpRequest<B>, Response = HttpResponse<R>>,
    S::Future: Send + 'static,
{
    type Response = HttpResponse<StreamBody<R>>;
    type Error = S::Error;
    type Future = Pin<Box<dyn std::future::Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: HttpRequest<B>) -> Self::Future {
        let remote = req.extensions().get::<TcpConnectInfo>().and_then(|i| i.remote_addr());
        let conn = remote.and_then(|a| self.registry.lock().get(&a).cloned()).map(Connection);
        // A health watch needs no token and never ends by itself: counted as use, 32 of them
        // per peer held every place anonymous clients may take, and the job API and health
        // checks were refused behind them. It does not count as use, so a connection whose
        // only open streams are watches is idle: it is closed after the idle timeout (the
        // watcher reconnects and is told the current status at once) or to make room.
        let open = conn.as_ref().filter(|_| req.uri().path() != HEALTH_WATCH_PATH).map(Connection::open_stream);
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
/// that says which limit and that the whole request was refused ([`too_large_message`]).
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
            Admission::Refused | Admission::WaitUntil(_) => None,
        }
    }

    fn addr(host: u8, port: u16) -> SocketAddr {
        SocketAddr::from(([127, 0, 0, host], port))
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
        // An idle one of the peer's own, authenticated or not, makes room for its new one.
        drop(a_busy);
        assert!(admit(&r, addr(1, 4)).is_some());
        assert!(a.evicted.load(Ordering::SeqCst) && !b.evicted.load(Ordering::SeqCst));
    }

    /// Fresh connections of clients that connected during a flood were closed to make room
    /// before they had sent their first request; none is now, until its grace ends.
    #[tokio::test]
    async fn a_new_connection_is_not_closed_before_it_could_send_its_first_request() {
        let grace = Duration::from_millis(300);
        let r = registry_with_grace(100, 2, 0, grace);
        let fresh = admit(&r, addr(1, 1)).unwrap();
        let served = admit(&r, addr(1, 2)).unwrap();
        // `served` made a request, which has ended: it is idle, and it has had its chance.
        drop(Connection(served.clone()).open_stream());
        assert!(admit(&r, addr(1, 3)).is_some());
        assert!(served.evicted.load(Ordering::SeqCst), "an idle connection that made its request makes room");
        assert!(!fresh.evicted.load(Ordering::SeqCst), "the fresh one is kept though it is older");
        assert!(admit(&r, addr(1, 4)).is_none(), "with only fresh ones left, the newcomer is refused");
        assert!(!fresh.evicted.load(Ordering::SeqCst));
        // Past max_connections too: a waiting newcomer takes a fresh one's place only once
        // its grace has ended.
        // (Two places for anonymous connections in the registry, so that the newcomer is
        // admitted; one place under the limit, which the fresh one holds.)
        let r = registry_with_grace(2, 100, 0, grace);
        let places = Arc::new(Semaphore::new(1));
        let fresh = admit(&r, addr(1, 1)).unwrap();
        let fresh_place = places.clone().try_acquire_owned().unwrap();
        let newcomer = admit(&r, addr(2, 1)).unwrap();
        let place = r.place_for(&newcomer, &places);
        tokio::pin!(place);
        assert!(tokio::time::timeout(grace / 3, place.as_mut()).await.is_err(), "the fresh one keeps its place");
        assert!(!fresh.evicted.load(Ordering::SeqCst));
        // After its grace the fresh one is closed (the test drops its place, as its task would).
        let closed = tokio::time::timeout(Duration::from_secs(10), async {
            while !fresh.evicted.load(Ordering::SeqCst) {
                tokio::select! {
                    _ = place.as_mut() => panic!("a place appeared while the fresh one held it"),
                    _ = tokio::time::sleep(Duration::from_millis(20)) => {}
                }
            }
        })
        .await;
        assert!(closed.is_ok(), "the fresh connection was not closed after its grace");
        drop(fresh_place);
        let _place = tokio::time::timeout(Duration::from_secs(5), place).await.expect("its place goes to the newcomer");
        // Under the anonymous share (one place here) a newcomer waits for the fresh one's
        // grace too, rather than close it or be refused; it is let in once the grace ends.
        let r = registry_with_grace(2, 100, 1, grace);
        let fresh = admit(&r, addr(1, 1)).unwrap();
        assert!(matches!(r.try_admit(addr(2, 1)), Admission::WaitUntil(_)));
        let started = Instant::now();
        let newcomer = tokio::time::timeout(Duration::from_secs(10), r.admit(addr(2, 1))).await;
        assert!(newcomer.expect("admitted once the grace ended").is_some());
        assert!(started.elapsed() >= grace / 2 && fresh.evicted.load(Ordering::SeqCst));
        // A fresh connection that authenticates leaves the anonymous share at once.
        let r = registry_with_grace(2, 100, 1, Duration::from_secs(3600));
        let fresh = admit(&r, addr(1, 1)).unwrap();
        let waiting = r.admit(addr(2, 1));
        tokio::pin!(waiting);
        assert!(tokio::time::timeout(grace / 3, waiting.as_mut()).await.is_err());
        Connection(fresh.clone()).authenticated();
        let newcomer = tokio::time::timeout(Duration::from_secs(5), waiting).await;
        assert!(newcomer.expect("admitted once the fresh one authenticated").is_some());
        assert!(!fresh.evicted.load(Ordering::SeqCst));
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
        let evict = || r.evict_oldest(&mut r.lock(), |c| c.id != newcomer.id, Victims::AnyIdle, "test");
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
        let places = Arc::new(Semaphore::new(2));
        let a = admit(&r, addr(1, 1)).unwrap();
        let a_place = places.clone().try_acquire_owned().unwrap();
        let b = admit(&r, addr(2, 1)).unwrap();
        let _b_place = places.clone().try_acquire_owned().unwrap();
        Connection(a.clone()).authenticated();
        Connection(b.clone()).authenticated();
        let a_stream = Connection(a.clone()).open_stream();
        let _b_stream = Connection(b.clone()).open_stream();
        let newcomer = admit(&r, addr(3, 1)).unwrap();
        let place = r.place_for(&newcomer, &places);
        tokio::pin!(place);
        let short = Duration::from_millis(50);
        assert!(tokio::time::timeout(short, place.as_mut()).await.is_err(), "every other connection is busy");
        drop(a_stream);
        assert!(tokio::time::timeout(short, place.as_mut()).await.is_err(), "the place is back once a is dropped");
        assert!(a.evicted.load(Ordering::SeqCst) && !b.evicted.load(Ordering::SeqCst));
        drop(a_place);
        let _place = tokio::time::timeout(Duration::from_secs(5), place).await.expect("a's place goes to the newcomer");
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
