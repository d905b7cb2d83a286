//! `bench maze` and `bench switch`: the maze task measured apart from the master.
//!
//! - `bench maze`: for a job directory's skills (a `reproduce` run), each Table 2 setting and
//!   initialisation, episodes of the hierarchy with the cell oracle, the waypoint oracle and
//!   the trained master choosing ([`metahrl_actor::hierarchy`]): success fraction, env steps to
//!   the goal, how episodes end and how far along the shortest path they get. Episode i of
//!   every arm has the same seed, so arms are paired.
//! - `bench switch`: on the open floor, each skill's velocity along its direction when it
//!   starts from the state another skill left after h steps, beside its velocity from the reset
//!   pose: whether the skills can take over from each other at all, with no wall involved.
//!
//! Skills come from the run as kept: the fine-tuned skills of `policies/master/<setting>__<init>/`
//! where the run kept them, or else the initialisations of `policies/skills/`, fine-tuned here
//! by the job's own meta-test rule (`metahrl_trainer::fine_tune`, seeded from the bench seed);
//! `--raw` uses the initialisations as they are.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use metahrl_actor::env::{Env, EnvParams, SkillEnv};
use metahrl_actor::eval::along_across;
use metahrl_actor::hierarchy::{Arm, Hierarchy, MazeRun, run_episodes};
use metahrl_core::config::TestConfig;
use metahrl_core::layout::{ACT_DIM, SKILL_OBS_DIM};
use metahrl_core::maze::{Maze, MazeSpec, skill_toward};
use metahrl_core::policy::Actor;
use metahrl_core::rng::{Rng, derive_seed};
use metahrl_core::task::PolicyBundle;
use metahrl_core::trajectory::EpisodeEnd;
use metahrl_core::{EnvConfig, SkillDirection};
use metahrl_job::{Init, JobSpec, MasterFiles, master_dir_path, skill_policy_path};
use serde::Serialize;

/// A job directory and the job it ran.
pub struct Run {
    pub dir: PathBuf,
    pub spec: JobSpec,
}

impl Run {
    /// `dir` is a job's directory (it holds `results.json`), or a `metahrl run --data-dir`
    /// directory holding exactly one job under `jobs/`.
    pub fn open(dir: &Path) -> Result<Run> {
        let job_dir = if dir.join("results.json").is_file() {
            dir.to_path_buf()
        } else {
            let jobs: Vec<PathBuf> = std::fs::read_dir(dir.join("jobs"))
                .with_context(|| format!("--run {}: no results.json and no jobs/ directory", dir.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.join("results.json").is_file())
                .collect();
            match jobs.as_slice() {
                [one] => one.clone(),
                [] => bail!("--run {}: no job under jobs/ has a results.json", dir.display()),
                _ => bail!("--run {}: several jobs under jobs/; name one job's directory", dir.display()),
            }
        };
        let text = std::fs::read_to_string(job_dir.join("results.json"))
            .with_context(|| format!("reading {}", job_dir.join("results.json").display()))?;
        let results: serde_json::Value = serde_json::from_str(&text).context("results.json: not JSON")?;
        let spec = results.get("spec").context("results.json has no `spec`")?;
        let spec = JobSpec::from_json(&spec.to_string()).map_err(|e| anyhow::anyhow!("results.json spec: {e}"))?;
        Ok(Run { dir: job_dir, spec })
    }

    fn load(path: &Path) -> Result<Arc<PolicyBundle>> {
        metahrl_trainer::policy_file::load(path).map(Arc::new).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
    }

    /// The initialisations of `init`, in skill order.
    pub fn initial_skills(&self, init: Init) -> Result<[Arc<PolicyBundle>; 4]> {
        let [a, b, c, d] = SkillDirection::ALL.map(|s| Self::load(&skill_policy_path(&self.dir, s, init)));
        Ok([a?, b?, c?, d?])
    }

    /// The hierarchy the run kept for (setting, init), if it kept one: its fine-tuned skills,
    /// and its master if that was kept too.
    pub fn kept_hierarchy(&self, setting: &str, init: Init) -> Result<Option<Skills>> {
        let files = MasterFiles::of(&master_dir_path(&self.dir, setting, init));
        if !files.skills().iter().all(|p| p.is_file()) {
            return Ok(None);
        }
        let [a, b, c, d] = files.skills().map(|p| Self::load(&p));
        let master = if files.master.is_file() { Some(Self::load(&files.master)?) } else { None };
        Ok(Some(Skills { skills: [a?, b?, c?, d?], master, source: SkillSource::Kept }))
    }
}

/// Which skills a cell of the report used.
#[derive(Debug, Clone, Copy, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum SkillSource {
    /// The fine-tuned skills the run kept beside its master.
    Kept,
    /// The run's initialisations, fine-tuned by the bench with the job's meta-test rule.
    FineTunedHere,
    /// The initialisations, not fine-tuned (`--raw`).
    Raw,
}

/// The skills (and master, where kept) of one (setting, init), as the report's cells use them.
pub struct Skills {
    pub skills: [Arc<PolicyBundle>; 4],
    pub master: Option<Arc<PolicyBundle>>,
    pub source: SkillSource,
}

/// The skills for (setting, init): kept, else fine-tuned here from the initialisations by the
/// job's rule (seed `derive_seed(seed, [setting index, init code])`), or raw.
pub fn skills_for(
    run: &Run,
    setting: &TestConfig,
    index: usize,
    init: Init,
    raw: bool,
    seed: u64,
    threads: usize,
) -> Result<Skills> {
    if raw {
        return Ok(Skills { skills: run.initial_skills(init)?, master: None, source: SkillSource::Raw });
    }
    if let Some(kept) = run.kept_hierarchy(setting.name(), init)? {
        return Ok(kept);
    }
    let initial = run.initial_skills(init)?.map(|b| (*b).clone());
    let seed = derive_seed(seed, &[index as u64, init.code()]);
    let tuned = metahrl_trainer::fine_tune_once(&run.spec, setting, initial, seed, threads)
        .map_err(|e| anyhow::anyhow!("fine-tuning the {} skills on {}: {e}", init.name(), setting.name()))?;
    Ok(Skills { skills: tuned.map(Arc::new), master: None, source: SkillSource::FineTunedHere })
}

impl Skills {
    /// The skills acting with the Gaussian noise `std` in every action dimension in place of
    /// their trained `log_std` (`None`: as trained); the mean action, the critic and the
    /// normaliser are untouched. An experiment's knob: whether a skill's exploration in the maze
    /// comes from its noise or from the mean action's reach.
    pub fn with_action_std(mut self, std: Option<f64>) -> Skills {
        let Some(std) = std else { return self };
        for skill in &mut self.skills {
            let mut b = (**skill).clone();
            let n = b.policy.shape.n_params();
            for ls in &mut b.policy.params[n..] {
                *ls = std.ln() as f32;
            }
            *skill = Arc::new(b);
        }
        self
    }
}

/// How the episodes of one report cell ended.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Ends {
    pub goal: u32,
    pub time_limit: u32,
    pub fell: u32,
    pub unstable: u32,
}

/// How far the episodes got along the shortest path.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Furthest {
    /// Cells on the path, start and goal included.
    pub path_cells: usize,
    /// Mean over episodes of the furthest path index reached (0 = start, path_cells - 1 = goal).
    pub mean: f64,
    /// Episodes whose furthest cell was path index k, for k = 0..path_cells.
    pub histogram: Vec<u32>,
}

/// One (arm, setting, init) cell of the report.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Cell {
    pub success_fraction: f64,
    pub episodes: u32,
    /// Median env steps of the successful episodes (null when none succeeded).
    pub median_steps_to_goal: Option<f64>,
    pub ends: Ends,
    pub furthest_cell: Furthest,
    /// The skill decisions per episode, mean (the master and cell oracle: env steps / h).
    pub decisions_mean: f64,
    pub first_turn: FirstTurn,
    pub skills: SkillSource,
}

/// Upper edges (m/s) of the speed bins of [`FirstTurn::by_speed`]; the last bin is open.
const TURN_SPEED_EDGES: [f64; 3] = [0.25, 0.5, 1.0];

/// The path's first corner, and the ant's state when the chooser first ordered the skill of
/// the leg after it: whether a turn ordered while the ant still walks along the first leg
/// fails more often than one ordered from a stop. For the oracles that order is the turn;
/// for the master and chance it is just the first choice of that skill, wherever it fell.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct FirstTurn {
    /// Path index of the corner cell (where the path first changes direction).
    pub corner_cell: usize,
    /// Episodes in which the second leg's skill was chosen at all.
    pub ordered: u32,
    /// Of those, the episodes whose ant entered a path cell beyond the corner afterwards.
    pub passed: u32,
    /// At the order, mean centre-of-mass speed along the first leg's direction (m/s), over
    /// the episodes that passed the corner and over those that did not.
    pub speed_along_first_leg_m_s: PassedStopped,
    /// At the order, mean offset of the centre of mass from the corner cell's centre along the
    /// first leg (m; positive: beyond the centre, toward the end wall).
    pub offset_from_corner_centre_m: PassedStopped,
    /// The ordered episodes by speed along the first leg at the order, in bins up to 0.25,
    /// 0.5, 1 m/s and above.
    pub by_speed: Vec<SpeedBin>,
}

/// A mean over the episodes that passed the corner, and over those that did not (null where
/// there were none).
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct PassedStopped {
    pub passed: Option<f64>,
    pub stopped: Option<f64>,
}

#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct SpeedBin {
    /// The bin's upper edge (m/s); null for the open last bin.
    pub below_m_s: Option<f64>,
    pub ordered: u32,
    pub passed: u32,
}

/// One episode's first turn: speed along the first leg and offset from the corner's centre
/// at the order, and whether the ant went on past the corner.
struct TurnOrder {
    speed: f64,
    offset: f64,
    passed: bool,
}

/// The first corner of `path` (cells of `maze`): its path index, the first leg's skill and the
/// second leg's. `None` for a path without a corner.
fn first_corner(maze: &Maze, path: &[(usize, usize)]) -> Option<(usize, usize, usize)> {
    let leg = |k: usize| skill_toward(maze.cell_center(path[k]), maze.cell_center(path[k + 1]));
    let first = leg(0);
    (1..path.len().saturating_sub(1)).map(|k| (k, leg(k))).find(|&(_, l)| l != first).map(|(k, l)| (k, first, l))
}

/// `run`'s first order of the `second` leg's skill, measured against the corner cell (path
/// index `corner`, centre `centre`) that the `first` leg's skill walks into.
fn first_turn_of(run: &MazeRun, corner: usize, centre: [f64; 2], first: usize, second: usize) -> Option<TurnOrder> {
    let i = run.choices.iter().position(|&c| c == second)?;
    let at = run.decided_at.get(i)?;
    let direction = SkillDirection::ALL[first];
    let offset = [at.position[0] - centre[0], at.position[1] - centre[1]];
    Some(TurnOrder {
        speed: along_across(direction, at.velocity).0,
        offset: along_across(direction, offset).0,
        passed: run.furthest_cell > corner,
    })
}

/// [`FirstTurn`] over `runs` (all in one maze).
pub fn first_turn(runs: &[MazeRun]) -> FirstTurn {
    let Some(maze) = runs.first().map(|r| &r.maze) else { return FirstTurn::default() };
    // One path for every run: they share the maze, so its corner is found once.
    let Some((corner, centre, first, second)) = maze
        .shortest_path()
        .and_then(|p| first_corner(maze, &p).map(|(k, first, second)| (k, maze.cell_center(p[k]), first, second)))
    else {
        return FirstTurn::default();
    };
    let orders: Vec<TurnOrder> = runs.iter().filter_map(|r| first_turn_of(r, corner, centre, first, second)).collect();
    let mean_of = |passed: bool, f: fn(&TurnOrder) -> f64| {
        let v: Vec<f64> = orders.iter().filter(|o| o.passed == passed).map(f).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    let group = |f: fn(&TurnOrder) -> f64| PassedStopped { passed: mean_of(true, f), stopped: mean_of(false, f) };
    let bin_of = |speed: f64| TURN_SPEED_EDGES.iter().position(|&e| speed < e).unwrap_or(TURN_SPEED_EDGES.len());
    let mut by_speed: Vec<SpeedBin> = TURN_SPEED_EDGES
        .iter()
        .map(|&e| Some(e))
        .chain([None])
        .map(|below_m_s| SpeedBin { below_m_s, ..SpeedBin::default() })
        .collect();
    for o in &orders {
        let bin = &mut by_speed[bin_of(o.speed)];
        bin.ordered += 1;
        bin.passed += u32::from(o.passed);
    }
    FirstTurn {
        corner_cell: corner,
        ordered: orders.len() as u32,
        passed: orders.iter().filter(|o| o.passed).count() as u32,
        speed_along_first_leg_m_s: group(|o| o.speed),
        offset_from_corner_centre_m: group(|o| o.offset),
        by_speed,
    }
}

fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 { v[n / 2] } else { (v[n / 2 - 1] + v[n / 2]) / 2.0 })
}

/// The report cell of `runs`.
pub fn summarise(runs: &[MazeRun], source: SkillSource) -> Cell {
    let n = runs.len() as u32;
    let mut ends = Ends::default();
    let mut steps = Vec::new();
    let path_cells = runs.first().and_then(|r| r.maze.shortest_path()).map_or(1, |p| p.len());
    let mut histogram = vec![0u32; path_cells];
    for r in runs {
        match r.end {
            EpisodeEnd::Goal => {
                ends.goal += 1;
                steps.push(f64::from(r.env_steps));
            }
            EpisodeEnd::Fell => ends.fell += 1,
            EpisodeEnd::Unstable => ends.unstable += 1,
            _ => ends.time_limit += 1,
        }
        histogram[r.furthest_cell.min(path_cells - 1)] += 1;
    }
    let mean = |f: &dyn Fn(&MazeRun) -> f64| if n == 0 { 0.0 } else { runs.iter().map(f).sum::<f64>() / f64::from(n) };
    Cell {
        success_fraction: if n == 0 { 0.0 } else { f64::from(ends.goal) / f64::from(n) },
        episodes: n,
        median_steps_to_goal: median(&mut steps),
        furthest_cell: Furthest { path_cells, mean: mean(&|r| r.furthest_cell as f64), histogram },
        decisions_mean: mean(&|r| r.choices.len() as f64),
        first_turn: first_turn(runs),
        ends,
        skills: source,
    }
}

/// What `bench maze` measures.
pub struct MazeBench {
    pub run: PathBuf,
    pub arms: Vec<Arm>,
    pub episodes: u32,
    /// h; `None` = the job's `budget.skill_horizon`.
    pub skill_horizon: Option<u32>,
    /// The maze; `None` = the job's.
    pub maze: Option<MazeSpec>,
    /// Episode limit; `None` = the job's `budget.maze_episode_length`.
    pub max_steps: Option<u32>,
    /// Only these settings (names) and initialisations; empty = all of the job's.
    pub settings: Vec<String>,
    pub inits: Vec<Init>,
    pub raw: bool,
    /// The skills' action noise, in place of their trained one ([`Skills::with_action_std`]).
    pub skill_action_std: Option<f64>,
    pub seed: u64,
    pub threads: usize,
}

/// The report: `{"run", "maze", "skill_horizon", ..., "arms": {ARM: {SETTING: {INIT: Cell}}}}`.
#[derive(Debug, Serialize)]
pub struct MazeReport {
    pub run: String,
    pub maze: String,
    pub skill_horizon: u32,
    pub max_steps: u32,
    pub seed: u64,
    /// The skills' action noise where the bench set it (null: as trained).
    pub skill_action_std: Option<f64>,
    pub arms: BTreeMap<String, BTreeMap<String, BTreeMap<String, Cell>>>,
    /// (arm, setting, init) cells left out, with the reason (a master arm where the run kept
    /// no master).
    pub skipped: Vec<String>,
}

/// The settings (with their index in the job's Table 2) and initialisations a bench covers.
pub(crate) struct Plan {
    pub(crate) settings: Vec<(usize, TestConfig)>,
    pub(crate) inits: Vec<Init>,
}

pub(crate) fn plan(run: &Run, settings: &[String], inits: &[Init]) -> Result<Plan> {
    let all: Vec<(usize, TestConfig)> = run.spec.table2_presets.iter().cloned().enumerate().collect();
    let chosen: Vec<(usize, TestConfig)> =
        all.iter().filter(|(_, c)| settings.is_empty() || settings.iter().any(|s| s == c.name())).cloned().collect();
    if chosen.is_empty() {
        let names: Vec<&str> = all.iter().map(|(_, c)| c.name()).collect();
        bail!("--settings: the job's Table 2 settings are {names:?}");
    }
    let run_inits = run.spec.inits();
    let inits: Vec<Init> = if inits.is_empty() { run_inits } else { inits.to_vec() };
    Ok(Plan { settings: chosen, inits })
}

pub fn bench_maze(b: &MazeBench) -> Result<MazeReport> {
    let run = Run::open(&b.run)?;
    let maze = b.maze.clone().unwrap_or_else(|| run.spec.maze.clone());
    maze.validate().map_err(|e| anyhow::anyhow!("maze {e}"))?;
    let h = b.skill_horizon.unwrap_or(run.spec.budget.skill_horizon).max(1);
    let max_steps = b.max_steps.unwrap_or(run.spec.budget.maze_episode_length).max(1);
    let Plan { settings, inits } = plan(&run, &b.settings, &b.inits)?;
    let mut report = MazeReport {
        run: b.run.display().to_string(),
        maze: maze.label(),
        skill_horizon: h,
        max_steps,
        seed: b.seed,
        skill_action_std: b.skill_action_std,
        arms: BTreeMap::new(),
        skipped: Vec::new(),
    };
    for (index, setting) in &settings {
        for &init in &inits {
            let s =
                skills_for(&run, setting, *index, init, b.raw, b.seed, b.threads)?.with_action_std(b.skill_action_std);
            let hierarchy = Hierarchy {
                config: setting.config(),
                maze: maze.clone(),
                skills: s.skills.clone(),
                master: s.master.clone(),
                skill_horizon: h,
                max_steps,
            };
            for &arm in &b.arms {
                if arm == Arm::Master && s.master.is_none() {
                    report.skipped.push(format!(
                        "{} {} {}: the run kept no master",
                        arm.name(),
                        setting.name(),
                        init.name()
                    ));
                    continue;
                }
                // Episode i has the same seed in every arm (paired), and in every setting.
                let runs =
                    run_episodes(&hierarchy, arm, b.episodes, |i| derive_seed(b.seed, &[u64::from(i)]), b.threads)?;
                report
                    .arms
                    .entry(arm.name().to_owned())
                    .or_default()
                    .entry(setting.name().to_owned())
                    .or_default()
                    .insert(init.name().to_owned(), summarise(&runs, s.source));
            }
        }
    }
    Ok(report)
}

/// What `bench switch` measures.
pub struct SwitchBench {
    pub run: PathBuf,
    pub episodes: u32,
    /// Env steps the first skill runs before the switch, and the second after it.
    pub before: u32,
    pub after: u32,
    pub settings: Vec<String>,
    pub inits: Vec<Init>,
    pub raw: bool,
    /// The skills' action noise, in place of their trained one ([`Skills::with_action_std`]).
    pub skill_action_std: Option<f64>,
    pub seed: u64,
    pub threads: usize,
}

/// One skill after a given predecessor (or from the reset pose), over the bench's episodes.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Takeover {
    /// Mean centre-of-mass velocity along the skill's direction over its steps (m/s).
    pub along_m_s: f64,
    /// Mean |velocity across| over its steps (m/s).
    pub across_m_s: f64,
    /// Share of episodes in which the skill made less than 0.2 m/s along its direction: it
    /// stalled (or fell).
    pub stalled_fraction: f64,
    /// Torso height at the end (m); the stalls of the maze crouch at about 0.37.
    pub final_z: f64,
    /// Share of episodes that fell before the skill's steps were over.
    pub fell_fraction: f64,
}

#[derive(Debug, Serialize)]
pub struct SwitchCell {
    pub skills: SkillSource,
    /// `from_reset[B]`: skill B from the reset pose.
    pub from_reset: BTreeMap<String, Takeover>,
    /// `after[A][B]`: skill B after skill A ran `before` steps from the reset pose.
    pub after: BTreeMap<String, BTreeMap<String, Takeover>>,
    /// Mean of `after[A][B].along_m_s` over A != B, per B, against `from_reset[B]`.
    pub takeover_ratio: BTreeMap<String, f64>,
}

#[derive(Debug, Serialize)]
pub struct SwitchReport {
    pub run: String,
    pub before: u32,
    pub after: u32,
    pub episodes: u32,
    pub seed: u64,
    /// The skills' action noise where the bench set it (null: as trained).
    pub skill_action_std: Option<f64>,
    /// `{SETTING: {INIT: SwitchCell}}`.
    pub settings: BTreeMap<String, BTreeMap<String, SwitchCell>>,
}

/// What the second skill of one takeover episode did.
struct EpisodeTakeover {
    along: f64,
    across: f64,
    final_z: f64,
    fell: bool,
}

/// Skill `first` (if any) for `before` steps, then `second` for `after` steps, on the open
/// floor in `config`; the second skill's velocities.
fn takeover_episode(
    config: &EnvConfig,
    skills: &mut [Actor],
    first: Option<usize>,
    second: usize,
    before: u32,
    after: u32,
    seed: u64,
) -> Result<EpisodeTakeover> {
    let params = EnvParams::default();
    let direction = SkillDirection::ALL[second];
    let mut env = SkillEnv::new(config, &params, direction, Default::default(), before + after + 1)?;
    let mut rng = Rng::derived(seed, &[0]);
    env.reset(&mut rng);
    let (mut obs, mut action) = ([0f32; SKILL_OBS_DIM], [0f32; ACT_DIM]);
    env.observe(&mut obs);
    if let Some(a) = first {
        for _ in 0..before {
            skills[a].act_gaussian_no_value(&obs, &mut rng, false, &mut action);
            if env.step(&action).end.is_some() {
                return Ok(EpisodeTakeover {
                    along: 0.0,
                    across: 0.0,
                    final_z: env.ant.torso_position()[2],
                    fell: true,
                });
            }
            env.observe(&mut obs);
        }
    }
    let (mut along, mut across) = (0.0, 0.0);
    for t in 0..after {
        skills[second].act_gaussian_no_value(&obs, &mut rng, false, &mut action);
        let step = env.step(&action);
        let (a, c) = along_across(direction, env.ant.com_velocity());
        along += a;
        across += c.abs();
        if step.end.is_some() {
            let n = f64::from(t + 1);
            let final_z = env.ant.torso_position()[2];
            return Ok(EpisodeTakeover { along: along / f64::from(after), across: across / n, final_z, fell: true });
        }
        env.observe(&mut obs);
    }
    let n = f64::from(after.max(1));
    Ok(EpisodeTakeover { along: along / n, across: across / n, final_z: env.ant.torso_position()[2], fell: false })
}

fn takeovers(
    config: &EnvConfig,
    skills: &[Arc<PolicyBundle>; 4],
    first: Option<usize>,
    second: usize,
    b: &SwitchBench,
) -> Result<Takeover> {
    let n = b.episodes.max(1);
    let next = std::sync::atomic::AtomicU32::new(0);
    let results = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|s| -> Result<()> {
        let workers: Vec<_> = (0..b.threads.clamp(1, n as usize))
            .map(|_| {
                s.spawn(|| -> Result<()> {
                    let mut actors = skills
                        .iter()
                        .map(|p| Actor::from_bundle(p))
                        .collect::<Result<Vec<_>, _>>()
                        .map_err(|e| anyhow::anyhow!("skill policy: {e}"))?;
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        if i >= n {
                            return Ok(());
                        }
                        // The same seeds for every (first, second): paired across the matrix.
                        let seed = derive_seed(b.seed, &[u64::from(i)]);
                        let r = takeover_episode(config, &mut actors, first, second, b.before, b.after, seed)?;
                        results.lock().expect("no worker panics while holding the lock").push((i, r));
                    }
                })
            })
            .collect();
        for w in workers {
            w.join().expect("takeover worker panicked")?;
        }
        Ok(())
    })?;
    let mut rs = results.into_inner().expect("the workers are done");
    rs.sort_by_key(|(i, _)| *i);
    let k = rs.len() as f64;
    let mean = |f: &dyn Fn(&EpisodeTakeover) -> f64| rs.iter().map(|(_, r)| f(r)).sum::<f64>() / k;
    Ok(Takeover {
        along_m_s: mean(&|r| r.along),
        across_m_s: mean(&|r| r.across),
        stalled_fraction: mean(&|r| f64::from(u8::from(r.along < 0.2))),
        final_z: mean(&|r| r.final_z),
        fell_fraction: mean(&|r| f64::from(u8::from(r.fell))),
    })
}

pub fn bench_switch(b: &SwitchBench) -> Result<SwitchReport> {
    let run = Run::open(&b.run)?;
    let Plan { settings, inits } = plan(&run, &b.settings, &b.inits)?;
    let mut report = SwitchReport {
        run: b.run.display().to_string(),
        before: b.before,
        after: b.after,
        episodes: b.episodes,
        seed: b.seed,
        skill_action_std: b.skill_action_std,
        settings: BTreeMap::new(),
    };
    for (index, setting) in &settings {
        for &init in &inits {
            let s =
                skills_for(&run, setting, *index, init, b.raw, b.seed, b.threads)?.with_action_std(b.skill_action_std);
            let config = setting.config();
            let mut from_reset = BTreeMap::new();
            let mut after: BTreeMap<String, BTreeMap<String, Takeover>> = BTreeMap::new();
            let mut takeover_ratio = BTreeMap::new();
            for second in 0..4 {
                let name = SkillDirection::ALL[second].name().to_owned();
                let reset = takeovers(&config, &s.skills, None, second, b)?;
                let mut others = Vec::new();
                for first in 0..4 {
                    let t = takeovers(&config, &s.skills, Some(first), second, b)?;
                    if first != second {
                        others.push(t.along_m_s);
                    }
                    after.entry(SkillDirection::ALL[first].name().to_owned()).or_default().insert(name.clone(), t);
                }
                let mean_after = others.iter().sum::<f64>() / others.len() as f64;
                takeover_ratio
                    .insert(name.clone(), if reset.along_m_s > 0.0 { mean_after / reset.along_m_s } else { 0.0 });
                from_reset.insert(name, reset);
            }
            report
                .settings
                .entry(setting.name().to_owned())
                .or_default()
                .insert(init.name().to_owned(), SwitchCell { skills: s.source, from_reset, after, takeover_ratio });
        }
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use metahrl_actor::fixtures::skill_bundle;
    use metahrl_actor::hierarchy::DecisionPoint;

    /// `--skill-action-std` replaces the log-std of every skill and nothing else.
    #[test]
    fn an_action_std_sets_every_skills_noise_and_leaves_the_mean_action() {
        let trained: [Arc<PolicyBundle>; 4] = std::array::from_fn(|i| Arc::new(skill_bundle(1, i as u64)));
        let skills = || Skills { skills: trained.clone(), master: None, source: SkillSource::Raw };
        let same = skills().with_action_std(None);
        assert!(same.skills.iter().zip(&trained).all(|(a, b)| a == b));
        let noisy = skills().with_action_std(Some(0.7));
        for (a, b) in noisy.skills.iter().zip(&trained) {
            let n = b.policy.shape.n_params();
            assert_eq!(a.policy.params[..n], b.policy.params[..n], "the mean action's weights");
            assert_eq!(a.policy.log_std(), &[0.7f64.ln() as f32; ACT_DIM][..]);
            assert_ne!(b.policy.log_std(), a.policy.log_std());
            assert_eq!((&a.critic, &a.normalizer), (&b.critic, &b.normalizer));
        }
    }

    /// The first turn is read at the first decision that chose the second leg's skill, in
    /// the first leg's frame, and split by whether the ant got beyond the corner cell.
    #[test]
    fn the_first_turn_is_read_where_the_second_legs_skill_was_first_chosen() {
        let maze = MazeSpec::default().grid().expect("the default layout is Maze 1, which parses");
        let path = maze.shortest_path().expect("Maze 1 joins its start and goal");
        let (corner, first, second) = first_corner(&maze, &path).expect("Maze 1 turns");
        assert_eq!((corner, first, second), (2, 0, 2), "Maze 1 goes +x to its first corner, then +y");
        let centre = maze.cell_center(path[corner]);
        let elsewhere = DecisionPoint { position: [9.0, 9.0], velocity: [9.0, 9.0] };
        // The first leg is +x: speed and offset along it are the x components.
        let episode = |speed: f64, offset: f64, furthest_cell: usize, turns: bool| MazeRun {
            maze: maze.clone(),
            path: Vec::new(),
            end: EpisodeEnd::TimeLimit,
            env_steps: 100,
            choices: vec![first, first, if turns { second } else { first }, second],
            decided_at: vec![
                elsewhere,
                elsewhere,
                DecisionPoint { position: [centre[0] + offset, centre[1] - 0.3], velocity: [speed, 0.4] },
                elsewhere,
            ],
            furthest_cell,
        };
        let runs = [
            episode(0.1, 0.5, 3, true),
            episode(0.8, -0.6, 2, true),
            episode(1.5, -0.9, 2, true),
            // Turns only at its last decision, from `elsewhere`, and gets past the corner.
            episode(0.0, 0.0, 4, false),
        ];
        let t = first_turn(&runs);
        assert_eq!((t.corner_cell, t.ordered, t.passed), (2, 4, 2));
        let close = |a: Option<f64>, b: f64| (a.expect("both groups have episodes") - b).abs() < 1e-12;
        assert!(close(t.speed_along_first_leg_m_s.passed, (0.1 + 9.0) / 2.0), "{t:?}");
        assert!(close(t.speed_along_first_leg_m_s.stopped, (0.8 + 1.5) / 2.0), "{t:?}");
        assert!(close(t.offset_from_corner_centre_m.passed, (0.5 + 9.0 - centre[0]) / 2.0), "{t:?}");
        assert!(close(t.offset_from_corner_centre_m.stopped, (-0.6 - 0.9) / 2.0), "{t:?}");
        let bins: Vec<(Option<f64>, u32, u32)> =
            t.by_speed.iter().map(|b| (b.below_m_s, b.ordered, b.passed)).collect();
        assert_eq!(bins, [(Some(0.25), 1, 1), (Some(0.5), 0, 0), (Some(1.0), 1, 0), (None, 2, 1)]);
        assert_eq!(first_turn(&[]), FirstTurn::default());
    }
}
