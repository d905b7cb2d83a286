//! `metahrl-actor`: stateless workers that turn rollout tasks into trajectories.
//!
//! - [`sim`]: the link to MuJoCo (through mujoco-rs): compiling models, stepping them.
//! - [`env`]: the Ant environments: MJCF generator, skill and maze tasks, ray sensor.
//! - [`eval`]: how well a skill policy walks: velocity along and across its direction.
//! - [`rollout`]: a rollout task in, a trajectory out (pure function of the task), and batches.
//! - [`render`]: PNGs of the ant (MuJoCo offscreen, EGL) and of a maze with the ant's path.
//! - [`transport`]: the one trait for trajectory chunks and its gRPC and iceoryx2 implementations.
//! - [`pool`]: the learner side: `Pool::run(tasks)` -> trajectories in task order, re-issuing
//!   the tasks of dead or late actors, rejecting and counting bad chunks.
//! - [`worker`]: the actor process (`metahrl actor`): register, pull, roll out, send, reconnect.
//! - [`fixtures`]: seeded skill tasks and `metahrl actor` processes, for the tests and the
//!   benchmarks (the benchmarks themselves live in `metahrl-bench`).

pub mod env;
pub mod eval;
pub mod fixtures;
pub mod pool;
pub mod render;
pub mod rollout;
pub mod sim;
pub mod transport;
pub mod worker;
