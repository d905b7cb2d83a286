//! Rollouts: a [`RolloutTask`] in, a [`Trajectory`] out, as a pure function of the task.
//!
//! Episode e of a task draws its reset noise and every action from
//! `Rng::derived(task.seed, &[e])`, so the trajectory is the same bit for bit on any thread,
//! any number of times. Skill tasks record one step per env step; maze tasks one step per
//! master decision, each running the chosen frozen skill for `skill_horizon` env steps.
//!
//! [`run_batch`] spreads tasks over worker threads; each worker keeps the models it compiled
//! (one per `EnvConfig` and maze) for the rest of the batch, and stepping allocates nothing.

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};

use metahrl_core::layout::{ACT_DIM, MASTER_OBS_DIM, N_SKILLS, SKILL_OBS_DIM};
use metahrl_core::maze::{MazeSpec, SkillStall, StallWatch};
use metahrl_core::policy::{Actor, Decision, Head, WeightError};
use metahrl_core::rng::Rng;
use metahrl_core::task::{PolicyBundle, RolloutLength, Takeover, TaskKind};
use metahrl_core::trajectory::{EpisodeEnd, EpisodeSummary};
use metahrl_core::{EnvConfig, RolloutTask, SkillDirection, Trajectory};

use crate::env::maze::{self, Maze};
use crate::env::{Ant, Env, EnvError, EnvParams, MazeEnv, SkillEnv, compile_ant};

/// A task that cannot be run; the message names what is wrong.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    #[error("task {task_id}: {source}")]
    Env { task_id: u64, source: EnvError },
    #[error("task {task_id}: {what}: {source}")]
    Policy { task_id: u64, what: String, source: WeightError },
    #[error("task {task_id}: {field}: {reason}")]
    Invalid { task_id: u64, field: &'static str, reason: String },
}

impl RolloutError {
    /// The task the error belongs to.
    pub fn task_id(&self) -> u64 {
        match self {
            RolloutError::Env { task_id, .. }
            | RolloutError::Policy { task_id, .. }
            | RolloutError::Invalid { task_id, .. } => *task_id,
        }
    }
}

/// The bit pattern of a config: the model cache key (configs are finite, so bits are equality).
fn config_key(c: &EnvConfig) -> [u64; 8] {
    let f = |x: f64| x.to_bits();
    [
        f(c.friction[0]),
        f(c.friction[1]),
        f(c.torso_scale),
        f(c.ankle_scale[0]),
        f(c.ankle_scale[1]),
        f(c.ankle_scale[2]),
        f(c.ankle_scale[3]),
        f(c.ctrl_range),
    ]
}

/// The bit pattern of a maze's walls: the model cache key's maze part.
type MazeKey = (metahrl_core::maze::MazeLayout, u64, u64);

fn maze_key(spec: &MazeSpec) -> MazeKey {
    (spec.layout.clone(), spec.cell_size.to_bits(), spec.wall_height.to_bits())
}

/// Compiled ants kept by one worker: keyed by config and maze (none for the open floor).
#[derive(Default)]
pub struct ModelCache {
    ants: HashMap<([u64; 8], Option<MazeKey>), Ant>,
}

impl ModelCache {
    /// Takes the cached ant for (config, maze), compiling it on first use.
    fn take(
        &mut self,
        config: &EnvConfig,
        maze: Option<(&MazeSpec, &Maze)>,
        params: &EnvParams,
    ) -> Result<Ant, EnvError> {
        let key = (config_key(config), maze.map(|m| maze_key(m.0)));
        if let Some(ant) = self.ants.remove(&key) {
            return Ok(ant);
        }
        let walls = maze.map(|(spec, m)| maze::walls(m, spec.wall_height)).unwrap_or_default();
        compile_ant(config, params, &walls)
    }

    fn put(&mut self, config: &EnvConfig, maze: Option<&MazeSpec>, ant: Ant) {
        self.ants.insert((config_key(config), maze.map(maze_key)), ant);
    }
}

fn invalid(task: &RolloutTask, field: &'static str, reason: impl Into<String>) -> RolloutError {
    RolloutError::Invalid { task_id: task.task_id, field, reason: reason.into() }
}

/// Builds an acting policy after checking that it fits `obs_dim` and its head.
fn make_actor(
    task: &RolloutTask,
    what: &str,
    bundle: &PolicyBundle,
    obs_dim: usize,
    head: Head,
) -> Result<Actor, RolloutError> {
    let err = |source| RolloutError::Policy { task_id: task.task_id, what: what.to_string(), source };
    let p = &bundle.policy;
    if p.head != head {
        return Err(err(WeightError::Shape {
            what: "policy",
            reason: format!("head {:?}, expected {head:?}", p.head),
        }));
    }
    if p.shape.input() != obs_dim {
        return Err(err(WeightError::Shape {
            what: "policy",
            reason: format!("{} inputs, the observation has {obs_dim}", p.shape.input()),
        }));
    }
    if let Some(i) = bundle.normalizer.mean.iter().chain(&bundle.normalizer.inv_std).position(|x| !x.is_finite()) {
        return Err(err(WeightError::NonFinite { what: "normalizer", index: i }));
    }
    Actor::from_bundle(bundle).map_err(err)
}

/// How many decisions and episodes a task asks for.
#[derive(Clone, Copy)]
struct Budget {
    episodes: Option<u32>,
    steps: Option<u32>,
}

impl Budget {
    fn of(task: &RolloutTask) -> Result<Self, RolloutError> {
        match task.length {
            RolloutLength::Episodes(0) | RolloutLength::Steps(0) => Err(invalid(task, "length", "must be positive")),
            RolloutLength::Episodes(n) => Ok(Budget { episodes: Some(n), steps: None }),
            RolloutLength::Steps(n) => Ok(Budget { episodes: None, steps: Some(n) }),
        }
    }

    fn more_episodes(&self, done: u32) -> bool {
        self.episodes.is_none_or(|n| done < n)
    }

    fn step_budget_left(&self, used: usize) -> bool {
        self.steps.is_none_or(|n| used < n as usize)
    }
}

fn reserve(traj: &mut Trajectory, decisions: usize) {
    // Capped: an `Episodes` budget may end much earlier than its time limit allows.
    let n = decisions.min(1 << 16);
    traj.obs.reserve(n * traj.obs_dim);
    traj.actions.reserve(n * traj.act_dim);
    traj.rewards.reserve(n);
    traj.log_probs.reserve(n);
    traj.values.reserve(n);
}

/// Runs one task with a fresh model cache.
pub fn run(task: &RolloutTask) -> Result<Trajectory, RolloutError> {
    run_with(task, &EnvParams::default(), &mut ModelCache::default())
}

/// Runs tasks on `threads` worker threads (at least one); results in the order of `tasks`.
pub fn run_batch(tasks: &[RolloutTask], threads: usize) -> Vec<Result<Trajectory, RolloutError>> {
    let params = EnvParams::default();
    let threads = threads.clamp(1, tasks.len().max(1));
    if threads == 1 {
        let mut cache = ModelCache::default();
        return tasks.iter().map(|t| run_with(t, &params, &mut cache)).collect();
    }
    let next = AtomicUsize::new(0);
    let mut slots: Vec<Option<Result<Trajectory, RolloutError>>> = (0..tasks.len()).map(|_| None).collect();
    std::thread::scope(|s| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    let mut cache = ModelCache::default();
                    let mut done = Vec::new();
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(task) = tasks.get(i) else { break };
                        done.push((i, run_with(task, &params, &mut cache)));
                    }
                    done
                })
            })
            .collect();
        for w in workers {
            // A worker only panics if a rollout panics, which is a bug worth propagating.
            for (i, r) in w.join().expect("rollout worker panicked") {
                slots[i] = Some(r);
            }
        }
    });
    slots.into_iter().map(|r| r.expect("every task index is claimed by exactly one worker")).collect()
}

/// Runs one task with the given environment parameters, reusing `cache`'s compiled models
/// (a cache is keyed by config and maze only: use one cache with one `EnvParams`).
pub fn run_with(task: &RolloutTask, params: &EnvParams, cache: &mut ModelCache) -> Result<Trajectory, RolloutError> {
    run_streaming(task, params, cache, &mut |_, _| {})
}

/// Told while a rollout runs that the first `settled` steps of the trajectory so far are
/// final: their arrays no longer change, and step i among them is done exactly when an
/// episode in `traj.episodes` ends at i. The actor streams them out from here. Watching
/// cannot change the rollout: it sees the trajectory only by shared reference.
pub type Progress<'a> = &'a mut dyn FnMut(&Trajectory, usize);

/// [`run_with`], reporting settled steps to `progress` as they accumulate (once per decision).
pub fn run_streaming(
    task: &RolloutTask,
    params: &EnvParams,
    cache: &mut ModelCache,
    progress: Progress<'_>,
) -> Result<Trajectory, RolloutError> {
    run_observed(task, params, cache, progress, &mut |_| {})
}

/// A maze task's trajectory with the centre-of-mass path of its ant: the start and then one
/// point per env step, all episodes in order. The rollout is the one [`run`] does (watching
/// the ant cannot change it), so this is the path of exactly that trajectory. Skill tasks
/// give an empty path.
pub fn trace_maze(task: &RolloutTask) -> Result<(Trajectory, Maze, Vec<[f64; 2]>), RolloutError> {
    let params = EnvParams::default();
    let mut path = Vec::new();
    let traj = run_observed(task, &params, &mut ModelCache::default(), &mut |_, _| {}, &mut |env| {
        path.push(env.ant.com_position())
    })?;
    let maze = match &task.kind {
        TaskKind::Maze { maze: spec, .. } => {
            maze::grid(spec).map_err(|source| RolloutError::Env { task_id: task.task_id, source })?
        }
        TaskKind::Skill { .. } => return Err(invalid(task, "kind", "a skill task has no maze to trace")),
    };
    Ok((traj, maze, path))
}

/// Called after every reset and every env step of a maze rollout.
type MazeObserver<'a> = &'a mut dyn FnMut(&MazeEnv);

fn run_observed(
    task: &RolloutTask,
    params: &EnvParams,
    cache: &mut ModelCache,
    progress: Progress<'_>,
    observe: MazeObserver<'_>,
) -> Result<Trajectory, RolloutError> {
    let env_err = |source| RolloutError::Env { task_id: task.task_id, source };
    task.env.validate().map_err(|e| env_err(e.into()))?;
    if task.max_episode_steps == 0 {
        return Err(invalid(task, "max_episode_steps", "must be positive"));
    }
    let budget = Budget::of(task)?;
    match &task.kind {
        TaskKind::Skill { direction, reward, start, takeover, arena } => {
            start.validate().map_err(|(field, reason)| invalid(task, field, reason))?;
            let gaussian = Head::Gaussian { act_dim: ACT_DIM };
            let mut actor = make_actor(task, "policy", &task.policy, SKILL_OBS_DIM, gaussian)?;
            let mut prefix = None;
            if let Some(t) = takeover {
                t.validate().map_err(|(field, reason)| invalid(task, field, reason))?;
                let mut actors = Vec::with_capacity(t.skills.len());
                for (k, s) in t.skills.iter().enumerate() {
                    actors.push(make_actor(task, &format!("takeover.skills[{k}]"), s, SKILL_OBS_DIM, gaussian)?);
                }
                prefix = Some((&**t, actors));
            }
            // An arena's walls are compiled into the model like a maze's, its start cell at the
            // origin where the ant is reset.
            let grid = arena.as_ref().map(|a| maze::grid(a).map_err(env_err)).transpose()?;
            let walls = arena.as_ref().zip(grid.as_ref());
            let ant = cache.take(&task.env, walls, params).map_err(env_err)?;
            let mut env = SkillEnv::with_ant(ant, params, *direction, *reward, task.max_episode_steps);
            env.start = *start;
            let prefix = prefix.as_mut().map(|(t, actors)| (*t, actors.as_mut_slice()));
            let traj = skill_rollout(task, budget, &mut env, &mut actor, prefix, progress);
            cache.put(&task.env, arena.as_ref(), env.ant);
            Ok(traj)
        }
        TaskKind::Maze { maze, skill_horizon, skills, deterministic_skills } => {
            if *skill_horizon == 0 {
                return Err(invalid(task, "skill_horizon", "must be positive"));
            }
            let mut master =
                make_actor(task, "policy", &task.policy, MASTER_OBS_DIM, Head::Categorical { n: N_SKILLS })?;
            let mut skill_actors = Vec::with_capacity(N_SKILLS);
            for (k, s) in skills.iter().enumerate() {
                let what = format!("skills[{k}]");
                skill_actors.push(make_actor(task, &what, s, SKILL_OBS_DIM, Head::Gaussian { act_dim: ACT_DIM })?);
            }
            let grid = maze::grid(maze).map_err(env_err)?;
            let ant = cache.take(&task.env, Some((maze, &grid)), params).map_err(env_err)?;
            let mut env = MazeEnv::with_ant(ant, grid, params, task.max_episode_steps).map_err(env_err)?;
            let opts = MasterOptions {
                horizon: *skill_horizon,
                deterministic_skills: *deterministic_skills,
                stall: maze.skill_stall,
            };
            let mut chooser = Master { actor: &mut master, deterministic: task.deterministic };
            let traj =
                maze_rollout(task.seed, budget, &mut env, &mut chooser, &mut skill_actors, opts, progress, observe);
            cache.put(&task.env, Some(maze), env.ant);
            Ok(traj)
        }
    }
}

/// Closes an episode in `traj`; truncated episodes bootstrap from the critic at `final_obs`.
fn close_episode(
    traj: &mut Trajectory,
    start: usize,
    env_steps: u32,
    ret: f64,
    end: EpisodeEnd,
    critic: impl FnOnce() -> f32,
) {
    let bootstrap_value = if end.is_terminal() { 0.0 } else { critic() };
    traj.episodes.push(EpisodeSummary {
        start: start as u32,
        len: (traj.len() - start) as u32,
        env_steps,
        ret,
        end,
        bootstrap_value,
    });
}

/// A takeover before the episode (see [`Takeover`]): with probability `fraction` a frozen
/// skill runs its prefix from the reset state; a prefix that falls is replaced by a new reset.
fn take_over(env: &mut SkillEnv, takeover: &Takeover, skills: &mut [Actor], rng: &mut Rng) {
    // A zero share draws nothing, so it gives the rollout of a task without a takeover.
    if skills.is_empty() || takeover.fraction == 0.0 || rng.next_f64() >= takeover.fraction {
        return;
    }
    let k = rng.below(skills.len() as u64) as usize;
    let [lo, hi] = takeover.steps;
    let n = lo + rng.below(u64::from(hi - lo) + 1) as u32;
    let skill = &mut skills[k];
    let mut act = |obs: &[f32], action: &mut [f32]| {
        skill.act_gaussian_no_value(obs, rng, false, action);
    };
    if !env.run_prefix(n, &mut act) {
        env.reset(rng);
    }
}

fn skill_rollout(
    task: &RolloutTask,
    budget: Budget,
    env: &mut SkillEnv,
    actor: &mut Actor,
    mut prefix: Option<(&Takeover, &mut [Actor])>,
    progress: Progress<'_>,
) -> Trajectory {
    let mut traj = Trajectory::new(SKILL_OBS_DIM, ACT_DIM);
    let per_episode = task.max_episode_steps as usize;
    reserve(&mut traj, budget.steps.map_or(per_episode * budget.episodes.unwrap_or(1) as usize, |n| n as usize));
    let mut obs = [0.0f32; SKILL_OBS_DIM];
    let mut action = [0.0f32; ACT_DIM];
    let mut episode = 0u32;
    while budget.more_episodes(episode) && budget.step_budget_left(traj.len()) {
        let mut rng = Rng::derived(task.seed, &[episode as u64]);
        env.reset(&mut rng);
        if let Some((takeover, skills)) = prefix.as_mut() {
            take_over(env, takeover, skills, &mut rng);
        }
        env.observe(&mut obs);
        let start = traj.len();
        let mut ret = 0.0;
        let end = loop {
            // Every step so far is final: the open episode went on past all of them.
            progress(&traj, traj.len());
            let d = actor.act_gaussian(&obs, &mut rng, task.deterministic, &mut action);
            traj.obs.extend_from_slice(&obs);
            traj.actions.extend_from_slice(&action);
            traj.log_probs.push(d.log_prob);
            traj.values.push(d.value);
            let step = env.step(&action);
            traj.rewards.push(step.reward as f32);
            ret += step.reward;
            env.observe(&mut obs);
            if let Some(end) = step.end {
                break end;
            }
            if !budget.step_budget_left(traj.len()) {
                break EpisodeEnd::RolloutEnd;
            }
        };
        close_episode(&mut traj, start, env.steps(), ret, end, || actor.value(&obs));
        episode += 1;
    }
    traj
}

/// The master and the frozen skills it chooses among.
/// Who picks the skill at each decision of a maze episode: in training and evaluation the
/// master policy (Algorithm 2); in pictures a stand-in that knows the maze (an oracle) or
/// chooses at random. All of them drive the one hierarchical loop, `maze_rollout`.
pub trait Chooser {
    /// The skill (0 +x, 1 -x, 2 +y, 3 -y) for the decision at `obs`, the master observation,
    /// with its log-probability and value (zeros for a chooser without a policy).
    fn choose(&mut self, env: &MazeEnv, obs: &[f32], rng: &mut Rng) -> (usize, Decision);
    /// The value that bootstraps an episode cut short by its time limit.
    fn value(&mut self, obs: &[f32]) -> f32;
    /// Asked after every env step of a decision: whether to decide again now rather than after
    /// the full h steps. The master never does (Algorithm 2's fixed horizon); an oracle may.
    fn decide_again(&mut self, _env: &MazeEnv) -> bool {
        false
    }
}

/// The trained master: a categorical policy over the skills, sampled (or its mode).
struct Master<'a> {
    actor: &'a mut Actor,
    deterministic: bool,
}

impl Chooser for Master<'_> {
    fn choose(&mut self, _: &MazeEnv, obs: &[f32], rng: &mut Rng) -> (usize, Decision) {
        self.actor.act_categorical(obs, rng, self.deterministic)
    }

    fn value(&mut self, obs: &[f32]) -> f32 {
        self.actor.value(obs)
    }
}

/// The trained master as a [`Chooser`], sampled or by its mode.
pub fn master_chooser(actor: &mut Actor, deterministic: bool) -> impl Chooser + '_ {
    Master { actor, deterministic }
}

/// A chooser without a policy: `f` sees the environment (and may draw from the episode's RNG).
pub struct ChooseBy<F>(pub F);

impl<F: FnMut(&MazeEnv, &mut Rng) -> usize> Chooser for ChooseBy<F> {
    fn choose(&mut self, env: &MazeEnv, _: &[f32], rng: &mut Rng) -> (usize, Decision) {
        ((self.0)(env, rng), Decision { log_prob: 0.0, value: 0.0 })
    }

    fn value(&mut self, _: &[f32]) -> f32 {
        0.0
    }
}

#[derive(Clone, Copy)]
struct MasterOptions {
    horizon: u32,
    deterministic_skills: bool,
    /// Ends a choice early when its skill stops advancing (none: every choice lasts `horizon`).
    stall: Option<SkillStall>,
}

/// One maze episode of `skills` sequenced by `chooser`, every `skill_horizon` env steps, with
/// the ant's centre-of-mass path (after the reset and after every step): the loop and seeding
/// of a maze task's rollout (episode 0 of task seed `seed`), for pictures and diagnoses.
pub fn maze_episode(
    config: &EnvConfig,
    maze: &MazeSpec,
    skills: &mut [Actor],
    chooser: &mut dyn Chooser,
    seed: u64,
    max_episode_steps: u32,
    skill_horizon: u32,
) -> Result<(Trajectory, Maze, Vec<[f64; 2]>), EnvError> {
    let params = EnvParams::default();
    let mut env = MazeEnv::new(config, &params, maze, max_episode_steps.max(1))?;
    let opts = MasterOptions { horizon: skill_horizon.max(1), deterministic_skills: false, stall: maze.skill_stall };
    let budget = Budget { episodes: Some(1), steps: None };
    let mut path = Vec::new();
    let traj = maze_rollout(seed, budget, &mut env, chooser, skills, opts, &mut |_, _| {}, &mut |env| {
        path.push(env.ant.com_position())
    });
    Ok((traj, env.maze.clone(), path))
}

/// Algorithm 2's rollout: every `opts.horizon` env steps `chooser` picks a skill from the master
/// observation, and the skill acts on its own 27 values for that many steps (or until the
/// episode ends, the chooser decides again, or the skill stalls under `opts.stall`); the
/// decision's reward is the sum over its steps.
#[allow(clippy::too_many_arguments)]
fn maze_rollout(
    seed: u64,
    budget: Budget,
    env: &mut MazeEnv,
    chooser: &mut dyn Chooser,
    skills: &mut [Actor],
    opts: MasterOptions,
    progress: Progress<'_>,
    observe: MazeObserver<'_>,
) -> Trajectory {
    let mut traj = Trajectory::new(MASTER_OBS_DIM, 1);
    let per_episode = env.max_steps.div_ceil(opts.horizon) as usize;
    reserve(&mut traj, budget.steps.map_or(per_episode * budget.episodes.unwrap_or(1) as usize, |n| n as usize));
    let mut obs = [0.0f32; MASTER_OBS_DIM];
    let mut action = [0.0f32; ACT_DIM];
    let mut episode = 0u32;
    let mut stall = opts.stall.map(StallWatch::new);
    while budget.more_episodes(episode) && budget.step_budget_left(traj.len()) {
        let mut rng = Rng::derived(seed, &[episode as u64]);
        env.reset(&mut rng);
        env.observe(&mut obs);
        observe(env);
        let start = traj.len();
        let mut ret = 0.0;
        let end = 'episode: loop {
            // Every decision so far is final: the open episode went on past all of them.
            progress(&traj, traj.len());
            let (choice, d) = chooser.choose(env, &obs, &mut rng);
            let choice = choice.min(skills.len() - 1);
            traj.obs.extend_from_slice(&obs);
            traj.actions.push(choice as f32);
            traj.log_probs.push(d.log_prob);
            traj.values.push(d.value);
            let skill = &mut skills[choice];
            let mut reward = 0.0;
            let mut end = None;
            if let Some(watch) = &mut stall {
                // The four skills are the four directions, in index order.
                watch.begin(SkillDirection::ALL[choice.min(N_SKILLS - 1)], env.ant.com_position());
            }
            for _ in 0..opts.horizon {
                // The skill sees only its own 27 values, the head of the master observation.
                skill.act_gaussian_no_value(&obs[..SKILL_OBS_DIM], &mut rng, opts.deterministic_skills, &mut action);
                let step = env.step(&action);
                reward += step.reward;
                env.observe(&mut obs);
                observe(env);
                if step.end.is_some() {
                    end = step.end;
                    break;
                }
                if chooser.decide_again(env) {
                    break;
                }
                if stall.as_mut().is_some_and(|watch| watch.stalled_after(env.ant.com_position())) {
                    break;
                }
            }
            traj.rewards.push(reward as f32);
            ret += reward;
            if let Some(end) = end {
                break 'episode end;
            }
            if !budget.step_budget_left(traj.len()) {
                break EpisodeEnd::RolloutEnd;
            }
        };
        close_episode(&mut traj, start, env.steps(), ret, end, || chooser.value(&obs));
        episode += 1;
    }
    traj
}
