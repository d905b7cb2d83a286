//! Requests that are not gRPC are refused before any service sees them.
//!
//! Why: the servers answered whatever came with any `content-type` (or none) as if it were
//! gRPC. The gRPC over HTTP/2 spec says a server should answer a request whose content-type does
//! not begin with `application/grpc` with HTTP 415 (Unsupported Media Type), which a gRPC client
//! reads as `Unknown` and another HTTP/2 client as what it is; [`GrpcOnlyLayer`] does.

use std::pin::Pin;
use std::task::{Context, Poll};

use tonic::codegen::http::{self, HeaderValue, Request, Response, StatusCode};

/// The media type of every gRPC request (`application/grpc`, `application/grpc+proto`, ...).
const GRPC: &[u8] = b"application/grpc";

/// Whether `value` is a gRPC content-type: `application/grpc` alone or followed by `+` (a
/// message encoding) or `;` (parameters), compared without regard to case as media types are.
fn is_grpc(value: &HeaderValue) -> bool {
    let v = value.as_bytes();
    v.len() >= GRPC.len()
        && v[..GRPC.len()].eq_ignore_ascii_case(GRPC)
        && matches!(v.get(GRPC.len()), None | Some(b'+' | b';'))
}

/// Puts [`GrpcOnly`] around a server's routes.
#[derive(Debug, Clone, Copy, Default)]
pub struct GrpcOnlyLayer;

impl<S> tower_layer::Layer<S> for GrpcOnlyLayer {
    type Service = GrpcOnly<S>;

    fn layer(&self, inner: S) -> GrpcOnly<S> {
        GrpcOnly { inner }
    }
}

/// Answers a request whose content-type is not gRPC with HTTP 415 (see the module
/// documentation) and passes the rest on.
#[derive(Debug, Clone)]
pub struct GrpcOnly<S> {
    inner: S,
}

impl<S, B> tonic::codegen::Service<Request<B>> for GrpcOnly<S>
where
    S: tonic::codegen::Service<Request<B>, Response = Response<tonic::body::Body>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
{
    type Response = Response<tonic::body::Body>;
    type Error = S::Error;
    type Future = Pin<Box<dyn std::future::Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: Request<B>) -> Self::Future {
        if req.headers().get(http::header::CONTENT_TYPE).is_some_and(is_grpc) {
            return Box::pin(self.inner.call(req));
        }
        let given =
            req.headers().get(http::header::CONTENT_TYPE).map(|v| String::from_utf8_lossy(v.as_bytes()).into_owned());
        tracing::debug!(path = req.uri().path(), content_type = ?given, "request refused: not gRPC");
        let mut res = Response::new(tonic::body::Body::new(String::from(
            "unsupported content-type: this server answers gRPC only (application/grpc)\n",
        )));
        *res.status_mut() = StatusCode::UNSUPPORTED_MEDIA_TYPE;
        res.headers_mut().insert(http::header::CONTENT_TYPE, HeaderValue::from_static("text/plain; charset=utf-8"));
        Box::pin(std::future::ready(Ok(res)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_content_types_are_told_from_others() {
        for ok in ["application/grpc", "application/grpc+proto", "application/grpc;charset=utf-8", "Application/GRPC"] {
            assert!(is_grpc(&HeaderValue::from_static(ok)), "{ok}");
        }
        for bad in ["application/json", "application/grpcx", "text/plain", "application/gr", ""] {
            assert!(!is_grpc(&HeaderValue::from_static(bad)), "{bad}");
        }
    }
}
