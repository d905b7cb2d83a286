//! The Locomotion + Maze task: a grid of cells (`1` wall, `0` free, `r` start, `g` goal),
//! walls built from it, success when the ant's centre of mass enters the goal cell.
//!
//! Coordinates: rows run along +y, columns along +x; cell (i, j) is centred at
//! `(j s - x_r, i s - y_r)` where `(x_r, y_r)` is the start cell's `(j s, i s)`, so the ant
//! starts at the origin.

use metahrl_core::EnvConfig;
use metahrl_core::layout::{ACT_DIM, MASTER_OBS_DIM, SENSOR_DIM, SKILL_OBS_DIM};
use metahrl_core::rng::Rng;
use metahrl_core::task::MazeId;
use metahrl_core::trajectory::EpisodeEnd;

use super::mjcf::WallBox;
use super::sensor::{RaySensor, SensorParams};
use super::skill::check_terminal;
use super::{Ant, Env, EnvError, EnvParams, ResetParams, Step, TerminationParams, compile_ant};

/// Maze 1 of the paper's Figure 1, first row at the lowest y.
pub const MAZE1: &str = "1 1 1 1 1\n1 r 0 0 1\n1 1 1 0 1\n1 g 0 0 1\n1 1 1 1 1";

/// Maze geometry; defaults from the spec.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MazeParams {
    /// Side of one cell (`maze_scaling`).
    pub scaling: f64,
    pub wall_height: f64,
    /// Reward for reaching the goal.
    pub goal_reward: f64,
    pub sensor: SensorParams,
}

impl Default for MazeParams {
    fn default() -> Self {
        MazeParams { scaling: 2.0, wall_height: 1.0, goal_reward: 1.0, sensor: SensorParams::default() }
    }
}

/// One grid cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cell {
    Free,
    Wall,
    Goal,
}

/// A parsed maze in world coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct Maze {
    /// `cells[i][j]`: row i (along +y), column j (along +x).
    pub cells: Vec<Vec<Cell>>,
    pub start: (usize, usize),
    pub goal: (usize, usize),
    pub scaling: f64,
}

impl Maze {
    /// Parses whitespace-separated rows; exactly one `r` and one `g`, rows of equal length.
    pub fn parse(text: &str, scaling: f64) -> Result<Maze, EnvError> {
        if !(scaling.is_finite() && scaling > 0.0) {
            return Err(EnvError::Maze(format!("scaling = {scaling}: must be positive")));
        }
        let (mut start, mut goal) = (None, None);
        let mut cells = Vec::new();
        for (i, line) in text.lines().filter(|l| !l.trim().is_empty()).enumerate() {
            let mut row = Vec::new();
            for (j, tok) in line.split_whitespace().enumerate() {
                let cell = match tok {
                    "1" => Cell::Wall,
                    "0" => Cell::Free,
                    "r" => {
                        if start.replace((i, j)).is_some() {
                            return Err(EnvError::Maze("more than one start cell `r`".into()));
                        }
                        Cell::Free
                    }
                    "g" => {
                        if goal.replace((i, j)).is_some() {
                            return Err(EnvError::Maze("more than one goal cell `g`".into()));
                        }
                        Cell::Goal
                    }
                    other => return Err(EnvError::Maze(format!("row {i}, column {j}: unknown cell `{other}`"))),
                };
                row.push(cell);
            }
            if let Some(first) = cells.first().map(Vec::len)
                && first != row.len()
            {
                return Err(EnvError::Maze(format!("row {i} has {} cells, row 0 has {first}", row.len())));
            }
            cells.push(row);
        }
        let start = start.ok_or_else(|| EnvError::Maze("no start cell `r`".into()))?;
        let goal = goal.ok_or_else(|| EnvError::Maze("no goal cell `g`".into()))?;
        Ok(Maze { cells, start, goal, scaling })
    }

    /// Maze 1, or Maze 2 = Maze 1 with its rows reversed.
    pub fn named(id: MazeId, scaling: f64) -> Result<Maze, EnvError> {
        let maze = Maze::parse(MAZE1, scaling)?;
        Ok(match id {
            MazeId::Maze1 => maze,
            MazeId::Maze2 => maze.reflected(),
        })
    }

    /// The maze with its rows reversed (start and goal swap ends).
    pub fn reflected(&self) -> Maze {
        let n = self.cells.len();
        let mut cells = self.cells.clone();
        cells.reverse();
        Maze {
            cells,
            start: (n - 1 - self.start.0, self.start.1),
            goal: (n - 1 - self.goal.0, self.goal.1),
            scaling: self.scaling,
        }
    }

    pub fn rows(&self) -> usize {
        self.cells.len()
    }

    pub fn cols(&self) -> usize {
        self.cells.first().map_or(0, Vec::len)
    }

    /// World (x, y) of a cell's centre.
    pub fn cell_center(&self, (i, j): (usize, usize)) -> [f64; 2] {
        let s = self.scaling;
        [(j as f64 - self.start.1 as f64) * s, (i as f64 - self.start.0 as f64) * s]
    }

    /// The cell containing world point (x, y), if inside the grid.
    pub fn cell_at(&self, x: f64, y: f64) -> Option<(usize, usize)> {
        let s = self.scaling;
        let u = (x / s + self.start.1 as f64 + 0.5).floor();
        let v = (y / s + self.start.0 as f64 + 0.5).floor();
        (u >= 0.0 && v >= 0.0 && (v as usize) < self.rows() && (u as usize) < self.cols())
            .then_some((v as usize, u as usize))
    }

    /// Whether (x, y) lies inside the goal cell's square (edges included).
    pub fn in_goal(&self, x: f64, y: f64) -> bool {
        let [gx, gy] = self.cell_center(self.goal);
        let h = self.scaling / 2.0;
        (x - gx).abs() <= h && (y - gy).abs() <= h
    }

    /// One box per wall cell, standing on the floor. (Merging runs of cells into longer boxes
    /// was measured slower: a longer box has a larger bounding sphere, so more ant geoms reach
    /// the exact box-capsule test.)
    pub fn walls(&self, height: f64) -> Vec<WallBox> {
        let h = self.scaling / 2.0;
        let mut out = Vec::new();
        for (i, row) in self.cells.iter().enumerate() {
            for (j, &c) in row.iter().enumerate() {
                if c == Cell::Wall {
                    out.push(WallBox { center: self.cell_center((i, j)), half: [h, h, height / 2.0] });
                }
            }
        }
        out
    }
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
    pub fn new(config: &EnvConfig, params: &EnvParams, id: MazeId, max_steps: u32) -> Result<Self, EnvError> {
        let maze = Maze::named(id, params.maze.scaling)?;
        let ant = compile_ant(config, params, &maze.walls(params.maze.wall_height))?;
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
