//! What a submission is refused with: the field, the value as given and what is wrong with it,
//! in a message of bounded size.

use std::sync::Arc;

use crate::common::{FakeTrainer, TestServer, authed, tiny_spec};
use metahrl_proto::pb;
use tonic::Code;

const TOKEN: &str = "s3cret";

/// The tiny job with one inline Table 1 configuration of the given torso and first friction.
fn with_inline(torso_scale: f64, friction: f64) -> pb::SubmitJobRequest {
    let mut spec = pb::JobSpec::from(&tiny_spec(1));
    let config = serde_json::json!({"name": "mine", "friction": [friction, 1.0], "torso_scale": torso_scale,
                                    "ankle_scale": [1.0, 1.0, 1.0, 1.0]});
    spec.table1_presets = vec![metahrl_proto::convert::json_to_value(&config)];
    pb::SubmitJobRequest { spec: Some(spec), preset: String::new() }
}

/// A torso of 1e-300 was accepted and the job "succeeded"; friction 5e-324 was refused as
/// "too large". Both are refused at submit naming the field, the value and the range.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn values_under_their_range_are_refused_as_too_small() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let mut c = server.client().await;
    for (request, field, shown) in [
        (with_inline(1e-300, 1.0), "table1_presets[0].torso_scale", "1e-300 is too small (the range is 0.1 to 4)"),
        (with_inline(1.0, 5e-324), "table1_presets[0].friction[0]", "5e-324 is too small (the range is 0.001 to 10)"),
    ] {
        let status = c.submit_job(authed(request, TOKEN)).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
        assert!(status.message().starts_with(&format!("{field}: ")), "{}", status.message());
        assert!(status.message().contains(shown), "{}", status.message());
    }
    let jobs = c.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN)).await.unwrap().into_inner().jobs;
    assert!(jobs.is_empty(), "nothing was accepted");
    server.stop().await;
}

/// A 60 KiB preset name came back whole in `grpc-message`, past what a client accepts in its
/// headers: the client saw a protocol error. The refusal is bounded and still says what it is.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_huge_echoed_value_is_cut_in_the_refusal() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let mut c = server.client().await;
    let name = "p".repeat(60 * 1024);
    let status = c
        .submit_job(authed(pb::SubmitJobRequest { spec: None, preset: name }, TOKEN))
        .await
        .expect_err("an unknown preset is refused");
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    let message = status.message();
    assert!(message.starts_with("preset: unknown job preset `ppp"), "{message}");
    assert!(message.contains("…"), "{message}");
    assert!(message.contains("quick"), "the known presets are still listed: {message}");
    assert!(message.len() < 2048, "{} bytes", message.len());
    // The connection is still good.
    c.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN)).await.expect("the client still works");
    server.stop().await;
}
