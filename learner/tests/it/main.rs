//! The learner's integration tests, one module per subject, in one test binary (one link
//! and one copy of `common` instead of one per file).

mod bad_input;
mod checkpoint;
mod common;
mod gradcheck;
mod maml_adapts;
mod ppo_learns;
mod ppo_options;
mod sparse;
mod stop;
