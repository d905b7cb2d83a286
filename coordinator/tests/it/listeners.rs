//! Issue 17 fault 3 and a nit: connections that never speak are closed and bounded, so they
//! cannot starve the job API or the running job; an undecodable request is InvalidArgument.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::common::{FakeTrainer, TestServer, authed, tiny_spec, watch_to_end};
use bytes::{Buf, BufMut};
use metahrl_proto::pb;
use tokio::io::AsyncReadExt;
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_undecodable_request_is_invalid_argument() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let _ready = server.client().await;
    let channel =
        tonic::transport::Channel::from_shared(format!("http://{}", server.addr)).unwrap().connect().await.unwrap();
    let mut grpc = tonic::client::Grpc::new(channel);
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
