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

/// How [`run`] runs a job beside its spec; the results do not depend on it.
#[derive(Clone)]
pub struct RunOptions {
    /// Units at once (see `CoordinatorConfig::concurrent_units`).
    pub concurrent_units: usize,
    /// Films each trained skill for the report.
    pub film: Option<crate::SkillFilm>,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions { concurrent_units: crate::DEFAULT_CONCURRENT_UNITS, film: None }
    }
}

/// Runs `spec` to its end (or resumes it), calling `on_progress` with every recorded step.
/// Returns the final record, and the artifacts directory.
pub async fn run(
    spec: JobSpec,
    data_dir: PathBuf,
    trainer: Arc<dyn Trainer>,
    options: RunOptions,
    shutdown: impl std::future::Future<Output = ()>,
    mut on_progress: impl FnMut(&JobRecord),
) -> Result<(JobRecord, PathBuf), EmbeddedError> {
    let coordinator = Coordinator::open(data_dir, trainer)?;
    coordinator.set_concurrent_units(options.concurrent_units);
    if let Some(film) = options.film {
        coordinator.set_skill_film(film);
    }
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

/// `metahrl run` at a terminal: [`run`] with a header and progress on stderr (bars in `bars`
/// at a terminal, which the caller's log writer should print around; see [`ProgressLine`]),
/// and the outcome, results digest and report on stdout. Returns the final record.
pub async fn run_in_terminal(
    spec: JobSpec,
    data_dir: PathBuf,
    trainer: Arc<dyn Trainer>,
    threads: usize,
    options: RunOptions,
    bars: indicatif::MultiProgress,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<JobRecord, EmbeddedError> {
    let planned = spec.planned_env_steps().total;
    eprintln!(
        "metahrl run: job {:?}, {} units ({} at once), {} planned env steps, {threads} rollout threads, artifacts in {}",
        spec.name,
        crate::pipeline::plan(&spec).len(),
        options.concurrent_units,
        human(planned as f64),
        data_dir.display()
    );
    let mut line = ProgressLine::new(planned, bars);
    let result = run(spec, data_dir, trainer, options, shutdown, |r| line.update(r)).await;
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

/// The progress of `metahrl run`. At a terminal, indicatif bars in `bars`: one for the job
/// (env steps of the plan, units done, rate, ETA) and one per running unit (its iterations),
/// which log lines written through the same `MultiProgress` (`MultiProgress::suspend`) print
/// above instead of through. Redirected, one plain line every 15 s.
pub struct ProgressLine {
    planned: u64,
    started: std::time::Instant,
    first_steps: Option<u64>,
    last_draw: Option<std::time::Instant>,
    tty: bool,
    bars: indicatif::MultiProgress,
    job: Option<indicatif::ProgressBar>,
    units: std::collections::BTreeMap<u32, indicatif::ProgressBar>,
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

fn style(template: &str) -> indicatif::ProgressStyle {
    indicatif::ProgressStyle::with_template(template)
        .expect("the templates are constants of this file, checked by its tests")
        .progress_chars("=> ")
}

const JOB_TEMPLATE: &str = "[{prefix}] [{bar:30}] {msg}";
const UNIT_TEMPLATE: &str = "  {prefix:40} [{bar:20}] {pos}/{len}";

impl ProgressLine {
    /// A display for a job of `planned` env steps, started now, drawn in `bars` at a terminal.
    pub fn new(planned: u64, bars: indicatif::MultiProgress) -> Self {
        use std::io::IsTerminal as _;
        let tty = std::io::stderr().is_terminal();
        ProgressLine {
            planned,
            started: std::time::Instant::now(),
            first_steps: None,
            last_draw: None,
            tty,
            bars,
            job: None,
            units: Default::default(),
        }
    }

    pub fn update(&mut self, r: &JobRecord) {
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
        let stage = if p.running.is_empty() { p.stage.clone() } else { stages(&p.running) };
        let stage = if stage.is_empty() || r.status.is_terminal() { r.status.name().to_owned() } else { stage };
        let summary = format!(
            "{}/{} units done | {}/{} env steps | {} steps/s | elapsed {} | ETA {}",
            p.units_done,
            p.units_total,
            human(p.env_steps as f64),
            human(self.planned as f64),
            human(rate),
            clock(elapsed),
            eta,
        );
        if self.tty {
            self.draw(r, stage, summary);
            return;
        }
        // Every running unit with its iteration; a record from before concurrent units has
        // only the last reporting one.
        let running = if p.running.is_empty() {
            format!("{} {}/{}", p.unit, p.iteration, p.iterations_total)
        } else {
            let units: Vec<String> =
                p.running.iter().map(|u| format!("{} {}/{}", u.unit, u.iteration, u.iterations_total)).collect();
            units.join(", ")
        };
        let line = format!("[{stage}] {summary} | running {running}");
        // Through the bars, so that nothing interleaves with a log line being written.
        self.bars.suspend(|| eprintln!("{line}"));
    }

    /// The bars: the job's, then one per running unit in plan order.
    fn draw(&mut self, r: &JobRecord, stage: String, summary: String) {
        let p = &r.progress;
        let job = self.job.get_or_insert_with(|| {
            let bar = self.bars.add(indicatif::ProgressBar::new(self.planned.max(1)));
            bar.set_style(style(JOB_TEMPLATE));
            bar
        });
        job.set_prefix(stage);
        job.set_position(p.env_steps.min(self.planned));
        job.set_message(summary);
        let running: std::collections::BTreeMap<u32, &crate::store::RunningUnit> =
            p.running.iter().map(|u| (u.unit_index, u)).collect();
        self.units.retain(|index, bar| {
            let keep = running.contains_key(index);
            if !keep {
                bar.finish_and_clear();
            }
            keep
        });
        for (index, u) in running {
            let bar = self.units.entry(index).or_insert_with(|| {
                let bar = self.bars.add(indicatif::ProgressBar::new(u.iterations_total.max(1)));
                bar.set_style(style(UNIT_TEMPLATE));
                bar.set_prefix(u.unit.clone());
                bar
            });
            bar.set_position(u.iteration.min(u.iterations_total));
        }
        if r.status.is_terminal() {
            for bar in std::mem::take(&mut self.units).into_values() {
                bar.finish_and_clear();
            }
            job.finish();
        }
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

#[cfg(test)]
mod tests {
    #[test]
    fn the_progress_templates_parse() {
        for t in [super::JOB_TEMPLATE, super::UNIT_TEMPLATE] {
            assert!(indicatif::ProgressStyle::with_template(t).is_ok(), "{t}");
        }
    }
}
