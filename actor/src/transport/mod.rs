//! One transport for trajectory chunks, two implementations.
//!
//! The control plane (register, heartbeat, task pulls, failures) is always gRPC: it is small,
//! needs request/response and authentication, and must work across hosts. Bulk data (the
//! [`pb::TrajectoryChunk`] stream) goes over the transport an actor registers with:
//!
//! - [`grpc`]: a client-streaming `PushChunks` call (any host);
//! - [`shm`]: an iceoryx2 publish-subscribe service per actor (same host, zero-copy: the chunk
//!   is encoded straight into the loaned shared-memory slice).
//!
//! Both carry the same protobuf encoding, so both deliver identical bytes, and everything above
//! [`ChunkSender`] (the actor's workers) and [`ChunkReceiver`] (the pool) is transport-blind.
//! Neither drops data: a full receiver blocks the sender (backpressure) until it drains or the
//! connection is declared lost.

use std::sync::Arc;

use metahrl_proto::pb;
use serde::{Deserialize, Serialize};

pub mod grpc;
pub mod shm;

/// Which transport carries trajectory chunks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TransportKind {
    #[default]
    Grpc,
    Iceoryx2,
}

impl TransportKind {
    pub fn name(self) -> &'static str {
        match self {
            TransportKind::Grpc => "grpc",
            TransportKind::Iceoryx2 => "iceoryx2",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        [TransportKind::Grpc, TransportKind::Iceoryx2].into_iter().find(|k| k.name() == s)
    }

    pub fn to_wire(self) -> pb::Transport {
        match self {
            TransportKind::Grpc => pb::Transport::Grpc,
            TransportKind::Iceoryx2 => pb::Transport::Iceoryx2,
        }
    }

    pub fn from_wire(t: i32) -> Option<Self> {
        match pb::Transport::try_from(t) {
            Ok(pb::Transport::Grpc) => Some(TransportKind::Grpc),
            Ok(pb::Transport::Iceoryx2) => Some(TransportKind::Iceoryx2),
            _ => None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("the receiver is gone: {0}")]
    Closed(String),
    #[error("a chunk of {size} bytes exceeds the maximum of {max}")]
    Oversized { size: usize, max: usize },
    #[error("iceoryx2: {0}")]
    Shm(String),
    #[error("the receiver made no room for {0:?} (backpressure timeout)")]
    Backpressure(std::time::Duration),
}

/// Actor side: sends one chunk, blocking while the receiver is full. Called from worker
/// threads, never from inside an async task.
pub trait ChunkSender: Send + Sync {
    fn send(&self, chunk: &pb::TrajectoryChunk) -> Result<(), TransportError>;
}

/// Learner side: where received chunks go (the pool's ingest).
/// A chunk that could not even be decoded arrives as `Err` (so it is counted, not lost).
pub type ChunkSink = Arc<dyn Fn(Result<pb::TrajectoryChunk, String>) + Send + Sync>;

/// Learner side: starts receiving one actor's chunks; dropping the handle stops it.
pub trait ChunkReceiver: Send + Sync {
    fn attach(&self, actor_id: u64, service: &str, sink: ChunkSink) -> Result<Attachment, TransportError>;
}

/// A running receiver; dropping it stops the receive loop.
pub struct Attachment {
    stop: Option<Box<dyn FnOnce() + Send + Sync>>,
}

impl Attachment {
    pub fn none() -> Self {
        Attachment { stop: None }
    }

    pub fn on_drop(f: impl FnOnce() + Send + Sync + 'static) -> Self {
        Attachment { stop: Some(Box::new(f)) }
    }
}

impl Drop for Attachment {
    fn drop(&mut self) {
        if let Some(f) = self.stop.take() {
            f();
        }
    }
}

/// The receiver for a transport. gRPC chunks arrive through the `PushChunks` call, which
/// feeds the pool directly, so attaching is a no-op.
pub fn receiver(kind: TransportKind, shm: &shm::ShmOptions) -> Box<dyn ChunkReceiver> {
    match kind {
        TransportKind::Grpc => Box::new(grpc::GrpcReceiver),
        TransportKind::Iceoryx2 => Box::new(shm::ShmReceiver::new(shm.clone())),
    }
}
