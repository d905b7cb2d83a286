//! A job runs independent units at once, and its results do not depend on how many.
//! The fake trainer is a pure function of its request and checkpoint, as the real one must be;
//! its delay makes concurrent units overlap, so they finish out of plan order.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Duration;

use crate::common::{FakeTrainer, tiny_spec};
use metahrl_coordinator::embedded::{self, EmbeddedError};
use metahrl_coordinator::service::results_message;
use metahrl_coordinator::store::{JobRecord, JobStatus};
use metahrl_coordinator::{JobSpec, Trainer};
use metahrl_job::{
    Context, EvaluateMaster, EvaluationOutcome, MasterTraining, MetaTest, MetaTestOutcome, SkillTraining, TrainError,
};

/// The fake trainer, counting the units that run at the same time.
struct Counted {
    inner: FakeTrainer,
    now: AtomicUsize,
    most: AtomicUsize,
}

impl Counted {
    fn new(delay: Duration) -> Self {
        Counted { inner: FakeTrainer::new(delay), now: AtomicUsize::new(0), most: AtomicUsize::new(0) }
    }

    fn unit<T>(&self, f: impl FnOnce() -> T) -> T {
        let n = self.now.fetch_add(1, Ordering::SeqCst) + 1;
        self.most.fetch_max(n, Ordering::SeqCst);
        let out = f();
        self.now.fetch_sub(1, Ordering::SeqCst);
        out
    }
}

impl Trainer for Counted {
    fn train_skill(&self, job: &SkillTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        self.unit(|| self.inner.train_skill(job, ctx))
    }
    fn meta_test(&self, job: &MetaTest, ctx: &mut dyn Context) -> Result<MetaTestOutcome, TrainError> {
        // A meta-test reads its skill's policy: it must have been written before.
        assert!(job.initial.exists(), "meta-test before its skill: {}", job.initial.display());
        self.unit(|| self.inner.meta_test(job, ctx))
    }
    fn train_master(&self, job: &MasterTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        assert!(job.skills.iter().all(|p| p.exists()), "a master before its skills");
        self.unit(|| self.inner.train_master(job, ctx))
    }
    fn evaluate_master(&self, job: &EvaluateMaster, ctx: &mut dyn Context) -> Result<EvaluationOutcome, TrainError> {
        assert!(job.master.exists(), "an evaluation before its master");
        self.unit(|| self.inner.evaluate_master(job, ctx))
    }
}

fn options(concurrent_units: usize) -> embedded::RunOptions {
    embedded::RunOptions { concurrent_units, film: None }
}

async fn run(dir: &Path, spec: JobSpec, trainer: Arc<dyn Trainer>, units: usize) -> JobRecord {
    let run = embedded::run(spec, dir.into(), trainer, options(units), std::future::pending(), |_| {});
    // A liveness bound, not a benchmark.
    let (record, _) = tokio::time::timeout(Duration::from_secs(120), run).await.expect("run finished").unwrap();
    assert_eq!(record.status, JobStatus::Succeeded, "{:?}", record.error);
    record
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_two_and_five_concurrent_units_give_the_same_results() {
    let spec = tiny_spec(21);
    let mut digests = Vec::new();
    let mut tables = Vec::new();
    for units in [1, 2, 5] {
        let dir = tempfile::tempdir().unwrap();
        let trainer = Arc::new(Counted::new(Duration::from_millis(2)));
        let record = run(dir.path(), spec.clone(), trainer.clone(), units).await;
        assert_eq!(trainer.most.load(Ordering::SeqCst), units, "{units} units ran at once");
        assert_eq!(record.units_done(), record.progress.units_total);
        assert!(record.done_units.is_empty(), "{:?}", record.done_units);
        digests.push(results_message(&record).results_digest);
        tables.push(record.results);
    }
    assert!(!digests[0].is_empty());
    assert_eq!(digests[0], digests[1], "1 vs 2 units at once");
    assert_eq!(digests[0], digests[2], "1 vs 5 units at once");
    // Rows in plan order, not in the order the units finished.
    assert_eq!(tables[0], tables[2]);
}

/// Stops a job while two units run, resumes it with another count, and gets the results of an
/// undisturbed run: every running unit resumes from its own checkpoint.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_stopped_with_two_units_running_resumes_to_the_same_results() {
    let spec = tiny_spec(22);
    let reference = {
        let dir = tempfile::tempdir().unwrap();
        let record = run(dir.path(), spec.clone(), Arc::new(FakeTrainer::default()), 1).await;
        results_message(&record).results_digest
    };
    let dir = tempfile::tempdir().unwrap();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let mut tx = Some(tx);
    let saw_two = Arc::new(AtomicBool::new(false));
    let seen = saw_two.clone();
    let trainer: Arc<dyn Trainer> = Arc::new(FakeTrainer::new(Duration::from_millis(10)));
    let interrupted = embedded::run(
        spec.clone(),
        dir.path().into(),
        trainer,
        options(2),
        async {
            let _ = rx.await;
        },
        move |r: &JobRecord| {
            // Two units at once, each past its first step.
            if r.progress.running.len() == 2 && r.progress.running.iter().all(|u| u.iteration >= 1) {
                seen.store(true, Ordering::SeqCst);
                tx.take().map(|tx| tx.send(()));
            }
        },
    )
    .await;
    assert!(matches!(interrupted, Err(EmbeddedError::Interrupted)), "{interrupted:?}");
    assert!(saw_two.load(Ordering::SeqCst));
    let record = run(dir.path(), spec, Arc::new(FakeTrainer::default()), 3).await;
    assert_eq!(results_message(&record).results_digest, reference);
}
