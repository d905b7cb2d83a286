//! The actor's integration tests, one module per subject, in one test binary (one link
//! instead of one per file).

mod env_physics;
mod env_rollout;
mod env_tasks;
mod mujoco_links;
mod render_memory;
