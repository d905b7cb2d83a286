//! A deadline for a request body to arrive whole.
//!
//! Why: a client that sends a call's headers and part of its body, then nothing, holds the
//! stream open, and its connection counts as busy, so it is never closed to make room (see
//! [`crate::listen`]). A server-wide request timeout does not bound that: tonic's
//! (`Server::timeout`) starts only once a call is past the per-connection concurrency limit, so
//! the streams queued behind that limit wait with no deadline at all, and when it fires the
//! stream is answered `Cancelled` only after as long as a slow handler may take (30 s in the
//! coordinator). [`BodyDeadlineLayer`] bounds the body alone, from when the server starts
//! serving the call until its end of stream: a body that has not arrived whole by then fails
//! the call with `DeadlineExceeded` (not `Cancelled`, which tonic's decoder reads as a clean
//! end of the request), the stream ends and its connection becomes idle.
//!
//! A client-streaming call may keep its request stream open between messages; a server
//! whose streams must outlive the deadline leaves their paths out
//! ([`BodyDeadlineLayer::except`]). The coordinator leaves out none: gRPC reflection's
//! `ServerReflectionInfo` is the only one it answers, `grpcurl` ends it within milliseconds,
//! and one left open was an open stream, so its connection was never idle and never made
//! room.

use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use http_body::{Frame, SizeHint};
use tonic::codegen::Bytes;
use tonic::codegen::http::{Request, Response};

/// Puts [`BodyDeadline`] around a server's routes.
#[derive(Debug, Clone)]
pub struct BodyDeadlineLayer {
    deadline: Duration,
    except: &'static [&'static str],
}

impl BodyDeadlineLayer {
    /// Every request body must arrive whole within `deadline` of the call's start.
    pub fn new(deadline: Duration) -> Self {
        BodyDeadlineLayer { deadline, except: &[] }
    }

    /// Leaves the calls of these paths (`/package.Service/Method`) unbounded: the client-streaming
    /// ones, whose request stream stays open by design.
    pub fn except(mut self, paths: &'static [&'static str]) -> Self {
        self.except = paths;
        self
    }
}

impl<S> tower_layer::Layer<S> for BodyDeadlineLayer {
    type Service = BodyDeadline<S>;

    fn layer(&self, inner: S) -> BodyDeadline<S> {
        BodyDeadline { inner, deadline: self.deadline, except: self.except }
    }
}

/// Fails a request body that has not ended within its deadline (see the module documentation).
#[derive(Debug, Clone)]
pub struct BodyDeadline<S> {
    inner: S,
    deadline: Duration,
    except: &'static [&'static str],
}

impl<S, R> tonic::codegen::Service<Request<tonic::body::Body>> for BodyDeadline<S>
where
    S: tonic::codegen::Service<Request<tonic::body::Body>, Response = Response<R>>,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = S::Future;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: Request<tonic::body::Body>) -> S::Future {
        if self.except.contains(&req.uri().path()) {
            return self.inner.call(req);
        }
        let deadline = self.deadline;
        let req = req.map(|body| {
            tonic::body::Body::new(TimedBody { body, sleep: Box::pin(tokio::time::sleep(deadline)), deadline })
        });
        self.inner.call(req)
    }
}

/// A request body that fails with `DeadlineExceeded` if it has not ended when `sleep` does.
struct TimedBody {
    body: tonic::body::Body,
    sleep: Pin<Box<tokio::time::Sleep>>,
    deadline: Duration,
}

impl http_body::Body for TimedBody {
    type Data = Bytes;
    type Error = tonic::Status;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, tonic::Status>>> {
        if let Poll::Ready(frame) = Pin::new(&mut self.body).poll_frame(cx) {
            return Poll::Ready(frame);
        }
        if self.sleep.as_mut().poll(cx).is_pending() {
            return Poll::Pending;
        }
        let ms = self.deadline.as_millis();
        tracing::warn!(deadline_ms = ms, "request refused: its body did not arrive whole within the deadline");
        Poll::Ready(Some(Err(tonic::Status::deadline_exceeded(format!(
            "the request body did not arrive whole within {ms} ms (the server's request body deadline)"
        )))))
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.body.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use http_body::Body as _;

    /// A body that sends `first` and then nothing, as a stalled client does.
    struct Stalled(Option<Bytes>);

    impl http_body::Body for Stalled {
        type Data = Bytes;
        type Error = tonic::Status;

        fn poll_frame(
            mut self: Pin<&mut Self>,
            _: &mut Context<'_>,
        ) -> Poll<Option<Result<Frame<Bytes>, tonic::Status>>> {
            match self.0.take() {
                Some(b) => Poll::Ready(Some(Ok(Frame::data(b)))),
                None => Poll::Pending,
            }
        }
    }

    fn timed(body: tonic::body::Body, deadline: Duration) -> TimedBody {
        TimedBody { body, sleep: Box::pin(tokio::time::sleep(deadline)), deadline }
    }

    async fn next(body: &mut TimedBody) -> Option<Result<Frame<Bytes>, tonic::Status>> {
        std::future::poll_fn(|cx| Pin::new(&mut *body).poll_frame(cx)).await
    }

    #[tokio::test]
    async fn a_stalled_body_fails_at_its_deadline_and_a_whole_one_does_not() {
        let stalled = tonic::body::Body::new(Stalled(Some(Bytes::from_static(b"\0\0\0\0\x64ab"))));
        let mut body = timed(stalled, Duration::from_millis(50));
        assert!(next(&mut body).await.unwrap().unwrap().is_data(), "what did arrive is passed on");
        let status = next(&mut body).await.unwrap().unwrap_err();
        assert_eq!(status.code(), tonic::Code::DeadlineExceeded);
        assert!(status.message().contains("within 50 ms"), "{}", status.message());

        let mut whole = timed(tonic::body::Body::new(String::from("whole")), Duration::from_millis(50));
        assert!(next(&mut whole).await.unwrap().unwrap().is_data());
        assert!(next(&mut whole).await.is_none());
        tokio::time::sleep(Duration::from_millis(100)).await;
        assert!(next(&mut whole).await.is_none(), "an ended body stays ended past the deadline");
    }
}
