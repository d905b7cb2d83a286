//! Raw HTTP/2 requests to a gRPC server, for the tests of every server here: what a client
//! that is not a well-behaved gRPC stub sends (another method, another content-type, a
//! malformed body) and what the server answered.

use tonic::codegen::http::{Request, StatusCode};

/// The error of a request that got no answer (the connection failed first).
pub type Error = Box<dyn std::error::Error + Send + Sync>;

/// Sends `request` on `channel` and returns the answer's HTTP status and its gRPC status, from
/// the headers (a trailers-only answer) or else from the trailers, if it has one.
pub async fn call(
    channel: &mut tonic::transport::Channel,
    request: Request<tonic::body::Body>,
) -> Result<(StatusCode, Option<tonic::Status>), Error> {
    use tonic::codegen::{Body as _, Service as _};
    std::future::poll_fn(|cx| channel.poll_ready(cx)).await?;
    let response = channel.call(request).await?;
    let code = response.status();
    if let Some(status) = tonic::Status::from_header_map(response.headers()) {
        return Ok((code, Some(status)));
    }
    let mut body = std::pin::pin!(response.into_body());
    while let Some(frame) = std::future::poll_fn(|cx| body.as_mut().poll_frame(cx)).await {
        if let Some(status) = frame?.trailers_ref().and_then(tonic::Status::from_header_map) {
            return Ok((code, Some(status)));
        }
    }
    Ok((code, None))
}

/// A request of `method` to `uri` with `content_type` (none if `None`), the extra `headers`
/// and `body` (ASCII, as every test body is), with the `te: trailers` a gRPC request carries.
pub fn request(
    method: &str,
    uri: &str,
    content_type: Option<&str>,
    headers: &[(&str, &str)],
    body: Vec<u8>,
) -> Request<tonic::body::Body> {
    let mut request = Request::builder().method(method).uri(uri).header("te", "trailers");
    if let Some(t) = content_type {
        request = request.header("content-type", t);
    }
    for (name, value) in headers {
        request = request.header(*name, *value);
    }
    let body = tonic::body::Body::new(String::from_utf8(body).expect("the test bodies are ASCII"));
    request.body(body).expect("a method, a URI and headers given as valid strings make a request")
}
