//! `metahrl-actor`: stateless workers that turn rollout tasks into trajectories.
//!
//! - [`sim`]: the link to MuJoCo (through mujoco-rs): compiling models, stepping them.
//! - [`mod@env`]: the Ant environments: MJCF generator, skill and maze tasks, ray sensor.
//! - [`eval`]: how well a skill policy walks: velocity along and across its direction.
//! - [`hierarchy`]: maze episodes of frozen skills sequenced by an oracle or the master, and
//!   how far each got (the maze task measured apart from the master).
//! - [`rollout`]: a rollout task in, a trajectory out (pure function of the task), and batches.
//! - [`render`]: PNGs of the ant (MuJoCo offscreen, EGL) and of a maze with the ant's path.
//! - [`transport`]: the one trait for trajectory chunks and its gRPC and iceoryx2 implementations
//!   (both ends: the learner's gateway, `metahrl_trainer::pool`, receives through it).
//! - [`worker`]: the actor process (`metahrl actor`): register, pull, roll out, send, reconnect.
//! - [`fixtures`]: seeded skill tasks and `metahrl actor` processes, for the tests and the
//!   benchmarks (the benchmarks themselves live in `metahrl-bench`).

pub mod env;
pub mod eval;
pub mod fixtures;
pub mod hierarchy;
pub mod render;
pub mod rollout;
pub mod sim;
pub mod transport;
pub mod worker;
