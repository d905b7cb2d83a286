//! The stage runner: walks one job through its units, records every step and every unit's
//! result durably, stops when cancelled or shut down, and resumes after a restart from the
//! unfinished units and their last checkpoints.
//!
//! A job is planned ([`plan`]) into units: skills (each skill x each initialisation), meta-test
//! (each Table 1 preset x skill x initialisation), master and evaluate (each Table 2 setting x
//! initialisation). A unit's seed is derived from the job seed and the unit's identity, never
//! from its position, so adding a preset to a job does not change the other units' results.
//!
//! Units run on up to [`Pipeline::concurrent_units`] workers, each taking the first unit in
//! plan order whose inputs are done ([`Unit::reads_from`]): the four skills and the
//! initialisations train side by side, a meta-test starts as soon as its skill is trained.
//! With one worker the order is the plan's. The tables do not depend on the count: every unit
//! is a pure function of its request, and its rows sit at its place in the plan.
//!
//! A finished file is trusted only as far as it loads: a unit that fails on one of its inputs
//! (its error names a file a done unit wrote) sets that file aside as `.corrupt.N` and the unit
//! that wrote it runs again, once per run, before the reader is tried again; the job fails
//! only if the file is damaged again.
//!
//! A skill unit under the job's skill gate (`hyperparameters.skill_gate`) may train its skill
//! more than once, inside the one unit: its extra iterations and env steps come on top of the
//! plan's.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Instant;

use metahrl_core::SkillDirection;
use metahrl_core::config::TestConfig;
use metahrl_core::rng::derive_seed;
use metahrl_job::{Init, JobSpec, MasterFiles, Stage};
use tracing::{error, info, warn};

use crate::hub::ProgressHub;
use crate::job_files::{self, CheckpointHeader, Owner};
use crate::report;
use crate::results::{Table1Row, Table2Row, mean_std};
use crate::store::{JobRecord, JobStatus, MetricRow, ProgressSnapshot, RunningUnit, Store, StoreError};
use metahrl_job::{
    Context, EvaluateMaster, MasterTraining, MetaTest, Progress, SkillMethod, SkillTraining, TrainError, Trainer,
};
use metahrl_serve::{ProgressClock, Telemetry};

/// What one unit does.
#[derive(Debug, Clone, PartialEq)]
pub enum UnitKind {
    TrainSkill { skill: SkillDirection, init: Init },
    MetaTest { preset: TestConfig, skill: SkillDirection, init: Init },
    Master { setting: TestConfig, init: Init },
    Evaluate { setting: TestConfig, init: Init },
}

/// One step of the pipeline whose result is recorded as a whole.
#[derive(Debug, Clone, PartialEq)]
pub struct Unit {
    pub stage: Stage,
    pub kind: UnitKind,
}

impl Unit {
    /// Human-readable identity, e.g. `skills/+x/maml_second_order`.
    pub fn key(&self) -> String {
        match &self.kind {
            UnitKind::TrainSkill { skill, init } => format!("skills/{}/{}", skill.name(), init.name()),
            UnitKind::MetaTest { preset, skill, init } => {
                format!("meta_test/{}/{}/{}", preset.name(), skill.name(), init.name())
            }
            UnitKind::Master { setting, init } => format!("master/{}/{}", setting.name(), init.name()),
            UnitKind::Evaluate { setting, init } => format!("evaluate/{}/{}", setting.name(), init.name()),
        }
    }

    /// The unit's seed: derived from the job seed and the unit's identity.
    pub fn seed(&self, job_seed: u64) -> u64 {
        // A preset's code is its position in `Preset::ALL`, a user's configuration's a hash of
        // its name and values (`TestConfig::seed_code`).
        let path: Vec<u64> = match &self.kind {
            UnitKind::TrainSkill { skill, init } => vec![1, skill.index() as u64, init.code()],
            UnitKind::MetaTest { preset, skill, init } => {
                vec![2, preset.seed_code(), skill.index() as u64, init.code()]
            }
            UnitKind::Master { setting, init } => vec![3, setting.seed_code(), init.code()],
            UnitKind::Evaluate { setting, init } => vec![4, setting.seed_code(), init.code()],
        };
        derive_seed(job_seed, &path)
    }

    /// Whether this unit reads what `other` writes, and so must wait for it: a meta-test and
    /// a master read the skills of their initialisation, an evaluation its master.
    pub fn reads_from(&self, other: &Unit) -> bool {
        match (&self.kind, &other.kind) {
            (UnitKind::MetaTest { skill, init, .. }, UnitKind::TrainSkill { skill: s, init: i }) => {
                skill == s && init == i
            }
            (UnitKind::Master { init, .. }, UnitKind::TrainSkill { init: i, .. }) => init == i,
            (UnitKind::Evaluate { setting, init }, UnitKind::Master { setting: s, init: i }) => {
                setting == s && init == i
            }
            _ => false,
        }
    }

    /// The files the unit writes for later units to read.
    pub fn outputs(&self, dirs: &JobDirs) -> Vec<PathBuf> {
        match &self.kind {
            UnitKind::TrainSkill { skill, init } => vec![dirs.skill_policy(*skill, *init)],
            UnitKind::Master { setting, init } => std::iter::once(dirs.master_policy(setting, *init))
                .chain(SkillDirection::ALL.map(|s| dirs.fine_tuned_skill(setting, *init, s)))
                .collect(),
            UnitKind::MetaTest { .. } | UnitKind::Evaluate { .. } => Vec::new(),
        }
    }

    /// Iterations the unit reports (for progress totals).
    pub fn iterations(&self, spec: &JobSpec) -> u64 {
        let b = &spec.budget;
        match &self.kind {
            UnitKind::TrainSkill { init: Init::Pretrained, .. } => {
                b.effective_pretrain_iterations(spec.hyperparameters.skill_ppo.batch_env_steps)
            }
            UnitKind::TrainSkill { .. } => u64::from(b.meta_iterations),
            UnitKind::MetaTest { .. } => u64::from(b.meta_test_updates) + 1,
            UnitKind::Master { .. } => u64::from(b.master_iterations),
            UnitKind::Evaluate { .. } => u64::from(b.eval_episodes),
        }
    }
}

/// The job's units in execution order.
pub fn plan(spec: &JobSpec) -> Vec<Unit> {
    let inits = spec.inits();
    let mut units = Vec::new();
    for stage in Stage::ALL.into_iter().filter(|&s| spec.runs(s)) {
        match stage {
            Stage::Skills => {
                for &skill in &spec.skills {
                    for &init in &inits {
                        units.push(Unit { stage, kind: UnitKind::TrainSkill { skill, init } });
                    }
                }
            }
            Stage::MetaTest => {
                for preset in &spec.table1_presets {
                    for &skill in &spec.skills {
                        for &init in &inits {
                            let preset = preset.clone();
                            units.push(Unit { stage, kind: UnitKind::MetaTest { preset, skill, init } });
                        }
                    }
                }
            }
            Stage::Master | Stage::Evaluate => {
                for setting in &spec.table2_presets {
                    for &init in &inits {
                        let setting = setting.clone();
                        let kind = if stage == Stage::Master {
                            UnitKind::Master { setting, init }
                        } else {
                            UnitKind::Evaluate { setting, init }
                        };
                        units.push(Unit { stage, kind });
                    }
                }
            }
        }
    }
    units
}

/// Where a job's files live: `<data_dir>/jobs/<job id>/`.
#[derive(Debug, Clone)]
pub struct JobDirs {
    pub root: PathBuf,
}

impl JobDirs {
    pub fn new(data_dir: &Path, job_id: &str) -> Self {
        JobDirs { root: data_dir.join("jobs").join(job_id) }
    }

    pub fn skill_policy(&self, skill: SkillDirection, init: Init) -> PathBuf {
        metahrl_job::skill_policy_path(&self.root, skill, init)
    }

    /// The master of `setting` and `init` with its fine-tuned skills: see [`MasterFiles`].
    pub fn master_dir(&self, setting: &TestConfig, init: Init) -> PathBuf {
        metahrl_job::master_dir_path(&self.root, setting.name(), init)
    }

    pub fn fine_tuned_skill(&self, setting: &TestConfig, init: Init, skill: SkillDirection) -> PathBuf {
        MasterFiles::of(&self.master_dir(setting, init)).skill(skill)
    }

    pub fn master_policy(&self, setting: &TestConfig, init: Init) -> PathBuf {
        MasterFiles::of(&self.master_dir(setting, init)).master
    }

    pub fn checkpoint(&self, unit: &Unit) -> PathBuf {
        self.root.join("checkpoints").join(Self::unit_dir_name(unit)).join("checkpoint.bin")
    }

    /// Where the damaged checkpoints of `unit` are kept: `set-aside/checkpoints/<unit>/`, not
    /// in the unit's checkpoint directory, which is removed when the unit is done or the job
    /// fails.
    pub fn set_aside_checkpoints(&self, unit: &Unit) -> PathBuf {
        self.root.join(SET_ASIDE_DIR).join("checkpoints").join(Self::unit_dir_name(unit))
    }

    fn unit_dir_name(unit: &Unit) -> String {
        unit.key().replace('/', "__").replace('+', "p").replace('-', "m")
    }
}

/// Why the runner stopped a job.
#[derive(Debug, Clone)]
pub struct StopFlags {
    /// The user cancelled this job.
    pub cancel: Arc<AtomicBool>,
    /// The coordinator is shutting down: leave the job running, to resume on restart.
    pub shutdown: Arc<AtomicBool>,
}

impl StopFlags {
    fn stop_requested(&self) -> bool {
        self.cancel.load(Ordering::SeqCst) || self.shutdown.load(Ordering::SeqCst)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("job {0} does not exist")]
    NoJob(String),
    /// A full disk or another I/O failure outlasted the unit's retries; the job stays
    /// `running` and resumes from its last checkpoint when the runner is called again.
    #[error("job {job_id}: {error} (transient; the job stays running and is retried)")]
    Transient { job_id: String, error: String },
}

/// Attempts of one unit within one call of the runner when it fails with a transient I/O
/// error; the waits between them double from [`RETRY_FIRST_WAIT`].
const UNIT_ATTEMPTS: u32 = 5;
/// Runs of a job that may die without progress (see `JobRecord::starts_without_progress`)
/// before the next start fails it: the run, then two resumes. One death is a kill or a power
/// cut; a resume that dies again, twice, with nothing done in between, is the job itself.
pub const MAX_STARTS_WITHOUT_PROGRESS: u32 = 3;

/// Counts a run of a job out when it returns, by any path, panics included: only a run the
/// process died under stays counted.
struct CountedOut<'a> {
    pipeline: &'a Pipeline,
    job_id: &'a str,
}

impl Drop for CountedOut<'_> {
    fn drop(&mut self) {
        let reset = self.pipeline.store.update(self.job_id, None, |r| r.starts_without_progress = 0);
        if let Err(e) = reset {
            warn!(job_id = self.job_id, error = %e, "cannot record that the run returned");
        }
    }
}
const RETRY_FIRST_WAIT: std::time::Duration = std::time::Duration::from_millis(500);

/// Errors that say "the disk (or the descriptor table) is full now", not "this job is wrong":
/// space may be freed, so the unit is retried rather than the job failed for good. The texts
/// are matched because trainers and the learner client carry I/O errors as strings.
fn is_transient_text(text: &str) -> bool {
    const SIGNS: [&str; 5] = [
        "No space left on device",
        "Disk quota exceeded",
        "Previous I/O error",
        "Too many open files",
        "Input/output error",
    ];
    SIGNS.iter().any(|s| text.contains(s))
}

fn is_transient(e: &TrainError) -> bool {
    match e {
        TrainError::Stopped => false,
        // ENOSPC, EDQUOT, EMFILE, EIO.
        TrainError::Io(io) if matches!(io.raw_os_error(), Some(28 | 122 | 24 | 5)) => true,
        other => is_transient_text(&other.to_string()),
    }
}

/// Sleeps `wait`, waking early when the job is cancelled or the coordinator shuts down.
fn sleep_unless_stopped(wait: std::time::Duration, job: &JobRun<'_>) {
    let until = Instant::now() + wait;
    while Instant::now() < until && !job.stop_requested() {
        std::thread::sleep(std::time::Duration::from_millis(50).min(until.saturating_duration_since(Instant::now())));
    }
}

/// Removes the trainer's scratch directories (`<data_dir>/scratch/ckpt-*`) that a failed unit
/// may leave half-written. Every running unit has one there, so call it only when no other
/// unit of the job runs.
fn clean_scratch(data_dir: &Path) {
    let Ok(entries) = std::fs::read_dir(data_dir.join("scratch")) else { return };
    for entry in entries.flatten() {
        if entry.file_name().to_string_lossy().starts_with("ckpt-") {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

fn now_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

/// The runner of one coordinator: the store, the trainer and where progress goes.
#[derive(Clone)]
pub struct Pipeline {
    pub store: Arc<Store>,
    pub trainer: Arc<dyn Trainer>,
    pub data_dir: PathBuf,
    pub hub: Arc<ProgressHub>,
    pub telemetry: Arc<Telemetry>,
    /// Most units of a job that run at once (see [`Pipeline::run_job`]); shared with the
    /// coordinator, which sets it from its configuration.
    pub concurrent_units: Arc<AtomicUsize>,
    /// Films each skill when the skills stage ends, for the report; set once by the binary.
    pub film: Arc<std::sync::OnceLock<SkillFilm>>,
    /// Jobs that cannot proceed now for a transient fault (a full disk), with what and until
    /// when: shown by `GetJob` as the job's error while it stays `running`. In memory, as the
    /// fault is often one that stops the database from committing too.
    pub blocked: Arc<Mutex<HashMap<String, String>>>,
}

impl Pipeline {
    /// Records that `job_id` is blocked by `why` (shown until it makes progress again).
    pub fn set_blocked(&self, job_id: &str, why: String) {
        self.blocked.lock().unwrap_or_else(|p| p.into_inner()).insert(job_id.to_owned(), why);
    }

    /// The job made progress, or ended: it is no longer blocked.
    pub fn clear_blocked(&self, job_id: &str) {
        let mut b = self.blocked.lock().unwrap_or_else(|p| p.into_inner());
        if !b.is_empty() {
            b.remove(job_id);
        }
    }

    /// What blocks `job_id` now, if anything.
    pub fn blocked(&self, job_id: &str) -> Option<String> {
        self.blocked.lock().unwrap_or_else(|p| p.into_inner()).get(job_id).cloned()
    }
}

/// Default `Pipeline::concurrent_units`: two, so that on two cores one unit's update runs
/// while another's rollouts do.
pub const DEFAULT_CONCURRENT_UNITS: usize = 2;

/// The job directory's folder of damaged files kept for inspection (see `JobDirs::set_aside_checkpoints`).
pub const SET_ASIDE_DIR: &str = "set-aside";

/// The job directory's folder of skill videos.
pub const VIDEO_DIR: &str = "videos";

/// One episode of a trained skill policy to film (see [`SkillFilm`]).
#[derive(Debug, Clone)]
pub struct SkillClip {
    pub policy: PathBuf,
    pub skill: SkillDirection,
    pub reward: metahrl_core::task::SkillRewardOptions,
    /// Time limit of the episode; it ends earlier when the ant falls.
    pub max_steps: u32,
    /// The episode's seed (reset noise and sampled actions).
    pub seed: u64,
    /// The animated PNG to write.
    pub out: PathBuf,
}

/// Films a [`SkillClip`] into an animated PNG. The binary hands one over (MuJoCo's offscreen
/// renderer, which needs EGL); this crate links neither, so without one there are no videos.
pub type SkillFilm = Arc<dyn Fn(&SkillClip) -> Result<(), String> + Send + Sync>;

/// Why a job's workers stopped starting units.
enum Ended {
    /// Cancelled, or the coordinator is shutting down.
    Stopped,
    /// A unit failed for good: the job fails with this message.
    Failed(String),
    /// The runner cannot go on now (a unit still failing on I/O, the database): the job stays
    /// running and is tried again.
    Error(PipelineError),
}

/// Which of a job's units are done and running: what its workers share, under one lock.
struct Schedule {
    done: Vec<bool>,
    /// Keyed by plan index, so the progress lists them in plan order.
    running: BTreeMap<usize, RunningUnit>,
    /// Env steps of the done units.
    completed_env_steps: u64,
    /// Set once: the first failure or stop. No unit starts after it.
    ended: Option<Ended>,
    /// Units run again in this run because a later unit found their output damaged; each
    /// only once, so a unit whose output is damaged again fails the job instead of looping.
    rerun: BTreeSet<usize>,
}

impl Schedule {
    /// Env steps of the whole job: the done units' and the running units' so far.
    fn job_env_steps(&self) -> u64 {
        self.completed_env_steps + self.running.values().map(|r| r.env_steps).sum::<u64>()
    }

    fn end(&mut self, why: Ended) {
        if self.ended.is_none() {
            self.ended = Some(why);
        }
    }
}

/// One job as its workers see it.
struct JobRun<'a> {
    job_id: &'a str,
    spec: &'a JobSpec,
    units: &'a [Unit],
    dirs: &'a JobDirs,
    owner: &'a Owner,
    stop: &'a StopFlags,
    /// Set when the job ends early (a unit failed): the other running units stop at their
    /// next step.
    abort: AtomicBool,
    schedule: Mutex<Schedule>,
    changed: Condvar,
}

impl JobRun<'_> {
    /// The done unit whose output unit `i` failed on, and that file: `error` names one of the
    /// files `i` reads (the trainers name the file they cannot load or verify, and transient
    /// I/O failures were retried before this).
    fn damaged_input(&self, i: usize, error: &str) -> Option<(usize, PathBuf)> {
        let unit = &self.units[i];
        self.units[..i].iter().enumerate().filter(|(_, u)| unit.reads_from(u)).find_map(|(j, u)| {
            u.outputs(self.dirs).into_iter().find(|p| error.contains(&p.display().to_string())).map(|p| (j, p))
        })
    }
    fn lock(&self) -> MutexGuard<'_, Schedule> {
        // A worker that panicked left the schedule as consistent as any step does (each change
        // is one statement); the others still need it to finish.
        self.schedule.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn stop_requested(&self) -> bool {
        self.stop.stop_requested() || self.abort.load(Ordering::SeqCst)
    }

    /// Whether unit `i` can start: every unit whose outputs it reads is done.
    fn ready(&self, s: &Schedule, i: usize) -> bool {
        let unit = &self.units[i];
        self.units[..i].iter().enumerate().all(|(j, u)| s.done[j] || !unit.reads_from(u))
    }
}

/// The [`Context`] a unit runs in.
struct UnitContext<'a> {
    pipeline: &'a Pipeline,
    job: &'a JobRun<'a>,
    unit_index: usize,
    unit_key: String,
    stage: Stage,
    iterations_total: u64,
    checkpoint: PathBuf,
    unit_env_steps: u64,
    /// The previous report, for the rate the progress shows (WatchJob).
    last: Option<(Instant, u64)>,
    rate: f64,
    /// The previous report, for the Prometheus counters and update times.
    clock: ProgressClock,
}

impl Context for UnitContext<'_> {
    fn report(&mut self, p: Progress) -> Result<(), TrainError> {
        let now = Instant::now();
        // Steps done since the last report in this process; a resumed unit restarts the clock.
        if let Some((t, steps)) = self.last {
            let dt = now.duration_since(t).as_secs_f64();
            if dt > 0.0 && p.env_steps >= steps {
                let r = (p.env_steps - steps) as f64 / dt;
                self.rate = if self.rate == 0.0 { r } else { 0.7 * self.rate + 0.3 * r };
            }
        }
        self.last = Some((now, p.env_steps));
        self.unit_env_steps = p.env_steps;
        // Registered only when the trainer runs in this process (see metahrl_serve::telemetry).
        self.pipeline.telemetry.report_progress(&mut self.clock, &p);
        // Under the schedule's lock, so that snapshots of concurrent units land in order.
        let mut s = self.job.lock();
        if let Some(r) = s.running.get_mut(&self.unit_index) {
            r.iteration = p.iteration;
            r.env_steps = p.env_steps;
            r.env_steps_per_s = self.rate;
        }
        let job_steps = s.job_env_steps();
        let running: Vec<RunningUnit> = s.running.values().cloned().collect();
        let row = MetricRow {
            unit_index: self.unit_index as u32,
            unit: self.unit_key.clone(),
            stage: self.stage.name().to_owned(),
            iteration: p.iteration,
            env_steps: job_steps,
            unit_env_steps: p.env_steps,
            metrics: p.metrics.clone(),
        };
        let (unit_key, stage, total, unit_index) =
            (self.unit_key.clone(), self.stage.name().to_owned(), self.iterations_total, self.unit_index as u32);
        let record = self
            .pipeline
            .store
            .update(self.job.job_id, Some(&row), |r| {
                r.updated_unix_ms = now_ms();
                r.starts_without_progress = 0;
                let mut latest_metrics = std::mem::take(&mut r.progress.latest_metrics);
                latest_metrics.extend(p.metrics.iter().cloned());
                r.progress = ProgressSnapshot {
                    stage,
                    unit: unit_key,
                    unit_index,
                    units_total: r.progress.units_total,
                    iteration: p.iteration,
                    iterations_total: total,
                    env_steps: job_steps,
                    env_steps_per_s: running.iter().map(|u| u.env_steps_per_s).sum(),
                    metrics: p.metrics,
                    units_done: r.units_done(),
                    running,
                    latest_metrics,
                };
            })
            .map_err(|e| TrainError::Failed(format!("recording progress: {e}")))?;
        self.pipeline.hub.publish(&record);
        drop(s);
        self.pipeline.clear_blocked(self.job.job_id);
        if self.stop_requested() { Err(TrainError::Stopped) } else { Ok(()) }
    }

    fn stop_requested(&self) -> bool {
        self.job.stop_requested()
    }

    fn identity(&self) -> (&str, &str) {
        (self.job.job_id, &self.unit_key)
    }

    fn waiting(&mut self, why: Option<String>) {
        match why {
            Some(why) => self.pipeline.set_blocked(self.job.job_id, format!("blocked: {}: {why}", self.unit_key)),
            None => self.pipeline.clear_blocked(self.job.job_id),
        }
    }

    /// Bound to this job, spec and unit, with a SHA-256 over the file (see [`job_files`]).
    fn save_checkpoint(&mut self, iteration: u64, state: &[u8]) -> Result<(), TrainError> {
        let header = CheckpointHeader {
            job_id: self.job.owner.job_id.clone(),
            spec_digest: self.job.owner.spec_digest.clone(),
            unit: self.unit_key.clone(),
            iteration,
            env_steps: self.unit_env_steps,
        };
        job_files::save_checkpoint(&self.checkpoint, &header, state).map_err(|e| TrainError::Failed(e.to_string()))
    }

    /// The newest intact checkpoint of this unit; a checkpoint of another job, spec or unit
    /// fails the unit (see [`job_files::load_checkpoint`]).
    fn load_checkpoint(&mut self) -> Result<Option<(u64, Vec<u8>)>, TrainError> {
        let aside = self.job.dirs.set_aside_checkpoints(&self.job.units[self.unit_index]);
        let found = job_files::load_checkpoint(&self.checkpoint, &aside, self.job.owner, &self.unit_key)
            .map_err(|e| TrainError::Failed(e.to_string()))?;
        Ok(found.map(|(header, state)| {
            // The unit continues counting from where the checkpoint was taken.
            self.unit_env_steps = header.env_steps;
            self.last = Some((Instant::now(), header.env_steps));
            self.clock.resumed_at(header.env_steps);
            (header.iteration, state)
        }))
    }
}

/// How one unit's run in this call of the runner ended.
enum UnitEnd {
    Done(Outcome),
    /// Cancelled, shut down, or stopped because another unit of the job failed.
    Stopped,
    Failed(TrainError),
    /// Still failing on I/O after [`UNIT_ATTEMPTS`].
    Transient(TrainError),
}
/// What a finished unit adds to the job's results.
enum Outcome {
    Nothing,
    Table1(Table1Row),
    Table2(Table2Row),
}

impl Pipeline {
    /// [`Pipeline::concurrent_units`], at least one.
    pub fn concurrent_units(&self) -> usize {
        self.concurrent_units.load(Ordering::SeqCst).max(1)
    }

    fn execute(
        &self,
        spec: &JobSpec,
        dirs: &JobDirs,
        unit: &Unit,
        ctx: &mut UnitContext<'_>,
    ) -> Result<Outcome, TrainError> {
        let b = spec.budget;
        let seed = unit.seed(spec.seed);
        let all_skills = |f: &dyn Fn(SkillDirection) -> PathBuf| SkillDirection::ALL.map(f);
        std::fs::create_dir_all(dirs.root.join("policies").join("skills"))?;
        match unit.kind.clone() {
            UnitKind::TrainSkill { skill, init } => {
                let method = match init {
                    Init::Maml(v) => SkillMethod::Maml(v),
                    Init::Pretrained => SkillMethod::Pretrain,
                };
                let job = SkillTraining {
                    skill,
                    method,
                    seed,
                    distribution: spec.training_distribution,
                    reward: spec.skill_reward,
                    budget: b,
                    hyper: spec.hyperparameters.clone(),
                    iterations: unit.iterations(spec),
                    output: dirs.skill_policy(skill, init),
                };
                self.trainer.train_skill(&job, ctx)?;
                Ok(Outcome::Nothing)
            }
            UnitKind::MetaTest { preset, skill, init } => {
                let job = MetaTest {
                    skill,
                    init,
                    preset: preset.clone(),
                    seed,
                    reward: spec.skill_reward,
                    budget: b,
                    hyper: spec.hyperparameters.clone(),
                    initial: dirs.skill_policy(skill, init),
                };
                let o = self.trainer.meta_test(&job, ctx)?;
                let expected = b.meta_test_updates as usize + 1;
                if o.reward_after_update.len() != expected {
                    return Err(TrainError::Failed(format!(
                        "meta-test returned {} rewards, expected {expected} (after 0..{} updates)",
                        o.reward_after_update.len(),
                        b.meta_test_updates
                    )));
                }
                Ok(Outcome::Table1(Table1Row {
                    preset,
                    skill,
                    init,
                    reward_after_update: o.reward_after_update,
                    mean: o.eval_mean,
                    std: o.eval_std,
                    episodes: o.eval_episodes,
                }))
            }
            UnitKind::Master { setting, init } => {
                std::fs::create_dir_all(dirs.master_dir(&setting, init))?;
                let job = MasterTraining {
                    setting: setting.clone(),
                    init,
                    seed,
                    reward: spec.skill_reward,
                    budget: b,
                    maze: spec.maze.clone(),
                    hyper: spec.hyperparameters.clone(),
                    skills: all_skills(&|s| dirs.skill_policy(s, init)),
                    fine_tuned: all_skills(&|s| dirs.fine_tuned_skill(&setting, init, s)),
                    master: dirs.master_policy(&setting, init),
                };
                self.trainer.train_master(&job, ctx)?;
                Ok(Outcome::Nothing)
            }
            UnitKind::Evaluate { setting, init } => {
                let job = EvaluateMaster {
                    setting: setting.clone(),
                    init,
                    seed,
                    budget: b,
                    maze: spec.maze.clone(),
                    skills: all_skills(&|s| dirs.fine_tuned_skill(&setting, init, s)),
                    master: dirs.master_policy(&setting, init),
                };
                let o = self.trainer.evaluate_master(&job, ctx)?;
                if o.episodes == 0 || o.success_steps.len() > o.episodes as usize {
                    return Err(TrainError::Failed(format!(
                        "evaluation returned {} successes of {} episodes",
                        o.success_steps.len(),
                        o.episodes
                    )));
                }
                let steps: Vec<f64> = o.success_steps.iter().map(|&s| s as f64).collect();
                let (steps_mean, steps_std) = mean_std(&steps);
                let successes = o.success_steps.len() as u32;
                Ok(Outcome::Table2(Table2Row {
                    setting,
                    init,
                    episodes: o.episodes,
                    successes,
                    success_fraction: f64::from(successes) / f64::from(o.episodes),
                    steps_mean,
                    steps_std,
                }))
            }
        }
    }

    /// One video per trained skill (the job's first initialisation) into `videos/`, for the
    /// report to link. Optional: without a film there are no videos. A video that is already
    /// there is not filmed again; one whose filming fails (no EGL, a full disk) gets a
    /// `<video>.missing` file beside it saying why, which the report shows, and is tried again
    /// before the job succeeds (see [`Pipeline::succeed`]). Returns the videos still missing,
    /// with why.
    fn film_skills(&self, job_id: &str, spec: &JobSpec, dirs: &JobDirs) -> Vec<(PathBuf, String)> {
        let Some(film) = self.film.get() else { return Vec::new() };
        let Some(&init) = spec.inits().first() else { return Vec::new() };
        let dir = dirs.root.join(VIDEO_DIR);
        let videos = spec.skills.iter().map(|&skill| {
            let out = dir.join(format!("{}__{}.png", metahrl_job::skill_file(skill), init.name()));
            (skill, dirs.skill_policy(skill, init), out)
        });
        if let Err(e) = std::fs::create_dir_all(&dir) {
            warn!(job_id, dir = %dir.display(), error = %e, "no skill videos");
            return videos.map(|(_, _, out)| (out, format!("creating {}: {e}", dir.display()))).collect();
        }
        let mut missing = Vec::new();
        for (skill, policy, out) in videos {
            if !policy.exists() || out.exists() {
                continue;
            }
            let marker = report::missing_marker(&out);
            let clip = SkillClip {
                out,
                policy,
                skill,
                reward: spec.skill_reward,
                // Ten seconds of walking at most: enough to see a gait, small enough to keep.
                max_steps: spec.budget.episode_length.min(500),
                seed: spec.seed,
            };
            match film(&clip) {
                Ok(()) if clip.out.exists() => {
                    let _ = std::fs::remove_file(&marker);
                }
                // A film that says it wrote the video and did not is a failure like any other.
                Ok(()) => missing.push((clip.out, "the film reported success but wrote no file".to_owned())),
                Err(e) => {
                    warn!(job_id, video = %clip.out.display(), error = %e, "a skill video could not be filmed; the report says so");
                    // Best effort here: a marker that cannot be written keeps the job from
                    // succeeding (see `Pipeline::succeed`), so the video is never left unnamed.
                    let _ = metahrl_core::fs::write_atomic(&marker, e.as_bytes());
                    missing.push((clip.out, e));
                }
            }
        }
        missing
    }

    /// Cancels a job that no runner runs now (an offline cancel).
    pub fn cancel_now(&self, job_id: &str) -> Result<JobRecord, PipelineError> {
        self.finish(job_id, JobStatus::Cancelled, None)
    }

    /// Fails a job for good with `error` (its runner kept failing).
    pub fn fail(&self, job_id: &str, error: String) -> Result<JobRecord, PipelineError> {
        let _ = std::fs::remove_dir_all(JobDirs::new(&self.data_dir, job_id).root.join("checkpoints"));
        self.finish(job_id, JobStatus::Failed, Some(error))
    }

    fn finish(&self, job_id: &str, status: JobStatus, error: Option<String>) -> Result<JobRecord, PipelineError> {
        if status == JobStatus::Succeeded {
            return self.succeed(job_id);
        }
        let record = self.store.update(job_id, None, |r| {
            r.status = status;
            r.error = error;
            r.updated_unix_ms = now_ms();
        })?;
        self.hub.publish(&record);
        self.write_reports(&record);
        Ok(record)
    }

    /// Ends a job `succeeded` only once its report is on disk: a job whose report.md,
    /// results.json or plots are missing has not delivered what it promises. A full disk keeps
    /// the job running, to be finished when space is back; any other failure fails it, naming
    /// the file.
    fn succeed(&self, job_id: &str) -> Result<JobRecord, PipelineError> {
        let mut done = self.store.get(job_id)?.ok_or_else(|| PipelineError::NoJob(job_id.to_owned()))?;
        // Videos that failed when the skills stage ended (a full disk since freed) get another try.
        let missing = match done.spec.runs(Stage::Skills) {
            true => self.film_skills(job_id, &done.spec, &JobDirs::new(&self.data_dir, job_id)),
            false => Vec::new(),
        };
        // A video missing for a passing reason (a full disk), or whose reason could not be put
        // beside it for the report to name, is filmed again before the job may succeed: the
        // job stays running, its error saying why. A job once succeeded with a video neither
        // linked nor named, its film and its marker both refused by a full disk.
        let retry =
            missing.iter().find(|(video, why)| is_transient_text(why) || !report::missing_marker(video).is_file());
        if let Some((video, why)) = retry {
            warn!(job_id, video = %video.display(), error = %why, "a skill video is missing; the job stays running to film it again");
            return Err(PipelineError::Transient {
                job_id: job_id.to_owned(),
                error: format!("skill video {}: {why}", video.display()),
            });
        }
        // Missing for good (no EGL): the job has delivered what it can, and says what it has
        // not, in its report and in GetJob's `error`.
        let shortfall = (!missing.is_empty()).then(|| {
            let named: Vec<String> = missing.iter().map(|(v, why)| format!("{}: {why}", v.display())).collect();
            format!("succeeded without {} skill video(s): {}", missing.len(), named.join("; "))
        });
        done.status = JobStatus::Succeeded;
        done.error = shortfall.clone();
        if let Err(e) = self.try_write_reports(&done) {
            if is_transient_text(&e) {
                warn!(job_id, error = %e, "the report cannot be written yet; the job stays running");
                return Err(PipelineError::Transient { job_id: job_id.to_owned(), error: format!("report: {e}") });
            }
            warn!(job_id, error = %e, "the report cannot be written; the job fails");
            return self.finish(job_id, JobStatus::Failed, Some(format!("writing the report: {e}")));
        }
        let record = self.store.update(job_id, None, |r| {
            r.status = JobStatus::Succeeded;
            r.error = shortfall;
            r.updated_unix_ms = now_ms();
        })?;
        self.hub.publish(&record);
        Ok(record)
    }

    /// Writes metrics.csv, report.md and the plots; a failure here is logged. A job ends
    /// `succeeded` only through [`Pipeline::try_write_reports`].
    pub fn write_reports(&self, record: &JobRecord) {
        if let Err(e) = self.try_write_reports(record) {
            warn!(job_id = %record.id, error = %e, "cannot write the report");
        }
    }

    /// [`Pipeline::write_reports`], saying what failed.
    fn try_write_reports(&self, record: &JobRecord) -> Result<(), String> {
        let dirs = JobDirs::new(&self.data_dir, &record.id);
        let metrics = self.store.metrics(&record.id).map_err(|e| format!("reading the metrics: {e}"))?;
        report::write_all(&dirs.root, record, &metrics).map(|_| ()).map_err(|e| e.to_string())
    }

    /// Runs (or resumes) a job until it ends or is stopped; returns its status afterwards.
    ///
    /// Up to [`Pipeline::concurrent_units`] units run at once, each as soon as the units whose
    /// outputs it reads are done, so that one unit's update overlaps another's rollouts. Every
    /// unit is a pure function of its inputs and seed, and its result lands in the tables at
    /// its place in the plan, so the results do not depend on the count or on the order in
    /// which units finish.
    pub fn run_job(&self, job_id: &str, stop: &StopFlags) -> Result<JobStatus, PipelineError> {
        let record = self.store.get(job_id)?.ok_or_else(|| PipelineError::NoJob(job_id.to_owned()))?;
        if record.status.is_terminal() {
            return Ok(record.status);
        }
        // A cancel recorded before a restart still counts.
        if stop.cancel.load(Ordering::SeqCst) || record.cancel_requested {
            stop.cancel.store(true, Ordering::SeqCst);
            return Ok(self.finish(job_id, JobStatus::Cancelled, None)?.status);
        }
        let units = plan(&record.spec);
        let resumed = record.status == JobStatus::Running;
        // Each run counts itself in before it starts and out when it returns or progresses
        // (see `JobRecord::starts_without_progress`). A job whose earlier runs died twice
        // without either did so from something it does itself, an abort no code can catch
        // (a failed allocation, a stack overflow in the trainer): resuming it would abort
        // the process again, every restart, and take the queue down with it.
        if record.starts_without_progress >= MAX_STARTS_WITHOUT_PROGRESS {
            let pending = (0..units.len() as u32)
                .find(|&i| !record.unit_done(i))
                .map_or_else(String::new, |i| format!(" (the first unit not done: {})", units[i as usize].key()));
            let msg = format!(
                "the process running this job died {} times in a row before any unit made progress{pending}, \
                 as a unit does that exhausts memory; failed rather than resumed into the same failure",
                record.starts_without_progress
            );
            error!(job_id, starts = record.starts_without_progress, "the job failed on resume; it is failed");
            return Ok(self.fail(job_id, msg)?.status);
        }
        let record = self.store.update(job_id, None, |r| {
            r.starts_without_progress += 1;
            r.status = JobStatus::Running;
            r.progress.units_total = units.len() as u32;
            r.progress.units_done = r.units_done();
            r.progress.running.clear();
            r.updated_unix_ms = now_ms();
        })?;
        let _counted = CountedOut { pipeline: self, job_id };
        self.hub.publish(&record);
        let workers = self.concurrent_units().clamp(1, units.len().max(1));
        info!(job_id, units_done = record.units_done(), units = units.len(), resumed, workers, "job running");
        let dirs = JobDirs::new(&self.data_dir, job_id);
        let spec = record.spec.clone();
        // The directory and every checkpoint in it belong to this job and spec; a directory of
        // another (a lost or replaced database) fails the job rather than lending it results.
        let owner = Owner { job_id: job_id.to_owned(), spec_digest: spec.digest() };
        if let Err(e) = job_files::bind_job_dir(&dirs.root, &owner) {
            // A full disk says nothing about this job: it stays running (so the queue behind
            // it waits, rather than every queued job failing in turn) and is tried again.
            if is_transient_text(&e.to_string()) {
                return Err(PipelineError::Transient { job_id: job_id.to_owned(), error: e.to_string() });
            }
            warn!(job_id, error = %e, "job directory refused");
            // Not `finish`: its reports would overwrite the other job's files in that directory.
            let record = self.store.update(job_id, None, |r| {
                r.status = JobStatus::Failed;
                r.error = Some(e.to_string());
                r.updated_unix_ms = now_ms();
            })?;
            self.hub.publish(&record);
            return Ok(record.status);
        }
        let job = JobRun {
            job_id,
            spec: &spec,
            units: &units,
            dirs: &dirs,
            owner: &owner,
            stop,
            abort: AtomicBool::new(false),
            schedule: Mutex::new(Schedule {
                done: (0..units.len()).map(|i| record.unit_done(i as u32)).collect(),
                running: BTreeMap::new(),
                completed_env_steps: record.completed_env_steps,
                ended: None,
                rerun: BTreeSet::new(),
            }),
            changed: Condvar::new(),
        };
        loop {
            std::thread::scope(|s| {
                for w in 0..workers {
                    let job = &job;
                    std::thread::Builder::new()
                        .name(format!("unit-worker-{w}"))
                        .spawn_scoped(s, move || self.work(job))
                        .expect("a worker thread spawns unless the process is out of threads");
                }
            });
            // Every unit done is not yet every file there: a policy lost since its unit
            // finished (deleted, or on a disk that lost it) would make a `succeeded` job that
            // lacks what it lists. Its unit runs again first.
            if !self.remake_missing_outputs(&job) {
                break;
            }
        }
        let schedule = job.schedule.into_inner().unwrap_or_else(|p| p.into_inner());
        let all_done = schedule.done.iter().all(|&d| d);
        // No unit runs now: what failed attempts left in the trainer's scratch can go.
        clean_scratch(&self.data_dir);
        match schedule.ended {
            Some(Ended::Failed(msg)) => {
                // The job has failed for good: nothing will resume from these files.
                let _ = std::fs::remove_dir_all(dirs.root.join("checkpoints"));
                Ok(self.finish(job_id, JobStatus::Failed, Some(msg))?.status)
            }
            Some(Ended::Error(e)) => Err(e),
            _ if stop.cancel.load(Ordering::SeqCst) => Ok(self.finish(job_id, JobStatus::Cancelled, None)?.status),
            None if all_done => Ok(self.finish(job_id, JobStatus::Succeeded, None)?.status),
            _ => {
                info!(job_id, "stopped for shutdown; resumes on restart");
                Ok(JobStatus::Running)
            }
        }
    }

    /// One worker of a job: takes the first ready unit in plan order, runs it, records it,
    /// until none is left or the job ends.
    fn work(&self, job: &JobRun<'_>) {
        // A panicking trainer must not leave the other workers waiting for its unit forever.
        struct EndOnPanic<'a, 'b>(&'a JobRun<'b>);
        impl Drop for EndOnPanic<'_, '_> {
            fn drop(&mut self) {
                if std::thread::panicking() {
                    self.0.lock().end(Ended::Failed("a unit's worker panicked".into()));
                    self.0.abort.store(true, Ordering::SeqCst);
                    self.0.changed.notify_all();
                }
            }
        }
        let _guard = EndOnPanic(job);
        while let Some(index) = self.next_ready(job) {
            let started = Instant::now();
            let (end, steps) = self.run_unit(job, index);
            self.record(job, index, end, steps, started);
        }
    }

    /// The next unit to run, marked running; None when every unit is done or running
    /// elsewhere with nothing left to wait for, or the job ended.
    fn next_ready(&self, job: &JobRun<'_>) -> Option<usize> {
        let mut s = job.lock();
        loop {
            if s.ended.is_some() {
                return None;
            }
            if job.stop.stop_requested() {
                s.end(Ended::Stopped);
                job.changed.notify_all();
                return None;
            }
            let ready = (0..job.units.len()).find(|&i| !s.done[i] && !s.running.contains_key(&i) && job.ready(&s, i));
            if let Some(i) = ready {
                let unit = &job.units[i];
                s.running.insert(
                    i,
                    RunningUnit {
                        unit: unit.key(),
                        unit_index: i as u32,
                        stage: unit.stage.name().to_owned(),
                        iterations_total: unit.iterations(job.spec),
                        ..RunningUnit::default()
                    },
                );
                return Some(i);
            }
            if s.running.is_empty() {
                return None;
            }
            // A running unit's end may make one ready; the timeout notices a stop.
            s = job
                .changed
                .wait_timeout(s, std::time::Duration::from_millis(200))
                .map_or_else(|p| p.into_inner().0, |r| r.0);
        }
    }

    /// Runs unit `index`, retrying transient I/O failures from its last checkpoint; returns
    /// how it ended and its env steps.
    fn run_unit(&self, job: &JobRun<'_>, index: usize) -> (UnitEnd, u64) {
        let unit = &job.units[index];
        let mut attempt = 1;
        loop {
            let mut ctx = UnitContext {
                pipeline: self,
                job,
                unit_index: index,
                unit_key: unit.key(),
                stage: unit.stage,
                iterations_total: unit.iterations(job.spec),
                checkpoint: job.dirs.checkpoint(unit),
                unit_env_steps: 0,
                last: Some((Instant::now(), 0)),
                rate: 0.0,
                clock: ProgressClock::start(),
            };
            let outcome = self.execute(job.spec, job.dirs, unit, &mut ctx);
            let steps = ctx.unit_env_steps;
            let e = match outcome {
                Ok(o) => return (UnitEnd::Done(o), steps),
                Err(TrainError::Stopped) => return (UnitEnd::Stopped, steps),
                Err(e) if !is_transient(&e) => return (UnitEnd::Failed(e), steps),
                Err(e) => e,
            };
            // The trainer's scratch directories belong to whichever units run; only the
            // unit that runs alone may clear them.
            if job.lock().running.len() == 1 {
                clean_scratch(&self.data_dir);
            }
            if attempt >= UNIT_ATTEMPTS {
                warn!(job_id = job.job_id, unit = %unit.key(), attempts = attempt, error = %e, "unit still failing on I/O; the job stays running");
                return (UnitEnd::Transient(e), steps);
            }
            let wait = RETRY_FIRST_WAIT * 2u32.pow(attempt - 1);
            self.set_blocked(
                job.job_id,
                format!(
                    "blocked: {}: {e}; retrying from its last checkpoint in {} ms (attempt {} of {UNIT_ATTEMPTS})",
                    unit.key(),
                    wait.as_millis(),
                    attempt + 1
                ),
            );
            warn!(
                job_id = job.job_id,
                unit = %unit.key(),
                attempt,
                retry_in_ms = wait.as_millis() as u64,
                error = %e,
                "unit hit a transient I/O failure; retrying from its last checkpoint"
            );
            sleep_unless_stopped(wait, job);
            if job.stop_requested() {
                return (UnitEnd::Stopped, steps);
            }
            attempt += 1;
        }
    }

    /// When every unit of `job` is done and nothing ended it, finds the files the units wrote
    /// that are not on disk and records each file's unit as not done, to run again (with its
    /// seed, so to the same file); true if there are such units. A unit already run again in
    /// this run whose file is missing again ends the job failed, naming the file: a job never
    /// succeeds without a file it lists.
    fn remake_missing_outputs(&self, job: &JobRun<'_>) -> bool {
        let mut s = job.lock();
        // Not skipped on a stop: a job stopped with a file missing must not end `succeeded`;
        // its unit is marked to run again, and the workers see the stop and start nothing.
        if s.ended.is_some() || !s.done.iter().all(|&d| d) {
            return false;
        }
        let mut again = false;
        for (i, unit) in job.units.iter().enumerate() {
            let Some(missing) = unit.outputs(job.dirs).into_iter().find(|p| !p.exists()) else { continue };
            if !s.rerun.insert(i) {
                error!(job_id = job.job_id, unit = %unit.key(), file = %missing.display(), "a finished file is missing again after its unit ran again");
                s.end(Ended::Failed(format!(
                    "{}: {} is missing after the unit that writes it ran again",
                    unit.key(),
                    missing.display()
                )));
                return false;
            }
            warn!(job_id = job.job_id, unit = %unit.key(), file = %missing.display(), "a finished file is missing; the unit that wrote it runs again");
            if let Err(e) = self.rerun_unit(job, i, &missing) {
                s.end(Ended::Error(e));
                return false;
            }
            s.done[i] = false;
            again = true;
        }
        again
    }

    /// Sets the damaged `path` aside (kept, numbered: [`metahrl_core::fs::set_aside`]) and
    /// records unit `index`, which wrote it, as not done, so that it runs again (with its
    /// seed, so to the same file).
    fn rerun_unit(&self, job: &JobRun<'_>, index: usize, path: &Path) -> Result<(), PipelineError> {
        match metahrl_core::fs::set_aside(path) {
            Ok(aside) => {
                info!(job_id = job.job_id, file = %path.display(), aside = %aside.display(), "damaged file set aside")
            }
            // Missing rather than damaged: nothing to keep.
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                return Err(PipelineError::Transient {
                    job_id: job.job_id.to_owned(),
                    error: format!("{}: {e}", path.display()),
                });
            }
        }
        let record = self.store.update(job.job_id, None, |r| {
            r.unmark_unit_done(index as u32);
            r.progress.units_done = r.units_done();
            r.progress.unit_index = r.next_unit;
            r.updated_unix_ms = now_ms();
        })?;
        self.hub.publish(&record);
        Ok(())
    }

    /// Records how unit `index` ended: its result and the job's advance in one write, or the
    /// reason the job ends.
    fn record(&self, job: &JobRun<'_>, index: usize, end: UnitEnd, unit_env_steps: u64, started: Instant) {
        let unit = &job.units[index];
        let ended = match &end {
            UnitEnd::Done(_) => "done",
            UnitEnd::Stopped => "stopped",
            UnitEnd::Failed(_) | UnitEnd::Transient(_) => "failed",
        };
        self.telemetry.observe_unit(unit.stage.name(), ended, started.elapsed());
        let job_id = job.job_id;
        let mut s = job.lock();
        // The unit's last iteration, for its timing row: more than its plan's when the skill
        // gate trained it again (see `metahrl_learner::SkillGate`).
        let last_iteration = s.running.remove(&index).map_or(0, |r| r.iteration).max(unit.iterations(job.spec));
        let mut stage_done = None;
        match end {
            UnitEnd::Done(outcome) => {
                let completed = s.completed_env_steps + unit_env_steps;
                // This process's share of the unit: a resumed unit's earlier attempts are not
                // in it (their progress rows are).
                let timing = MetricRow {
                    unit_index: index as u32,
                    unit: unit.key(),
                    stage: unit.stage.name().to_owned(),
                    iteration: last_iteration,
                    env_steps: completed,
                    unit_env_steps,
                    metrics: vec![("time/unit_wall_s".to_owned(), started.elapsed().as_secs_f64())],
                };
                let running: Vec<RunningUnit> = s.running.values().cloned().collect();
                let job_steps = completed + running.iter().map(|r| r.env_steps).sum::<u64>();
                let order = |u: &Unit| job.units.iter().position(|x| x == u).unwrap_or(usize::MAX);
                let recorded = self.store.update(job_id, Some(&timing), |r| {
                    // Rows sit in plan order whatever order the units finish in: the tables
                    // (and their digest) are the same with any number of concurrent units.
                    match outcome {
                        Outcome::Nothing => {}
                        Outcome::Table1(row) => {
                            r.results
                                .table1
                                .retain(|x| (&x.preset, x.skill, x.init) != (&row.preset, row.skill, row.init));
                            r.results.table1.push(row);
                            r.results.table1.sort_by_key(|x| {
                                order(&Unit {
                                    stage: Stage::MetaTest,
                                    kind: UnitKind::MetaTest { preset: x.preset.clone(), skill: x.skill, init: x.init },
                                })
                            });
                        }
                        Outcome::Table2(row) => {
                            r.results.table2.retain(|x| (&x.setting, x.init) != (&row.setting, row.init));
                            r.results.table2.push(row);
                            r.results.table2.sort_by_key(|x| {
                                order(&Unit {
                                    stage: Stage::Evaluate,
                                    kind: UnitKind::Evaluate { setting: x.setting.clone(), init: x.init },
                                })
                            });
                        }
                    }
                    r.mark_unit_done(index as u32);
                    r.starts_without_progress = 0;
                    r.completed_env_steps = completed;
                    r.progress.units_done = r.units_done();
                    // As before units ran concurrently: the first unit not done yet.
                    r.progress.unit_index = r.next_unit;
                    r.progress.running = running;
                    r.progress.env_steps = job_steps;
                    r.updated_unix_ms = now_ms();
                });
                match recorded {
                    Ok(record) => {
                        s.done[index] = true;
                        s.completed_env_steps = completed;
                        self.hub.publish(&record);
                        // The result is recorded; the checkpoint is no longer needed.
                        if let Some(dir) = job.dirs.checkpoint(unit).parent() {
                            let _ = std::fs::remove_dir_all(dir);
                        }
                        let stage_units = || job.units.iter().enumerate().filter(|(_, u)| u.stage == unit.stage);
                        if stage_units().all(|(j, _)| s.done[j]) {
                            stage_done = Some(record);
                        }
                    }
                    Err(e) => {
                        s.end(Ended::Error(e.into()));
                        job.abort.store(true, Ordering::SeqCst);
                    }
                }
            }
            UnitEnd::Stopped => {
                if !job.abort.load(Ordering::SeqCst) {
                    info!(job_id, unit = %unit.key(), "unit stopped; it resumes from its last checkpoint");
                }
                s.end(Ended::Stopped);
            }
            UnitEnd::Failed(e) => match job.damaged_input(index, &e.to_string()) {
                // Another unit found the same file first: its unit is being made again, and
                // this one runs once it is done.
                Some((producer, _)) if !s.done[producer] => {
                    info!(job_id, unit = %unit.key(), error = %e, "unit waits for its input to be made again");
                }
                Some((producer, path)) if s.rerun.insert(producer) => {
                    let producer_key = job.units[producer].key();
                    warn!(job_id, unit = %unit.key(), error = %e, rerun = %producer_key, "a finished file is damaged; the unit that wrote it runs again");
                    if let Err(e) = self.rerun_unit(job, producer, &path) {
                        s.end(Ended::Error(e));
                        job.abort.store(true, Ordering::SeqCst);
                    } else {
                        s.done[producer] = false;
                    }
                }
                _ => {
                    warn!(job_id, unit = %unit.key(), error = %e, "unit failed");
                    s.end(Ended::Failed(format!("{}: {e}", unit.key())));
                    job.abort.store(true, Ordering::SeqCst);
                }
            },
            UnitEnd::Transient(e) => {
                s.end(Ended::Error(PipelineError::Transient {
                    job_id: job_id.to_owned(),
                    error: format!("{}: {e}", unit.key()),
                }));
                job.abort.store(true, Ordering::SeqCst);
            }
        }
        job.changed.notify_all();
        drop(s);
        if let Some(record) = stage_done {
            info!(job_id, stage = unit.stage.name(), "stage done");
            if unit.stage == Stage::Skills {
                // What is missing now is filmed again when the job ends.
                let _ = self.film_skills(job.job_id, job.spec, job.dirs);
            }
            self.write_reports(&record);
        }
    }
}
