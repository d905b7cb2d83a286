//! `metahrl-proto`: the wire contract between coordinator, learner and actors.
//!
//! - `proto/metahrl/v1/*.proto`: the services and messages, compiled at build time with protox
//!   (no protoc) into [`pb`]. Generated code stays inside this crate's [`pb`] module.
//! - [`convert`]: validating conversions between wire messages and `metahrl-core` domain
//!   types; a bad message becomes a [`convert::FieldError`] that names the offending field.
//! - [`rollout`]: rollout tasks, policy bundles and trajectory chunks (`actor.proto`) to and
//!   from the core types, with packed little-endian arrays and digest-referenced policies.
//! - `job.rs`: the wire form of the job a user submits (`coordinator.proto`), converted to and
//!   from `metahrl_job::JobSpec` with the field-naming validation.
//! - [`mod@unit`]: the learner service's messages (`learner.proto`) to and from the units of
//!   `metahrl_job`.
//! - [`tensorboard`]: TensorBoard's event messages (`proto/tensorboard/event.proto`), for the
//!   event files every job writes beside `metrics.csv`.
//! - [`FILE_DESCRIPTOR_SET`]: the encoded descriptors, served by gRPC reflection.

pub mod convert;
mod job;
pub mod rollout;
pub mod unit;

pub use convert::FieldError;

/// Generated prost messages and tonic services of package `metahrl.v1`.
pub mod pb {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("metahrl.v1");
}

/// Generated prost messages of TensorBoard's package `tensorboard` (scalar events only).
pub mod tensorboard {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("tensorboard");
}

/// Encoded `FileDescriptorSet` of every `.proto` in this crate, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/metahrl_descriptor.bin"));
