//! Nothing wrong is reported as success, and nothing waits forever in silence.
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

/// The fake trainer, except that a finished skill policy is lost: with `lose_after_masters`
/// of N, the first evaluation that runs once N masters are trained (none reads the skill
/// policies again) deletes the first skill policy, as a user or a failing disk might after
/// the units that read it; `never_writes` is a skill whose training never leaves its policy on
/// disk.
#[derive(Default)]
struct LosesAPolicy {
    inner: FakeTrainer,
    lose_after_masters: Option<u32>,
    never_writes: Option<metahrl_core::SkillDirection>,
    written: std::sync::Mutex<Vec<std::path::PathBuf>>,
    skill_runs: std::sync::atomic::AtomicU32,
    masters_done: std::sync::atomic::AtomicU32,
    lost: std::sync::atomic::AtomicBool,
}

impl Trainer for LosesAPolicy {
    fn train_skill(&self, job: &SkillTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        self.skill_runs.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        self.inner.train_skill(job, ctx)?;
        if self.never_writes == Some(job.skill) {
            std::fs::remove_file(&job.output)?;
        }
        self.written.lock().unwrap().push(job.output.clone());
        Ok(())
    }
    fn meta_test(&self, job: &MetaTest, ctx: &mut dyn Context) -> Result<MetaTestOutcome, TrainError> {
        self.inner.meta_test(job, ctx)
    }
    fn train_master(&self, job: &MasterTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        self.inner.train_master(job, ctx)?;
        self.masters_done.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        Ok(())
    }
    fn evaluate_master(&self, job: &EvaluateMaster, ctx: &mut dyn Context) -> Result<EvaluationOutcome, TrainError> {
        use std::sync::atomic::Ordering::SeqCst;
        let outcome = self.inner.evaluate_master(job, ctx)?;
        let all_masters = self.lose_after_masters.is_some_and(|n| self.masters_done.load(SeqCst) == n);
        if all_masters && !self.lost.swap(true, SeqCst) {
            let first = self.written.lock().unwrap().first().cloned().expect("the skills ran before");
            std::fs::remove_file(first)?;
        }
        Ok(outcome)
    }
}

/// Every unit done, a skill policy gone since its unit finished: the job reported `succeeded`
/// without a file it lists. Now the unit that writes the file runs again (to the same file,
/// with its seed) before the job succeeds.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_policy_lost_after_its_unit_finished_is_made_again_before_the_job_succeeds() {
    let dir = tempfile::tempdir().unwrap();
    let spec = tiny_spec(31);
    let masters = (spec.table2_presets.len() * spec.inits().len()) as u32;
    let trainer = Arc::new(LosesAPolicy { lose_after_masters: Some(masters), ..Default::default() });
    let run =
        embedded::run(spec, dir.path().into(), trainer.clone(), Default::default(), std::future::pending(), |_| {});
    // A liveness bound, not a benchmark.
    let (record, _) = tokio::time::timeout(Duration::from_secs(120), run).await.expect("run finished").unwrap();
    assert_eq!(record.status, JobStatus::Succeeded, "{:?}", record.error);
    assert_eq!(record.units_done(), record.progress.units_total);
    assert!(trainer.lost.load(std::sync::atomic::Ordering::SeqCst), "a policy was lost");
    let written = trainer.written.lock().unwrap().clone();
    for p in &written {
        assert!(p.exists(), "{} is missing from a succeeded job", p.display());
    }
    let skills = tiny_spec(31).skills.len() * tiny_spec(31).inits().len();
    assert_eq!(trainer.skill_runs.load(std::sync::atomic::Ordering::SeqCst) as usize, skills + 1, "one unit ran again");
}

/// A policy that its unit never leaves on disk, in a job no later unit reads it in: the job
/// fails naming the file, after one more try, instead of succeeding without it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_policy_missing_again_after_its_unit_ran_again_fails_the_job_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut spec = tiny_spec(32);
    spec.stages = vec![metahrl_coordinator::Stage::Skills];
    spec.table1_presets.clear();
    spec.table2_presets.clear();
    let trainer =
        Arc::new(LosesAPolicy { never_writes: Some(metahrl_core::SkillDirection::ALL[1]), ..Default::default() });
    let run = embedded::run(spec, dir.path().into(), trainer, Default::default(), std::future::pending(), |_| {});
    // A liveness bound, not a benchmark.
    let (record, _) = tokio::time::timeout(Duration::from_secs(120), run).await.expect("run finished").unwrap();
    assert_eq!(record.status, JobStatus::Failed, "{record:?}");
    let error = record.error.unwrap_or_default();
    assert!(
        error.contains("is missing after the unit that writes it ran again") && error.contains(".safetensors"),
        "{error}"
    );
}
