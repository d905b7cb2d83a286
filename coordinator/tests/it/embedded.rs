//! `metahrl run` (`embedded::run`) on a data directory that other runs used.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use crate::common::{FakeTrainer, tiny_spec};
use metahrl_coordinator::embedded::{self, EmbeddedError};
use metahrl_coordinator::store::{JobRecord, JobStatus, Store};
use metahrl_coordinator::{JobSpec, Trainer};

/// Runs `spec` until its first unit is past `iteration`, then interrupts it as Ctrl-C does.
/// Returns the job's id.
async fn interrupt_mid_unit(dir: &Path, spec: JobSpec, iteration: u64) -> String {
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let mut tx = Some(tx);
    let mut id = None;
    let trainer: Arc<dyn Trainer> = Arc::new(FakeTrainer::new(Duration::from_millis(25)));
    let result = embedded::run(
        spec,
        dir.into(),
        trainer,
        Default::default(),
        async {
            let _ = rx.await;
        },
        |r: &JobRecord| {
            id = Some(r.id.clone());
            if r.status == JobStatus::Running && r.progress.iteration >= iteration {
                tx.take().map(|tx| tx.send(()));
            }
        },
    )
    .await;
    assert!(matches!(result, Err(EmbeddedError::Interrupted)), "{result:?}");
    id.expect("progress was reported")
}

/// Runs `spec` to its end; returns the final record and the ids of every record reported.
async fn run_to_end(dir: &Path, spec: JobSpec) -> (JobRecord, Vec<String>) {
    let mut seen = Vec::new();
    let trainer = Arc::new(FakeTrainer::default());
    let run = embedded::run(spec, dir.into(), trainer, Default::default(), std::future::pending(), |r| {
        seen.push(r.id.clone())
    });
    // A liveness bound, not a benchmark: the tiny job takes well under a second with the fake.
    let (record, _dir) = tokio::time::timeout(Duration::from_secs(60), run).await.expect("run finished").unwrap();
    (record, seen)
}

fn record(dir: &Path, id: &str) -> JobRecord {
    Store::open(&dir.join("coordinator.redb")).unwrap().get(id).unwrap().unwrap()
}

/// Interrupt `--job A`, then `metahrl run --job B` on the same artifacts: B runs (A used to
/// run first, to its end, while B waited queued), and A stays where it stopped, resumed by the
/// next `metahrl run --job A`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn run_runs_the_job_it_was_asked_for_and_leaves_the_other_resumable() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (tiny_spec(1), tiny_spec(2));
    let a_id = interrupt_mid_unit(dir.path(), a.clone(), 2).await;
    let a_stopped = record(dir.path(), &a_id);
    assert_eq!(a_stopped.status, JobStatus::Running);

    let (b_done, seen) = run_to_end(dir.path(), b.clone()).await;
    assert_eq!(b_done.status, JobStatus::Succeeded, "{:?}", b_done.error);
    assert_ne!(b_done.id, a_id);
    assert!(seen.iter().all(|id| *id == b_done.id), "{seen:?}");
    // A did not move while B ran.
    let a_after = record(dir.path(), &a_id);
    assert_eq!(a_after.status, JobStatus::Running);
    assert_eq!(a_after.next_unit, a_stopped.next_unit);
    assert_eq!(a_after.completed_env_steps, a_stopped.completed_env_steps);

    // Asked for again, A resumes under its own id rather than starting another job.
    let (a_done, _) = run_to_end(dir.path(), a).await;
    assert_eq!(a_done.id, a_id);
    assert_eq!(a_done.status, JobStatus::Succeeded, "{:?}", a_done.error);
    // And B, finished, is not run again: a new run of its spec is a new job.
    let (b_again, _) = run_to_end(dir.path(), b).await;
    assert_ne!(b_again.id, b_done.id);
    assert_eq!(Store::open(&dir.path().join("coordinator.redb")).unwrap().list().unwrap().len(), 3);
}

/// Every submitted job gets `runs/<name>-s<seed>-<id>` -> `../jobs/<id>`, through the job API
/// and `metahrl run` alike; `jobs/<id>` stays where the files are.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_job_is_linked_under_runs_by_name_and_seed() {
    let dir = tempfile::tempdir().unwrap();
    let mut spec = tiny_spec(3);
    spec.name = "my job/../x".into();
    let (done, _) = run_to_end(dir.path(), spec.clone()).await;
    let link = dir.path().join("runs").join(format!("my_job_.._x-s3-{}", done.id));
    assert_eq!(metahrl_coordinator::run_link_name(&spec, &done.id), format!("my_job_.._x-s3-{}", done.id));
    assert_eq!(std::fs::read_link(&link).unwrap(), Path::new("../jobs").join(&done.id));
    let through_link = std::fs::canonicalize(link.join("report.md")).unwrap();
    assert_eq!(through_link, std::fs::canonicalize(dir.path().join("jobs").join(&done.id).join("report.md")).unwrap());

    // A job submitted to the service (here queued, no scheduler) is linked at submission.
    let coordinator =
        metahrl_coordinator::Coordinator::open(dir.path().into(), Arc::new(FakeTrainer::default())).unwrap();
    let queued = coordinator.submit(tiny_spec(4)).unwrap();
    let link = dir.path().join("runs").join(format!("tiny-s4-{}", queued.id));
    assert_eq!(std::fs::read_link(&link).unwrap(), Path::new("../jobs").join(&queued.id));
}
