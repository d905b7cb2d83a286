//! SIGKILL in the middle of a job: the coordinator runs in a child process (this test binary
//! re-executed, running `child_server`), is killed without warning mid-unit, and a new child
//! on the same data directory finishes the job with the results of an undisturbed run.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::Arc;
use std::time::Duration;

use crate::common::{FakeTrainer, TestServer, authed, tiny_spec, watch_to_end};
use metahrl_proto::pb;
use metahrl_proto::pb::coordinator_client::CoordinatorClient;

const TOKEN: &str = "kill";
const DIR_ENV: &str = "METAHRL_TEST_CHILD_DIR";

/// Not a test on its own: the body of the child process. Without the variable it does nothing.
#[test]
#[ignore = "run only as the child process of sigkill_mid_job_resumes_with_equal_results"]
fn child_server() {
    let Ok(dir) = std::env::var(DIR_ENV) else { return };
    let dir = PathBuf::from(dir);
    let rt = tokio::runtime::Runtime::new().expect("child runtime");
    rt.block_on(async move {
        // Every recorded step goes to the watcher, which stops at one inside a meta-test.
        let every_step = |c: &mut metahrl_coordinator::CoordinatorConfig| c.watch_interval_ms = 0;
        let trainer = Arc::new(FakeTrainer::new(Duration::from_millis(3)));
        let server = TestServer::start_with(&dir, trainer, Some(TOKEN), every_step).await;
        drop(server.client().await);
        let tmp = dir.join("addr.tmp");
        std::fs::write(&tmp, server.addr.to_string()).expect("write address");
        std::fs::rename(&tmp, dir.join("addr")).expect("publish address");
        // Serve until killed.
        std::future::pending::<()>().await;
    });
}

fn spawn_child(dir: &Path) -> Child {
    let _ = std::fs::remove_file(dir.join("addr"));
    Command::new(std::env::current_exe().expect("test binary path"))
        .args(["sigkill::child_server", "--exact", "--ignored", "--nocapture"])
        .env(DIR_ENV, dir)
        .spawn()
        .expect("spawn the child coordinator")
}

async fn child_client(dir: &Path) -> CoordinatorClient<tonic::transport::Channel> {
    for _ in 0..1000 {
        if let Ok(addr) = std::fs::read_to_string(dir.join("addr")) {
            return CoordinatorClient::connect(format!("http://{addr}")).await.expect("connect to the child");
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    panic!("the child coordinator did not start");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_mid_job_resumes_with_equal_results() {
    let spec = tiny_spec(5);
    let submit = pb::SubmitJobRequest { spec: Some(pb::JobSpec::from(&spec)), preset: String::new() };

    let undisturbed = crate::common::undisturbed_results(submit.clone(), TOKEN).await;

    let dir = tempfile::tempdir().unwrap();
    let mut child = spawn_child(dir.path());
    let mut c = child_client(dir.path()).await;
    let id = c.submit_job(authed(submit, TOKEN)).await.unwrap().into_inner().job_id;
    let mut stream = c.watch_job(authed(pb::WatchJobRequest { job_id: id.clone() }, TOKEN)).await.unwrap().into_inner();
    while let Some(p) = stream.message().await.unwrap() {
        assert_ne!(p.status, "succeeded", "the job must not finish before the kill");
        if p.stage == "meta_test" && p.iteration >= 2 {
            break;
        }
    }
    child.kill().expect("SIGKILL the child");
    child.wait().expect("reap the child");
    drop(stream);
    drop(c);

    let mut child = spawn_child(dir.path());
    let mut c = child_client(dir.path()).await;
    assert_eq!(watch_to_end(&mut c, &id, TOKEN).await.last().unwrap().status, "succeeded");
    let resumed =
        c.get_results(authed(pb::GetResultsRequest { job_id: id.clone() }, TOKEN)).await.unwrap().into_inner();
    child.kill().expect("stop the second child");
    child.wait().expect("reap the second child");
    assert_eq!(resumed.table1, undisturbed.table1);
    assert_eq!(resumed.figure2, undisturbed.figure2);
    assert_eq!(resumed.table2, undisturbed.table2);
    assert!(dir.path().join("jobs").join(&id).join("report.md").exists());
}
