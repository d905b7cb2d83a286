//! `metahrl._native`: the Rust half of the `metahrl` Python package (PyO3). The Gymnasium
//! classes live in Python (`python/metahrl/`); each wraps one of the cores here, which hold
//! the project's own environments (`metahrl_actor::env`) and nothing re-implemented.
//!
//! - [`SkillCore`]: one skill task (+x, -x, +y, -y) on the open floor, 27 values in, 8 out.
//! - [`AntMazeCore`]: the maze at the ant level (67 values, 8-value actions).
//! - [`MazeCore`]: the master's view of the maze: one step is one skill decision, the frozen
//!   skill acting for `skill_horizon` env steps exactly as the rollout's hierarchical loop.
//! - [`SkillVecCore`]: N skill envs stepped together on worker threads, without the GIL.
//! - [`RenderCore`]: `render_mode="rgb_array"` pictures, MuJoCo's offscreen renderer (EGL).
//! - `sample_config`, `parse_config`: the training distribution and the job's config JSON.
//! - `_rollout_skill`, `_maze_episode`, `_write_test_skill`: the Rust rollouts themselves, for
//!   the parity tests (same config, seed and actions give the same values, bit for bit).
//!
//! Seeding follows the rollout's: `reset(seed=s)` starts episode 0 of seed `s`, whose reset
//! noise (and, in the master's view, the skills' actions) come from `Rng::derived(s, [0])`;
//! every later `reset()` without a seed starts the next episode, `Rng::derived(s, [e])`.
//!
//! Bad input raises `ValueError` naming the field (`config.ankle_scale[3] = -1: ...`); a Rust
//! panic would surface as `pyo3_runtime.PanicException`, never abort the interpreter.

use std::panic::AssertUnwindSafe;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::time::{Duration, Instant};

use metahrl_actor::env::maze::Maze;
use metahrl_actor::env::{Env, EnvParams, MazeEnv, SkillEnv, compile_ant};
use metahrl_actor::eval::along_across;
use metahrl_actor::rollout::{self, ChooseBy};
use metahrl_core::config::{TestConfig, TrainingDistribution};
use metahrl_core::layout::{ACT_DIM, MASTER_OBS_DIM, N_SKILLS, SKILL_OBS_DIM};
use metahrl_core::maze::{MazeLayout, MazeSpec, StallWatch};
use metahrl_core::policy::Actor;
use metahrl_core::rng::Rng;
use metahrl_core::task::{RolloutLength, SkillRewardOptions, SkillStart, TaskKind};
use metahrl_core::trajectory::EpisodeEnd;
use metahrl_core::{EnvConfig, RolloutTask, SkillDirection};
use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyBytes};

fn value_error(field: &str, msg: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(format!("{field}: {msg}"))
}

/// A config as a job's JSON gives it: a preset's name, `"nominal"`, or an inline object
/// (`name` optional here, `ctrl_range` optional as in jobs). Errors name the field.
fn config_from(text: Option<&str>) -> PyResult<EnvConfig> {
    config_named(text, "config")
}

/// [`config_from`], with errors naming the field under `prefix` (`configs[2].friction[0]`).
fn config_named(text: Option<&str>, prefix: &str) -> PyResult<EnvConfig> {
    let Some(text) = text.map(str::trim) else { return Ok(EnvConfig::default()) };
    if text == "nominal" {
        return Ok(EnvConfig::default());
    }
    let mut value: serde_json::Value = if text.starts_with('{') {
        serde_json::from_str(text).map_err(|e| value_error("config", format!("not JSON: {e}")))?
    } else {
        serde_json::Value::String(text.to_owned())
    };
    if let Some(object) = value.as_object_mut() {
        object.entry("name").or_insert_with(|| "custom".into());
    }
    let c: TestConfig = serde_path_to_error::deserialize(value).map_err(|e| {
        let path = e.path().to_string();
        let field = if path == "." { prefix.to_owned() } else { format!("{prefix}.{path}") };
        value_error(&field, e.inner())
    })?;
    c.validate().map_err(|e| PyValueError::new_err(format!("{prefix}.{} = {}: {}", e.field, e.value, e.reason)))?;
    Ok(c.config())
}

fn reward_from(text: Option<&str>) -> PyResult<SkillRewardOptions> {
    match text.map(str::trim) {
        None | Some("rllab") => Ok(SkillRewardOptions::RLLAB),
        Some("velocity_only") => Ok(SkillRewardOptions::VELOCITY_ONLY),
        Some(t) if t.starts_with('{') => {
            let mut de = serde_json::Deserializer::from_str(t);
            let r: SkillRewardOptions = serde_path_to_error::deserialize(&mut de)
                .map_err(|e| value_error(&format!("reward.{}", e.path()), e.inner()))?;
            for (name, v) in [
                ("ctrl_cost_weight", r.ctrl_cost_weight),
                ("contact_cost_weight", r.contact_cost_weight),
                ("survive_bonus", r.survive_bonus),
                ("drift_weight", r.drift_weight),
            ] {
                if !v.is_finite() {
                    return Err(value_error(&format!("reward.{name}"), format!("{v} must be finite")));
                }
            }
            Ok(r)
        }
        Some(t) => Err(value_error(
            "reward",
            format!("unknown `{t}` (\"rllab\", \"velocity_only\" or an object of the weights)"),
        )),
    }
}

fn skill_from(name: &str) -> PyResult<SkillDirection> {
    SkillDirection::from_name(name)
        .ok_or_else(|| value_error("skill", format!("unknown `{name}` (one of +x, -x, +y, -y)")))
}

fn max_steps_from(n: i64) -> PyResult<u32> {
    u32::try_from(n)
        .ok()
        .filter(|&n| n > 0)
        .ok_or_else(|| value_error("max_episode_steps", format!("{n} must be a positive integer below 2^32")))
}

/// `maze1`, `maze2`, a grid of `1 0 r g` rows, or a job's `maze` JSON object
/// (`{"layout": {"grid": [...]}, "cell_size": 3}`), validated.
fn maze_spec_from(text: &str) -> PyResult<MazeSpec> {
    let spec = match text.trim() {
        "maze1" => MazeSpec::default(),
        "maze2" => MazeSpec { layout: MazeLayout::Maze2, ..MazeSpec::default() },
        json if json.starts_with('{') => serde_json::from_str(json).map_err(|e| value_error("maze", e))?,
        grid => MazeSpec {
            layout: MazeLayout::Grid(grid.lines().filter(|l| !l.trim().is_empty()).map(str::to_owned).collect()),
            ..MazeSpec::default()
        },
    };
    spec.validate().map_err(|e| value_error("maze", e))?;
    Ok(spec)
}

/// The grid of [`maze_spec_from`] and its wall boxes.
fn maze_from(text: &str) -> PyResult<(Maze, Vec<metahrl_actor::env::mjcf::WallBox>)> {
    let spec = maze_spec_from(text)?;
    let grid = spec.grid().map_err(|e| value_error("maze", e))?;
    let walls = metahrl_actor::env::maze::walls(&grid, spec.wall_height);
    Ok((grid, walls))
}

fn env_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// Reads 8 little-endian f32 actions; non-finite values are refused (naming the index).
fn action_from(bytes: &[u8], out: &mut [f32; ACT_DIM]) -> PyResult<()> {
    if bytes.len() != ACT_DIM * 4 {
        return Err(value_error("action", format!("expected {ACT_DIM} float32 values, got {} bytes", bytes.len())));
    }
    for (i, (o, c)) in out.iter_mut().zip(bytes.chunks_exact(4)).enumerate() {
        *o = f32::from_le_bytes(c.try_into().expect("chunks_exact(4) yields 4 bytes"));
        if !o.is_finite() {
            return Err(value_error(&format!("action[{i}]"), format!("{o} is not finite")));
        }
    }
    Ok(())
}

fn f32_le(v: &[f32]) -> Vec<u8> {
    let mut b = Vec::with_capacity(v.len() * 4);
    for x in v {
        b.extend_from_slice(&x.to_le_bytes());
    }
    b
}

fn f64_le(v: &[f64]) -> Vec<u8> {
    let mut b = Vec::with_capacity(v.len() * 8);
    for x in v {
        b.extend_from_slice(&x.to_le_bytes());
    }
    b
}

fn f32_bytes<'py>(py: Python<'py>, v: &[f32]) -> Bound<'py, PyBytes> {
    PyBytes::new(py, &f32_le(v))
}

/// Which episode of which seed comes next, as the rollout numbers them.
#[derive(Default)]
struct Episodes {
    seed: Option<u64>,
    episode: u64,
}

impl Episodes {
    fn next(&mut self, seed: Option<u64>) -> PyResult<Rng> {
        match seed {
            Some(s) => {
                self.seed = Some(s);
                self.episode = 0;
            }
            None => self.episode += 1,
        }
        let s = self.seed.ok_or_else(|| value_error("seed", "the first reset needs a seed"))?;
        Ok(Rng::derived(s, &[self.episode]))
    }
}

/// Where an episode stands between steps.
#[derive(Clone, Copy, PartialEq)]
enum Phase {
    NotReset,
    Running,
    Ended,
}

fn check_running(phase: Phase) -> PyResult<()> {
    match phase {
        Phase::Running => Ok(()),
        Phase::NotReset => Err(PyRuntimeError::new_err("step() before reset()")),
        Phase::Ended => Err(PyRuntimeError::new_err("step() after the episode ended: call reset()")),
    }
}

fn end_name(end: Option<EpisodeEnd>) -> Option<&'static str> {
    end.map(EpisodeEnd::name)
}

/// One skill task: `step` returns (obs bytes, reward, terminated, truncated, end, along,
/// across, vx, vy).
#[pyclass(module = "metahrl._native")]
pub struct SkillCore {
    env: SkillEnv,
    episodes: Episodes,
    phase: Phase,
    obs: [f32; SKILL_OBS_DIM],
    action: [f32; ACT_DIM],
}

type SkillStep<'py> = (Bound<'py, PyBytes>, f64, bool, bool, Option<&'static str>, f64, f64, f64, f64);

#[pymethods]
impl SkillCore {
    /// The ant's generalised positions (15: free joint, then the 8 hinges), for pictures.
    fn qpos(&self) -> Vec<f64> {
        self.env.ant.data().qpos().to_vec()
    }

    #[new]
    #[pyo3(signature = (skill, config=None, reward=None, max_episode_steps=1000))]
    fn new(skill: &str, config: Option<&str>, reward: Option<&str>, max_episode_steps: i64) -> PyResult<Self> {
        let direction = skill_from(skill)?;
        let config = config_from(config)?;
        let reward = reward_from(reward)?;
        let max = max_steps_from(max_episode_steps)?;
        let env = SkillEnv::new(&config, &EnvParams::default(), direction, reward, max).map_err(env_error)?;
        Ok(SkillCore {
            env,
            episodes: Episodes::default(),
            phase: Phase::NotReset,
            obs: [0.0; SKILL_OBS_DIM],
            action: [0.0; ACT_DIM],
        })
    }

    #[pyo3(signature = (seed=None))]
    fn reset<'py>(&mut self, py: Python<'py>, seed: Option<u64>) -> PyResult<Bound<'py, PyBytes>> {
        let mut rng = self.episodes.next(seed)?;
        self.env.reset(&mut rng);
        self.env.observe(&mut self.obs);
        self.phase = Phase::Running;
        Ok(f32_bytes(py, &self.obs))
    }

    fn step<'py>(&mut self, py: Python<'py>, action: &[u8]) -> PyResult<SkillStep<'py>> {
        check_running(self.phase)?;
        action_from(action, &mut self.action)?;
        let step = self.env.step(&self.action);
        self.env.observe(&mut self.obs);
        if step.end.is_some() {
            self.phase = Phase::Ended;
        }
        let v = self.env.ant.com_velocity();
        let (along, across) = along_across(self.env.direction, v);
        let terminated = step.end.is_some_and(EpisodeEnd::is_terminal);
        let truncated = step.end.is_some() && !terminated;
        Ok((
            f32_bytes(py, &self.obs),
            step.reward,
            terminated,
            truncated,
            end_name(step.end),
            along,
            across,
            v[0],
            v[1],
        ))
    }

    /// The torso's (x, y, z).
    fn torso_position(&self) -> [f64; 3] {
        self.env.ant.torso_position()
    }
}

fn maze_env(config: Option<&str>, maze: &str, max_episode_steps: i64) -> PyResult<MazeEnv> {
    let config = config_from(config)?;
    let params = EnvParams::default();
    let (grid, walls) = maze_from(maze)?;
    let max = max_steps_from(max_episode_steps)?;
    let ant = compile_ant(&config, &params, &walls).map_err(env_error)?;
    MazeEnv::with_ant(ant, grid, &params, max).map_err(env_error)
}

/// The maze at the ant level: `step` returns (obs bytes, reward, terminated, truncated, end,
/// x, y, vx, vy) with (x, y) the centre of mass.
#[pyclass(module = "metahrl._native")]
pub struct AntMazeCore {
    env: MazeEnv,
    episodes: Episodes,
    phase: Phase,
    obs: [f32; MASTER_OBS_DIM],
    action: [f32; ACT_DIM],
}

type MazeStep<'py> = (Bound<'py, PyBytes>, f64, bool, bool, Option<&'static str>, f64, f64, f64, f64);

#[pymethods]
impl AntMazeCore {
    /// The ant's generalised positions (15: free joint, then the 8 hinges), for pictures.
    fn qpos(&self) -> Vec<f64> {
        self.env.ant.data().qpos().to_vec()
    }

    #[new]
    #[pyo3(signature = (config=None, maze="maze1", max_episode_steps=10000))]
    fn new(config: Option<&str>, maze: &str, max_episode_steps: i64) -> PyResult<Self> {
        let env = maze_env(config, maze, max_episode_steps)?;
        Ok(AntMazeCore {
            env,
            episodes: Episodes::default(),
            phase: Phase::NotReset,
            obs: [0.0; MASTER_OBS_DIM],
            action: [0.0; ACT_DIM],
        })
    }

    #[pyo3(signature = (seed=None))]
    fn reset<'py>(&mut self, py: Python<'py>, seed: Option<u64>) -> PyResult<Bound<'py, PyBytes>> {
        let mut rng = self.episodes.next(seed)?;
        self.env.reset(&mut rng);
        self.env.observe(&mut self.obs);
        self.phase = Phase::Running;
        Ok(f32_bytes(py, &self.obs))
    }

    fn step<'py>(&mut self, py: Python<'py>, action: &[u8]) -> PyResult<MazeStep<'py>> {
        check_running(self.phase)?;
        action_from(action, &mut self.action)?;
        let step = self.env.step(&self.action);
        self.env.observe(&mut self.obs);
        if step.end.is_some() {
            self.phase = Phase::Ended;
        }
        let [x, y] = self.env.ant.com_position();
        let v = self.env.ant.com_velocity();
        let terminated = step.end.is_some_and(EpisodeEnd::is_terminal);
        let truncated = step.end.is_some() && !terminated;
        Ok((f32_bytes(py, &self.obs), step.reward, terminated, truncated, end_name(step.end), x, y, v[0], v[1]))
    }
}

fn load_skills(paths: &[String]) -> PyResult<Vec<Actor>> {
    if paths.len() != N_SKILLS {
        return Err(value_error(
            "skills",
            format!("expected {N_SKILLS} policy files (+x, -x, +y, -y), got {}", paths.len()),
        ));
    }
    paths
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let field = format!("skills[{k}]");
            let bundle = metahrl_trainer::policy_file::load(Path::new(p)).map_err(|e| value_error(&field, e))?;
            if bundle.policy.shape.input() != SKILL_OBS_DIM || bundle.policy.out_dim() != ACT_DIM {
                return Err(value_error(
                    &field,
                    format!("{p}: not a skill policy ({SKILL_OBS_DIM} inputs, {ACT_DIM} actions)"),
                ));
            }
            Actor::from_bundle(&bundle).map_err(|e| value_error(&field, e))
        })
        .collect()
}

/// The master's view: `step(k)` runs skill k for up to `skill_horizon` env steps, its actions
/// drawn from the episode's RNG after the reset noise, as the rollout's hierarchical loop does.
/// Returns (obs bytes, summed reward, terminated, truncated, end, env steps taken, x, y).
#[pyclass(module = "metahrl._native")]
pub struct MazeCore {
    env: MazeEnv,
    skills: Vec<Actor>,
    horizon: u32,
    /// The maze's stall rule: a choice ends early once its skill stops advancing.
    stall: Option<StallWatch>,
    deterministic_skills: bool,
    episodes: Episodes,
    rng: Rng,
    phase: Phase,
    obs: [f32; MASTER_OBS_DIM],
}

type MasterStep<'py> = (Bound<'py, PyBytes>, f64, bool, bool, Option<&'static str>, u32, f64, f64);

#[pymethods]
impl MazeCore {
    /// The ant's generalised positions (15: free joint, then the 8 hinges), for pictures.
    fn qpos(&self) -> Vec<f64> {
        self.env.ant.data().qpos().to_vec()
    }

    #[new]
    #[pyo3(signature = (skills, config=None, maze="maze1", skill_horizon=200, max_episode_steps=10000, deterministic_skills=false))]
    fn new(
        skills: Vec<String>,
        config: Option<&str>,
        maze: &str,
        skill_horizon: i64,
        max_episode_steps: i64,
        deterministic_skills: bool,
    ) -> PyResult<Self> {
        let horizon = u32::try_from(skill_horizon)
            .ok()
            .filter(|&h| h > 0)
            .ok_or_else(|| value_error("skill_horizon", format!("{skill_horizon} must be a positive integer")))?;
        let skills = load_skills(&skills)?;
        let stall = maze_spec_from(maze)?.skill_stall.map(StallWatch::new);
        let env = maze_env(config, maze, max_episode_steps)?;
        Ok(MazeCore {
            env,
            skills,
            horizon,
            stall,
            deterministic_skills,
            episodes: Episodes::default(),
            rng: Rng::new(0),
            phase: Phase::NotReset,
            obs: [0.0; MASTER_OBS_DIM],
        })
    }

    #[pyo3(signature = (seed=None))]
    fn reset<'py>(&mut self, py: Python<'py>, seed: Option<u64>) -> PyResult<Bound<'py, PyBytes>> {
        self.rng = self.episodes.next(seed)?;
        self.env.reset(&mut self.rng);
        self.env.observe(&mut self.obs);
        self.phase = Phase::Running;
        Ok(f32_bytes(py, &self.obs))
    }

    fn step<'py>(&mut self, py: Python<'py>, skill: i64) -> PyResult<MasterStep<'py>> {
        check_running(self.phase)?;
        let k = usize::try_from(skill)
            .ok()
            .filter(|&k| k < N_SKILLS)
            .ok_or_else(|| value_error("action", format!("{skill} is not a skill index (0 +x, 1 -x, 2 +y, 3 -y)")))?;
        let mut action = [0.0f32; ACT_DIM];
        let mut reward = 0.0;
        let mut end = None;
        let start = self.env.steps();
        if let Some(watch) = &mut self.stall {
            watch.begin(SkillDirection::ALL[k], self.env.ant.com_position());
        }
        for _ in 0..self.horizon {
            // The skill sees only its own 27 values, the head of the master observation.
            self.skills[k].act_gaussian_no_value(
                &self.obs[..SKILL_OBS_DIM],
                &mut self.rng,
                self.deterministic_skills,
                &mut action,
            );
            let step = self.env.step(&action);
            reward += step.reward;
            self.env.observe(&mut self.obs);
            if step.end.is_some() {
                end = step.end;
                break;
            }
            if self.stall.as_mut().is_some_and(|watch| watch.stalled_after(self.env.ant.com_position())) {
                break;
            }
        }
        if end.is_some() {
            self.phase = Phase::Ended;
        }
        let [x, y] = self.env.ant.com_position();
        let terminated = end.is_some_and(EpisodeEnd::is_terminal);
        let truncated = end.is_some() && !terminated;
        Ok((f32_bytes(py, &self.obs), reward, terminated, truncated, end_name(end), self.env.steps() - start, x, y))
    }
}

/// One env of the vector and its episode numbering.
struct Slot {
    env: SkillEnv,
    episodes: Episodes,
    /// The last step ended the episode: the next step resets instead (Gymnasium's next-step
    /// autoreset).
    ended: bool,
}

/// What one env's step left behind, gathered in env order.
#[derive(Default, Clone, Copy)]
struct SlotOut {
    reward: f64,
    end: Option<EpisodeEnd>,
    along: f64,
    across: f64,
}

/// One env with its action in and its observation and step out: whichever thread claims the
/// env in a step owns all of it for that step, so no two threads ever share an env's data.
struct Cell {
    slot: Slot,
    action: [f32; ACT_DIM],
    obs: [f32; SKILL_OBS_DIM],
    out: SlotOut,
}

/// How long a thread that has run out of work keeps checking for more before it sleeps. A
/// sleeping thread costs a scheduler wake-up (tens to hundreds of microseconds on a busy or
/// virtual machine) to get back; the Python side between two vector steps takes far less than
/// this, so a worker stepping in a loop never sleeps, and one left idle sleeps soon.
const SPIN: Duration = Duration::from_micros(200);

/// The first part of [`SPIN`], spent checking without giving the core away: what is waited
/// for is most often this close (the other thread finishing its last env, or Python handing
/// over the next step).
const BUSY: Duration = Duration::from_micros(20);

/// Spins, then yields the core, then sleeps on `cv` until `ready` holds. Whoever makes
/// `ready` true must then take `lock` and notify `cv`, so a sleeper cannot miss it.
fn wait_until(lock: &Mutex<()>, cv: &Condvar, ready: impl Fn() -> bool) {
    let start = Instant::now();
    while !ready() {
        let waited = start.elapsed();
        if waited > SPIN {
            let mut guard = lock.lock().unwrap_or_else(PoisonError::into_inner);
            while !ready() {
                guard = cv.wait(guard).unwrap_or_else(PoisonError::into_inner);
            }
            return;
        }
        if waited > BUSY {
            // On a machine whose cores are all busy, the thread waited for may need this core.
            std::thread::yield_now();
        } else {
            std::hint::spin_loop();
        }
    }
}

/// What the calling thread and the workers share. A step is a round: the caller writes the
/// actions into the cells, resets the claim counter and starts the round; every thread then
/// claims the next unclaimed env until none is left. Claiming one env at a time (not a fixed
/// share per thread) means a thread the scheduler holds back, or wakes late, leaves its envs
/// to the others instead of holding the whole step up; and since each env is stepped alone on
/// its own data, which thread steps it changes nothing in the result.
struct Shared {
    cells: Vec<Mutex<Cell>>,
    /// The next env to claim in the current round (>= the env count: none left).
    next: AtomicUsize,
    /// Envs stepped in the current round.
    done: AtomicUsize,
    /// Rounds started; a worker waits for it to move past the last round it saw.
    round: AtomicU64,
    /// An env's step panicked: its state is lost, and the vector with it.
    failed: AtomicBool,
    /// The vector is being dropped: the workers return.
    stop: AtomicBool,
    /// Sleeping threads' lock: workers wait on `start` for a round, the caller on `finish`.
    lock: Mutex<()>,
    start: Condvar,
    finish: Condvar,
}

impl Shared {
    /// Steps claimed envs until none is left in this round.
    fn work(&self) {
        let n = self.cells.len();
        loop {
            let i = self.next.fetch_add(1, Ordering::AcqRel);
            if i >= n {
                return;
            }
            let stepped = {
                let mut cell = self.cells[i].lock().unwrap_or_else(PoisonError::into_inner);
                let cell = &mut *cell;
                std::panic::catch_unwind(AssertUnwindSafe(|| {
                    step_slot(&mut cell.slot, &mut cell.obs, &cell.action, &mut cell.out);
                }))
            };
            if stepped.is_err() {
                self.failed.store(true, Ordering::Release);
            }
            if self.done.fetch_add(1, Ordering::AcqRel) + 1 == n {
                drop(self.lock.lock().unwrap_or_else(PoisonError::into_inner));
                self.finish.notify_all();
            }
        }
    }

    fn worker(&self) {
        let mut seen = 0u64;
        loop {
            wait_until(&self.lock, &self.start, || {
                self.stop.load(Ordering::Acquire) || self.round.load(Ordering::Acquire) != seen
            });
            if self.stop.load(Ordering::Acquire) {
                return;
            }
            seen = self.round.load(Ordering::Acquire);
            self.work();
        }
    }

    /// One round, run by the calling thread with the workers; the actions are in the cells.
    fn step(&self) {
        // `done` before `next`: a worker still looping from the last round may claim an env of
        // this one as soon as `next` is back at 0, and its step must count in this round.
        self.done.store(0, Ordering::Release);
        self.next.store(0, Ordering::Release);
        self.round.fetch_add(1, Ordering::AcqRel);
        drop(self.lock.lock().unwrap_or_else(PoisonError::into_inner));
        self.start.notify_all();
        self.work();
        let n = self.cells.len();
        wait_until(&self.lock, &self.finish, || self.done.load(Ordering::Acquire) == n);
    }
}

/// N skill envs on `threads` threads (the calling one and `threads - 1` workers); `step`
/// releases the GIL while they run. Autoreset is Gymnasium's next-step mode: the step after an
/// episode ended resets that env (its action is ignored, reward 0, neither terminated nor
/// truncated).
#[pyclass(module = "metahrl._native")]
pub struct SkillVecCore {
    shared: Arc<Shared>,
    workers: Vec<std::thread::JoinHandle<()>>,
    obs: Vec<f32>,
    actions: Vec<f32>,
    out: Vec<SlotOut>,
    started: bool,
}

/// (obs f32, rewards f64, end codes (255: none), along f64, across f64), each a bytearray:
/// numpy arrays over a bytearray are writable, so Python hands them out without a copy.
type VecStep<'py> = (
    Bound<'py, PyByteArray>,
    Bound<'py, PyByteArray>,
    Bound<'py, PyByteArray>,
    Bound<'py, PyByteArray>,
    Bound<'py, PyByteArray>,
);

impl SkillVecCore {
    fn check_failed(&self) -> PyResult<()> {
        if self.shared.failed.load(Ordering::Acquire) {
            return Err(PyRuntimeError::new_err("an env of the vector panicked in a step; make a new vector env"));
        }
        Ok(())
    }

    /// Copies every env's observation and step out, in env order.
    fn gather(&mut self) {
        for (i, cell) in self.shared.cells.iter().enumerate() {
            let cell = cell.lock().unwrap_or_else(PoisonError::into_inner);
            self.obs[i * SKILL_OBS_DIM..(i + 1) * SKILL_OBS_DIM].copy_from_slice(&cell.obs);
            self.out[i] = cell.out;
        }
    }
}

impl Drop for SkillVecCore {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Release);
        drop(self.shared.lock.lock().unwrap_or_else(PoisonError::into_inner));
        self.shared.start.notify_all();
        for w in self.workers.drain(..) {
            // A worker catches the envs' panics, so it only ends by returning; should it have
            // ended otherwise, there is nothing left of it to clean up.
            let _ = w.join();
        }
    }
}

#[pymethods]
impl SkillVecCore {
    #[new]
    #[pyo3(signature = (skill, configs, reward=None, max_episode_steps=1000, threads=0))]
    fn new(
        skill: &str,
        configs: Vec<Option<String>>,
        reward: Option<&str>,
        max_episode_steps: i64,
        threads: usize,
    ) -> PyResult<Self> {
        if configs.is_empty() {
            return Err(value_error("num_envs", "must be at least 1"));
        }
        let direction = skill_from(skill)?;
        let reward = reward_from(reward)?;
        let max = max_steps_from(max_episode_steps)?;
        let params = EnvParams::default();
        let mut cells = Vec::with_capacity(configs.len());
        for (i, c) in configs.iter().enumerate() {
            let config = config_named(c.as_deref(), &format!("configs[{i}]"))?;
            let env = SkillEnv::new(&config, &params, direction, reward, max).map_err(env_error)?;
            cells.push(Mutex::new(Cell {
                slot: Slot { env, episodes: Episodes::default(), ended: false },
                action: [0.0; ACT_DIM],
                obs: [0.0; SKILL_OBS_DIM],
                out: SlotOut::default(),
            }));
        }
        let n = cells.len();
        let threads = if threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { threads };
        let threads = threads.clamp(1, n);
        let shared = Arc::new(Shared {
            cells,
            next: AtomicUsize::new(0),
            done: AtomicUsize::new(0),
            round: AtomicU64::new(0),
            failed: AtomicBool::new(false),
            stop: AtomicBool::new(false),
            lock: Mutex::new(()),
            start: Condvar::new(),
            finish: Condvar::new(),
        });
        let mut core = SkillVecCore {
            shared,
            workers: Vec::with_capacity(threads - 1),
            obs: vec![0.0; n * SKILL_OBS_DIM],
            actions: vec![0.0; n * ACT_DIM],
            out: vec![SlotOut::default(); n],
            started: false,
        };
        for i in 1..threads {
            let shared = Arc::clone(&core.shared);
            let worker = std::thread::Builder::new()
                .name(format!("metahrl-vec-{i}"))
                .spawn(move || shared.worker())
                // Dropping `core` here stops and joins the workers already started.
                .map_err(|e| PyRuntimeError::new_err(format!("worker threads: {e}")))?;
            core.workers.push(worker);
        }
        Ok(core)
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.shared.cells.len()
    }

    /// Resets every env: env i with `seeds[i]` (None continues its episode numbering).
    fn reset<'py>(&mut self, py: Python<'py>, seeds: Vec<Option<u64>>) -> PyResult<Bound<'py, PyBytes>> {
        self.check_failed()?;
        let n = self.shared.cells.len();
        if seeds.len() != n {
            return Err(value_error("seed", format!("expected {n} seeds, got {}", seeds.len())));
        }
        for (i, (cell, seed)) in self.shared.cells.iter().zip(&seeds).enumerate() {
            let mut cell = cell.lock().unwrap_or_else(PoisonError::into_inner);
            let cell = &mut *cell;
            let mut rng = cell
                .slot
                .episodes
                .next(*seed)
                .map_err(|_| value_error(&format!("seed[{i}]"), "the first reset needs a seed"))?;
            cell.slot.env.reset(&mut rng);
            cell.slot.env.observe(&mut cell.obs);
            cell.slot.ended = false;
        }
        self.gather();
        self.started = true;
        Ok(f32_bytes(py, &self.obs))
    }

    fn step<'py>(&mut self, py: Python<'py>, actions: &[u8]) -> PyResult<VecStep<'py>> {
        self.check_failed()?;
        if !self.started {
            return Err(PyRuntimeError::new_err("step() before reset()"));
        }
        let n = self.shared.cells.len();
        if actions.len() != n * ACT_DIM * 4 {
            return Err(value_error(
                "actions",
                format!("expected {n}x{ACT_DIM} float32 values, got {} bytes", actions.len()),
            ));
        }
        // Every action is checked before any env moves, so a refused step leaves all as they were.
        for (i, (a, c)) in self.actions.iter_mut().zip(actions.chunks_exact(4)).enumerate() {
            *a = f32::from_le_bytes(c.try_into().expect("chunks_exact(4) yields 4 bytes"));
            if !a.is_finite() {
                return Err(value_error(
                    &format!("actions[{}][{}]", i / ACT_DIM, i % ACT_DIM),
                    format!("{a} is not finite"),
                ));
            }
        }
        for (cell, action) in self.shared.cells.iter().zip(self.actions.chunks_exact(ACT_DIM)) {
            cell.lock().unwrap_or_else(PoisonError::into_inner).action.copy_from_slice(action);
        }
        let shared = &self.shared;
        py.detach(|| shared.step());
        self.check_failed()?;
        self.gather();
        let rewards: Vec<f64> = self.out.iter().map(|o| o.reward).collect();
        let ends: Vec<u8> = self.out.iter().map(|o| o.end.map_or(255, EpisodeEnd::code)).collect();
        let along: Vec<f64> = self.out.iter().map(|o| o.along).collect();
        let across: Vec<f64> = self.out.iter().map(|o| o.across).collect();
        Ok((
            PyByteArray::new(py, &f32_le(&self.obs)),
            PyByteArray::new(py, &f64_le(&rewards)),
            PyByteArray::new(py, &ends),
            PyByteArray::new(py, &f64_le(&along)),
            PyByteArray::new(py, &f64_le(&across)),
        ))
    }
}

fn step_slot(slot: &mut Slot, obs: &mut [f32], action: &[f32], out: &mut SlotOut) {
    if slot.ended {
        let mut rng = slot.episodes.next(None).expect("an env that ended was seeded by its first reset");
        slot.env.reset(&mut rng);
        slot.env.observe(obs);
        slot.ended = false;
        *out = SlotOut::default();
        return;
    }
    let step = slot.env.step(action);
    slot.env.observe(obs);
    slot.ended = step.end.is_some();
    let (along, across) = along_across(slot.env.direction, slot.env.ant.com_velocity());
    *out = SlotOut { reward: step.reward, end: step.end, along, across };
}

/// Offscreen pictures of an env's ant (MuJoCo's renderer through EGL, as `metahrl render`):
/// a model of its own compiled from the same config (and walls), posed from the env's qpos.
/// Made and used on one thread (a GL context is), hence `unsendable`.
#[pyclass(module = "metahrl._native", unsendable)]
pub struct RenderCore {
    data: MjData<Arc<MjModel>>,
    renderer: MjRenderer,
    distance: f64,
    elevation: f64,
}

#[pymethods]
impl RenderCore {
    /// `maze`: None for the open floor, else as the maze envs take it. Raises RuntimeError
    /// where EGL cannot make a context.
    #[new]
    #[pyo3(signature = (config=None, maze=None, width=480, height=480))]
    fn new(config: Option<&str>, maze: Option<&str>, width: usize, height: usize) -> PyResult<Self> {
        if !(1..=4096).contains(&width) || !(1..=4096).contains(&height) {
            return Err(value_error("width, height", format!("{width}x{height}: each must be 1 to 4096")));
        }
        let config = config_from(config)?;
        let params = EnvParams::default();
        let walls = match maze {
            Some(m) => maze_from(m)?.1,
            None => Vec::new(),
        };
        let xml = metahrl_actor::env::mjcf::ant_xml(&config, &params.ant, &walls);
        let model = Arc::new(metahrl_actor::sim::compile(&xml).map_err(env_error)?);
        let renderer = MjRenderer::new(&model, width, height, 0)
            .map_err(|e| PyRuntimeError::new_err(format!("render: MuJoCo offscreen rendering needs EGL: {e}")))?;
        let data = MjData::new(model);
        let (distance, elevation) = if maze.is_some() { (9.0, -55.0) } else { (2.2 + config.torso_scale, -25.0) };
        Ok(RenderCore { data, renderer, distance, elevation })
    }

    /// An RGB picture (height x width x 3 bytes, top row first) of the ant at `qpos`, the
    /// camera following the torso.
    fn render<'py>(&mut self, py: Python<'py>, qpos: Vec<f64>) -> PyResult<Bound<'py, PyBytes>> {
        if qpos.len() != self.data.qpos().len() || qpos.iter().any(|q| !q.is_finite()) {
            return Err(value_error("qpos", format!("expected {} finite values", self.data.qpos().len())));
        }
        self.data.qpos_mut().copy_from_slice(&qpos);
        self.data.forward();
        let cam = self.renderer.camera_mut();
        cam.lookat = [qpos[0], qpos[1], 0.3];
        cam.distance = self.distance;
        cam.azimuth = 120.0;
        cam.elevation = self.elevation;
        let gl = |e: mujoco_rs::renderer::RendererError| PyRuntimeError::new_err(format!("render: {e}"));
        self.renderer.sync_data(&mut self.data).map_err(gl)?;
        self.renderer.render().map_err(gl)?;
        let rgb = self.renderer.rgb_flat().ok_or_else(|| PyRuntimeError::new_err("render: no RGB image"))?;
        Ok(PyBytes::new(py, rgb))
    }
}

/// The names of the episode-end codes `SkillVecCore.step` returns, by code.
#[pyfunction]
fn episode_end_names() -> Vec<(u8, &'static str, bool)> {
    [EpisodeEnd::TimeLimit, EpisodeEnd::RolloutEnd, EpisodeEnd::Fell, EpisodeEnd::Unstable, EpisodeEnd::Goal]
        .into_iter()
        .map(|e| (e.code(), e.name(), e.is_terminal()))
        .collect()
}

/// One draw of the training distribution p(E) (the default one, or `distribution` as a job's
/// JSON gives it) from `Rng::new(seed)`, as the skill trainer draws its configurations; JSON
/// of the inline config.
#[pyfunction]
#[pyo3(signature = (seed, distribution=None))]
fn sample_config(seed: u64, distribution: Option<&str>) -> PyResult<String> {
    let dist: TrainingDistribution = match distribution {
        None => TrainingDistribution::default(),
        Some(t) => {
            let mut de = serde_json::Deserializer::from_str(t);
            serde_path_to_error::deserialize(&mut de)
                .map_err(|e| value_error(&format!("distribution.{}", e.path()), e.inner()))?
        }
    };
    dist.validate()
        .map_err(|e| PyValueError::new_err(format!("distribution.{} = {}: {}", e.field, e.value, e.reason)))?;
    let c = dist.sample(&mut Rng::new(seed));
    Ok(serde_json::to_string(&c).expect("an EnvConfig serialises"))
}

/// The config a job's JSON names, checked, as the inline JSON object (no name).
#[pyfunction]
#[pyo3(signature = (config=None))]
fn parse_config(config: Option<&str>) -> PyResult<String> {
    Ok(serde_json::to_string(&config_from(config)?).expect("an EnvConfig serialises"))
}

/// The preset names a config may be.
#[pyfunction]
fn presets() -> Vec<&'static str> {
    metahrl_core::config::Preset::ALL.iter().map(|p| p.name()).collect()
}

/// A skill rollout's obs, actions, rewards and episodes (start, len, end, return).
type SkillRollout<'py> =
    (Bound<'py, PyBytes>, Bound<'py, PyBytes>, Bound<'py, PyBytes>, Vec<(u32, u32, &'static str, f64)>);

/// The Rust skill rollout itself (`metahrl_actor::rollout::run`) with a seeded test policy
/// (the fixtures' 3x64 one): (obs f32, actions f32, rewards f32, [(start, len, end, return)]).
#[pyfunction]
#[pyo3(signature = (skill, config, reward, max_episode_steps, seed, steps, policy_seed))]
#[allow(clippy::too_many_arguments)]
fn _rollout_skill<'py>(
    py: Python<'py>,
    skill: &str,
    config: Option<&str>,
    reward: Option<&str>,
    max_episode_steps: i64,
    seed: u64,
    steps: u32,
    policy_seed: u64,
) -> PyResult<SkillRollout<'py>> {
    let task = RolloutTask {
        task_id: 0,
        seed,
        env: config_from(config)?,
        kind: TaskKind::Skill {
            direction: skill_from(skill)?,
            reward: reward_from(reward)?,
            start: SkillStart::RESET,
            takeover: None,
            arena: None,
        },
        policy: Arc::new(metahrl_actor::fixtures::skill_bundle(1, policy_seed)),
        length: RolloutLength::Steps(steps),
        max_episode_steps: max_steps_from(max_episode_steps)?,
        deterministic: false,
    };
    let t = rollout::run(&task).map_err(env_error)?;
    let eps = t.episodes.iter().map(|e| (e.start, e.len, e.end.name(), e.ret)).collect();
    Ok((f32_bytes(py, &t.obs), f32_bytes(py, &t.actions), f32_bytes(py, &t.rewards), eps))
}

/// One maze episode through the Rust hierarchical loop (`rollout::maze_episode`) with the
/// skills in `skills` chosen in the order `choices` gives (then the last one):
/// (obs f32, rewards f32, [(start, len, env_steps, end, return)]).
#[pyfunction]
#[pyo3(signature = (skills, config, maze, choices, seed, max_episode_steps, skill_horizon))]
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
fn _maze_episode<'py>(
    py: Python<'py>,
    skills: Vec<String>,
    config: Option<&str>,
    maze: &str,
    choices: Vec<usize>,
    seed: u64,
    max_episode_steps: u32,
    skill_horizon: u32,
) -> PyResult<(Bound<'py, PyBytes>, Bound<'py, PyBytes>, Vec<(u32, u32, u32, &'static str, f64)>)> {
    let mut actors = load_skills(&skills)?;
    let spec = maze_spec_from(maze)?;
    let mut k = 0usize;
    let mut chooser = ChooseBy(|_: &MazeEnv, _: &mut Rng| {
        let c = choices.get(k).or(choices.last()).copied().unwrap_or(0);
        k += 1;
        c
    });
    let (t, _, _) = rollout::maze_episode(
        &config_from(config)?,
        &spec,
        &mut actors,
        &mut chooser,
        seed,
        max_episode_steps,
        skill_horizon,
    )
    .map_err(env_error)?;
    let eps = t.episodes.iter().map(|e| (e.start, e.len, e.env_steps, e.end.name(), e.ret)).collect();
    Ok((f32_bytes(py, &t.obs), f32_bytes(py, &t.rewards), eps))
}

/// Writes a seeded skill policy file (the fixtures' 3x64 policy), for tests and examples that
/// need skills without training them.
#[pyfunction]
fn _write_test_skill(path: &str, seed: u64) -> PyResult<()> {
    metahrl_trainer::policy_file::save(Path::new(path), &metahrl_actor::fixtures::skill_bundle(1, seed))
        .map_err(|e| value_error("path", e))
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<SkillCore>()?;
    m.add_class::<AntMazeCore>()?;
    m.add_class::<MazeCore>()?;
    m.add_class::<SkillVecCore>()?;
    m.add_class::<RenderCore>()?;
    m.add_function(wrap_pyfunction!(sample_config, m)?)?;
    m.add_function(wrap_pyfunction!(parse_config, m)?)?;
    m.add_function(wrap_pyfunction!(presets, m)?)?;
    m.add_function(wrap_pyfunction!(episode_end_names, m)?)?;
    m.add_function(wrap_pyfunction!(_rollout_skill, m)?)?;
    m.add_function(wrap_pyfunction!(_maze_episode, m)?)?;
    m.add_function(wrap_pyfunction!(_write_test_skill, m)?)?;
    m.add("SKILL_OBS_DIM", SKILL_OBS_DIM)?;
    m.add("MASTER_OBS_DIM", MASTER_OBS_DIM)?;
    m.add("ACT_DIM", ACT_DIM)?;
    m.add("N_SKILLS", N_SKILLS)?;
    Ok(())
}
