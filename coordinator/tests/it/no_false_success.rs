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
