//! A streamed request whose messages are malformed ends its call with an error, not `OK`.
//!
//! Why: tonic's gRPC reflection service reads its request stream until the first message that
//! does not decode (or a body cut off inside a frame, or a compressed flag it cannot read) and
//! then ends its answer as if the client had finished: garbage sent to
//! `ServerReflectionInfo` was answered `OK` with no messages, a wrong success. The service's own
//! code cannot be told otherwise, so [`StreamedRequestsLayer`] follows the request's frames on
//! the way in, checks each whole message with the service's own decoder, and if one was
//! malformed puts the status tonic's decoder would have given (`InvalidArgument`, or
//! `Internal` for a compressed flag without `grpc-encoding`, as the gRPC spec says) into the
//! answer's trailers in place of `OK`. Answers already sent stay sent; the status says the
//! stream did not end well.

use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};

use http_body::{Frame, SizeHint};
use tonic::codegen::Bytes;
use tonic::codegen::http::{HeaderMap, HeaderValue, Request, Response};

/// Whether a message payload decodes as the request type of a call.
pub type Check = fn(&[u8]) -> bool;

/// Length of a gRPC message's frame header: a compressed flag and a 4-byte length.
const FRAME_HEADER: usize = 5;
/// The largest message followed whole: tonic's default decoding limit (4 MiB), which the
/// reflection services keep; a longer one is refused by tonic's decoder itself.
const MAX_MESSAGE: usize = 4 << 20;

/// Puts [`StreamedRequests`] around a server's routes, for the calls of the paths it names.
#[derive(Debug, Clone, Default)]
pub struct StreamedRequestsLayer {
    checked: &'static [(&'static str, Check)],
}

impl StreamedRequestsLayer {
    /// Follows the request streams of these paths (`/package.Service/Method`), each message
    /// checked by its [`Check`].
    pub fn new(checked: &'static [(&'static str, Check)]) -> Self {
        StreamedRequestsLayer { checked }
    }
}

impl<S> tower_layer::Layer<S> for StreamedRequestsLayer {
    type Service = StreamedRequests<S>;

    fn layer(&self, inner: S) -> StreamedRequests<S> {
        StreamedRequests { inner, checked: self.checked }
    }
}

/// Ends a call whose request stream held a malformed message with that fault's status (see the
/// module documentation).
#[derive(Debug, Clone)]
pub struct StreamedRequests<S> {
    inner: S,
    checked: &'static [(&'static str, Check)],
}

/// What was wrong with a request stream: the status code (as `grpc-status` text) and message.
type Fault = Arc<Mutex<Option<(&'static str, &'static str)>>>;

impl<S> tonic::codegen::Service<Request<tonic::body::Body>> for StreamedRequests<S>
where
    S: tonic::codegen::Service<Request<tonic::body::Body>, Response = Response<tonic::body::Body>>,
    S::Future: Send + 'static,
{
    type Response = Response<tonic::body::Body>;
    type Error = S::Error;
    type Future = Pin<Box<dyn std::future::Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: Request<tonic::body::Body>) -> Self::Future {
        let Some(&(_, check)) = self.checked.iter().find(|(path, _)| *path == req.uri().path()) else {
            return Box::pin(self.inner.call(req));
        };
        let fault = Fault::default();
        let seen = fault.clone();
        let req =
            req.map(|body| tonic::body::Body::new(Followed { body, messages: Messages::default(), check, fault }));
        let fut = self.inner.call(req);
        Box::pin(async move {
            let res = fut.await?;
            Ok(res.map(|body| tonic::body::Body::new(Answered { body, fault: seen })))
        })
    }
}

/// Where a request stream is in its gRPC frames.
#[derive(Debug, Default)]
struct Messages {
    header: [u8; FRAME_HEADER],
    header_seen: usize,
    /// The current message's payload so far, and how much of it is still to come.
    payload: Vec<u8>,
    payload_left: usize,
    /// The current message is too long to follow and is skipped (tonic's decoder refuses it).
    skipping: bool,
}

impl Messages {
    /// Follows `data`; the first fault found in it, if any.
    fn follow(&mut self, mut data: &[u8], check: Check) -> Option<(&'static str, &'static str)> {
        while !data.is_empty() {
            if self.payload_left == 0 {
                let n = data.len().min(FRAME_HEADER - self.header_seen);
                self.header[self.header_seen..self.header_seen + n].copy_from_slice(&data[..n]);
                self.header_seen += n;
                data = &data[n..];
                if self.header_seen < FRAME_HEADER {
                    return None;
                }
                self.header_seen = 0;
                let [flag, len @ ..] = self.header;
                match flag {
                    0 => {}
                    1 => {
                        return Some((
                            "13",
                            "protocol error: received message with compressed-flag but no grpc-encoding",
                        ));
                    }
                    _ => return Some(("3", "protocol error: received message with invalid compression flag")),
                }
                let len = usize::try_from(u32::from_be_bytes(len)).unwrap_or(usize::MAX);
                self.skipping = len > MAX_MESSAGE;
                self.payload.clear();
                self.payload_left = len;
                if len == 0 && !check(&[]) {
                    return Some(("3", "request: a message of the stream does not decode"));
                }
                continue;
            }
            let n = data.len().min(self.payload_left);
            if !self.skipping {
                self.payload.extend_from_slice(&data[..n]);
            }
            self.payload_left -= n;
            data = &data[n..];
            if self.payload_left == 0 && !self.skipping && !check(&self.payload) {
                return Some(("3", "request: a message of the stream does not decode"));
            }
        }
        None
    }

    /// The fault of a stream that ends here, if it ends inside a message.
    fn end(&self) -> Option<(&'static str, &'static str)> {
        (self.header_seen > 0 || self.payload_left > 0)
            .then_some(("3", "request: the stream ended inside a message (Unexpected EOF decoding stream)"))
    }
}

/// A request body that records the first fault of its messages.
struct Followed {
    body: tonic::body::Body,
    messages: Messages,
    check: Check,
    fault: Fault,
}

impl Followed {
    fn record(&self, fault: Option<(&'static str, &'static str)>) {
        if let Some(f) = fault {
            self.fault.lock().unwrap_or_else(|p| p.into_inner()).get_or_insert(f);
        }
    }
}

impl http_body::Body for Followed {
    type Data = Bytes;
    type Error = tonic::Status;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, tonic::Status>>> {
        let polled = Pin::new(&mut self.body).poll_frame(cx);
        match &polled {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(data) = frame.data_ref() {
                    let data = data.clone();
                    let check = self.check;
                    let fault = self.messages.follow(&data, check);
                    self.record(fault);
                }
            }
            Poll::Ready(None) => {
                let fault = self.messages.end();
                self.record(fault);
            }
            _ => {}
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

/// An answer whose `OK` trailers become the request's fault, if it had one.
struct Answered {
    body: tonic::body::Body,
    fault: Fault,
}

/// `trailers` with `fault` in place of an `OK` status; other statuses are left as they are.
fn with_fault(trailers: &mut HeaderMap, fault: (&'static str, &'static str)) {
    if trailers.get("grpc-status").is_some_and(|s| s.as_bytes() == b"0") {
        trailers.insert("grpc-status", HeaderValue::from_static(fault.0));
        trailers.insert("grpc-message", HeaderValue::from_static(fault.1));
    }
}

impl http_body::Body for Answered {
    type Data = Bytes;
    type Error = tonic::Status;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, tonic::Status>>> {
        let polled = Pin::new(&mut self.body).poll_frame(cx);
        let Poll::Ready(Some(Ok(frame))) = polled else {
            return polled;
        };
        let fault = *self.fault.lock().unwrap_or_else(|p| p.into_inner());
        match (frame.into_trailers(), fault) {
            (Ok(mut trailers), Some(fault)) => {
                with_fault(&mut trailers, fault);
                Poll::Ready(Some(Ok(Frame::trailers(trailers))))
            }
            (Ok(trailers), None) => Poll::Ready(Some(Ok(Frame::trailers(trailers)))),
            (Err(frame), _) => Poll::Ready(Some(Ok(frame))),
        }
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

    /// A stand-in decoder: a payload decodes when it is all `b'a'`.
    fn all_a(payload: &[u8]) -> bool {
        payload.iter().all(|b| *b == b'a')
    }

    fn follow_cut(body: &[u8], cut: usize) -> Option<(&'static str, &'static str)> {
        let mut m = Messages::default();
        let (a, b) = body.split_at(cut);
        m.follow(a, all_a).or_else(|| m.follow(b, all_a)).or_else(|| m.end())
    }

    #[test]
    fn a_malformed_message_is_found_however_the_stream_is_cut() {
        let good = [0, 0, 0, 0, 2, b'a', b'a', 0, 0, 0, 0, 0];
        let garbage = [0, 0, 0, 0, 2, b'a', b'a', 0, 0, 0, 0, 1, b'z'];
        let truncated = [0, 0, 0, 0, 9, b'a', b'a'];
        let compressed = [1, 0, 0, 0, 1, b'a'];
        let bad_flag = [7, 0, 0, 0, 1, b'a'];
        for cut in 0..=good.len() {
            assert_eq!(follow_cut(&good, cut), None, "cut at {cut}");
        }
        for cut in 0..=garbage.len() {
            assert_eq!(follow_cut(&garbage, cut).map(|f| f.0), Some("3"), "cut at {cut}");
        }
        for cut in 0..=truncated.len() {
            assert_eq!(follow_cut(&truncated, cut).map(|f| f.0), Some("3"), "cut at {cut}");
        }
        assert_eq!(follow_cut(&compressed, 0).map(|f| f.0), Some("13"), "the gRPC spec's Internal");
        assert_eq!(follow_cut(&bad_flag, 0).map(|f| f.0), Some("3"));
        assert_eq!(follow_cut(&good[..3], 3).map(|f| f.0), Some("3"), "a stream cut inside a frame header");
        assert_eq!(follow_cut(&[], 0), None, "an empty stream is a stream of no messages");
    }

    #[test]
    fn only_an_ok_status_is_replaced() {
        let mut ok = HeaderMap::new();
        ok.insert("grpc-status", HeaderValue::from_static("0"));
        with_fault(&mut ok, ("3", "bad"));
        assert_eq!(ok.get("grpc-status").unwrap(), "3");
        assert_eq!(ok.get("grpc-message").unwrap(), "bad");
        let mut not_found = HeaderMap::new();
        not_found.insert("grpc-status", HeaderValue::from_static("5"));
        with_fault(&mut not_found, ("3", "bad"));
        assert_eq!(not_found.get("grpc-status").unwrap(), "5", "the service's own error stays");
    }
}
