//! `metahrl-serve`: what the coordinator, the learner service and the actor gateway share as
//! servers, so each rule exists once.
//!
//! - [`auth`]: the one token rule: a token or an explicit `no_auth`, compared in constant
//!   time; the Bearer interceptor of the gRPC APIs and the shared-token check of the actor
//!   gateway use it.
//! - [`listen`]: listener hardening (bounded connections, a handshake deadline, keepalive,
//!   accept errors that back off) and `InvalidArgument` for undecodable requests.
//! - [`content_type`]: requests that are not gRPC answered HTTP 415, as the gRPC spec says.
//! - [`deadline`]: a deadline for a request body to arrive whole, so that a stalled call ends
//!   and its connection can be closed to make room.
//! - [`one_message`]: a unary call's request is one message, not the first of several.
//! - [`streamed`]: a streamed request with a malformed message ends its call with an error,
//!   not `OK` (gRPC reflection's).
//! - [`shown`]: error messages of a bounded size, whatever a client sent, with control and
//!   invisible characters escaped.
//! - [`fixtures`]: raw HTTP/2 requests and their HTTP and gRPC statuses, for the servers'
//!   tests.
//! - [`health`]: the client side of `grpc.health.v1` (`metahrl health`).
//! - [`resolve`]: one server URL, several addresses (a scaled service's DNS name), re-resolved
//!   on demand: how the coordinator finds its learners and an actor its pools.
//! - [`Telemetry`]: the Prometheus registry of a process (`prometheus-client`), which process
//!   exports which metric, and [`serve_metrics`], the `/metrics` and `/healthz` endpoint.

pub mod auth;
pub mod content_type;
pub mod deadline;
pub mod fixtures;
pub mod health;
pub mod listen;
pub mod one_message;
pub mod resolve;
pub mod shown;
pub mod streamed;
pub mod telemetry;

pub use auth::{Auth, AuthError};
pub use telemetry::{Api, ProgressClock, Telemetry, serve_metrics};
