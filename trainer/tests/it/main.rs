//! The trainer's pool and listener tests in one test binary (one link instead of one per
//! file). `logs.rs` stays its own binary: it installs a process-wide tracing subscriber.

mod listeners;
mod transport_pool;
