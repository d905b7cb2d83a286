//! The coordinator's integration tests, one module per subject, in one test binary (one link
//! and one copy of `common` instead of one per file).

mod common;
mod concurrent_units;
mod disk_full;
mod embedded;
mod grpcurl;
mod integrity;
mod learner_names;
mod listeners;
mod metrics;
mod no_false_success;
mod poison;
mod refusals;
mod service;
mod sigkill;
mod store_recovery;
mod videos;
