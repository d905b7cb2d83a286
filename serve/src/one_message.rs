//! A call whose request is one message carries exactly one.
//!
//! Why: tonic serves a unary (or server-streaming) call from the first message of its request
//! body and reads past the rest without a word, so a SubmitJob whose body held two jobs was
//! answered as if it held the first alone: the client's second request vanished. The gRPC spec
//! says a unary request is one message; [`OneMessageLayer`] fails a body that starts a second
//! one with `InvalidArgument`, which tonic answers as the call's status. Calls whose request is
//! a stream of messages by design (gRPC reflection's) are left out by path
//! ([`OneMessageLayer::except`]).

use std::pin::Pin;
use std::task::{Context, Poll};

use http_body::{Frame, SizeHint};
use tonic::codegen::Bytes;
use tonic::codegen::http::{Request, Response};

/// Length of a gRPC message's frame header: a compressed flag and a 4-byte length.
const FRAME_HEADER: usize = 5;

/// Puts [`OneMessage`] around a server's routes.
#[derive(Debug, Clone, Default)]
pub struct OneMessageLayer {
    except: &'static [&'static str],
}

impl OneMessageLayer {
    pub fn new() -> Self {
        OneMessageLayer::default()
    }

    /// Leaves the calls of these paths (`/package.Service/Method`) alone: the ones whose request
    /// is a stream of messages.
    pub fn except(mut self, paths: &'static [&'static str]) -> Self {
        self.except = paths;
        self
    }
}

impl<S> tower_layer::Layer<S> for OneMessageLayer {
    type Service = OneMessage<S>;

    fn layer(&self, inner: S) -> OneMessage<S> {
        OneMessage { inner, except: self.except }
    }
}

/// Fails a request body that holds more than one gRPC message (see the module documentation).
#[derive(Debug, Clone)]
pub struct OneMessage<S> {
    inner: S,
    except: &'static [&'static str],
}

impl<S, R> tonic::codegen::Service<Request<tonic::body::Body>> for OneMessage<S>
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
        self.inner.call(req.map(|body| tonic::body::Body::new(Counted { body, frames: Frames::default() })))
    }
}

/// Where a body is in its gRPC frames.
#[derive(Debug, Default)]
struct Frames {
    /// Messages begun (their first header byte seen).
    begun: u32,
    /// The header of the message being read, as far as it has arrived.
    header: [u8; FRAME_HEADER],
    header_seen: usize,
    /// Bytes of the current message's payload still to come.
    payload_left: u64,
}

impl Frames {
    /// Follows `data`; false once a second message begins.
    fn follow(&mut self, mut data: &[u8]) -> bool {
        while !data.is_empty() {
            if self.payload_left > 0 {
                let n = data.len().min(usize::try_from(self.payload_left).unwrap_or(usize::MAX));
                self.payload_left -= n as u64;
                data = &data[n..];
                continue;
            }
            if self.header_seen == 0 {
                self.begun += 1;
                if self.begun > 1 {
                    return false;
                }
            }
            let n = data.len().min(FRAME_HEADER - self.header_seen);
            self.header[self.header_seen..self.header_seen + n].copy_from_slice(&data[..n]);
            self.header_seen += n;
            data = &data[n..];
            if self.header_seen == FRAME_HEADER {
                let [_, len @ ..] = self.header;
                self.payload_left = u64::from(u32::from_be_bytes(len));
                self.header_seen = 0;
            }
        }
        true
    }
}

/// A request body that fails with `InvalidArgument` where a second message begins.
struct Counted {
    body: tonic::body::Body,
    frames: Frames,
}

impl http_body::Body for Counted {
    type Data = Bytes;
    type Error = tonic::Status;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, tonic::Status>>> {
        let polled = Pin::new(&mut self.body).poll_frame(cx);
        if let Poll::Ready(Some(Ok(frame))) = &polled
            && let Some(data) = frame.data_ref()
        {
            let data = data.clone();
            if !self.frames.follow(&data) {
                return Poll::Ready(Some(Err(tonic::Status::invalid_argument(
                    "request: holds more than one message; this call takes exactly one",
                ))));
            }
        }
        polled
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

    #[test]
    fn a_second_message_is_found_however_the_body_is_cut() {
        // Two messages: 3 payload bytes, then 1.
        let body = [0, 0, 0, 0, 3, b'a', b'b', b'c', 0, 0, 0, 0, 1, b'd'];
        for cut in 0..body.len() {
            let mut f = Frames::default();
            let (a, b) = body.split_at(cut);
            assert!(!(f.follow(a) && f.follow(b)), "cut at {cut}: the second message went unseen");
        }
        // One message, in any pieces, and an empty body are fine.
        for cut in 0..8 {
            let mut f = Frames::default();
            let (a, b) = body[..8].split_at(cut);
            assert!(f.follow(a) && f.follow(b), "cut at {cut}");
        }
        assert!(Frames::default().follow(&[]));
        // An empty message followed by another is two messages.
        assert!(!Frames::default().follow(&[0, 0, 0, 0, 0, 0, 0, 0, 0, 0]));
    }
}
