//! Durable state: jobs, their stage state and results, and every recorded metric row, in one
//! embedded redb database (`<data_dir>/coordinator.redb`).
//!
//! Why redb: pure Rust (no C compile, unlike rusqlite's bundled SQLite), ACID with
//! copy-on-write commits that survive a SIGKILL (an interrupted commit is rolled back on the
//! next open), and the coordinator's access pattern is key-value: a job record by id and metric
//! rows by (job, unit, iteration). Nothing here needs SQL.
//!
//! Each change is one write transaction: a job never exists half-created, and a unit's result
//! lands together with the job's advance to the next unit.

use std::path::{Path, PathBuf};
use std::sync::{RwLock, RwLockReadGuard};

use redb::{Database, ReadableDatabase, ReadableTable, ReadableTableMetadata, TableDefinition};
use serde::{Deserialize, Serialize};

use crate::results::Results;
use metahrl_job::JobSpec;

/// job id -> JSON [`JobRecord`].
const JOBS: TableDefinition<&str, &[u8]> = TableDefinition::new("jobs");
/// (job id, unit index, iteration) -> JSON [`MetricRow`]; a unit that resumes from a checkpoint
/// rewrites the rows of the iterations it repeats, so there are never duplicates.
const METRICS: TableDefinition<(&str, u32, u64), &[u8]> = TableDefinition::new("metrics");
/// Counters ("next_job").
const META: TableDefinition<&str, u64> = TableDefinition::new("meta");
/// Ids of the unfinished (queued or running) jobs: the queue limit counts them without reading
/// every record. Rebuilt from JOBS at every open, so databases from before it need nothing.
const UNFINISHED: TableDefinition<&str, ()> = TableDefinition::new("unfinished");

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database: {0}")]
    Db(#[from] redb::Error),
    #[error("corrupt record: {0}")]
    Json(#[from] serde_json::Error),
    #[error("no job {0}")]
    NotFound(String),
    /// The database file or its directory is not the one opened (deleted, moved or replaced
    /// under the running process): a commit would go to a file nobody will read again.
    #[error(
        "{file}: {why}; the database this process opened is no longer the data directory's, so nothing it \
         commits is durable: refusing all work (restore the data directory and restart)"
    )]
    Lost { file: String, why: String },
}

fn db<E: Into<redb::Error>>(e: E) -> StoreError {
    StoreError::Db(e.into())
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobStatus {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobStatus {
    pub fn name(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Succeeded => "succeeded",
            JobStatus::Failed => "failed",
            JobStatus::Cancelled => "cancelled",
        }
    }

    /// The status a [`JobStatus::name`] names, as the job API's messages carry it.
    pub fn from_name(name: &str) -> Option<JobStatus> {
        [JobStatus::Queued, JobStatus::Running, JobStatus::Succeeded, JobStatus::Failed, JobStatus::Cancelled]
            .into_iter()
            .find(|s| s.name() == name)
    }

    pub fn is_terminal(self) -> bool {
        matches!(self, JobStatus::Succeeded | JobStatus::Failed | JobStatus::Cancelled)
    }
}

/// Where a job is: the latest recorded step.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ProgressSnapshot {
    pub stage: String,
    pub unit: String,
    pub unit_index: u32,
    pub units_total: u32,
    pub iteration: u64,
    pub iterations_total: u64,
    /// Env steps of the whole job so far.
    pub env_steps: u64,
    pub env_steps_per_s: f64,
    pub metrics: Vec<(String, f64)>,
    /// Units finished, of `units_total`.
    #[serde(default)]
    pub units_done: u32,
    /// Every unit running now (several when the job runs units concurrently), in plan order;
    /// the fields above are those of the unit that reported last.
    #[serde(default)]
    pub running: Vec<RunningUnit>,
    /// The latest value of every metric the job's units have reported, by name: what WatchJob
    /// sends instead of every step's metrics (bounded by the metric names, some tens).
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub latest_metrics: std::collections::BTreeMap<String, f64>,
}

/// Where one running unit is.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RunningUnit {
    pub unit: String,
    pub unit_index: u32,
    pub stage: String,
    pub iteration: u64,
    pub iterations_total: u64,
    /// Env steps of this unit so far.
    pub env_steps: u64,
    pub env_steps_per_s: f64,
}

/// A record with only its status parsed.
#[derive(Deserialize)]
struct StatusOnly {
    status: JobStatus,
}

/// One job and its stage state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobRecord {
    pub id: String,
    pub spec: JobSpec,
    pub status: JobStatus,
    pub error: Option<String>,
    pub created_unix_ms: u64,
    pub updated_unix_ms: u64,
    /// Index of the first unit not yet completed; units before it have their results recorded.
    pub next_unit: u32,
    /// Units after `next_unit` that are completed too (units run concurrently finish out of
    /// order), ascending.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub done_units: Vec<u32>,
    /// Env steps of the completed units.
    pub completed_env_steps: u64,
    pub results: Results,
    pub progress: ProgressSnapshot,
    /// A user asked to cancel the running job; durable so that a restart honours it.
    #[serde(default)]
    pub cancel_requested: bool,
    /// Runs of this job that started and neither returned nor recorded any progress: the
    /// process died under them (killed, or aborted by a failed allocation). Reset by every
    /// progress report and every run that returns; see `MAX_STARTS_WITHOUT_PROGRESS`.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub starts_without_progress: u32,
}

fn is_zero(v: &u32) -> bool {
    *v == 0
}

impl JobRecord {
    /// Whether unit `index` of the job's plan has its result recorded.
    pub fn unit_done(&self, index: u32) -> bool {
        index < self.next_unit || self.done_units.binary_search(&index).is_ok()
    }

    /// Records unit `index` as done: `next_unit` moves past every done unit.
    pub fn mark_unit_done(&mut self, index: u32) {
        if let Err(at) = self.done_units.binary_search(&index) {
            self.done_units.insert(at, index);
        }
        while let Some(at) = self.done_units.iter().position(|&u| u <= self.next_unit) {
            if self.done_units[at] == self.next_unit {
                self.next_unit += 1;
            }
            self.done_units.remove(at);
        }
    }

    /// Units done, of the plan.
    /// Records unit `index` as not done: its output was found damaged and it runs again.
    pub fn unmark_unit_done(&mut self, index: u32) {
        if index < self.next_unit {
            // Every unit after it in the prefix stays done, now past `next_unit`.
            self.done_units.splice(0..0, index + 1..self.next_unit);
            self.next_unit = index;
        } else if let Ok(at) = self.done_units.binary_search(&index) {
            self.done_units.remove(at);
        }
    }

    pub fn units_done(&self) -> u32 {
        self.next_unit + self.done_units.len() as u32
    }
}

/// One recorded step of one unit (a line of metrics.csv).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricRow {
    pub unit_index: u32,
    pub unit: String,
    pub stage: String,
    pub iteration: u64,
    /// Env steps of the whole job at this step.
    pub env_steps: u64,
    /// Env steps of this unit at this step.
    #[serde(default)]
    pub unit_env_steps: u64,
    pub metrics: Vec<(String, f64)>,
}

impl MetricRow {
    /// `newer` written over this row at the same (unit, iteration): its fields and the metrics it
    /// names win, the metrics it does not name stay. A repeated iteration names the same metrics
    /// (it replaces the row); a unit's closing timing row (`time/unit_wall_s`, at the unit's last
    /// iteration) joins that iteration's metrics instead of erasing them.
    fn merged_with(self, newer: &MetricRow) -> MetricRow {
        let mut metrics: Vec<(String, f64)> =
            self.metrics.into_iter().filter(|(name, _)| newer.metrics.iter().all(|(n, _)| n != name)).collect();
        metrics.extend(newer.metrics.iter().cloned());
        MetricRow { metrics, ..newer.clone() }
    }
}

/// Opens (or creates) the file, saying so when redb had to repair it.
///
/// redb repairs a file that was not closed cleanly (a SIGKILL, a power cut, a failed commit):
/// it rebuilds the allocator and, when the newest commit slot is torn or fails its checksum,
/// rolls back to the previous commit. That silently drops the last committed change, so the
/// operator must hear of it, with the file's name.
fn open_database(path: &Path, #[cfg(test)] backend: Option<&tests::Flaky>) -> Result<Database, StoreError> {
    let repaired = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let seen = repaired.clone();
    let file = path.display().to_string();
    let mut builder = Database::builder();
    builder.set_repair_callback(move |session| {
            // Called repeatedly while the repair runs; announce it once.
            if !seen.swap(true, std::sync::atomic::Ordering::Relaxed) {
                tracing::warn!(
                    file,
                    progress = session.progress(),
                    "database was not closed cleanly; repairing it (a torn or corrupt newest commit is rolled back to the previous one)"
                );
            }
        });
    #[cfg(test)]
    let database = match backend {
        Some(b) => builder.create_with_backend(b.clone()),
        None => builder.create(path),
    };
    #[cfg(not(test))]
    let database = builder.create(path);
    let database = database.map_err(db)?;
    if repaired.load(std::sync::atomic::Ordering::Relaxed) {
        tracing::warn!(
            file = %path.display(),
            "database repaired; the last change before the crash may have been rolled back"
        );
    }
    Ok(database)
}

/// The coordinator's database.
///
/// After a failed commit (a full disk, an I/O error) redb refuses every later write with
/// "Previous I/O error occurred. Please close and re-open the database.", also once space is
/// free again; so the store does just that: it closes the database on such an error and
/// opens it again (redb repairs it to the last good commit) on the next call. Until the
/// reopen succeeds, every call answers with the error, and nothing is lost: the failed
/// transaction never committed.
pub struct Store {
    path: PathBuf,
    /// Device and inode of the database file and of its directory when opened; `None` for a
    /// storage that is not a file (tests).
    identity: Option<Identity>,
    /// Set once the identity was found changed: every later call fails with [`StoreError::Lost`].
    lost: std::sync::Mutex<Option<String>>,
    /// The file's length after the last commit (`None` for a storage that is not a file). An
    /// in place truncation (`truncate -s 0`, `: > file`) keeps the device and inode; a file
    /// shorter than what was committed has lost commits. Held across each commit and each
    /// check, so that a check never sees a commit half done (redb may shrink the file).
    committed_len: std::sync::Mutex<Option<u64>>,
    /// `None` between a failed write and the next successful reopen.
    db: RwLock<Option<Database>>,
    /// A storage that fails on demand, in place of the file (the reopen test).
    #[cfg(test)]
    backend: Option<tests::Flaky>,
}

/// Which file and directory a path names: (device, inode) of each.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Identity {
    file: (u64, u64),
    dir: (u64, u64),
}

impl Identity {
    fn of(path: &Path) -> std::io::Result<Identity> {
        use std::os::unix::fs::MetadataExt as _;
        let id = |m: std::fs::Metadata| (m.dev(), m.ino());
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        Ok(Identity { file: id(std::fs::metadata(path)?), dir: id(std::fs::metadata(dir)?) })
    }
}

/// The open database, for one call.
struct Open<'a>(RwLockReadGuard<'a, Option<Database>>);

impl std::ops::Deref for Open<'_> {
    type Target = Database;
    fn deref(&self) -> &Database {
        self.0.as_ref().expect("Store::db hands out only an open database")
    }
}

impl StoreError {
    /// An I/O failure (a full disk, EIO) or redb's refusal after one: the database must be
    /// closed and reopened, and the operation may succeed later.
    pub fn is_io(&self) -> bool {
        matches!(self, StoreError::Db(redb::Error::Io(_) | redb::Error::PreviousIo))
    }
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Store")
    }
}

impl Store {
    /// Opens (or creates) the database; redb repairs an interrupted commit here.
    pub fn open(path: &Path) -> Result<Store, StoreError> {
        Self::open_in(
            path,
            #[cfg(test)]
            None,
        )
    }

    fn open_in(path: &Path, #[cfg(test)] backend: Option<tests::Flaky>) -> Result<Store, StoreError> {
        let database = open_database(
            path,
            #[cfg(test)]
            backend.as_ref(),
        )?;
        let txn = database.begin_write().map_err(db)?;
        txn.open_table(JOBS).map_err(db)?;
        txn.open_table(METRICS).map_err(db)?;
        txn.open_table(META).map_err(db)?;
        {
            let jobs = txn.open_table(JOBS).map_err(db)?;
            let mut unfinished = txn.open_table(UNFINISHED).map_err(db)?;
            unfinished.retain(|_, _| false).map_err(db)?;
            for entry in jobs.iter().map_err(db)? {
                let (k, v) = entry.map_err(db)?;
                let record: StatusOnly = serde_json::from_slice(v.value())?;
                if !record.status.is_terminal() {
                    unfinished.insert(k.value(), ()).map_err(db)?;
                }
            }
        }
        txn.commit().map_err(db)?;
        #[cfg(test)]
        let identity = if backend.is_some() {
            None
        } else {
            Some(Identity::of(path).map_err(|e| StoreError::Db(redb::Error::Io(e)))?)
        };
        #[cfg(not(test))]
        let identity = Some(Identity::of(path).map_err(|e| StoreError::Db(redb::Error::Io(e)))?);
        let committed_len = match identity {
            Some(_) => Some(std::fs::metadata(path).map_err(|e| StoreError::Db(redb::Error::Io(e)))?.len()),
            None => None,
        };
        Ok(Store {
            path: path.to_owned(),
            identity,
            lost: std::sync::Mutex::new(None),
            committed_len: std::sync::Mutex::new(committed_len),
            db: RwLock::new(Some(database)),
            #[cfg(test)]
            backend,
        })
    }

    /// Fails with [`StoreError::Lost`] if the database file or its directory is no longer the
    /// one opened (`rm -rf` of the data directory, a file moved or replaced under the running
    /// process). redb keeps writing to the open, deleted file, and the process would report as
    /// done what vanishes at the next start; so every call checks first, and every commit
    /// after, and once lost the store stays lost. Two `stat`s a call: nothing beside a commit.
    pub fn verify(&self) -> Result<(), StoreError> {
        let lost = || self.lost.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(why) = lost().as_ref() {
            return Err(StoreError::Lost { file: self.path.display().to_string(), why: why.clone() });
        }
        let Some(opened) = self.identity else { return Ok(()) };
        let why = match Identity::of(&self.path) {
            Ok(now) if now == opened => match self.truncated() {
                None => return Ok(()),
                Some(why) => why,
            },
            Ok(now) if now.dir != opened.dir => "its directory was replaced".to_owned(),
            Ok(_) => "the file was replaced".to_owned(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => "the file or its directory was deleted".to_owned(),
            // Cannot tell (EIO, EACCES): not proof of loss; the call goes on and fails or
            // succeeds on its own.
            Err(_) => return Ok(()),
        };
        tracing::error!(file = %self.path.display(), why, "the database was deleted or replaced under the running coordinator; refusing all work");
        *lost() = Some(why.clone());
        Err(StoreError::Lost { file: self.path.display().to_string(), why })
    }

    /// Why the file is shorter than its last commit left it, if it is.
    fn truncated(&self) -> Option<String> {
        let committed = self.committed_len.lock().unwrap_or_else(|p| p.into_inner());
        let was = (*committed)?;
        // Cannot tell: not proof of loss (see `verify`).
        let now = std::fs::metadata(&self.path).ok()?.len();
        (now < was).then(|| format!("the file was truncated in place ({now} bytes, {was} when last committed)"))
    }

    /// Commits `txn` and records the file's length after it (see [`Store::committed_len`]).
    fn commit(&self, txn: redb::WriteTransaction) -> Result<(), StoreError> {
        let mut committed = self.committed_len.lock().unwrap_or_else(|p| p.into_inner());
        txn.commit().map_err(db)?;
        if committed.is_some() {
            // A file that cannot be measured now keeps the last length known.
            if let Ok(m) = std::fs::metadata(&self.path) {
                *committed = Some(m.len());
            }
        }
        Ok(())
    }

    /// The open database, reopened first if an I/O failure closed it.
    fn db(&self) -> Result<Open<'_>, StoreError> {
        // Before a reopen too: reopening a deleted file would create an empty database.
        self.verify()?;
        {
            let open = self.db.read().unwrap_or_else(|p| p.into_inner());
            if open.is_some() {
                return Ok(Open(open));
            }
        }
        let mut slot = self.db.write().unwrap_or_else(|p| p.into_inner());
        if slot.is_none() {
            *slot = Some(open_database(
                &self.path,
                #[cfg(test)]
                self.backend.as_ref(),
            )?);
            tracing::info!(file = %self.path.display(), "database reopened after an I/O failure");
            // The repair may have rolled back to the last good commit: that is now the file's
            // committed length.
            let mut committed = self.committed_len.lock().unwrap_or_else(|p| p.into_inner());
            if committed.is_some()
                && let Ok(m) = std::fs::metadata(&self.path)
            {
                *committed = Some(m.len());
            }
        }
        drop(slot);
        Ok(Open(self.db.read().unwrap_or_else(|p| p.into_inner())))
    }

    /// Closes the database after an I/O failure, so that the next call reopens it.
    fn after<T>(&self, r: Result<T, StoreError>) -> Result<T, StoreError> {
        if let Err(e) = &r
            && e.is_io()
        {
            let mut slot = self.db.write().unwrap_or_else(|p| p.into_inner());
            if slot.take().is_some() {
                tracing::warn!(
                    file = %self.path.display(),
                    error = %e,
                    "database write failed; closing it, to reopen on the next call"
                );
            }
        }
        r
    }

    /// Stores a new job with the next id (`job-000001`, ...), in one transaction.
    /// Stores a new job with the next id, reopening the database after an I/O failure.
    pub fn create_job(&self, spec: JobSpec, now_ms: u64, units_total: u32) -> Result<JobRecord, StoreError> {
        let r = self.create_job_once(spec, now_ms, units_total);
        self.after(r)
    }

    fn create_job_once(&self, spec: JobSpec, now_ms: u64, units_total: u32) -> Result<JobRecord, StoreError> {
        let txn = self.db()?.begin_write().map_err(db)?;
        let record = {
            let mut meta = txn.open_table(META).map_err(db)?;
            let n = meta.get("next_job").map_err(db)?.map(|g| g.value()).unwrap_or(1);
            meta.insert("next_job", n + 1).map_err(db)?;
            let record = JobRecord {
                id: format!("job-{n:06}"),
                spec,
                status: JobStatus::Queued,
                error: None,
                created_unix_ms: now_ms,
                updated_unix_ms: now_ms,
                next_unit: 0,
                done_units: Vec::new(),
                completed_env_steps: 0,
                results: Results::default(),
                progress: ProgressSnapshot { units_total, ..ProgressSnapshot::default() },
                cancel_requested: false,
                starts_without_progress: 0,
            };
            let mut jobs = txn.open_table(JOBS).map_err(db)?;
            jobs.insert(record.id.as_str(), serde_json::to_vec(&record)?.as_slice()).map_err(db)?;
            txn.open_table(UNFINISHED).map_err(db)?.insert(record.id.as_str(), ()).map_err(db)?;
            record
        };
        self.commit(txn)?;
        // Committed to the file this process opened: durable only if it is still the data
        // directory's.
        self.verify()?;
        Ok(record)
    }

    pub fn get(&self, id: &str) -> Result<Option<JobRecord>, StoreError> {
        let txn = self.db()?.begin_read().map_err(db)?;
        let jobs = txn.open_table(JOBS).map_err(db)?;
        match jobs.get(id).map_err(db)? {
            Some(g) => Ok(Some(serde_json::from_slice(g.value())?)),
            None => Ok(None),
        }
    }

    /// Every job, oldest first (ids sort by creation).
    pub fn list(&self) -> Result<Vec<JobRecord>, StoreError> {
        let txn = self.db()?.begin_read().map_err(db)?;
        let jobs = txn.open_table(JOBS).map_err(db)?;
        let mut out = Vec::new();
        for entry in jobs.iter().map_err(db)? {
            let (_, v) = entry.map_err(db)?;
            out.push(serde_json::from_slice(v.value())?);
        }
        Ok(out)
    }

    /// Up to `limit` jobs after the id `after` (none = from the first), oldest first, and
    /// whether more follow: one page of `ListJobs`, read without loading the others.
    pub fn list_page(&self, after: Option<&str>, limit: usize) -> Result<(Vec<JobRecord>, bool), StoreError> {
        use std::ops::Bound;
        let txn = self.db()?.begin_read().map_err(db)?;
        let jobs = txn.open_table(JOBS).map_err(db)?;
        let lower = match after {
            Some(id) => Bound::Excluded(id),
            None => Bound::Unbounded,
        };
        let mut out = Vec::new();
        let range: (Bound<&str>, Bound<&str>) = (lower, Bound::Unbounded);
        for entry in jobs.range(range).map_err(db)? {
            let (_, v) = entry.map_err(db)?;
            if out.len() == limit {
                return Ok((out, true));
            }
            out.push(serde_json::from_slice(v.value())?);
        }
        Ok((out, false))
    }

    /// Jobs that are queued or running (not finished), for the queue limit.
    pub fn count_unfinished(&self) -> Result<usize, StoreError> {
        let txn = self.db()?.begin_read().map_err(db)?;
        Ok(txn.open_table(UNFINISHED).map_err(db)?.len().map_err(db)? as usize)
    }

    /// Reads, changes and writes one job atomically, optionally with a metric row.
    pub fn update(
        &self,
        id: &str,
        row: Option<&MetricRow>,
        change: impl FnOnce(&mut JobRecord),
    ) -> Result<JobRecord, StoreError> {
        let r = self.update_once(id, row, change);
        self.after(r)
    }

    fn update_once(
        &self,
        id: &str,
        row: Option<&MetricRow>,
        change: impl FnOnce(&mut JobRecord),
    ) -> Result<JobRecord, StoreError> {
        let txn = self.db()?.begin_write().map_err(db)?;
        let record = {
            let mut jobs = txn.open_table(JOBS).map_err(db)?;
            let mut record: JobRecord = match jobs.get(id).map_err(db)? {
                Some(g) => serde_json::from_slice(g.value())?,
                None => return Err(StoreError::NotFound(id.to_owned())),
            };
            change(&mut record);
            jobs.insert(id, serde_json::to_vec(&record)?.as_slice()).map_err(db)?;
            if record.status.is_terminal() {
                txn.open_table(UNFINISHED).map_err(db)?.remove(id).map_err(db)?;
            }
            if let Some(row) = row {
                let mut metrics = txn.open_table(METRICS).map_err(db)?;
                let key = (id, row.unit_index, row.iteration);
                let earlier: Option<MetricRow> = match metrics.get(key).map_err(db)? {
                    Some(g) => Some(serde_json::from_slice(g.value())?),
                    None => None,
                };
                let merged = earlier.map(|e| e.merged_with(row));
                metrics.insert(key, serde_json::to_vec(merged.as_ref().unwrap_or(row))?.as_slice()).map_err(db)?;
            }
            record
        };
        self.commit(txn)?;
        self.verify()?;
        Ok(record)
    }

    /// The job's metric rows in (unit, iteration) order.
    pub fn metrics(&self, id: &str) -> Result<Vec<MetricRow>, StoreError> {
        let txn = self.db()?.begin_read().map_err(db)?;
        let metrics = txn.open_table(METRICS).map_err(db)?;
        let mut out = Vec::new();
        for entry in metrics.range((id, 0u32, 0u64)..=(id, u32::MAX, u64::MAX)).map_err(db)? {
            let (_, v) = entry.map_err(db)?;
            out.push(serde_json::from_slice(v.value())?);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, Mutex};

    use redb::{BackendError, StorageBackend};

    use super::*;

    /// Storage in memory that answers ENOSPC to every write while `full` is set, as a full
    /// disk does; reads always work. Clones share the bytes, as reopening a file does.
    #[derive(Debug, Clone, Default)]
    pub(super) struct Flaky {
        bytes: Arc<Mutex<Vec<u8>>>,
        full: Arc<AtomicBool>,
    }

    impl Flaky {
        fn check(&self) -> Result<(), BackendError> {
            if self.full.load(Ordering::SeqCst) {
                return Err(BackendError::Io(std::io::Error::from_raw_os_error(28)));
            }
            Ok(())
        }
        fn bytes(&self) -> std::sync::MutexGuard<'_, Vec<u8>> {
            self.bytes.lock().unwrap_or_else(|p| p.into_inner())
        }
    }

    impl StorageBackend for Flaky {
        fn len(&self) -> Result<u64, BackendError> {
            Ok(self.bytes().len() as u64)
        }
        fn read(&self, offset: u64, out: &mut [u8]) -> Result<(), BackendError> {
            let b = self.bytes();
            let at = offset as usize;
            let src =
                b.get(at..at + out.len()).ok_or_else(|| BackendError::Io(std::io::ErrorKind::UnexpectedEof.into()))?;
            out.copy_from_slice(src);
            Ok(())
        }
        fn set_len(&self, len: u64) -> Result<(), BackendError> {
            if len > self.bytes().len() as u64 {
                self.check()?;
            }
            self.bytes().resize(len as usize, 0);
            Ok(())
        }
        fn sync_data(&self) -> Result<(), BackendError> {
            self.check()
        }
        fn write(&self, offset: u64, data: &[u8]) -> Result<(), BackendError> {
            self.check()?;
            let mut b = self.bytes();
            let end = offset as usize + data.len();
            if b.len() < end {
                b.resize(end, 0);
            }
            b[offset as usize..end].copy_from_slice(data);
            Ok(())
        }
    }

    /// A unit's closing timing row lands at its last iteration: it joins that iteration's
    /// metrics (which it used to erase from metrics.csv), and a repeated iteration still replaces
    /// its row.
    #[test]
    fn a_row_at_the_same_iteration_keeps_the_metrics_it_does_not_name() {
        let store = Store::open_in(Path::new("merge.redb"), Some(Flaky::default())).unwrap();
        let spec = metahrl_job::builtin_preset("quick").unwrap();
        let job = store.create_job(spec, 1, 66).unwrap();
        let row = |env_steps, metrics: &[(&str, f64)]| MetricRow {
            unit_index: 0,
            unit: "skills/+x/pretrained".into(),
            stage: "skills".into(),
            iteration: 7,
            env_steps,
            unit_env_steps: env_steps,
            metrics: metrics.iter().map(|&(n, v)| (n.to_owned(), v)).collect(),
        };
        let write = |r: MetricRow| store.update(&job.id, Some(&r), |_| {}).unwrap();
        write(row(10, &[("charts/episodic_return", 1.0), ("losses/approx_kl", 0.01)]));
        write(row(10, &[("charts/episodic_return", 2.0), ("losses/approx_kl", 0.02)]));
        write(row(12, &[("time/unit_wall_s", 3.5)]));
        let rows = store.metrics(&job.id).unwrap();
        let expected =
            row(12, &[("charts/episodic_return", 2.0), ("losses/approx_kl", 0.02), ("time/unit_wall_s", 3.5)]);
        assert_eq!(rows, vec![expected]);
    }

    /// A full disk: after one failed commit redb refuses every later write ("Previous I/O
    /// error occurred") until the database is reopened, also once space is back. The store
    /// reopens it by itself; the failed change is not there, the earlier ones are.
    #[test]
    fn a_failed_commit_closes_the_database_and_the_next_call_reopens_it() {
        let disk = Flaky::default();
        let store = Store::open_in(Path::new("flaky.redb"), Some(disk.clone())).unwrap();
        let spec = metahrl_job::builtin_preset("quick").unwrap();
        let job = store.create_job(spec.clone(), 1, 66).unwrap();

        disk.full.store(true, Ordering::SeqCst);
        let failed = store.update(&job.id, None, |r| r.updated_unix_ms = 2);
        assert!(failed.as_ref().is_err_and(StoreError::is_io), "{failed:?}");
        assert!(store.create_job(spec.clone(), 3, 66).is_err(), "the disk is still full");

        disk.full.store(false, Ordering::SeqCst);
        let updated = store.update(&job.id, None, |r| r.updated_unix_ms = 4).unwrap();
        assert_eq!(updated.updated_unix_ms, 4);
        let second = store.create_job(spec, 5, 66).unwrap();
        assert_eq!(second.id, "job-000002", "the failed submission took no id");
        assert_eq!(store.list().unwrap().len(), 2);
    }

    /// A database file truncated in place keeps its device and inode, and was not noticed:
    /// the coordinator went on over a file that had lost its commits. A file shorter than its
    /// last commit left it is lost, as a deleted one is, and stays so.
    #[test]
    fn a_database_truncated_in_place_is_lost() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("coordinator.redb");
        let store = Store::open(&path).unwrap();
        let spec = metahrl_job::builtin_preset("quick").unwrap();
        let job = store.create_job(spec, 1, 66).unwrap();
        store.update(&job.id, None, |r| r.updated_unix_ms = 2).unwrap();
        store.verify().unwrap();
        let len = std::fs::metadata(&path).unwrap().len();
        // Same inode, fewer bytes: what `truncate -s` or `: > coordinator.redb` does.
        std::fs::OpenOptions::new().write(true).open(&path).unwrap().set_len(len / 2).unwrap();
        for (call, result) in [
            ("verify", store.verify().map(drop)),
            ("get", store.get(&job.id).map(drop)),
            ("update", store.update(&job.id, None, |r| r.updated_unix_ms = 3).map(drop)),
        ] {
            match result {
                Err(StoreError::Lost { why, .. }) => assert!(why.contains("truncated in place"), "{call}: {why}"),
                other => panic!("{call}: {other:?}"),
            }
        }
    }
}
