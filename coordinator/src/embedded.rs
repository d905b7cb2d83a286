//! `metahrl run`: the whole pipeline in one process. The same [`Coordinator`] as the service
//! (database, runner, reports), with the trainer it is handed; no network API, so nothing needs
//! a token. Running it again on the same data directory resumes the unfinished job of the same
//! spec from its last checkpoint instead of starting another.

use std::path::PathBuf;
use std::sync::Arc;

use metahrl_proto::job::JobSpec;
use tracing::info;

use crate::store::JobRecord;
use crate::{Coordinator, CoordinatorError, SubmitError, Trainer};

#[derive(Debug, thiserror::Error)]
pub enum EmbeddedError {
    #[error(transparent)]
    Coordinator(#[from] CoordinatorError),
    #[error("job: {0}")]
    Submit(#[from] SubmitError),
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    #[error("writing a report: {0}")]
    Report(String),
    #[error("interrupted: the job stays running in the database and resumes on the next run")]
    Interrupted,
}

/// Runs `spec` to its end (or resumes it), calling `on_progress` with every recorded step.
/// Returns the final record, and the artifacts directory.
pub async fn run(
    spec: JobSpec,
    data_dir: PathBuf,
    trainer: Arc<dyn Trainer>,
    shutdown: impl std::future::Future<Output = ()>,
    mut on_progress: impl FnMut(&JobRecord),
) -> Result<(JobRecord, PathBuf), EmbeddedError> {
    let coordinator = Coordinator::open(data_dir, trainer)?;
    let unfinished = coordinator.store.list()?.into_iter().find(|j| !j.status.is_terminal() && j.spec == spec);
    let record = match unfinished {
        Some(r) => {
            info!(job_id = %r.id, next_unit = r.next_unit, "resuming the unfinished job of this spec");
            r
        }
        None => coordinator.submit(spec)?,
    };
    let id = record.id.clone();
    let mut rx = coordinator.hub.subscribe(&record);
    let scheduler = tokio::spawn(coordinator.clone().scheduler());
    tokio::pin!(shutdown);
    let outcome = loop {
        let current = rx.borrow_and_update().clone();
        on_progress(&current);
        if current.status.is_terminal() {
            break Ok(current);
        }
        tokio::select! {
            changed = rx.changed() => {
                if changed.is_err() {
                    break Err(EmbeddedError::Interrupted);
                }
            }
            _ = &mut shutdown => break Err(EmbeddedError::Interrupted),
        }
    };
    coordinator.begin_shutdown();
    // The runner stops at the unit's next recorded step; wait so the database closes cleanly.
    let _ = scheduler.await;
    let dir = coordinator.job_dir(&id);
    outcome.map(|r| (r, dir))
}

/// Rewrites every job's report files (report.md, results.json, metrics.csv, plots) from the
/// database in `data_dir`, e.g. after an upgrade that adds a plot. Returns the job directories.
pub fn rewrite_reports(data_dir: &std::path::Path) -> Result<Vec<PathBuf>, EmbeddedError> {
    let store = crate::store::Store::open(&data_dir.join("coordinator.redb"))?;
    let mut dirs = Vec::new();
    for job in store.list()? {
        let dir = crate::pipeline::JobDirs::new(data_dir, &job.id).root;
        let metrics = store.metrics(&job.id)?;
        crate::report::write_all(&dir, &job, &metrics)
            .map_err(|e| EmbeddedError::Report(format!("{}: {e}", dir.display())))?;
        dirs.push(dir);
    }
    Ok(dirs)
}
