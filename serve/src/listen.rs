//! Listener hardening: a bounded number of connections, a deadline for a connection's first
//! bytes, TCP keepalive, and accept errors that back off instead of spinning.
//!
//! Why: connections that never speak were never closed and needed no token; 300 of them with a
//! descriptor limit of 256 made the coordinator stop answering, spin at 100% CPU on `accept`
//! (EMFILE, retried at once) and fail the running job (`Too many open files`). Now at most
//! `max_connections` are open at once (past it, new ones wait in the kernel's backlog and use
//! no descriptor of ours), a connection that has not sent the HTTP/2 preface within
//! `handshake_timeout` is closed, and a failed accept waits before the next try. Dead peers of
//! established connections are found by HTTP/2 and TCP keepalives (see `metahrl_coordinator::run`).

use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio_stream::StreamExt as _;
use tonic::transport::server::{Connected, TcpConnectInfo, TcpIncoming};

/// Length of the HTTP/2 client preface; a connection that has sent it has begun to speak.
const PREFACE_LEN: usize = 24;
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

/// One accepted connection: holds its place under [`Limits::max_connections`] until dropped,
/// and fails its reads if the peer has not spoken within the handshake timeout.
pub struct Guarded {
    inner: TcpStream,
    deadline: Option<Pin<Box<tokio::time::Sleep>>>,
    read: usize,
    _permit: OwnedSemaphorePermit,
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
                Poll::Pending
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

/// The connections of `listener` under `limits`, for `serve_with_incoming_shutdown`. The
/// accept loop ends (and closes the listener) when the stream is dropped.
pub fn incoming(
    listener: TcpListener,
    limits: Limits,
    name: &'static str,
) -> tokio_stream::wrappers::ReceiverStream<Result<Guarded, io::Error>> {
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let places = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    tokio::spawn(async move {
        let mut accepted =
            TcpIncoming::from(listener).with_nodelay(Some(true)).with_keepalive(Some(limits.tcp_keepalive));
        loop {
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
            let next = tokio::select! {
                next = accepted.next() => next,
                _ = tx.closed() => return,
            };
            match next {
                None => return,
                Some(Ok(inner)) => {
                    let guarded = Guarded {
                        inner,
                        deadline: Some(Box::pin(tokio::time::sleep(limits.handshake_timeout))),
                        read: 0,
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

/// tonic answers a request body that is not valid protobuf with `Internal`; it is the
/// client's error, so the job API says `InvalidArgument` (the message stays tonic's).
#[derive(Debug, Clone)]
pub struct DecodeErrorsAreInvalid<S>(pub S);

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
            // prost's DecodeError text, percent-encoded by tonic in grpc-message.
            let decode_error = headers.get("grpc-message").is_some_and(|m| {
                m.as_bytes().starts_with(b"failed to decode") || m.as_bytes().starts_with(b"failed%20to%20decode")
            });
            if decode_error && headers.get("grpc-status").is_some_and(|s| s.as_bytes() == b"13") {
                headers.insert("grpc-status", tonic::codegen::http::HeaderValue::from_static("3"));
            }
            Ok(res)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
