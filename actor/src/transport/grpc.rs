//! gRPC (tonic) transport: chunks travel on one client-streaming `PushChunks` call per actor
//! session. A bounded channel between the worker threads and the call gives backpressure:
//! `send` blocks while HTTP/2 flow control holds the stream.

use metahrl_proto::pb;
use metahrl_proto::pb::actor_gateway_client::ActorGatewayClient;
use tokio::sync::mpsc;
use tonic::transport::Channel;

use super::{Attachment, ChunkReceiver, ChunkSender, ChunkSink, TransportError};

/// HTTP/2 flow-control window of both ends: the 64 KiB default caps a 1 MiB chunk stream at
/// a fraction of the loopback bandwidth (one round trip per window).
pub const WINDOW: u32 = 8 << 20;

/// Metadata key carrying the job's shared token.
pub const TOKEN_KEY: &str = "x-metahrl-token";

/// Wraps a message in a request carrying the token (when there is one).
pub fn request<T>(msg: T, token: Option<&str>) -> Result<tonic::Request<T>, TransportError> {
    let mut req = tonic::Request::new(msg);
    if let Some(t) = token {
        let value = t.parse().map_err(|_| TransportError::Closed("the token is not valid ASCII metadata".into()))?;
        req.metadata_mut().insert(TOKEN_KEY, value);
    }
    Ok(req)
}

/// gRPC chunks reach the pool through its `PushChunks` handler; nothing to attach.
pub struct GrpcReceiver;

impl ChunkReceiver for GrpcReceiver {
    fn attach(&self, _actor_id: u64, _service: &str, _sink: ChunkSink) -> Result<Attachment, TransportError> {
        Ok(Attachment::none())
    }
}

/// The actor's end of the `PushChunks` stream.
pub struct GrpcSender {
    tx: mpsc::Sender<pb::TrajectoryChunk>,
    max_len: usize,
}

impl GrpcSender {
    /// Opens the stream on `rt`; it ends when the sender is dropped.
    pub fn connect(
        rt: &tokio::runtime::Handle,
        mut client: ActorGatewayClient<Channel>,
        token: Option<&str>,
        max_chunk_bytes: usize,
    ) -> Result<Self, TransportError> {
        let (tx, rx) = mpsc::channel(4);
        let req = request(tokio_stream::wrappers::ReceiverStream::new(rx), token)?;
        rt.spawn(async move {
            if let Err(status) = client.push_chunks(req).await {
                tracing::warn!(code = ?status.code(), message = status.message(), "PushChunks stream ended");
            }
        });
        Ok(GrpcSender { tx, max_len: max_chunk_bytes })
    }
}

impl ChunkSender for GrpcSender {
    fn send(&self, chunk: &pb::TrajectoryChunk) -> Result<(), TransportError> {
        use prost::Message;
        let len = chunk.encoded_len();
        if len > self.max_len {
            return Err(TransportError::Oversized { size: len, max: self.max_len });
        }
        // Cloning a chunk clones `Bytes` handles, not the arrays.
        self.tx.blocking_send(chunk.clone()).map_err(|_| TransportError::Closed("PushChunks stream closed".into()))
    }
}
