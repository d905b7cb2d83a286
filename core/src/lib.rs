//! `metahrl-core`: the contract between actors and the learner.
//!
//! Actors simulate and act; the learner differentiates. Both must agree, bit for bit, on what
//! an observation is, how a policy turns one into an action, and how a rollout is seeded. That
//! agreement lives here and nowhere else.
//!
//! - [`layout`]: observation and action sizes of the skill and master policies.
//! - [`config`]: [`EnvConfig`] (friction, torso and ankle sizes, control range), its
//!   validation, the paper's named presets and the training distribution.
//! - [`task`]: what a rollout is asked to do: [`RolloutTask`], skill directions and starts.
//! - [`maze`]: the maze task's layout and geometry ([`maze::MazeSpec`]), its parsed grid,
//!   shortest path and the oracles that choose skills from the ant's position.
//! - [`policy`]: MLP layout, flat weight vectors, the forward pass actors run, Gaussian and
//!   categorical heads, the observation normaliser.
//! - [`rng`]: the one seeded RNG ([`rng::Rng`]) and how seeds are derived from a job seed.
//! - [`trajectory`]: what a rollout returns, and its digest.
//! - [`fs`]: the one atomic, durable file write every crate replaces files with.
//!
//! Nothing here allocates per step or keeps global state.

pub mod config;
pub mod fs;
pub mod layout;
pub mod maze;
pub mod policy;
pub mod rng;
pub mod task;
pub mod trajectory;

pub use config::{ConfigError, EnvConfig};
pub use task::{RolloutTask, SkillDirection};
pub use trajectory::Trajectory;
