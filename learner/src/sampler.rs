//! How the learner gets data: it hands a [`Sampler`] rollout requests and gets trajectories back
//! in request order. The learner never steps a simulator; the actor pool implements this trait
//! for the Ant (building `RolloutTask`s from requests), tests implement it with tiny pure-Rust
//! environments.

use std::sync::Arc;

use metahrl_core::task::{PolicyBundle, RolloutLength};
use metahrl_core::trajectory::Trajectory;

/// One rollout to perform: a pure function of its fields.
#[derive(Debug, Clone)]
pub struct RolloutRequest<E> {
    pub env: E,
    pub policy: Arc<PolicyBundle>,
    pub seed: u64,
    pub length: RolloutLength,
    pub deterministic: bool,
}

/// Why sampling failed (transport down, actor error...): the learner propagates it unchanged.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct SampleError(pub String);

pub trait Sampler {
    /// One environment/task configuration.
    type Env: Clone;
    /// Performs every request; the result has one trajectory per request, in request order.
    fn sample(&mut self, requests: &[RolloutRequest<Self::Env>]) -> Result<Vec<Trajectory>, SampleError>;
}

/// The training distribution over environment configurations. A draw is a pure function of
/// the seed (the learner derives it from the run seed and the iteration/task identity).
pub trait EnvDistribution<E> {
    fn draw(&self, seed: u64) -> E;
}

impl<E, F: Fn(u64) -> E> EnvDistribution<E> for F {
    fn draw(&self, seed: u64) -> E {
        self(seed)
    }
}

/// Names of the learner's seed streams: `derive_seed(run_seed, &[stream, iteration, index])`.
pub mod stream {
    pub const PPO_ROLLOUT: u64 = 1;
    pub const PPO_ENV: u64 = 2;
    pub const PPO_SHUFFLE: u64 = 3;
    pub const MAML_ENV: u64 = 11;
    pub const MAML_INNER: u64 = 12;
    pub const MAML_OUTER: u64 = 13;
    pub const MAML_OUTER_SHUFFLE: u64 = 14;
    pub const META_TEST: u64 = 21;
    pub const META_TEST_EVAL: u64 = 22;
    pub const INIT: u64 = 31;
}
