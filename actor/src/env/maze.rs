//! The Locomotion + Maze task at the ant level: walls built from the grid
//! ([`metahrl_core::maze`] parses it and holds its geometry), success when the ant's centre of
//! mass enters the goal cell, and the ray sensor's view.

use metahrl_core::EnvConfig;
use metahrl_core::layout::{ACT_DIM, MASTER_OBS_DIM, SENSOR_DIM, SKILL_OBS_DIM};
pub use metahrl_core::maze::{Cell, MAZE1, Maze, MazeSpec};
use metahrl_core::rng::Rng;
use metahrl_core::trajectory::EpisodeEnd;

use super::mjcf::WallBox;
use super::sensor::{RaySensor, SensorParams};
use super::skill::check_terminal;
use super::{Ant, Env, EnvError, EnvParams, ResetParams, Step, TerminationParams, compile_ant};

/// What the maze task adds besides its grid and geometry (which come with each task as a
/// [`MazeSpec`]); defaults from the spec.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MazeParams {
    /// Reward for reaching the goal.
    pub goal_reward: f64,
    pub sensor: SensorParams,
}

impl Default for MazeParams {
    fn default() -> Self {
        MazeParams { goal_reward: 1.0, sensor: SensorParams::default() }
    }
}

/// The spec's grid, or an error naming the maze field.
pub fn grid(spec: &MazeSpec) -> Result<Maze, EnvError> {
    spec.grid().map_err(|e| EnvError::Maze(e.to_string()))
}

/// One box per wall cell of `maze`, `height` tall, standing on the floor. (Merging runs of
/// cells into longer boxes was measured slower: a longer box has a larger bounding sphere, so
/// more ant geoms reach the exact box-capsule test.)
pub fn walls(maze: &Maze, height: f64) -> Vec<WallBox> {
    let h = maze.scaling / 2.0;
    let mut out = Vec::new();
    for (i, row) in maze.cells.iter().enumerate() {
        for (j, &c) in row.iter().enumerate() {
            if c == Cell::Wall {
                out.push(WallBox { center: maze.cell_center((i, j)), half: [h, h, height / 2.0] });
            }
        }
    }
    out
}

/// The maze task at the ant level: 8-value actions, 67-value observations, reward +1 on
/// reaching the goal. The hierarchical loop (master over skills) lives in the rollout.
pub struct MazeEnv {
    pub ant: Ant,
    pub maze: Maze,
    pub sensor: RaySensor,
    pub goal_reward: f64,
    pub reset_params: ResetParams,
    pub termination: TerminationParams,
    pub max_steps: u32,
    steps: u32,
}

impl MazeEnv {
    pub fn new(config: &EnvConfig, params: &EnvParams, spec: &MazeSpec, max_steps: u32) -> Result<Self, EnvError> {
        let maze = grid(spec)?;
        let ant = compile_ant(config, params, &walls(&maze, spec.wall_height))?;
        Self::with_ant(ant, maze, params, max_steps)
    }

    /// Reuses an ant compiled with this maze's walls (the rollout's model cache).
    pub fn with_ant(ant: Ant, maze: Maze, params: &EnvParams, max_steps: u32) -> Result<Self, EnvError> {
        let sensor = RaySensor::new(params.maze.sensor).map_err(EnvError::Maze)?;
        Ok(MazeEnv {
            ant,
            maze,
            sensor,
            goal_reward: params.maze.goal_reward,
            reset_params: params.reset,
            termination: params.termination,
            max_steps,
            steps: 0,
        })
    }

    /// The 40 sensor values for the ant's current pose.
    pub fn sense(&self, out: &mut [f32]) {
        let [x, y, _] = self.ant.torso_position();
        self.sensor.read(&self.maze, x, y, self.ant.heading(), out);
    }
}

impl Env for MazeEnv {
    fn obs_dim(&self) -> usize {
        MASTER_OBS_DIM
    }

    fn reset(&mut self, rng: &mut Rng) {
        self.ant.reset(rng, &self.reset_params);
        self.steps = 0;
    }

    fn observe(&self, out: &mut [f32]) {
        debug_assert_eq!(out.len(), MASTER_OBS_DIM);
        let (skill, sensors) = out.split_at_mut(SKILL_OBS_DIM);
        self.ant.observe(skill);
        if self.ant.is_healthy() {
            self.sense(sensors);
        } else {
            sensors[..SENSOR_DIM].fill(0.0);
        }
    }

    fn step(&mut self, action: &[f32]) -> Step {
        debug_assert_eq!(action.len(), ACT_DIM);
        let healthy = self.ant.step(action);
        self.steps += 1;
        if let Some(end) = check_terminal(&self.ant, healthy, &self.termination) {
            return Step { reward: 0.0, end: Some(end) };
        }
        let [x, y] = self.ant.com_position();
        if self.maze.in_goal(x, y) {
            return Step { reward: self.goal_reward, end: Some(EpisodeEnd::Goal) };
        }
        Step { reward: 0.0, end: (self.steps >= self.max_steps).then_some(EpisodeEnd::TimeLimit) }
    }

    fn steps(&self) -> u32 {
        self.steps
    }
}
