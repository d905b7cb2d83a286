//! `metahrl-actor`: stateless workers that turn rollout tasks into trajectories.
//!
//! - [`sim`]: the link to MuJoCo (through mujoco-rs): compiling models, stepping them.

pub mod sim;
