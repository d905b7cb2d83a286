//! Maze episodes of four frozen skills sequenced by one of five choosers, watched from
//! outside: how each episode ended, after how many env steps, and how far along the maze's
//! shortest path the ant got. This is how the maze task is measured apart from the master
//! (`metahrl bench maze`, `metahrl render --oracle`):
//!
//! - [`Arm::CellOracle`]: every h steps, the skill toward the centre of the next cell on a
//!   shortest path from the ant's cell ([`metahrl_core::maze::cell_oracle`]).
//! - [`Arm::WaypointOracle`]: the skill toward the next waypoint (the path's cell centres, on
//!   the corridors' centre lines), deciding again as soon as the ant reaches it, and after h
//!   steps at the latest ([`metahrl_core::maze::WaypointOracle`]). Where it succeeds and the
//!   cell oracle does not, h is too long for the cells; where both fail, the skills are.
//! - [`Arm::BrakingOracle`]: the waypoint oracle, but a turn is ordered only once the ant has
//!   slowed to 0.25 m/s along its walk, braking with the opposite skill until then
//!   ([`metahrl_core::maze::BrakingOracle`]): whether the turns fail because they are ordered
//!   at speed.
//! - [`Arm::Master`]: the trained master, sampled, as Table 2's evaluation runs it.
//!
//! An episode is the rollout's loop (`rollout::maze_episode`) with the chooser in the master's
//! place, seeded as episode 0 of a rollout with the given task seed, so arms given the same
//! seed start from the same reset and draw the skills' noise from the same stream.

use std::sync::Arc;

use metahrl_core::EnvConfig;
use metahrl_core::maze::{self as grid, BrakingOracle, MazeSpec, WaypointOracle};
use metahrl_core::policy::Actor;
use metahrl_core::rng::Rng;
use metahrl_core::task::PolicyBundle;
use metahrl_core::trajectory::EpisodeEnd;

use crate::env::{EnvError, MazeEnv};
use crate::rollout::{ChooseBy, Chooser, master_chooser, maze_episode};

/// Who chooses the skills.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Arm {
    CellOracle,
    WaypointOracle,
    BrakingOracle,
    Master,
    /// A skill drawn uniformly every h steps: what an untrained master finds by chance, the
    /// floor its exploration starts from.
    Random,
}

impl Arm {
    pub const ALL: [Arm; 5] = [Arm::CellOracle, Arm::WaypointOracle, Arm::BrakingOracle, Arm::Master, Arm::Random];

    pub fn name(self) -> &'static str {
        match self {
            Arm::CellOracle => "cell-oracle",
            Arm::WaypointOracle => "waypoint-oracle",
            Arm::BrakingOracle => "braking-oracle",
            Arm::Master => "master",
            Arm::Random => "random",
        }
    }

    pub fn from_name(s: &str) -> Option<Arm> {
        Arm::ALL.into_iter().find(|a| a.name() == s)
    }
}

/// One episode, seen from outside.
#[derive(Debug, Clone)]
pub struct MazeRun {
    pub maze: grid::Maze,
    /// Centre of mass, from the reset on, one point per env step.
    pub path: Vec<[f64; 2]>,
    pub end: EpisodeEnd,
    pub env_steps: u32,
    /// Skill chosen at each decision (0 +x, 1 -x, 2 +y, 3 -y).
    pub choices: Vec<usize>,
    /// Where the ant was, and how fast it moved, when each of `choices` was made.
    pub decided_at: Vec<DecisionPoint>,
    /// The furthest cell of the maze's shortest path the ant's centre of mass entered, as an
    /// index into that path (0 = the start cell; the path's last index = the goal).
    pub furthest_cell: usize,
}

impl MazeRun {
    pub fn reached_goal(&self) -> bool {
        self.end == EpisodeEnd::Goal
    }
}

/// The ant's centre of mass and its velocity (world frame, m and m/s) at a decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecisionPoint {
    pub position: [f64; 2],
    pub velocity: [f64; 2],
}

/// A chooser watched from outside: it records the ant's state at every decision and leaves
/// the choice, and the random stream, to the chooser it wraps.
struct Watched<'a> {
    inner: &'a mut dyn Chooser,
    points: Vec<DecisionPoint>,
}

impl Chooser for Watched<'_> {
    fn choose(&mut self, env: &MazeEnv, obs: &[f32], rng: &mut Rng) -> (usize, metahrl_core::policy::Decision) {
        self.points.push(DecisionPoint { position: env.ant.com_position(), velocity: env.ant.com_velocity() });
        self.inner.choose(env, obs, rng)
    }

    fn value(&mut self, obs: &[f32]) -> f32 {
        self.inner.value(obs)
    }

    fn decide_again(&mut self, env: &MazeEnv) -> bool {
        self.inner.decide_again(env)
    }
}

/// The waypoint oracle as a [`Chooser`].
struct Waypoints(WaypointOracle);

impl Chooser for Waypoints {
    fn choose(&mut self, env: &MazeEnv, _: &[f32], _: &mut Rng) -> (usize, metahrl_core::policy::Decision) {
        (self.0.choose(env.ant.com_position()), metahrl_core::policy::Decision { log_prob: 0.0, value: 0.0 })
    }

    fn value(&mut self, _: &[f32]) -> f32 {
        0.0
    }

    fn decide_again(&mut self, env: &MazeEnv) -> bool {
        self.0.advance(env.ant.com_position())
    }
}

/// The braking oracle as a [`Chooser`].
struct Braking(BrakingOracle);

impl Chooser for Braking {
    fn choose(&mut self, env: &MazeEnv, _: &[f32], _: &mut Rng) -> (usize, metahrl_core::policy::Decision) {
        let skill = self.0.choose(env.ant.com_position(), env.ant.com_velocity());
        (skill, metahrl_core::policy::Decision { log_prob: 0.0, value: 0.0 })
    }

    fn value(&mut self, _: &[f32]) -> f32 {
        0.0
    }

    fn decide_again(&mut self, env: &MazeEnv) -> bool {
        self.0.decide_again(env.ant.com_position(), env.ant.com_velocity())
    }
}

/// What a hierarchy episode needs besides its arm.
#[derive(Debug, Clone)]
pub struct Hierarchy {
    pub config: EnvConfig,
    pub maze: MazeSpec,
    /// The frozen skills, in the order +x, -x, +y, -y.
    pub skills: [Arc<PolicyBundle>; 4],
    /// The master, for [`Arm::Master`].
    pub master: Option<Arc<PolicyBundle>>,
    pub skill_horizon: u32,
    pub max_steps: u32,
}

/// A hierarchy episode could not be run.
#[derive(Debug, thiserror::Error)]
pub enum HierarchyError {
    #[error("{0}")]
    Env(#[from] EnvError),
    #[error("{what}: {reason}")]
    Policy { what: &'static str, reason: String },
    #[error("the master arm needs a master policy")]
    NoMaster,
}

/// One episode of `h` with `arm` choosing, seeded as a rollout of task seed `seed`.
pub fn run_episode(h: &Hierarchy, arm: Arm, seed: u64) -> Result<MazeRun, HierarchyError> {
    let policy = |what: &'static str, b: &PolicyBundle| {
        Actor::from_bundle(b).map_err(|e| HierarchyError::Policy { what, reason: e.to_string() })
    };
    let mut skills = h.skills.iter().map(|b| policy("skill", b)).collect::<Result<Vec<_>, _>>()?;
    let maze = h.maze.grid().map_err(|e| EnvError::Maze(e.to_string()))?;
    let mut master = match (arm, &h.master) {
        (Arm::Master, Some(m)) => Some(policy("master", m)?),
        (Arm::Master, None) => return Err(HierarchyError::NoMaster),
        _ => None,
    };
    let dist = maze.distances_to_goal();
    let mut cell = ChooseBy(|env: &MazeEnv, _: &mut Rng| grid::cell_oracle(&env.maze, &dist, env.ant.com_position()));
    let mut waypoints = Waypoints(WaypointOracle::new(&maze));
    let mut braking = Braking(BrakingOracle::new(&maze));
    let mut random = ChooseBy(|_: &MazeEnv, rng: &mut Rng| rng.below(4) as usize);
    let mut trained;
    let chooser: &mut dyn Chooser = match arm {
        Arm::CellOracle => &mut cell,
        Arm::WaypointOracle => &mut waypoints,
        Arm::BrakingOracle => &mut braking,
        Arm::Random => &mut random,
        Arm::Master => {
            trained = master_chooser(master.as_mut().expect("the master arm was given a master above"), false);
            &mut trained
        }
    };
    let mut watched = Watched { inner: chooser, points: Vec::new() };
    let (traj, maze, path) =
        maze_episode(&h.config, &h.maze, &mut skills, &mut watched, seed, h.max_steps, h.skill_horizon)?;
    let episode = traj.episodes.first().ok_or(HierarchyError::Policy {
        what: "episode",
        reason: "the rollout ended without closing its episode".into(),
    })?;
    let shortest = maze.shortest_path().unwrap_or_else(|| vec![maze.start]);
    let furthest_cell = path.iter().filter_map(|&p| grid::path_index(&maze, &shortest, p)).max().unwrap_or(0);
    Ok(MazeRun {
        end: episode.end,
        env_steps: episode.env_steps,
        choices: traj.actions.iter().map(|&a| a as usize).collect(),
        decided_at: watched.points,
        furthest_cell,
        maze,
        path,
    })
}

/// Episodes `0..n` of `arm` on `threads` threads: episode i with task seed `seed(i)`; results
/// in episode order, each a pure function of its seed.
pub fn run_episodes(
    h: &Hierarchy,
    arm: Arm,
    n: u32,
    seed: impl Fn(u32) -> u64 + Sync,
    threads: usize,
) -> Result<Vec<MazeRun>, HierarchyError> {
    let next = std::sync::atomic::AtomicU32::new(0);
    let mut out: Vec<Option<Result<MazeRun, HierarchyError>>> = (0..n).map(|_| None).collect();
    std::thread::scope(|s| {
        let workers: Vec<_> = (0..threads.clamp(1, n.max(1) as usize))
            .map(|_| {
                s.spawn(|| {
                    let mut done = Vec::new();
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        if i >= n {
                            break done;
                        }
                        done.push((i, run_episode(h, arm, seed(i))));
                    }
                })
            })
            .collect();
        for w in workers {
            // An episode only panics on a bug, which is worth propagating.
            for (i, r) in w.join().expect("maze episode worker panicked") {
                out[i as usize] = Some(r);
            }
        }
    });
    out.into_iter().map(|r| r.expect("every episode index is claimed by exactly one worker")).collect()
}
