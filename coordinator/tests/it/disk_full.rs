//! A full disk is transient. The running unit is retried with backoff from
//! its last checkpoint instead of failing the job for good, the queued job behind it is not
//! failed, and what the failed attempts left behind (`scratch/ckpt-*`) is cleaned up.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

use crate::common::{FakeTrainer, TestServer, authed, tiny_spec, watch_to_end};
use metahrl_job::{
    Context, EvaluateMaster, EvaluationOutcome, MasterTraining, MetaTest, MetaTestOutcome, SkillTraining, TrainError,
    Trainer,
};
use metahrl_proto::pb;

const TOKEN: &str = "s3cret";

/// The fake trainer on a disk that is full for its first `failures` skill units: each of them
/// leaves a scratch directory behind (as the real trainer's checkpoint packing would) and fails
/// with ENOSPC.
struct FullDisk {
    inner: FakeTrainer,
    scratch: PathBuf,
    failures: AtomicU32,
}

impl Trainer for FullDisk {
    fn train_skill(&self, job: &SkillTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        let left = self.failures.load(Ordering::SeqCst);
        if left > 0 {
            self.failures.store(left - 1, Ordering::SeqCst);
            let leftover = self.scratch.join(format!("ckpt-{}-{left}", std::process::id()));
            std::fs::create_dir_all(&leftover).unwrap();
            std::fs::write(leftover.join("state.bin"), b"half written").unwrap();
            return Err(TrainError::Io(std::io::Error::from_raw_os_error(28)));
        }
        self.inner.train_skill(job, ctx)
    }
    fn meta_test(&self, job: &MetaTest, ctx: &mut dyn Context) -> Result<MetaTestOutcome, TrainError> {
        self.inner.meta_test(job, ctx)
    }
    fn train_master(&self, job: &MasterTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        self.inner.train_master(job, ctx)
    }
    fn evaluate_master(&self, job: &EvaluateMaster, ctx: &mut dyn Context) -> Result<EvaluationOutcome, TrainError> {
        self.inner.evaluate_master(job, ctx)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_is_retried_and_neither_the_job_nor_the_queue_fails() {
    let dir = tempfile::tempdir().unwrap();
    let scratch = dir.path().join("scratch");
    // Three failures in a row: within the runner's attempts (the waits are 0.5, 1 and 2 s).
    let trainer = FullDisk { inner: FakeTrainer::default(), scratch: scratch.clone(), failures: AtomicU32::new(3) };
    let server = TestServer::start(dir.path(), Arc::new(trainer), Some(TOKEN)).await;
    let mut c = server.client().await;
    let mut ids = Vec::new();
    for _ in 0..2 {
        let spec = Some(pb::JobSpec::from(&tiny_spec(4)));
        let r = c.submit_job(authed(pb::SubmitJobRequest { spec, preset: String::new() }, TOKEN)).await.unwrap();
        ids.push(r.into_inner().job_id);
    }
    let mut digests = Vec::new();
    for id in &ids {
        let end = tokio::time::timeout(Duration::from_secs(120), watch_to_end(&mut c, id, TOKEN)).await.unwrap();
        let last = end.last().unwrap();
        assert_eq!(last.status, "succeeded", "{id}: {last:?}");
        let r = c.get_results(authed(pb::GetResultsRequest { job_id: id.clone() }, TOKEN)).await.unwrap();
        digests.push(r.into_inner().results_digest);
    }
    // The retried job's results are those of the undisturbed one with the same spec.
    assert_eq!(digests[0], digests[1]);
    let left: Vec<_> = std::fs::read_dir(&scratch).unwrap().flatten().map(|e| e.file_name()).collect();
    assert!(left.is_empty(), "leftovers of the failed attempts: {left:?}");
    drop(c);
    server.stop().await;
}

/// A job blocked by a full disk showed `running` with no error in GetJob, as if it were
/// moving: it says what blocks it and when it retries, and the error is gone once it moves.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_blocked_by_a_full_disk_says_so_until_it_moves() {
    let dir = tempfile::tempdir().unwrap();
    let scratch = dir.path().join("scratch");
    // Two failures: the waits are 0.5 and 1 s.
    let trainer = FullDisk { inner: FakeTrainer::default(), scratch, failures: AtomicU32::new(2) };
    let server = TestServer::start(dir.path(), Arc::new(trainer), Some(TOKEN)).await;
    let mut c = server.client().await;
    let req = pb::SubmitJobRequest { spec: Some(pb::JobSpec::from(&tiny_spec(4))), preset: String::new() };
    let id = c.submit_job(authed(req, TOKEN)).await.unwrap().into_inner().job_id;
    let mut shown = None;
    for _ in 0..600 {
        let job = c.get_job(authed(pb::GetJobRequest { job_id: id.clone() }, TOKEN)).await.unwrap().into_inner();
        if !job.error.is_empty() {
            shown = Some(job);
            break;
        }
        assert_ne!(job.status, "succeeded", "never showed the fault");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let job = shown.expect("GetJob shows the fault while the job is blocked");
    assert_eq!(job.status, "running");
    assert!(job.error.contains("No space left on device"), "{}", job.error);
    assert!(job.error.contains("retrying"), "{}", job.error);
    assert_eq!(watch_to_end(&mut c, &id, TOKEN).await.last().unwrap().status, "succeeded");
    let job = c.get_job(authed(pb::GetJobRequest { job_id: id.clone() }, TOKEN)).await.unwrap().into_inner();
    assert!(job.error.is_empty(), "{}", job.error);
    drop(c);
    server.stop().await;
}

/// A job whose learner cannot be reached showed `running` with an empty error for as long as
/// it waited (the log alone said "no learner available"): it says so in GetJob, as a job
/// blocked by a full disk does.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_waiting_for_an_unreachable_learner_says_so() {
    let dir = tempfile::tempdir().unwrap();
    // A port nobody listens on: connections to it are refused at once.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let trainer = metahrl_coordinator::learner_client::RemoteTrainer::new(
        &[format!("http://127.0.0.1:{port}")],
        None,
        tokio::runtime::Handle::current(),
    )
    .unwrap();
    let server = TestServer::start(dir.path(), Arc::new(trainer), Some(TOKEN)).await;
    let mut c = server.client().await;
    let req = pb::SubmitJobRequest { spec: Some(pb::JobSpec::from(&tiny_spec(4))), preset: String::new() };
    let id = c.submit_job(authed(req, TOKEN)).await.unwrap().into_inner().job_id;
    let mut shown = None;
    for _ in 0..300 {
        let job = c.get_job(authed(pb::GetJobRequest { job_id: id.clone() }, TOKEN)).await.unwrap().into_inner();
        if !job.error.is_empty() {
            shown = Some(job);
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let job = shown.expect("GetJob shows that no learner is reachable within 15 s");
    assert_eq!(job.status, "running");
    assert!(job.error.contains("learner"), "{}", job.error);
    assert!(job.error.contains("retrying") || job.error.contains("goes again"), "{}", job.error);
    c.cancel_job(authed(pb::CancelJobRequest { job_id: id.clone() }, TOKEN)).await.unwrap();
    drop(c);
    server.stop().await;
}
