//! Requests that are not gRPC are refused before any service sees them.
//!
//! Why: the servers answered whatever came with any `content-type` (or none) as if it were
//! gRPC. The gRPC over HTTP/2 spec says a server should answer a request whose content-type does
//! not begin with `application/grpc` with HTTP 415 (Unsupported Media Type), which a gRPC client
//! reads as `Unknown` and another HTTP/2 client as what it is; [`GrpcOnlyLayer`] does.
//!
//! tonic routes by path alone, so a `GET`, `PUT`, `DELETE` or `HEAD` with a gRPC content-type
//! was served as the call it named: a `DELETE` of ListJobs answered `OK` with the jobs. Every
//! gRPC call is a `POST` (the spec's `:method POST`); any other method is HTTP 405 (Method Not
//! Allowed, with `Allow: POST`), checked before the content-type, as an HTTP server would. The
//! answer to a `HEAD` has no body: HTTP forbids one (RFC 9110, 9.3.2), and the server under
//! tonic does not remove it.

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
        if req.method() != http::Method::POST {
            tracing::debug!(path = req.uri().path(), method = %req.method(), "request refused: not a POST");
            let mut res = refusal(
                StatusCode::METHOD_NOT_ALLOWED,
                "method not allowed: this server answers gRPC only, whose calls are POST\n",
            );
            if req.method() == http::Method::HEAD {
                *res.body_mut() = tonic::body::Body::empty();
            }
            res.headers_mut().insert(http::header::ALLOW, HeaderValue::from_static("POST"));
            return Box::pin(std::future::ready(Ok(res)));
        }
        if req.headers().get(http::header::CONTENT_TYPE).is_some_and(is_grpc) {
            return Box::pin(self.inner.call(req));
        }
        let given =
            req.headers().get(http::header::CONTENT_TYPE).map(|v| String::from_utf8_lossy(v.as_bytes()).into_owned());
        tracing::debug!(path = req.uri().path(), content_type = ?given, "request refused: not gRPC");
        let res = refusal(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported content-type: this server answers gRPC only (application/grpc)\n",
        );
        Box::pin(std::future::ready(Ok(res)))
    }
}

/// An HTTP answer with `status` and `text` as its plain-text body.
fn refusal(status: StatusCode, text: &'static str) -> Response<tonic::body::Body> {
    let mut res = Response::new(tonic::body::Body::new(String::from(text)));
    *res.status_mut() = status;
    res.headers_mut().insert(http::header::CONTENT_TYPE, HeaderValue::from_static("text/plain; charset=utf-8"));
    res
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

    /// What the refusals are put in front of: answers every request 200.
    #[derive(Clone)]
    struct Served;

    impl tonic::codegen::Service<Request<()>> for Served {
        type Response = Response<tonic::body::Body>;
        type Error = std::convert::Infallible;
        type Future = std::future::Ready<Result<Self::Response, Self::Error>>;

        fn poll_ready(&mut self, _: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
            Poll::Ready(Ok(()))
        }

        fn call(&mut self, _: Request<()>) -> Self::Future {
            std::future::ready(Ok(Response::new(tonic::body::Body::empty())))
        }
    }

    /// The status, the `Allow` header and the body's length of the answer to `method`.
    async fn status_of(
        method: http::Method,
        content_type: Option<&'static str>,
    ) -> (StatusCode, Option<HeaderValue>, Option<u64>) {
        use tonic::codegen::Service as _;
        use tower_layer::Layer as _;
        let mut req = Request::builder().method(method).uri("/metahrl.v1.Coordinator/ListJobs");
        if let Some(t) = content_type {
            req = req.header(http::header::CONTENT_TYPE, t);
        }
        let res = GrpcOnlyLayer.layer(Served).call(req.body(()).unwrap()).await.unwrap();
        let body_len = http_body::Body::size_hint(res.body()).exact();
        (res.status(), res.headers().get(http::header::ALLOW).cloned(), body_len)
    }

    #[tokio::test]
    async fn only_a_post_is_served_and_any_other_method_is_405() {
        assert_eq!(status_of(http::Method::POST, Some("application/grpc")).await.0, StatusCode::OK);
        for method in
            [http::Method::GET, http::Method::PUT, http::Method::DELETE, http::Method::HEAD, http::Method::PATCH]
        {
            for content_type in [Some("application/grpc"), None] {
                let (status, allow, body_len) = status_of(method.clone(), content_type).await;
                assert_eq!(status, StatusCode::METHOD_NOT_ALLOWED, "{method} {content_type:?}");
                assert_eq!(allow.as_ref().map(|v| v.as_bytes()), Some(&b"POST"[..]), "{method}");
                // A HEAD's answer carries no body; the others say why they were refused.
                if method == http::Method::HEAD {
                    assert_eq!(body_len, Some(0), "HEAD {content_type:?}");
                } else {
                    assert!(body_len.is_some_and(|n| n > 0), "{method} {content_type:?}: {body_len:?}");
                }
            }
        }
        assert_eq!(status_of(http::Method::POST, Some("application/json")).await.0, StatusCode::UNSUPPORTED_MEDIA_TYPE);
    }
}
