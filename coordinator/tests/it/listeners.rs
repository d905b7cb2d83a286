//! Connections that never speak, or speak HTTP/2 and then sit idle, are closed and bounded, so
//! they cannot starve the job API, `/healthz` or the running job; an undecodable request is
//! InvalidArgument.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::common::{FakeTrainer, TestServer, authed, tiny_spec, watch_to_end};
use bytes::{Buf, BufMut};
use metahrl_proto::pb;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tonic::Code;
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};

const TOKEN: &str = "s3cret";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_connections_are_closed_and_cannot_starve_the_api() {
    let dir = tempfile::tempdir().unwrap();
    let server =
        TestServer::start_with(dir.path(), Arc::new(FakeTrainer::new(Duration::from_millis(2))), Some(TOKEN), |c| {
            c.max_connections = 8;
            c.handshake_timeout_ms = 300;
        })
        .await;
    let mut c = server.client().await;
    let spec = tiny_spec(4);
    let id = c
        .submit_job(authed(pb::SubmitJobRequest { spec: Some(pb::JobSpec::from(&spec)), preset: String::new() }, TOKEN))
        .await
        .unwrap()
        .into_inner()
        .job_id;
    // Many more silent connections than the limit.
    let mut idle = Vec::new();
    for _ in 0..40 {
        idle.push(tokio::net::TcpStream::connect(server.addr).await.unwrap());
    }
    // A new client still gets an answer (it waits at most for the silent ones to time out).
    let started = Instant::now();
    let mut fresh = server.client().await;
    let list =
        tokio::time::timeout(Duration::from_secs(20), fresh.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN)))
            .await
            .expect("the API answers despite the idle connections")
            .unwrap()
            .into_inner();
    assert_eq!(list.jobs.len(), 1);
    assert!(started.elapsed() < Duration::from_secs(20));
    // Every silent connection is closed by the server (EOF or reset; the server may send its
    // HTTP/2 settings first), none stays open.
    for mut s in idle {
        let mut buf = Vec::new();
        let r = tokio::time::timeout(Duration::from_secs(20), s.read_to_end(&mut buf)).await;
        assert!(r.is_ok(), "a silent connection is still open after 20 s");
    }
    // The established client connection was not affected, and the job ran on.
    assert_eq!(watch_to_end(&mut c, &id, TOKEN).await.last().unwrap().status, "succeeded");
    drop(c);
    drop(fresh);
    server.stop().await;
}

/// The HTTP/2 client preface: a connection that sent it has passed the handshake deadline.
const PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";

/// A TCP connection to `addr` from 127.0.0.2: a flood from another address than the clients
/// it must not lock out (who connect from 127.0.0.1). Connections are capped per address, so
/// a client that shares its address with a flood shares its cap.
async fn connect_from_another_address(addr: std::net::SocketAddr) -> std::io::Result<tokio::net::TcpStream> {
    connect_from(2, addr).await
}

/// A TCP connection to `addr` from 127.0.0.`host` (Linux routes all of 127.0.0.0/8 to the
/// loopback device).
async fn connect_from(host: u8, addr: std::net::SocketAddr) -> std::io::Result<tokio::net::TcpStream> {
    let socket = tokio::net::TcpSocket::new_v4()?;
    socket.bind(std::net::SocketAddr::from(([127, 0, 0, host], 0)))?;
    socket.connect(addr).await
}

/// A fresh client's call and a fresh `/healthz`, each on a new connection, timed.
async fn fresh_calls(server: &TestServer) -> (Duration, Duration) {
    let started = Instant::now();
    let call = async {
        let mut c = pb::coordinator_client::CoordinatorClient::connect(format!("http://{}", server.addr)).await?;
        c.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN)).await.map_err(|s| s.to_string().into())
    };
    let answer: Result<_, Box<dyn std::error::Error + Send + Sync>> =
        tokio::time::timeout(Duration::from_secs(10), call).await.expect("the job API answers a fresh client");
    answer.expect("ListJobs succeeds");
    let api = started.elapsed();
    let started = Instant::now();
    let health =
        tokio::time::timeout(Duration::from_secs(10), crate::common::http_get(server.metrics_addr, "/healthz"))
            .await
            .expect("/healthz answers a fresh connection");
    assert!(health.starts_with("HTTP/1.1 200 OK"), "{health}");
    (api, started.elapsed())
}

/// 257 connections that send the HTTP/2 preface and then sit idle (and as many silent ones on
/// the metrics port) once held every place of a coordinator under `ulimit -n 256` (128
/// connections): new clients waited, `/healthz` too. Now a peer's connections are capped (its
/// further ones refused while its own are new), so a fresh client from another address is
/// answered at once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_preface_flood_locks_out_neither_the_api_nor_healthz() {
    let dir = tempfile::tempdir().unwrap();
    let server =
        TestServer::start_with(dir.path(), Arc::new(FakeTrainer::new(Duration::from_millis(2))), Some(TOKEN), |c| {
            // What the default comes to under `ulimit -n 256`; the rest are defaults.
            c.max_connections = 128;
        })
        .await;
    let mut c = server.client().await;
    let spec = tiny_spec(4);
    let id = c
        .submit_job(authed(pb::SubmitJobRequest { spec: Some(pb::JobSpec::from(&spec)), preset: String::new() }, TOKEN))
        .await
        .unwrap()
        .into_inner()
        .job_id;
    let mut flood = Vec::new();
    for _ in 0..257 {
        let mut s = connect_from_another_address(server.addr).await.unwrap();
        // The server may already have closed it, past the peer's cap.
        let _ = s.write_all(PREFACE).await;
        flood.push(s);
        flood.push(connect_from_another_address(server.metrics_addr).await.unwrap());
    }
    // Throughout the flood (the flood's connections are all still held on our side).
    for _ in 0..3 {
        let (api, health) = fresh_calls(&server).await;
        // "Within a second", with slack for a loaded machine.
        assert!(api < Duration::from_secs(3), "ListJobs took {api:?} under the flood");
        assert!(health < Duration::from_secs(3), "/healthz took {health:?} under the flood");
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    // The client that authenticated before the flood was never closed to make room.
    assert_eq!(watch_to_end(&mut c, &id, TOKEN).await.last().unwrap().status, "succeeded");
    c.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN))
        .await
        .expect("the first client's connection still works");
    drop(flood);
    drop(c);
    server.stop().await;
}

/// A connection with no open stream is closed after the idle timeout, even one that
/// authenticated; one with a stream open (WatchJob) is not, however long the stream is quiet.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_without_an_open_stream_are_closed_when_idle() {
    let dir = tempfile::tempdir().unwrap();
    // A unit long enough that the WatchJob stream below stays open past the idle timeout.
    let server =
        TestServer::start_with(dir.path(), Arc::new(FakeTrainer::new(Duration::from_millis(40))), Some(TOKEN), |c| {
            c.idle_timeout_ms = 500;
        })
        .await;
    let mut idle = tokio::net::TcpStream::connect(server.addr).await.unwrap();
    idle.write_all(PREFACE).await.unwrap();
    let mut c = server.client().await;
    let spec = tiny_spec(4);
    let id = c
        .submit_job(authed(pb::SubmitJobRequest { spec: Some(pb::JobSpec::from(&spec)), preset: String::new() }, TOKEN))
        .await
        .unwrap()
        .into_inner()
        .job_id;
    let started = Instant::now();
    let watched = watch_to_end(&mut c, &id, TOKEN).await;
    assert_eq!(watched.last().unwrap().status, "succeeded");
    assert!(started.elapsed() > Duration::from_secs(1), "the job ran longer than the idle timeout");
    let mut buf = Vec::new();
    let closed = tokio::time::timeout(Duration::from_secs(10), idle.read_to_end(&mut buf)).await;
    assert!(closed.is_ok(), "an idle connection that sent the preface is still open");
    // Told before it is closed, as grpc-go's idle connections are: a GOAWAY with NO_ERROR
    // that names no stream as processed (it opened none).
    let goaway = [0, 0, 8, 7, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0];
    assert!(buf.ends_with(&goaway), "closed without a GOAWAY: {buf:?}");
    // The authenticated connection, idle now, is closed too; the client reconnects on its own.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let again = c.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN)).await;
    let again = match again {
        Ok(r) => r,
        // A call that raced the close is retried, as any client would.
        Err(_) => c.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN)).await.unwrap(),
    };
    assert_eq!(again.into_inner().jobs.len(), 1);
    drop(c);
    server.stop().await;
}

/// Sends raw bytes as the request body.
#[derive(Clone, Default)]
struct RawCodec;
struct RawEncoder;
struct RawDecoder;

impl Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(&mut self, item: Vec<u8>, buf: &mut EncodeBuf<'_>) -> Result<(), tonic::Status> {
        buf.put_slice(&item);
        Ok(())
    }
}

impl Decoder for RawDecoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<Vec<u8>>, tonic::Status> {
        let v = buf.chunk().to_vec();
        buf.advance(v.len());
        Ok(Some(v))
    }
}

impl Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawEncoder;
    type Decoder = RawDecoder;
    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }
    fn decoder(&mut self) -> RawDecoder {
        RawDecoder
    }
}

/// A plain channel to the server's job API, with no client-side checks of its own.
async fn channel_to(server: &TestServer) -> tonic::transport::Channel {
    tonic::transport::Channel::from_shared(format!("http://{}", server.addr)).unwrap().connect().await.unwrap()
}

/// A gRPC client over [`channel_to`], for requests a generated client cannot send.
async fn raw_grpc(server: &TestServer) -> tonic::client::Grpc<tonic::transport::Channel> {
    tonic::client::Grpc::new(channel_to(server).await)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_undecodable_request_is_invalid_argument() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let _ready = server.client().await;
    let mut grpc = raw_grpc(&server).await;
    for method in ["SubmitJob", "ListJobs", "GetJob"] {
        grpc.ready().await.unwrap();
        let path =
            tonic::codegen::http::uri::PathAndQuery::try_from(format!("/metahrl.v1.Coordinator/{method}")).unwrap();
        // Field 1 with wire type 7, which does not exist.
        let status = grpc.unary(authed(vec![0x0f, 0x01], TOKEN), path, RawCodec).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{method}: {status:?}");
    }
    // A well-formed request still works through the same wrapper.
    grpc.ready().await.unwrap();
    let path = tonic::codegen::http::uri::PathAndQuery::from_static("/metahrl.v1.Coordinator/ListJobs");
    grpc.unary(authed(Vec::new(), TOKEN), path, RawCodec).await.unwrap();
    server.stop().await;
}

/// Opens a `grpc.health.v1.Health/Watch` stream on a connection of its own, as a watcher that
/// never authenticates would; `None` if the server refused the connection.
async fn health_watch(addr: std::net::SocketAddr) -> Option<tonic::Streaming<tonic_health::pb::HealthCheckResponse>> {
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}")).ok()?.connect().await.ok()?;
    let mut h = tonic_health::pb::health_client::HealthClient::new(channel);
    let mut s = h.watch(tonic_health::pb::HealthCheckRequest { service: String::new() }).await.ok()?.into_inner();
    // The first message is the current status: the stream is open on the server.
    s.message().await.ok()??;
    Some(s)
}

/// Health watches need no token and never end by themselves; counted as use, they once held
/// every anonymous place (8 peers of 32 watches each) and ListJobs and `metahrl health` were
/// refused behind them. A connection whose only streams are watches is idle now: it makes room
/// for a new client and is closed after the idle timeout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_watches_hold_no_places() {
    let dir = tempfile::tempdir().unwrap();
    let server =
        TestServer::start_with(dir.path(), Arc::new(FakeTrainer::new(Duration::from_millis(2))), Some(TOKEN), |c| {
            // 8 places for anonymous connections (8 more kept for authenticated ones).
            c.max_connections = 16;
            c.idle_timeout_ms = 2000;
        })
        .await;
    let mut watches = Vec::new();
    for _ in 0..24 {
        if let Some(w) = health_watch(server.addr).await {
            watches.push(w);
        }
    }
    assert!(watches.len() >= 8, "only {} watches were opened", watches.len());
    for _ in 0..3 {
        let (api, _) = fresh_calls(&server).await;
        assert!(api < Duration::from_secs(3), "ListJobs took {api:?} behind the watches");
        let status = metahrl_serve::health::check(&format!("http://{}", server.addr), "", Duration::from_secs(5))
            .await
            .expect("a health check is answered behind the watches");
        assert_eq!(status, metahrl_serve::health::ServingStatus::Serving);
    }
    // Every watch ends: closed to make room or after the idle timeout (the watcher reconnects).
    for mut w in watches {
        let ended =
            tokio::time::timeout(Duration::from_secs(20), async { while let Ok(Some(_)) = w.message().await {} }).await;
        assert!(ended.is_ok(), "a watch-only connection is still open after 20 s");
    }
    server.stop().await;
}

/// The gRPC status of a call to `method` whose request body is exactly `body` (its frame
/// header included, so it may be cut short), from the headers or the trailers.
async fn raw_call(channel: &mut tonic::transport::Channel, method: &str, body: Vec<u8>) -> Code {
    let body = tonic::body::Body::new(String::from_utf8(body).expect("the test bodies are ASCII"));
    raw_call_with(channel, method, body).await.unwrap()
}

/// [`raw_call`] with any request body; an error if the connection failed first.
async fn raw_call_with(
    channel: &mut tonic::transport::Channel,
    method: &str,
    body: tonic::body::Body,
) -> Result<Code, Box<dyn std::error::Error + Send + Sync>> {
    use tonic::codegen::http;
    let request = http::Request::builder()
        .method("POST")
        .uri(format!("http://localhost/metahrl.v1.Coordinator/{method}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .header("authorization", format!("Bearer {TOKEN}"))
        .body(body)
        .unwrap();
    match metahrl_serve::fixtures::call(channel, request).await? {
        (_, Some(status)) => Ok(status.code()),
        (_, None) => Err(format!("{method}: no grpc-status in the response").into()),
    }
}

/// A body cut off inside its gRPC frame, one shorter than a frame header and one with no
/// message at all were `Internal`, as if the server had failed; they are the client's error.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_truncated_request_is_invalid_argument() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let _ready = server.client().await;
    let mut channel = channel_to(&server).await;
    // A frame header that promises 100 bytes, and 3 of them.
    let cut_in_the_message = vec![0, 0, 0, 0, 100, b'a', b'b', b'c'];
    let cut_in_the_header = vec![0, 0, 0];
    for method in ["SubmitJob", "ListJobs", "GetJob"] {
        for (what, body) in [("cut in its message", &cut_in_the_message), ("cut in its header", &cut_in_the_header)] {
            let code = raw_call(&mut channel, method, body.clone()).await;
            assert_eq!(code, Code::InvalidArgument, "{method}, a body {what}");
        }
        assert_eq!(raw_call(&mut channel, method, Vec::new()).await, Code::InvalidArgument, "{method}, no message");
    }
    // A whole, empty message is still a good ListJobs.
    assert_eq!(raw_call(&mut channel, "ListJobs", vec![0, 0, 0, 0, 0]).await, Code::Ok);
    server.stop().await;
}

/// A unary call whose body held two messages was served from the first, the second dropped
/// without a word; it is refused whole. Reflection's streams still take several.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_unary_call_with_two_messages_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let _ready = server.client().await;
    let mut channel = channel_to(&server).await;
    let two = vec![0, 0, 0, 0, 0, 0, 0, 0, 0, 0];
    for method in ["ListJobs", "GetJob", "SubmitJob"] {
        assert_eq!(raw_call(&mut channel, method, two.clone()).await, Code::InvalidArgument, "{method}");
    }
    assert_eq!(raw_call(&mut channel, "ListJobs", vec![0, 0, 0, 0, 0]).await, Code::Ok, "one message is fine");
    server.stop().await;
}

/// `field` of `number` with wire type 2 (length-delimited) holding `bytes`, as protobuf
/// encodes it.
fn length_delimited(number: u64, bytes: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(bytes.len() + 8);
    prost::encoding::encode_key(number as u32, prost::encoding::WireType::LengthDelimited, &mut out);
    prost::encoding::encode_varint(bytes.len() as u64, &mut out);
    out.extend_from_slice(bytes);
    out
}

/// A SubmitJob body whose first Table 1 entry is `depth` lists nested in one another, encoded
/// by hand (prost would recurse as deep to build and encode it).
fn nested_submit(depth: usize) -> Vec<u8> {
    // google.protobuf.Value: list_value = 6; ListValue: values = 1.
    let mut value = Vec::new();
    for _ in 0..depth {
        value = length_delimited(6, &length_delimited(1, &value));
    }
    // SubmitJobRequest.spec = 1; JobSpec.table1_presets = 13.
    length_delimited(1, &length_delimited(13, &value))
}

/// Thousands of nested lists in a job field were refused with the decoder's own message, a
/// hundred `Value.kind: ListValue.values:` long; the refusal names the field and the limit.
/// (10,000 of them make a body past the job API's 64 KiB: `OutOfRange`, saying so.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_deeply_nested_job_field_is_refused_naming_the_field_and_the_limit() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let _ready = server.client().await;
    let mut grpc = raw_grpc(&server).await;
    let path = tonic::codegen::http::uri::PathAndQuery::from_static("/metahrl.v1.Coordinator/SubmitJob");
    for depth in [5_000, 200] {
        grpc.ready().await.unwrap();
        let status = grpc.unary(authed(nested_submit(depth), TOKEN), path.clone(), RawCodec).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{depth}: {status:?}");
        let message = status.message();
        assert!(message.starts_with("table1_presets: "), "{depth}: {message}");
        assert!(message.contains("nested more than 100 levels deep"), "{depth}: {message}");
        assert!(message.len() < 300, "{depth}: {message}");
    }
    server.stop().await;
}

/// A fresh client's ListJobs on a new connection, which fails the test if it is not answered
/// within 5 s ("within a second", with slack for a loaded host); the client, kept or dropped.
async fn fresh_list_jobs(
    addr: std::net::SocketAddr,
) -> pb::coordinator_client::CoordinatorClient<tonic::transport::Channel> {
    fresh_list_jobs_within(addr, Duration::from_secs(5)).await
}

/// [`fresh_list_jobs`] within `limit`.
async fn fresh_list_jobs_within(
    addr: std::net::SocketAddr,
    limit: Duration,
) -> pb::coordinator_client::CoordinatorClient<tonic::transport::Channel> {
    let call = async {
        let mut c = pb::coordinator_client::CoordinatorClient::connect(format!("http://{addr}"))
            .await
            .expect("a fresh client connects");
        c.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN)).await.map(|_| c)
    };
    let answer = tokio::time::timeout(limit, call).await;
    answer
        .unwrap_or_else(|_| panic!("a fresh client's ListJobs is answered within {limit:?}"))
        .expect("ListJobs succeeds")
}

/// Connections that had each made one authenticated call and then sat idle once held every
/// place: room was made only by closing anonymous ones, so a new client waited for the whole
/// idle timeout (300 s). An idle connection is closed for it now, whoever it belongs to; its
/// client reconnects on its next call.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_authenticated_connections_make_room_for_a_new_client() {
    const MAX_CONNECTIONS: usize = 8;
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start_with(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN), |c| {
        c.max_connections = MAX_CONNECTIONS
    })
    .await;
    drop(server.client().await);
    // Every place but one, each held by a client that made one authenticated call and keeps
    // its connection, idle.
    let mut idle = Vec::new();
    for _ in 1..MAX_CONNECTIONS {
        let mut c = pb::coordinator_client::CoordinatorClient::new(channel_to(&server).await);
        c.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN)).await.unwrap();
        idle.push(c);
    }
    // New clients that keep their connections too: the first takes the last place, every later
    // one finds only idle authenticated connections to make room.
    for _ in 0..3 {
        idle.push(fresh_list_jobs(server.addr).await);
    }
    // The clients whose connections were closed to make room reconnect on their next call.
    for c in &mut idle {
        let again = match c.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN)).await {
            Ok(r) => r,
            // A call that raced the close is retried, as any client would.
            Err(_) => c.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN)).await.unwrap(),
        };
        assert!(again.into_inner().jobs.is_empty());
    }
    drop(idle);
    server.stop().await;
}

/// A request body that sends `first` and then nothing, as a stalled client does.
struct Stalled(Option<bytes::Bytes>);

impl tonic::codegen::Body for Stalled {
    type Data = bytes::Bytes;
    type Error = tonic::Status;

    fn poll_frame(
        mut self: std::pin::Pin<&mut Self>,
        _: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Result<http_body::Frame<bytes::Bytes>, tonic::Status>>> {
        match self.0.take() {
            Some(b) => std::task::Poll::Ready(Some(Ok(http_body::Frame::data(b)))),
            // Never woken: the body holds for as long as the call lasts.
            None => std::task::Poll::Pending,
        }
    }
}

/// Calls whose SubmitJob body never finished (the frame header and part of the message sent,
/// then nothing) held their streams, and through them their connections, which are never
/// closed to make room: a few on every connection place kept ListJobs and health checks from
/// new clients until `REQUEST_TIMEOUT`, and then, their connections authenticated and idle,
/// for the idle timeout. Each ends at the body deadline now, `DeadlineExceeded`, and its
/// connection, idle, makes room.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stalled_request_bodies_end_at_their_deadline_and_lock_no_one_out() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start_with(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN), |c| {
        c.max_connections = 8;
        c.request_body_timeout_ms = 500;
    })
    .await;
    drop(server.client().await);
    let addr = server.addr;
    // Every place, each connection with several stalled calls.
    const STALLS_PER_CONNECTION: usize = 4;
    let mut stalls = Vec::new();
    for _ in 0..8 {
        let channel = channel_to(&server).await;
        for _ in 0..STALLS_PER_CONNECTION {
            let mut channel = channel.clone();
            // A frame header that promises 100 bytes, and 3 of them.
            let body =
                tonic::body::Body::new(Stalled(Some(bytes::Bytes::from_static(&[0, 0, 0, 0, 100, b'a', b'b', b'c']))));
            stalls.push(tokio::spawn(async move { raw_call_with(&mut channel, "SubmitJob", body).await }));
        }
    }
    // A new client arrives while they hold.
    let fresh = tokio::spawn(async move { drop(fresh_list_jobs(addr).await) });
    let mut deadline_exceeded = 0;
    for s in stalls {
        let ended = tokio::time::timeout(Duration::from_secs(5), s)
            .await
            .expect("a stalled call ends within 5 s")
            .expect("the stalled call's task does not panic");
        deadline_exceeded += usize::from(matches!(ended, Ok(Code::DeadlineExceeded)));
    }
    // The connection closed for the new client may go before its answers reach the client.
    assert!(deadline_exceeded >= 7 * STALLS_PER_CONNECTION, "only {deadline_exceeded} calls ended DeadlineExceeded");
    fresh.await.expect("the fresh client is answered");
    let status = metahrl_serve::health::check(&format!("http://{}", server.addr), "", Duration::from_secs(5))
        .await
        .expect("a health check is answered after the stalled calls");
    assert_eq!(status, metahrl_serve::health::ServingStatus::Serving);
    server.stop().await;
}

/// The HTTP response to a POST of `body` to `path` with `content_type` (none if `None`): its
/// HTTP status and its gRPC status, from the headers or the trailers, if it has one.
async fn post(
    channel: &mut tonic::transport::Channel,
    path: &str,
    content_type: Option<&str>,
    body: Vec<u8>,
) -> (tonic::codegen::http::StatusCode, Option<tonic::Status>) {
    send(channel, "POST", path, content_type, body).await
}

/// [`post`] with another HTTP method.
async fn send(
    channel: &mut tonic::transport::Channel,
    method: &str,
    path: &str,
    content_type: Option<&str>,
    body: Vec<u8>,
) -> (tonic::codegen::http::StatusCode, Option<tonic::Status>) {
    let request = metahrl_serve::fixtures::request(method, &format!("http://localhost{path}"), content_type, &[], body);
    metahrl_serve::fixtures::call(channel, request).await.expect("the server answers")
}

/// `grpc.health.v1.Health/Check` with a body that is not a HealthCheckRequest was `Internal`,
/// as if the server had failed, where the job API says `InvalidArgument`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_malformed_health_check_is_invalid_argument() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let _ready = server.client().await;
    let mut channel = channel_to(&server).await;
    // A whole frame whose message has field 1 with wire type 7, which does not exist; then a
    // frame cut short.
    for body in [vec![0, 0, 0, 0, 2, 0x0f, 0x01], vec![0, 0, 0, 0, 100, b'a']] {
        let (_, status) = post(&mut channel, "/grpc.health.v1.Health/Check", Some("application/grpc"), body).await;
        let status = status.expect("a gRPC status");
        assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    }
    let (_, ok) = post(&mut channel, "/grpc.health.v1.Health/Check", Some("application/grpc"), vec![0; 5]).await;
    assert_eq!(ok.expect("a gRPC status").code(), Code::Ok, "a well-formed check still works");
    server.stop().await;
}

/// A request whose content-type is not gRPC was answered as if it were; the gRPC spec says
/// HTTP 415, which a gRPC client reads as `Unknown`. The server keeps answering after them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_that_is_not_grpc_is_unsupported_media_type() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let _ready = server.client().await;
    let mut channel = channel_to(&server).await;
    for path in ["/metahrl.v1.Coordinator/ListJobs", "/grpc.health.v1.Health/Check", "/no.such.Service/Call"] {
        for content_type in [Some("application/json"), Some("text/plain"), Some("application/grpcx"), None] {
            let (code, _) = post(&mut channel, path, content_type, vec![0; 5]).await;
            assert_eq!(code, tonic::codegen::http::StatusCode::UNSUPPORTED_MEDIA_TYPE, "{path} {content_type:?}");
        }
    }
    let (code, status) =
        post(&mut channel, "/grpc.health.v1.Health/Check", Some("application/grpc+proto"), vec![0; 5]).await;
    assert_eq!(
        (code.as_u16(), status.map(|s| s.code())),
        (200, Some(Code::Ok)),
        "gRPC with its encoding named is gRPC"
    );
    server.stop().await;
}

/// tonic routes by path alone: a GET, PUT or DELETE with a gRPC content-type was served as the
/// call it named (a DELETE of ListJobs answered `OK` with the jobs). Every gRPC call is a POST;
/// anything else is HTTP 405, token or not.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_that_is_not_a_post_is_method_not_allowed() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let _ready = server.client().await;
    let mut channel = channel_to(&server).await;
    for path in ["/metahrl.v1.Coordinator/ListJobs", "/grpc.health.v1.Health/Check", "/no.such.Service/Call"] {
        for method in ["GET", "PUT", "DELETE", "PATCH"] {
            for content_type in [Some("application/grpc"), None] {
                let (code, status) = send(&mut channel, method, path, content_type, vec![0; 5]).await;
                assert_eq!(code.as_u16(), 405, "{method} {path} {content_type:?}: {status:?}");
            }
        }
    }
    let (code, status) = post(&mut channel, "/grpc.health.v1.Health/Check", Some("application/grpc"), vec![0; 5]).await;
    assert_eq!((code.as_u16(), status.map(|s| s.code())), (200, Some(Code::Ok)), "a POST is still served");
    server.stop().await;
}

/// gRPC reflection read its request stream up to a message that did not decode (or a body cut
/// off inside a frame, or a compressed flag) and ended the call `OK`, a wrong success; now the
/// call ends with the decoder's status.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_malformed_reflection_stream_does_not_end_ok() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let _ready = server.client().await;
    let mut channel = channel_to(&server).await;
    // ListServices: field 7, an empty string.
    let list_services = vec![0, 0, 0, 0, 2, 0x3a, 0x00];
    for path in [
        "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
        "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
    ] {
        let (_, ok) = post(&mut channel, path, Some("application/grpc"), list_services.clone()).await;
        assert_eq!(ok.map(|s| s.code()), Some(Code::Ok), "{path}: a well-formed stream is answered");
        let garbage = [list_services.clone(), vec![0, 0, 0, 0, 2, 0x0f, 0x01]].concat();
        let truncated = [list_services.clone(), vec![0, 0, 0, 0, 50, 0x3a]].concat();
        let compressed = vec![1, 0, 0, 0, 2, 0x3a, 0x00];
        for (body, want) in
            [(garbage, Code::InvalidArgument), (truncated, Code::InvalidArgument), (compressed, Code::Internal)]
        {
            let (_, status) = post(&mut channel, path, Some("application/grpc"), body.clone()).await;
            assert_eq!(status.as_ref().map(|s| s.code()), Some(want), "{path} {body:?}: {status:?}");
        }
    }
    server.stop().await;
}

/// A client holding the token, from 127.0.0.2 (or from each of `hosts`), that keeps every
/// connection it can get busy with SubmitJob bodies that never finish, and reconnects at once
/// whenever one is cut or closed.
struct StalledFlood {
    stop: Arc<std::sync::atomic::AtomicBool>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl StalledFlood {
    fn start(addr: std::net::SocketAddr, connections: usize) -> StalledFlood {
        StalledFlood::from_hosts(addr, &[2], connections, 4)
    }

    /// `connections` connections spread over 127.0.0.`hosts`, each with `calls` stalled calls.
    fn from_hosts(addr: std::net::SocketAddr, hosts: &[u8], connections: usize, calls: usize) -> StalledFlood {
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let tasks = (0..connections)
            .map(|i| {
                let stop = stop.clone();
                let host = hosts[i % hosts.len()];
                tokio::spawn(async move {
                    while !stop.load(std::sync::atomic::Ordering::SeqCst) {
                        let endpoint = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
                            .unwrap()
                            .local_address(Some([127, 0, 0, host].into()));
                        let Ok(channel) = endpoint.connect().await else {
                            tokio::time::sleep(Duration::from_millis(5)).await;
                            continue;
                        };
                        let calls: Vec<_> = (0..calls)
                            .map(|_| {
                                let mut channel = channel.clone();
                                // A frame header that promises 100 bytes, and 3 of them.
                                let body = tonic::body::Body::new(Stalled(Some(bytes::Bytes::from_static(&[
                                    0, 0, 0, 0, 100, b'a', b'b', b'c',
                                ]))));
                                tokio::spawn(async move { raw_call_with(&mut channel, "SubmitJob", body).await })
                            })
                            .collect();
                        for c in calls {
                            let _ = c.await;
                        }
                    }
                })
            })
            .collect();
        StalledFlood { stop, tasks }
    }

    fn stop(self) {
        self.stop.store(true, std::sync::atomic::Ordering::SeqCst);
        for t in self.tasks {
            t.abort();
        }
    }
}

/// A client with the token that kept every connection busy with stalled SubmitJob bodies, each
/// cut by the body deadline and sent again at once on a new connection, locked authenticated
/// clients out: a fresh ListJobs took 7-9 s and health checks failed. Its connections count
/// against its address's cap now, authenticated or not, so the rest of the places stay for
/// others and a fresh client is answered at once, throughout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_token_holders_stalled_flood_locks_no_one_out() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start_with(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN), |c| {
        c.max_connections = 16;
        c.max_connections_per_peer = 4;
        // Longer than a fresh client is given below: a client that has to wait for a stalled
        // body to be cut fails the test.
        c.request_body_timeout_ms = 8_000;
    })
    .await;
    drop(server.client().await);
    let flood = StalledFlood::start(server.addr, 32);
    // Let the flood take what it can.
    tokio::time::sleep(Duration::from_millis(500)).await;
    for round in 0..5 {
        let started = Instant::now();
        drop(fresh_list_jobs(server.addr).await);
        let took = started.elapsed();
        assert!(took < Duration::from_secs(3), "round {round}: ListJobs took {took:?} during the flood");
        let status = metahrl_serve::health::check(&format!("http://{}", server.addr), "", Duration::from_secs(3))
            .await
            .unwrap_or_else(|e| panic!("round {round}: the health check failed during the flood: {e}"));
        assert_eq!(status, metahrl_serve::health::ServingStatus::Serving);
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    flood.stop();
    server.stop().await;
}

/// Whether the server has closed `s` (EOF or an error), reading whatever it sent (its HTTP/2
/// settings) until it has been quiet for a moment.
async fn closed_by_server(s: &mut tokio::net::TcpStream) -> bool {
    let mut buf = [0u8; 1024];
    loop {
        match tokio::time::timeout(Duration::from_millis(200), s.read(&mut buf)).await {
            Err(_) => return false,
            Ok(Ok(0) | Err(_)) => return true,
            Ok(Ok(_)) => {}
        }
    }
}

/// Clients that connected during a flood of idle connections from many addresses had their
/// new connections closed to make room before they had sent their first request (8-20% of
/// their calls failed, those whose request was on its way). A client's new connection is not
/// closed to make room before its first request while its address holds no more than any
/// other: places go from the addresses that hold most to those that hold least.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_new_connection_survives_a_flood_until_its_first_request() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start_with(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN), |c| {
        // 16 places for anonymous connections; 4 per address.
        c.max_connections = 32;
        c.reserved_connections = 16;
        c.max_connections_per_peer = 4;
    })
    .await;
    drop(server.client().await);
    // Clients that have connected and sent the preface, and not yet their request, each from
    // an address of its own (a client's channel is one connection; three new connections
    // from one address, while 8 others hold two each, would be that address's flood).
    let mut clients = Vec::new();
    for host in [1, 20, 21] {
        let mut s = connect_from(host, server.addr).await.unwrap();
        s.write_all(PREFACE).await.unwrap();
        clients.push(s);
    }
    // Idle connections from 8 other addresses, four times the anonymous places.
    let mut flood = Vec::new();
    for _ in 0..8 {
        for host in 2..10u8 {
            let socket = tokio::net::TcpSocket::new_v4().unwrap();
            socket.bind(std::net::SocketAddr::from(([127, 0, 0, host], 0))).unwrap();
            if let Ok(mut s) = socket.connect(server.addr).await {
                let _ = s.write_all(PREFACE).await;
                flood.push(s);
            }
        }
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    for (i, c) in clients.iter_mut().enumerate() {
        assert!(!closed_by_server(c).await, "client {i}'s new connection was closed before its first request");
    }
    drop(flood);
    drop(clients);
    server.stop().await;
}

/// A gRPC reflection stream whose client sent a request and then kept its side open was left
/// out of the body deadline: an open stream, so its connection was never idle, and anonymous
/// clients could hold places with them for good. It ends at the deadline like every call.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reflection_stream_left_open_ends_at_the_body_deadline() {
    use tonic::codegen::{Body as _, Service as _, http};
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start_with(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN), |c| {
        c.request_body_timeout_ms = 500;
    })
    .await;
    let _ready = server.client().await;
    let mut channel = channel_to(&server).await;
    // One whole ServerReflectionRequest (list_services = ""), then nothing, the stream open.
    let body = tonic::body::Body::new(Stalled(Some(bytes::Bytes::from_static(&[0, 0, 0, 0, 2, 0x3a, 0x00]))));
    let request = http::Request::builder()
        .method("POST")
        .uri("http://localhost/grpc.reflection.v1.ServerReflection/ServerReflectionInfo")
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(body)
        .unwrap();
    std::future::poll_fn(|cx| channel.poll_ready(cx)).await.unwrap();
    let ended = tokio::time::timeout(Duration::from_secs(10), async {
        let response = channel.call(request).await.expect("the server answers");
        let mut body = std::pin::pin!(response.into_body());
        while let Some(Ok(_)) = std::future::poll_fn(|cx| body.as_mut().poll_frame(cx)).await {}
    })
    .await;
    assert!(ended.is_ok(), "a reflection stream left open is still open after 10 s");
    server.stop().await;
}

/// Clients that send the HTTP/2 preface and then nothing, spread over 127.0.0.`hosts`, each
/// reconnecting as soon as the server closes it; `held` counts those open at the moment.
struct PrefaceFlood {
    held: Arc<std::sync::atomic::AtomicUsize>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl PrefaceFlood {
    fn start(
        addr: std::net::SocketAddr,
        hosts: std::ops::Range<u8>,
        connections: usize,
        opening: &'static [u8],
    ) -> Self {
        let held = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let hosts: Vec<u8> = hosts.collect();
        let tasks = (0..connections)
            .map(|i| {
                let (held, host) = (held.clone(), hosts[i % hosts.len()]);
                tokio::spawn(async move {
                    loop {
                        let Ok(mut s) = connect_from(host, addr).await else {
                            tokio::time::sleep(Duration::from_millis(1)).await;
                            continue;
                        };
                        if s.write_all(opening).await.is_err() {
                            continue;
                        }
                        held.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                        // Whatever the server sends (its settings), until it closes.
                        let mut buf = [0u8; 256];
                        while let Ok(n) = s.read(&mut buf).await {
                            if n == 0 {
                                break;
                            }
                        }
                        held.fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
                    }
                })
            })
            .collect();
        PrefaceFlood { held, tasks }
    }

    fn held(&self) -> usize {
        self.held.load(std::sync::atomic::Ordering::SeqCst)
    }

    fn stop(self) {
        for t in self.tasks {
            t.abort();
        }
    }
}

/// A fresh client's ListJobs from 127.0.0.1 on a new connection, timed; it fails the test if
/// it is not answered within 10 s.
async fn timed_list_jobs(addr: std::net::SocketAddr) -> Duration {
    let started = Instant::now();
    drop(fresh_list_jobs_within(addr, Duration::from_secs(10)).await);
    started.elapsed()
}

/// 300 connections from 127.0.0.2 to 127.0.0.11 that send the HTTP/2 preface, sit idle and
/// reconnect as soon as they are closed, under `ulimit -n 256` (128 connections, 32 per
/// address): 4 addresses' caps fill every place, a new connection could not be closed within
/// its first-request grace, and a flood connection waiting for room held up the accept loop,
/// so that 7 of 7 fresh ListJobs failed to connect within 10 s. A flood's new connections now
/// yield to a newcomer from an address that holds fewer, and one that must wait for room waits
/// off the accept loop.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_preface_flood_from_many_addresses_that_reconnects_at_once_locks_no_one_out() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start_with(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN), |c| {
        // What the default comes to under `ulimit -n 256`; the rest are defaults.
        c.max_connections = 128;
    })
    .await;
    drop(server.client().await);
    let flood = PrefaceFlood::start(server.addr, 2..12, 300, PREFACE);
    // Let the flood take every place it can.
    tokio::time::sleep(Duration::from_secs(1)).await;
    // Under a second on a quiet machine; 3 s, as the other floods here, leaves a loaded
    // 2-core runner room and is far from the lockout (no answer within 10 s).
    for round in 0..7 {
        let held = flood.held();
        let took = timed_list_jobs(server.addr).await;
        assert!(
            took < Duration::from_secs(3),
            "round {round}: ListJobs took {took:?} with {held} flood connections open"
        );
        assert!(held >= 100, "round {round}: the flood held only {held} connections: no flood to test");
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    flood.stop();
    server.stop().await;
}

/// 160 SubmitJob calls with the token whose bodies stall, one a connection, from 8 addresses,
/// each sent again at once on a new connection when it is cut: with their connections busy,
/// none could be closed, and every fresh ListJobs waited for a stalled body to reach its
/// deadline (7.6-9 s). A connection whose every stream still waits for its request yields to
/// a newcomer from an address that holds fewer.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stalled_bodies_from_many_addresses_lock_no_one_out() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start_with(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN), |c| {
        c.max_connections = 128;
    })
    .await;
    drop(server.client().await);
    let flood = StalledFlood::from_hosts(server.addr, &[2, 3, 4, 5, 6, 7, 8, 9], 160, 1);
    tokio::time::sleep(Duration::from_secs(2)).await;
    for round in 0..5 {
        let took = timed_list_jobs(server.addr).await;
        assert!(took < Duration::from_secs(3), "round {round}: ListJobs took {took:?} during the flood");
        let status = metahrl_serve::health::check(&format!("http://{}", server.addr), "", Duration::from_secs(1))
            .await
            .unwrap_or_else(|e| panic!("round {round}: the health check failed during the flood: {e}"));
        assert_eq!(status, metahrl_serve::health::ServingStatus::Serving);
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    flood.stop();
    server.stop().await;
}

/// 64 HTTP requests to the metrics port that never finish their headers, from 8 addresses,
/// held `/healthz` off for 7-9 s: every place was taken by a connection within its grace, and
/// the next ones waited in the accept loop. The same rule as the job API's lets `/healthz` in.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unfinished_metrics_requests_hold_healthz_off_no_longer() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let flood = PrefaceFlood::start(server.metrics_addr, 2..10, 64, b"GET /healthz HTTP/1.1\r\nHost: x\r\n");
    tokio::time::sleep(Duration::from_millis(500)).await;
    for round in 0..5 {
        let held = flood.held();
        let started = Instant::now();
        let health =
            tokio::time::timeout(Duration::from_secs(10), crate::common::http_get(server.metrics_addr, "/healthz"))
                .await
                .expect("/healthz answers a fresh connection within 10 s");
        let took = started.elapsed();
        assert!(health.starts_with("HTTP/1.1 200 OK"), "{health}");
        assert!(took < Duration::from_secs(3), "round {round}: /healthz took {took:?} with {held} requests unfinished");
        assert!(held >= 24, "round {round}: only {held} unfinished requests held: no flood to test");
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    flood.stop();
    server.stop().await;
}
