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
pub use maml::{HvpMethod, Maml, MamlConfig, MamlOrder, MetaTestConfig, meta_test};
pub use ppo::{Ppo, PpoConfig, PpoMetrics};
pub use sampler::{EnvDistribution, RolloutRequest, SampleError, Sampler};
pub use stats::mean_std;
