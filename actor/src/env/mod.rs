//! The environments: a parameterised Ant on MuJoCo, the four locomotion skill tasks and the
//! Ant maze with its ray sensor, behind one small [`Env`] interface.
//!
//! - [`mjcf`]: the Ant's MJCF, generated from an `EnvConfig` (and a maze's walls).
//! - [`ant`]: the compiled body: reset with seeded noise, step, observation, centre-of-mass velocity.
//! - [`skill`]: the +x, -x, +y, -y skill tasks (paper rewards, termination, time limit).
//! - [`maze`]: grid parsing, Maze 1 and its reflection Maze 2, walls, goal-cell success.
//! - [`sensor`]: the 20-ray, two-channel (wall, goal) range sensor.

pub mod ant;
pub mod maze;
pub mod mjcf;
pub mod sensor;
pub mod skill;

use metahrl_core::rng::Rng;
use metahrl_core::trajectory::EpisodeEnd;
use metahrl_core::{ConfigError, EnvConfig};

pub use ant::{Ant, ResetParams};
pub use maze::{Maze, MazeEnv, MazeParams};
pub use mjcf::AntParams;
pub use skill::{SkillEnv, TerminationParams};

/// What one env step returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// Always finite (a step that diverged rewards 0).
    pub reward: f64,
    /// `Some` when the episode is over: terminal (fell, unstable, goal) or the time limit.
    pub end: Option<EpisodeEnd>,
}

/// An episodic environment: the rollout loop drives skill and maze tasks through this alone.
pub trait Env {
    fn obs_dim(&self) -> usize;
    /// Starts an episode; all randomness comes from `rng`.
    fn reset(&mut self, rng: &mut Rng);
    /// The current observation (`obs_dim` values, always finite).
    fn observe(&self, out: &mut [f32]);
    /// Advances one env step with `action` (8 values, clipped to [-1, 1] by the env).
    fn step(&mut self, action: &[f32]) -> Step;
    /// Env steps since the last reset.
    fn steps(&self) -> u32;
}

/// Everything besides the `EnvConfig` that shapes an environment; defaults from the spec.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvParams {
    pub ant: AntParams,
    pub reset: ResetParams,
    pub termination: TerminationParams,
    pub maze: MazeParams,
}

/// An environment could not be built.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("env: {0}")]
    Config(#[from] ConfigError),
    #[error("{0}")]
    Compile(#[from] crate::sim::CompileError),
    #[error("generated model: {0}")]
    Model(#[from] ant::MissingPart),
    #[error("maze: {0}")]
    Maze(String),
}

/// Compiles the Ant for `config` (validated first) with the given walls.
pub fn compile_ant(config: &EnvConfig, params: &EnvParams, walls: &[mjcf::WallBox]) -> Result<Ant, EnvError> {
    config.validate()?;
    let xml = mjcf::ant_xml(config, &params.ant, walls);
    let model = std::sync::Arc::new(crate::sim::compile(&xml)?);
    Ok(Ant::new(model, config.ctrl_range)?)
}
