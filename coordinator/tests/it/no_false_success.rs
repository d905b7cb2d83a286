//! Issue 17: nothing wrong is reported as success, and nothing waits forever in silence.
//! A job whose report cannot be written does not end `succeeded`; a job whose runner keeps
//! failing on a disk that never clears fails after the retry limit, saying why, and the job
//! queued behind it runs.

use std::sync::Arc;
use std::time::Duration;

use crate::common::{FakeTrainer, TestServer, authed, tiny_spec, watch_to_end};
use metahrl_coordinator::embedded;
use metahrl_coordinator::store::{JobRecord, JobStatus};
use metahrl_job::{
    Context, EvaluateMaster, EvaluationOutcome, MasterTraining, MetaTest, MetaTestOutcome, SkillTraining, TrainError,
    Trainer,
};
use metahrl_proto::pb;

const TOKEN: &str = "s3cret";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_whose_report_cannot_be_written_does_not_succeed() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let mut blocked = false;
    let run = embedded::run(
        tiny_spec(8),
        root.clone(),
        Arc::new(FakeTrainer::default()),
        Default::default(),
        std::future::pending(),
        {
            let root = root.clone();
            move |r: &JobRecord| {
                // A directory where report.md goes: no write there can succeed.
                if !blocked && r.status == JobStatus::Running {
                    std::fs::create_dir_all(root.join("jobs").join(&r.id).join("report.md").join("x")).unwrap();
                    blocked = true;
                }
            }
        },
    );
    // A liveness bound, not a benchmark.
    let (record, _) = tokio::time::timeout(Duration::from_secs(120), run).await.expect("run finished").unwrap();
    assert_eq!(record.status, JobStatus::Failed, "{record:?}");
    let error = record.error.unwrap_or_default();
    assert!(error.contains("writing the report") && error.contains("report.md"), "{error}");
}

/// A disk full for every unit of the first job, for ever.
struct FullForJobOne(FakeTrainer);

fn full(output: &std::path::Path) -> Result<(), TrainError> {
    if output.display().to_string().contains("job-000001") {
        return Err(TrainError::Io(std::io::Error::from_raw_os_error(28)));
    }
    Ok(())
}

impl Trainer for FullForJobOne {
    fn train_skill(&self, job: &SkillTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        full(&job.output)?;
        self.0.train_skill(job, ctx)
    }
    fn meta_test(&self, job: &MetaTest, ctx: &mut dyn Context) -> Result<MetaTestOutcome, TrainError> {
        self.0.meta_test(job, ctx)
    }
    fn train_master(&self, job: &MasterTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        self.0.train_master(job, ctx)
    }
    fn evaluate_master(&self, job: &EvaluateMaster, ctx: &mut dyn Context) -> Result<EvaluationOutcome, TrainError> {
        self.0.evaluate_master(job, ctx)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_disk_that_never_clears_fails_the_job_after_the_retry_limit_and_the_queue_moves() {
    let dir = tempfile::tempdir().unwrap();
    let trainer = Arc::new(FullForJobOne(FakeTrainer::default()));
    let limit = |c: &mut metahrl_coordinator::CoordinatorConfig| c.retry_limit_s = 1;
    let server = TestServer::start_with(dir.path(), trainer, Some(TOKEN), limit).await;
    let mut c = server.client().await;
    let mut ids = Vec::new();
    for seed in [4, 5] {
        let spec = Some(pb::JobSpec::from(&tiny_spec(seed)));
        let r = c.submit_job(authed(pb::SubmitJobRequest { spec, preset: String::new() }, TOKEN)).await.unwrap();
        ids.push(r.into_inner().job_id);
    }
    assert_eq!(ids[0], "job-000001");
    // Each runner call retries the unit five times over 7.5 s; the second call passes the limit.
    let first = tokio::time::timeout(Duration::from_secs(90), watch_to_end(&mut c, &ids[0], TOKEN)).await.unwrap();
    assert_eq!(first.last().unwrap().status, "failed");
    let job = c.get_job(authed(pb::GetJobRequest { job_id: ids[0].clone() }, TOKEN)).await.unwrap().into_inner();
    assert!(job.error.contains("gave up") && job.error.contains("No space left on device"), "{}", job.error);
    let second = tokio::time::timeout(Duration::from_secs(60), watch_to_end(&mut c, &ids[1], TOKEN)).await.unwrap();
    assert_eq!(second.last().unwrap().status, "succeeded");
    drop(c);
    server.stop().await;
}

/// `rm -rf` of the data directory under a running coordinator: it once kept committing to the
/// deleted database, accepted a new job and reported it `succeeded`, and after a restart both
/// jobs were gone. Now it refuses the job (`FailedPrecondition`, saying why) and exits with an
/// error instead of working on state that is not durable.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_deleted_data_directory_is_refused_not_reported_as_success() {
    let parent = tempfile::tempdir().unwrap();
    let data = parent.path().join("data");
    let server = TestServer::start(&data, Arc::new(FakeTrainer::new(Duration::from_millis(2))), Some(TOKEN)).await;
    let mut c = server.client().await;
    let submit = || pb::SubmitJobRequest { spec: Some(pb::JobSpec::from(&tiny_spec(4))), preset: String::new() };
    let id = c.submit_job(authed(submit(), TOKEN)).await.unwrap().into_inner().job_id;
    assert_eq!(watch_to_end(&mut c, &id, TOKEN).await.last().unwrap().status, "succeeded");

    std::fs::remove_dir_all(&data).unwrap();
    match c.submit_job(authed(submit(), TOKEN)).await {
        Ok(r) => panic!("a job was accepted into a deleted database: {:?}", r.into_inner()),
        // The server may already have stopped (its watch saw the loss first).
        Err(s) if s.code() == tonic::Code::Unavailable && !s.message().contains("database") => {}
        Err(s) => {
            assert_eq!(s.code(), tonic::Code::FailedPrecondition, "{s:?}");
            assert!(s.message().contains("deleted"), "{s:?}");
        }
    }
    let ended = server.ended_by_itself(Duration::from_secs(20)).await;
    let e = ended.expect_err("the coordinator exits with an error");
    assert!(e.to_string().contains("durable"), "{e}");
}
