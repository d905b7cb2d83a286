//! The gRPC job API `metahrl.v1.Coordinator`: wire messages in, validated domain values to the
//! [`crate::Coordinator`], records back out. Authentication is an interceptor in front of it
//! (see `metahrl_serve::auth`).

use std::pin::Pin;
use std::sync::Arc;

use metahrl_job::JobSpec;
use metahrl_proto::pb;
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

use crate::store::{JobRecord, JobStatus, StoreError};
use crate::{Coordinator, SubmitError};

/// `ListJobs` page size when the request gives none, and the largest accepted. A maximal job
/// message is about 19 KB (a 4 KiB description, a 128-byte name, 16 inline configurations in
/// each table, the resolved hyperparameters, an error); a page of 150 of them is 2.8 MiB,
/// within the default 4 MiB client message limit with room for fields still to come
/// (`maximal_pages_fit_a_default_client` measures it). A job with a large maze grid is bigger;
/// [`MAX_PAGE_BYTES`] bounds those pages.
pub const DEFAULT_PAGE_SIZE: usize = 100;
pub const MAX_PAGE_SIZE: usize = 150;
/// Most encoded bytes of the jobs of one `ListJobs` page: a page ends early (with a
/// `next_page_token`) rather than pass it, whatever `page_size` says. The count alone did not
/// bound it: a 64x64 grid padded with spaces makes a spec of 63.5 KB, and a default page of
/// such jobs was 5.5 MB. A MiB under the 4 MiB a default client accepts, for the framing and
/// fields still to come; a page always holds at least one job (a spec is at most 64 KiB).
pub const MAX_PAGE_BYTES: usize = 3 * 1024 * 1024;

/// The tonic service over a shared [`Coordinator`].
#[derive(Debug, Clone)]
pub struct CoordinatorService {
    pub inner: Arc<Coordinator>,
}

/// A database failure as the API answers it: a lost data directory is `FailedPrecondition`
/// (nothing works until an operator restores it), a full disk or another I/O failure
/// `Unavailable` (the database reopens and the call may succeed when retried), the rest
/// `Internal`.
fn internal(e: StoreError) -> Status {
    tracing::error!(error = %e, "store error");
    let message = format!("coordinator database: {e}");
    match &e {
        StoreError::Lost { .. } => Status::failed_precondition(message),
        e if e.is_io() => Status::unavailable(message),
        _ => Status::internal(message),
    }
}

/// A refused request (`InvalidArgument`), its message bounded: a refusal may echo what the
/// client sent (a preset's name, a serde error quoting a field), and a 64 KiB echo made
/// trailers past what a client accepts (see `metahrl_serve::shown`).
fn invalid(e: impl std::fmt::Display) -> Status {
    Status::invalid_argument(metahrl_serve::shown::bounded_message(&e.to_string()))
}

/// Job ids are short and printable; anything else cannot name a job.
fn check_id(id: &str) -> Result<(), Status> {
    if id.is_empty() {
        return Err(Status::invalid_argument("job_id: is required"));
    }
    if id.len() > 64 || !id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-') {
        return Err(Status::invalid_argument("job_id: not a job id"));
    }
    Ok(())
}

/// The status a client is shown: `cancelling` for a running job whose cancel was asked for
/// and whose units are still stopping. CancelJob answered `running` there, which read as if the
/// cancel had been ignored.
fn shown_status(r: &JobRecord) -> &'static str {
    match r.status {
        JobStatus::Running if r.cancel_requested => "cancelling",
        status => status.name(),
    }
}

fn progress(r: &JobRecord) -> pb::JobProgress {
    let p = &r.progress;
    // A job that has ended runs nothing, whatever its last progress report said.
    let running = if r.status.is_terminal() { &[][..] } else { &p.running[..] };
    pb::JobProgress {
        job_id: r.id.clone(),
        status: shown_status(r).to_owned(),
        stage: p.stage.clone(),
        unit: p.unit.clone(),
        unit_index: p.unit_index,
        units_total: p.units_total,
        iteration: p.iteration,
        iterations_total: p.iterations_total,
        env_steps: p.env_steps,
        env_steps_per_s: p.env_steps_per_s,
        metrics: p.metrics.iter().map(|(name, value)| pb::Metric { name: name.clone(), value: *value }).collect(),
        latest_metrics: p
            .latest_metrics
            .iter()
            .map(|(name, value)| pb::Metric { name: name.clone(), value: *value })
            .collect(),
        units_done: p.units_done,
        running: running
            .iter()
            .map(|u| pb::RunningUnit {
                unit: u.unit.clone(),
                unit_index: u.unit_index,
                stage: u.stage.clone(),
                iteration: u.iteration,
                iterations_total: u.iterations_total,
                env_steps: u.env_steps,
                env_steps_per_s: u.env_steps_per_s,
            })
            .collect(),
    }
}

/// A WatchJob message: the job's progress without the last step's metrics, which
/// `latest_metrics` holds (see `WatchJob` in coordinator.proto).
fn watch_message(r: &JobRecord) -> pb::JobProgress {
    pb::JobProgress { metrics: Vec::new(), ..progress(r) }
}

/// Whether `next` must go to a watcher at once rather than at the next interval: the status,
/// the units done or planned, or which units run changed. Env steps, iterations, rates and
/// metrics alone wait for the interval.
fn changes_units_or_status(last: &pb::JobProgress, next: &pb::JobProgress) -> bool {
    last.status != next.status
        || last.units_done != next.units_done
        || last.units_total != next.units_total
        || last.running.len() != next.running.len()
        || last.running.iter().zip(&next.running).any(|(a, b)| a.unit_index != b.unit_index)
}

pub fn job_message(r: &JobRecord, artifacts_dir: String) -> pb::Job {
    pb::Job {
        job_id: r.id.clone(),
        status: shown_status(r).to_owned(),
        spec: Some(pb::JobSpec::from(&r.spec)),
        progress: Some(progress(r)),
        error: r.error.clone().unwrap_or_default(),
        artifacts_dir,
        planned_env_steps: r.spec.planned_env_steps().total,
        created_unix_ms: r.created_unix_ms,
        updated_unix_ms: r.updated_unix_ms,
    }
}

pub fn results_message(r: &JobRecord) -> pb::JobResults {
    let mut m = tables_message(r);
    m.results_digest = results_digest(&m);
    m.job_id = r.id.clone();
    m.status = r.status.name().to_owned();
    m
}

/// The digest of the tables alone (not the job id or status): prost encodes fields in number
/// order and floats bit for bit, so equal tables give equal bytes. Empty when there are no
/// tables yet (a job of the skills stage only, or one that has not reached meta-test): the
/// SHA-256 of nothing (`e3b0c442...`) would look like a result that every such job shares.
pub fn results_digest(m: &pb::JobResults) -> String {
    use prost::Message as _;
    use sha2::Digest as _;
    if m.table1.is_empty() && m.figure2.is_empty() && m.table2.is_empty() {
        return String::new();
    }
    let tables = pb::JobResults {
        table1: m.table1.clone(),
        figure2: m.figure2.clone(),
        table2: m.table2.clone(),
        ..Default::default()
    };
    sha2::Sha256::digest(tables.encode_to_vec()).iter().map(|b| format!("{b:02x}")).collect()
}

fn tables_message(r: &JobRecord) -> pb::JobResults {
    let res = &r.results;
    pb::JobResults {
        results_digest: String::new(),
        job_id: r.id.clone(),
        status: r.status.name().to_owned(),
        table1: res
            .table1
            .iter()
            .map(|t| pb::Table1Row {
                preset: t.preset.name().to_owned(),
                skill: t.skill.name().to_owned(),
                init: t.init.name().to_owned(),
                mean: t.mean,
                std: t.std,
                episodes: t.episodes,
                env: Some(pb::EnvConfig::from(&t.preset.config())),
            })
            .collect(),
        figure2: res
            .table1
            .iter()
            .map(|t| pb::Figure2Curve {
                preset: t.preset.name().to_owned(),
                skill: t.skill.name().to_owned(),
                init: t.init.name().to_owned(),
                reward: t.reward_after_update.clone(),
            })
            .collect(),
        table2: res
            .table2
            .iter()
            .map(|t| pb::Table2Row {
                setting: t.setting.name().to_owned(),
                init: t.init.name().to_owned(),
                success_fraction: t.success_fraction,
                steps_mean: t.steps_mean,
                steps_std: t.steps_std,
                episodes: t.episodes,
                successes: t.successes,
                env: Some(pb::EnvConfig::from(&t.setting.config())),
            })
            .collect(),
    }
}

impl CoordinatorService {
    fn job(&self, id: &str) -> Result<JobRecord, Status> {
        check_id(id)?;
        self.inner.store.get(id).map_err(internal)?.ok_or_else(|| Status::not_found(format!("no job {id}")))
    }

    /// The job as the API shows it: a running job blocked by a transient fault says so in
    /// `error` (with when it retries), so that `running` with no error means it is moving.
    fn message(&self, r: &JobRecord) -> pb::Job {
        let mut m = job_message(r, self.inner.job_dir(&r.id).display().to_string());
        if r.status == crate::store::JobStatus::Running
            && m.error.is_empty()
            && let Some(why) = self.inner.blocked(&r.id)
        {
            m.error = why;
        }
        m
    }
}

type ProgressStream = Pin<Box<dyn Stream<Item = Result<pb::JobProgress, Status>> + Send + 'static>>;
type FileStream = Pin<Box<dyn Stream<Item = Result<pb::JobFileChunk, Status>> + Send + 'static>>;

/// Bytes of one `JobFileChunk`: well under the 4 MiB a default client accepts, large enough
/// that a policy of some MB is a few messages.
pub const FILE_CHUNK_BYTES: usize = 256 * 1024;

#[tonic::async_trait]
impl pb::coordinator_server::Coordinator for CoordinatorService {
    async fn submit_job(&self, request: Request<pb::SubmitJobRequest>) -> Result<Response<pb::Job>, Status> {
        let req = request.into_inner();
        let spec = match (&req.spec, req.preset.as_str()) {
            (Some(_), p) if !p.is_empty() => {
                return Err(Status::invalid_argument("preset: give either a spec or a preset, not both"));
            }
            (Some(m), _) => JobSpec::try_from(m).map_err(invalid)?,
            (None, "") => return Err(Status::invalid_argument("spec: is required (or name a preset)")),
            (None, name) => crate::builtin_preset(name).map_err(invalid)?,
        };
        match self.inner.submit(spec) {
            Ok(r) => Ok(Response::new(self.message(&r))),
            Err(SubmitError::Invalid(e)) => Err(invalid(e)),
            Err(e @ SubmitError::QueueFull { .. }) => Err(Status::resource_exhausted(e.to_string())),
            Err(SubmitError::Store(e)) => Err(internal(e)),
        }
    }

    async fn get_job(&self, request: Request<pb::GetJobRequest>) -> Result<Response<pb::Job>, Status> {
        let r = self.job(&request.into_inner().job_id)?;
        Ok(Response::new(self.message(&r)))
    }

    /// One page of jobs: the token is the last job id of the previous page (ids sort by
    /// creation), so pages neither skip nor repeat jobs submitted meanwhile.
    async fn list_jobs(&self, request: Request<pb::ListJobsRequest>) -> Result<Response<pb::ListJobsResponse>, Status> {
        let req = request.into_inner();
        let size = match req.page_size {
            0 => DEFAULT_PAGE_SIZE,
            n if n as usize > MAX_PAGE_SIZE => {
                return Err(Status::invalid_argument(format!("page_size: {n} is too large (at most {MAX_PAGE_SIZE})")));
            }
            n => n as usize,
        };
        let after = if req.page_token.is_empty() {
            None
        } else {
            // A token is the last job id of a page: one that names no job is not ours, and
            // read as a position it would silently restart the listing or skip jobs.
            let bad = || Status::invalid_argument("page_token: not a token from a ListJobs response");
            check_id(&req.page_token).map_err(|_| bad())?;
            if self.inner.store.get(&req.page_token).map_err(internal)?.is_none() {
                return Err(bad());
            }
            Some(req.page_token.as_str())
        };
        let (records, mut more) = self.inner.store.list_page(after, size).map_err(internal)?;
        let (mut jobs, mut bytes, mut last) = (Vec::with_capacity(records.len()), 0usize, None);
        for r in &records {
            use prost::Message as _;
            let m = self.message(r);
            // As a repeated field: the message, its length prefix and its tag.
            let len = m.encoded_len();
            let framed = len + prost::length_delimiter_len(len) + 1;
            if !jobs.is_empty() && bytes + framed > MAX_PAGE_BYTES {
                more = true;
                break;
            }
            bytes += framed;
            jobs.push(m);
            last = Some(r.id.as_str());
        }
        let next_page_token = match (more, last) {
            (true, Some(last)) => last.to_owned(),
            _ => String::new(),
        };
        Ok(Response::new(pb::ListJobsResponse { jobs, next_page_token }))
    }

    type WatchJobStream = ProgressStream;

    /// The job's state now, then what changed (see `WatchJob` in coordinator.proto): the hub
    /// publishes every recorded step, some ten a second for a small job with two units, and
    /// sending each made thousands of messages per job. Here a change of the status or of the
    /// units goes at once, anything else at most once per `watch_interval`, as the newest
    /// state then; the final status always goes, as the stream's last message.
    async fn watch_job(&self, request: Request<pb::WatchJobRequest>) -> Result<Response<Self::WatchJobStream>, Status> {
        let current = self.job(&request.into_inner().job_id)?;
        let mut rx = self.inner.hub.subscribe(&current);
        let interval = self.inner.watch_interval();
        let stream = async_stream(move |tx| async move {
            let record = rx.borrow_and_update().clone();
            let mut last = watch_message(&record);
            if tx.send(Ok(last.clone())).await.is_err() || record.status.is_terminal() {
                return;
            }
            let mut last_at = tokio::time::Instant::now();
            // A change that waits for the interval.
            let mut pending = false;
            loop {
                let record = tokio::select! {
                    changed = rx.changed() => {
                        if changed.is_err() {
                            return;
                        }
                        let record = rx.borrow_and_update().clone();
                        let next = watch_message(&record);
                        let now_or_later = record.status.is_terminal()
                            || changes_units_or_status(&last, &next)
                            || last_at.elapsed() >= interval;
                        if next == last || !now_or_later {
                            pending |= next != last;
                            continue;
                        }
                        record
                    }
                    () = tokio::time::sleep_until(last_at + interval), if pending => rx.borrow_and_update().clone(),
                    // A client that went away must free its stream now, not at the job's next
                    // change: a stalled job has none, and every abandoned watcher stayed.
                    () = tx.closed() => return,
                };
                last = watch_message(&record);
                if tx.send(Ok(last.clone())).await.is_err() || record.status.is_terminal() {
                    return;
                }
                last_at = tokio::time::Instant::now();
                pending = false;
            }
        });
        Ok(Response::new(stream))
    }

    async fn cancel_job(&self, request: Request<pb::CancelJobRequest>) -> Result<Response<pb::Job>, Status> {
        let id = request.into_inner().job_id;
        self.job(&id)?;
        let r = self.inner.cancel(&id).map_err(internal)?;
        Ok(Response::new(self.message(&r)))
    }

    async fn get_results(&self, request: Request<pb::GetResultsRequest>) -> Result<Response<pb::JobResults>, Status> {
        let r = self.job(&request.into_inner().job_id)?;
        Ok(Response::new(results_message(&r)))
    }

    type FetchJobFilesStream = FileStream;

    /// The job directory's files as chunks (see `FetchJobFiles` in coordinator.proto): the
    /// files are listed first, so that a path with nothing there is an error before the stream
    /// starts, then read and sent one after another on a blocking thread, a few chunks ahead of
    /// the client at most.
    async fn fetch_job_files(
        &self,
        request: Request<pb::FetchJobFilesRequest>,
    ) -> Result<Response<Self::FetchJobFilesStream>, Status> {
        let req = request.into_inner();
        let record = self.job(&req.job_id)?;
        let within = crate::job_files::relative_path(&req.path).map_err(|why| invalid(format!("path: {why}")))?;
        let root = self.inner.job_dir(&record.id);
        let listed = {
            let (root, within) = (root.clone(), within.clone());
            tokio::task::spawn_blocking(move || crate::job_files::list_files(&root, &within))
                .await
                .map_err(|e| Status::internal(format!("listing the job's files: {e}")))?
        };
        let files = match listed {
            Ok(Some(files)) => files,
            Ok(None) => {
                return Err(Status::not_found(format!(
                    "path: no file or directory {:?} in the directory of job {}",
                    req.path, record.id
                )));
            }
            Err(e) => return Err(Status::unavailable(format!("listing the files of job {}: {e}", record.id))),
        };
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tokio::task::spawn_blocking(move || {
            for (name, path) in files {
                match send_file(&tx, &name, &path) {
                    Ok(()) => {}
                    // Gone since it was listed: a running job removes a unit's checkpoints
                    // when the unit is done.
                    Err(SendFileError::Io(e)) if e.kind() == std::io::ErrorKind::NotFound => {}
                    Err(SendFileError::Io(e)) => {
                        let _ = tx.blocking_send(Err(Status::unavailable(format!("reading {name}: {e}"))));
                        return;
                    }
                    Err(SendFileError::Closed) => return,
                }
            }
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))))
    }
}

/// Why a file was not sent whole.
enum SendFileError {
    Io(std::io::Error),
    /// The client went away.
    Closed,
}

/// Sends the file at `path` as `name`: chunks in offset order, up to the size it had when
/// opened, the last one marked and carrying the SHA-256 of what was sent.
fn send_file(
    tx: &tokio::sync::mpsc::Sender<Result<pb::JobFileChunk, Status>>,
    name: &str,
    path: &std::path::Path,
) -> Result<(), SendFileError> {
    use sha2::Digest as _;
    use std::io::Read as _;
    let file = std::fs::File::open(path).map_err(SendFileError::Io)?;
    let size = file.metadata().map_err(SendFileError::Io)?.len();
    // Only the bytes there when it was opened: a file the job appends to meanwhile (its event
    // files, metrics) is sent as a consistent prefix, not as a moving target.
    let mut file = file.take(size);
    let (mut offset, mut hash) = (0u64, sha2::Sha256::new());
    loop {
        let mut data = Vec::with_capacity(FILE_CHUNK_BYTES.min(size.saturating_sub(offset) as usize));
        (&mut file).take(FILE_CHUNK_BYTES as u64).read_to_end(&mut data).map_err(SendFileError::Io)?;
        hash.update(&data);
        let end = offset + data.len() as u64;
        // The end of the file as opened, or earlier if it was shortened meanwhile.
        let last = end >= size || data.is_empty();
        let chunk = pb::JobFileChunk {
            path: name.to_owned(),
            offset,
            data: data.into(),
            size,
            last,
            sha256: if last {
                std::mem::take(&mut hash).finalize().iter().map(|b| format!("{b:02x}")).collect()
            } else {
                String::new()
            },
        };
        tx.blocking_send(Ok(chunk)).map_err(|_| SendFileError::Closed)?;
        if last {
            return Ok(());
        }
        offset = end;
    }
}

/// A stream fed by a task through a small channel (no extra stream-macro dependency).
fn async_stream<F, Fut>(f: F) -> ProgressStream
where
    F: FnOnce(tokio::sync::mpsc::Sender<Result<pb::JobProgress, Status>>) -> Fut,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    tokio::spawn(f(tx));
    Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))
}

#[cfg(test)]
mod tests {
    use super::*;
    use pb::coordinator_server::Coordinator as _;

    fn maximal_spec() -> JobSpec {
        let mut spec = crate::builtin_preset("quick").unwrap();
        spec.name = "n".repeat(metahrl_job::MAX_NAME_LEN);
        spec.description = "d".repeat(metahrl_job::MAX_DESCRIPTION_LEN);
        let own = |t: usize, i: usize| -> metahrl_core::config::TestConfig {
            let name = format!("{t}{i:0>63}");
            let v = serde_json::json!({"name": name, "friction": [0.123456789012345, 0.987654321098765],
                "torso_scale": 1.23456789012345, "ankle_scale": [0.1234567890123, 0.2345678901234,
                0.3456789012345, 0.4567890123456], "ctrl_range": 49.876543210987});
            serde_json::from_value(v).unwrap()
        };
        spec.table1_presets = (0..metahrl_job::MAX_TEST_CONFIGS).map(|i| own(1, i)).collect();
        spec.table2_presets = (0..metahrl_job::MAX_TEST_CONFIGS).map(|i| own(2, i)).collect();
        spec.validate().expect("maximal, still valid");
        spec
    }

    /// The adversarial round: a page of 300 maximal jobs was 4.2 MB and of 500 5.7 MB, over the
    /// 4 MiB a default gRPC client accepts, though the proto promised a page stays under it.
    #[test]
    fn maximal_pages_fit_a_default_client() {
        use prost::Message as _;
        let dir = tempfile::tempdir().unwrap();
        let store = crate::store::Store::open(&dir.path().join("db.redb")).unwrap();
        let mut record = store.create_job(maximal_spec(), u64::MAX, u32::MAX).unwrap();
        record.id = "job-999999".into();
        record.error = Some("e".repeat(1024));
        record.progress.metrics = (0..64).map(|i| (format!("metric/{i:0>40}"), f64::MAX)).collect();
        record.progress.latest_metrics = record.progress.metrics.iter().cloned().collect();
        let one = job_message(&record, "a".repeat(256));
        let page = pb::ListJobsResponse { jobs: vec![one; MAX_PAGE_SIZE], next_page_token: "job-999999".into() };
        let bytes = page.encoded_len();
        assert!(bytes < 4 * 1024 * 1024, "a page of {MAX_PAGE_SIZE} maximal jobs is {bytes} bytes");
    }

    /// A default page of maximal jobs (a spec of 63.5 KB each: a 64x64 grid padded with
    /// spaces) was 5.5 MB, over the 4 MiB a default client accepts: a page ends early by size,
    /// and the pages together still list every job once.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_page_of_large_jobs_ends_early_under_the_message_limit() {
        use prost::Message as _;
        let dir = tempfile::tempdir().unwrap();
        let coordinator = Coordinator::open(dir.path().to_path_buf(), std::sync::Arc::new(crate::NoTrainer)).unwrap();
        let mut spec = maximal_spec();
        // As large as an accepted spec gets, in its longest field.
        spec.description = "d".repeat(60 * 1024);
        let total = DEFAULT_PAGE_SIZE + 10;
        for _ in 0..total {
            coordinator.store.create_job(spec.clone(), 0, 1).unwrap();
        }
        let service = CoordinatorService { inner: coordinator };
        let (mut seen, mut token, mut pages) = (Vec::new(), String::new(), 0);
        loop {
            let req = Request::new(pb::ListJobsRequest { page_size: 0, page_token: token.clone() });
            let page = service.list_jobs(req).await.unwrap().into_inner();
            let bytes = page.encoded_len();
            assert!(bytes < 4 * 1024 * 1024, "a page of {} large jobs is {bytes} bytes", page.jobs.len());
            assert!(!page.jobs.is_empty());
            seen.extend(page.jobs.into_iter().map(|j| j.job_id));
            pages += 1;
            if page.next_page_token.is_empty() {
                break;
            }
            token = page.next_page_token;
        }
        assert!(pages > 2, "{pages} pages");
        let mut unique = seen.clone();
        unique.dedup();
        assert_eq!((seen.len(), unique.len()), (total, total));
    }

    /// SubmitJob on a full disk answered `Internal`, as if the service were broken: a failed
    /// commit is retryable (the database reopens), and a lost data directory needs an operator.
    #[test]
    fn database_failures_say_whether_a_retry_can_help() {
        let full = StoreError::Db(redb::Error::Io(std::io::Error::from_raw_os_error(28)));
        assert_eq!(internal(full).code(), tonic::Code::Unavailable);
        assert_eq!(internal(StoreError::Db(redb::Error::PreviousIo)).code(), tonic::Code::Unavailable);
        let lost = StoreError::Lost { file: "coordinator.redb".into(), why: "deleted".into() };
        assert_eq!(internal(lost).code(), tonic::Code::FailedPrecondition);
        assert_eq!(internal(StoreError::NotFound("job-1".into())).code(), tonic::Code::Internal);
    }

    /// A page token that names no job was read as a position: `aaa` restarted the listing.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_page_token_that_names_no_job_is_invalid() {
        let dir = tempfile::tempdir().unwrap();
        let coordinator = Coordinator::open(dir.path().to_path_buf(), std::sync::Arc::new(crate::NoTrainer)).unwrap();
        let first = coordinator.submit(crate::builtin_preset("quick").unwrap()).unwrap().id;
        coordinator.submit(crate::builtin_preset("quick").unwrap()).unwrap();
        let service = CoordinatorService { inner: coordinator };
        let list = |token: &str| {
            let req = Request::new(pb::ListJobsRequest { page_size: 1, page_token: token.into() });
            service.list_jobs(req)
        };
        for bad in ["aaa", "job-999999", "zzz", "../x"] {
            let status = list(bad).await.unwrap_err();
            assert_eq!(status.code(), tonic::Code::InvalidArgument, "{bad}");
            assert!(status.message().starts_with("page_token:"), "{bad}: {}", status.message());
        }
        let page = list(&first).await.unwrap().into_inner();
        assert_eq!(page.jobs.len(), 1);
        assert_ne!(page.jobs[0].job_id, first);
        let status = service
            .list_jobs(Request::new(pb::ListJobsRequest {
                page_size: MAX_PAGE_SIZE as u32 + 1,
                page_token: String::new(),
            }))
            .await
            .unwrap_err();
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
    }

    /// Abandoned WatchJob streams on a job that does not change kept their task and channel
    /// until the job ended (6.3 MB per 800 in the adversarial round).
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn abandoned_watchers_of_a_stalled_job_are_freed() {
        let dir = tempfile::tempdir().unwrap();
        let coordinator = Coordinator::open(dir.path().to_path_buf(), std::sync::Arc::new(crate::NoTrainer)).unwrap();
        // Nothing runs it: the job stays queued and its channel never changes.
        let id = coordinator.submit(crate::builtin_preset("quick").unwrap()).unwrap().id;
        let service = CoordinatorService { inner: coordinator.clone() };
        for _ in 0..1000 {
            let req = Request::new(pb::WatchJobRequest { job_id: id.clone() });
            let mut stream = service.watch_job(req).await.unwrap().into_inner();
            use tokio_stream::StreamExt as _;
            assert_eq!(stream.next().await.unwrap().unwrap().status, "queued");
            drop(stream);
        }
        let mut left = coordinator.hub.watchers(&id);
        for _ in 0..200 {
            if left == 0 {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            left = coordinator.hub.watchers(&id);
        }
        assert_eq!(left, 0, "watchers of 1000 closed streams still alive");
        // A watcher that stays open still sees the job's next change.
        let mut stream =
            service.watch_job(Request::new(pb::WatchJobRequest { job_id: id.clone() })).await.unwrap().into_inner();
        use tokio_stream::StreamExt as _;
        stream.next().await.unwrap().unwrap();
        coordinator.cancel(&id).unwrap();
        assert_eq!(stream.next().await.unwrap().unwrap().status, "cancelled");
    }

    /// A job without tables once reported e3b0c442..., the SHA-256 of nothing, as if it
    /// were a results digest that every such job shares.
    #[test]
    fn no_tables_no_digest() {
        assert_eq!(results_digest(&pb::JobResults::default()), "");
        let one =
            pb::JobResults { table2: vec![pb::Table2Row { episodes: 3, ..Default::default() }], ..Default::default() };
        let d = results_digest(&one);
        assert_eq!(d.len(), 64);
        assert_ne!(d, "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
    }
}
