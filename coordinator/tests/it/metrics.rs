//! The coordinator's `/metrics`: Prometheus text that a parser reads, the
//! job API's refused tokens counted, HEAD and `/healthz` answered, and no training counters
//! when the trainer is another process's (the learner owns those).

use std::net::SocketAddr;
use std::sync::Arc;

use crate::common::{FakeTrainer, TestServer, authed, http_get, tiny_spec, watch_to_end};
use metahrl_proto::pb;
use tonic::Code;

const TOKEN: &str = "s3cret";

async fn scrape(addr: SocketAddr) -> prometheus_parse::Scrape {
    let response = http_get(addr, "/metrics").await;
    let (head, body) = response.split_once("\r\n\r\n").expect("a head and a body");
    assert!(head.starts_with("HTTP/1.1 200 OK"), "{head}");
    assert!(head.contains("Content-Type: text/plain; version=0.0.4"), "{head}");
    prometheus_parse::Scrape::parse(body.lines().map(|l| Ok(l.to_owned()))).expect("Prometheus text format")
}

fn value(s: &prometheus_parse::Scrape, name: &str, label: Option<(&str, &str)>) -> Option<f64> {
    s.samples.iter().find_map(|x| {
        if x.metric != name || label.is_some_and(|(k, v)| x.labels.get(k) != Some(v)) {
            return None;
        }
        match x.value {
            prometheus_parse::Value::Counter(v) | prometheus_parse::Value::Gauge(v) => Some(v),
            _ => None,
        }
    })
}

async fn raw(addr: SocketAddr, request: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(request.as_bytes()).await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_tokens_are_counted_and_the_endpoint_parses() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let mut c = server.client().await;

    let before = scrape(server.metrics_addr).await;
    assert_eq!(value(&before, "metahrl_auth_refused_total", Some(("api", "jobs"))), Some(0.0));
    assert_eq!(value(&before, "metahrl_build_info", Some(("version", env!("CARGO_PKG_VERSION")))), Some(1.0));

    let wrong = c.list_jobs(authed(pb::ListJobsRequest::default(), "not-the-token")).await.unwrap_err();
    assert_eq!(wrong.code(), Code::Unauthenticated);
    let missing = c.list_jobs(pb::ListJobsRequest::default()).await.unwrap_err();
    assert_eq!(missing.code(), Code::Unauthenticated);
    c.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN)).await.unwrap();
    let after = scrape(server.metrics_addr).await;
    assert_eq!(value(&after, "metahrl_auth_refused_total", Some(("api", "jobs"))), Some(2.0));

    // One job to the end: job states and unit histograms, and no training counters (this
    // coordinator's trainer is not "here": a learner owns env steps and the pool).
    let job = c
        .submit_job(authed(
            pb::SubmitJobRequest { spec: Some(pb::JobSpec::from(&tiny_spec(1))), preset: String::new() },
            TOKEN,
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(watch_to_end(&mut c, &job.job_id, TOKEN).await.last().unwrap().status, "succeeded");
    // The scheduler lets go of the job just after its last update.
    let mut done = scrape(server.metrics_addr).await;
    for _ in 0..100 {
        if value(&done, "metahrl_jobs", Some(("state", "running"))) == Some(0.0) {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        done = scrape(server.metrics_addr).await;
    }
    assert_eq!(value(&done, "metahrl_jobs", Some(("state", "running"))), Some(0.0));
    assert_eq!(value(&done, "metahrl_jobs", Some(("state", "queued"))), Some(0.0));
    let units = done.samples.iter().filter(|x| x.metric == "metahrl_unit_seconds").count();
    assert!(units > 0, "unit histograms by stage");
    assert!(value(&done, "process_resident_memory_bytes", None).unwrap() > 0.0);
    assert!(value(&done, "process_open_fds", None).unwrap() > 0.0);
    for owned_by_the_learner in ["metahrl_env_steps_total", "metahrl_actors_alive", "metahrl_tasks_reissued_total"] {
        assert!(done.samples.iter().all(|x| x.metric != owned_by_the_learner), "{owned_by_the_learner}");
    }

    let head = raw(server.metrics_addr, "HEAD /metrics HTTP/1.1\r\nHost: x\r\n\r\n").await;
    assert!(head.starts_with("HTTP/1.1 200 OK") && head.ends_with("\r\n\r\n"), "headers only: {head}");
    let health = http_get(server.metrics_addr, "/healthz").await;
    assert!(health.starts_with("HTTP/1.1 200 OK") && health.ends_with("\r\n\r\nok\n"), "{health}");
    assert!(http_get(server.metrics_addr, "/nothing").await.starts_with("HTTP/1.1 404"));
    drop(c);
    server.stop().await;
}
