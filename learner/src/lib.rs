//! `metahrl-learner`: the paper's algorithms as plain synchronous code over flat parameter
//! vectors. The learner never steps a simulator; it asks a [`sampler::Sampler`] for
//! trajectories (returned in request order) and derives every seed from the run seed and the
//! iteration/task identity, so results do not depend on who samples.
//!
//! - [`scalar`]: the compute type (`f32` for speed, `f64` for gradient checks and MAML's
//!   Hessian-vector products) and its GEMM kernel.
//! - [`gemm`]: the matrix products the networks use, register-tiled for their small shapes.
//! - [`nn`]: batched MLP forward/backward over core's flat weight format; Gaussian and
//!   categorical log-probabilities and entropies with their gradients.
//! - [`optim`]: Adam and gradient-norm clipping.
//! - [`batch`]: trajectories to training arrays (validation, normalisation), GAE, the linear
//!   feature baseline.
//! - [`sampler`]: the `Sampler` and `EnvDistribution` traits, rollout requests, seed streams.
//! - `rop.rs`: exact Hessian-vector products (Pearlmutter's R-operator) for MAML.
//! - [`ppo`]: PPO (skills, pre-trained baseline, master).
//! - [`inner`]: MAML's inner step rules (vanilla, KL-normalised, Meta-SGD).
//! - [`maml`]: MAML with the meta-gradient through the adaptation (second and first order),
//!   and meta-test fine-tuning.
//! - [`hyper`]: every learning hyperparameter of a job in one place, merged over its defaults.
//! - `checkpoint.rs`: safetensors weights and optimiser/normaliser state; resume is bit-identical.
//! - Examples: `cargo run --release -p metahrl-learner --example write_checkpoint DIR` writes a
//!   checkpoint to inspect; `--example gemm_shapes` is a profiling aid. The learner's benchmark
//!   (`metahrl bench learner`) lives in `metahrl-bench`.
//! - `stats.rs`: the mean and standard deviation reports quote.
//! - `error.rs`: the one error type.

pub mod batch;
mod checkpoint;
mod error;
pub mod gemm;
pub mod hyper;
pub mod inner;
pub mod maml;
pub mod nn;
pub mod optim;
pub mod ppo;
mod rop;
pub mod sampler;
pub mod scalar;
mod stats;

pub use error::{LearnerError, Result};
pub use hyper::{Hyperparameters, SkillGate};
pub use inner::InnerRule;
pub use maml::{HvpMethod, Maml, MamlConfig, MamlOrder, MetaTestConfig, meta_test, meta_test_or_stop};
pub use ppo::{Ppo, PpoConfig, PpoMetrics};
pub use sampler::{EnvDistribution, RolloutRequest, SampleError, Sampler};
pub use stats::mean_std;

/// Asked inside the learner's long loops (before each of PPO's minibatch steps, each of MAML's
/// inner and outer steps, each meta-test update) whether to give up, so that a cancelled unit
/// stops within one such step however large its budget or hyperparameters are. True makes the
/// call return [`LearnerError::Interrupted`] with the learner's state as before the call; the
/// unit resumes from its last checkpoint, so stopping changes no result. Called on the
/// learner's own thread only.
pub type StopCheck<'a> = &'a dyn Fn() -> bool;

/// The [`StopCheck`] of a caller that never stops the learner early.
pub fn never_stop() -> bool {
    false
}

/// [`LearnerError::Interrupted`] when `stop` says so.
pub(crate) fn check_stop(stop: StopCheck<'_>) -> Result<()> {
    if stop() { Err(LearnerError::Interrupted) } else { Ok(()) }
}
