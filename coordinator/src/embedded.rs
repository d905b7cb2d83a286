//! `metahrl run`: the whole pipeline in one process. The same [`Coordinator`] as the service
//! (database, runner, reports), with the trainer it is handed; no network API, so nothing needs
//! a token. Running it again on the same data directory resumes the unfinished job of the same
//! spec from its last checkpoint instead of starting another; it runs that job only, so other
//! unfinished jobs there stay as they are, each resumed by its own `metahrl run`.

use std::path::PathBuf;
use std::sync::Arc;

use metahrl_job::JobSpec;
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

/// Runs `spec` to its end (or resumes it), up to `concurrent_units` units at once, calling
/// `on_progress` with every recorded step. Returns the final record, and the artifacts
/// directory.
pub async fn run(
    spec: JobSpec,
    data_dir: PathBuf,
    trainer: Arc<dyn Trainer>,
    concurrent_units: usize,
    shutdown: impl std::future::Future<Output = ()>,
    mut on_progress: impl FnMut(&JobRecord),
) -> Result<(JobRecord, PathBuf), EmbeddedError> {
    let coordinator = Coordinator::open(data_dir, trainer)?;
    coordinator.set_concurrent_units(concurrent_units);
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
    // This job only: another unfinished job in the same directory (an interrupted run of
    // another spec or seed) waits for its own `metahrl run`, instead of running first.
    let scheduler = tokio::spawn(coordinator.clone().scheduler_of(id.clone()));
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

/// `metahrl run` at a terminal: [`run`] with a header and a progress line on stderr, and the
/// outcome, results digest and report on stdout. Returns the final record.
pub async fn run_in_terminal(
    spec: JobSpec,
    data_dir: PathBuf,
    trainer: Arc<dyn Trainer>,
    threads: usize,
    concurrent_units: usize,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<JobRecord, EmbeddedError> {
    let planned = spec.planned_env_steps().total;
    eprintln!(
        "metahrl run: job {:?}, {} units ({concurrent_units} at once), {} planned env steps, {threads} rollout threads, artifacts in {}",
        spec.name,
        crate::pipeline::plan(&spec).len(),
        human(planned as f64),
        data_dir.display()
    );
    let mut line = ProgressLine::new(planned);
    let result = run(spec, data_dir, trainer, concurrent_units, shutdown, |r| line.update(r)).await;
    eprintln!();
    let (record, dir) = result?;
    let wall = line.started.elapsed().as_secs_f64();
    println!("job {} {} in {} (wall {wall:.0} s)", record.id, record.status.name(), clock(wall));
    println!("results_digest: {}", crate::service::results_message(&record).results_digest);
    println!("report: {}", dir.join("report.md").display());
    if let Ok(report) = std::fs::read_to_string(dir.join("report.md")) {
        println!("\n{report}");
    }
    Ok(record)
}

/// The terminal progress line of `metahrl run`: stage, unit, iterations, env steps/s, ETA.
pub struct ProgressLine {
    planned: u64,
    started: std::time::Instant,
    first_steps: Option<u64>,
    last_draw: Option<std::time::Instant>,
    tty: bool,
}

fn human(n: f64) -> String {
    match n {
        n if n >= 1e6 => format!("{:.2}M", n / 1e6),
        n if n >= 1e3 => format!("{:.1}k", n / 1e3),
        n => format!("{n:.0}"),
    }
}

fn clock(s: f64) -> String {
    let s = s.max(0.0) as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

impl ProgressLine {
    /// A line for a job of `planned` env steps, started now.
    pub fn new(planned: u64) -> Self {
        use std::io::IsTerminal as _;
        let tty = std::io::stderr().is_terminal();
        ProgressLine { planned, started: std::time::Instant::now(), first_steps: None, last_draw: None, tty }
    }

    pub fn update(&mut self, r: &JobRecord) {
        use std::io::Write as _;
        let now = std::time::Instant::now();
        // A terminal gets 5 redraws a second; a log file one line every 15 s.
        let every = if self.tty { 0.2 } else { 15.0 };
        if self.last_draw.is_some_and(|t| now.duration_since(t).as_secs_f64() < every) && !r.status.is_terminal() {
            return;
        }
        self.last_draw = Some(now);
        let p = &r.progress;
        let first = *self.first_steps.get_or_insert(p.env_steps);
        let elapsed = now.duration_since(self.started).as_secs_f64();
        let rate = if elapsed > 1.0 { p.env_steps.saturating_sub(first) as f64 / elapsed } else { 0.0 };
        let eta = if rate > 0.0 { clock(self.planned.saturating_sub(p.env_steps) as f64 / rate) } else { "-".into() };
        // Every running unit with its iteration; a record from before concurrent units has
        // only the last reporting one.
        let running = if p.running.is_empty() {
            format!("{} {}/{}", p.unit, p.iteration, p.iterations_total)
        } else {
            let units: Vec<String> =
                p.running.iter().map(|u| format!("{} {}/{}", u.unit, u.iteration, u.iterations_total)).collect();
            units.join(", ")
        };
        let stage = if p.running.is_empty() { p.stage.clone() } else { stages(&p.running) };
        let line = format!(
            "[{}] {}/{} units done | running {} | {}/{} env steps | {} steps/s | elapsed {} | ETA {}",
            if stage.is_empty() { r.status.name() } else { &stage },
            p.units_done,
            p.units_total,
            running,
            human(p.env_steps as f64),
            human(self.planned as f64),
            human(rate),
            clock(elapsed),
            eta,
        );
        let mut err = std::io::stderr().lock();
        if self.tty {
            let _ = write!(err, "\r\x1b[2K{line}");
        } else {
            let _ = writeln!(err, "{line}");
        }
        let _ = err.flush();
    }
}

/// The stages of the running units, each once, in plan order (`skills+meta_test`).
fn stages(running: &[crate::store::RunningUnit]) -> String {
    let mut names: Vec<&str> = Vec::new();
    for u in running {
        if !names.contains(&u.stage.as_str()) {
            names.push(&u.stage);
        }
    }
    names.join("+")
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
