//! `metahrl-proto`: the wire contract between coordinator, learner and actors.
//!
//! The `.proto` files under `proto/proto/` are compiled here (protox, no protoc) and the
//! generated code never leaves this crate: other crates use `metahrl-core` domain types through
//! validating `TryFrom` conversions.
