//! iceoryx2 zero-copy publish-subscribe for actors on the learner's host.
//!
//! One service per actor (`metahrl/<pool>/actor/<id>/chunks`), one publisher (the actor), one
//! subscriber (the pool). iceoryx2's defaults are changed where they would lose data or cap
//! us: safe overflow is off (it overwrites the oldest sample) and the publisher retries while
//! the subscriber's buffer is full (backpressure, bounded by a timeout after which the
//! connection counts as lost); the max slice length is set explicitly to the pool's max chunk
//! size, with a static allocation, so an oversized chunk is an error and never a silent
//! reallocation. Each side removes the shared memory of dead nodes when it starts.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use iceoryx2::port::BackpressureAction;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use metahrl_proto::pb;
use prost::Message;
use serde::{Deserialize, Serialize};

use super::{Attachment, ChunkReceiver, ChunkSender, ChunkSink, TransportError};

type Ipc = ipc_threadsafe::Service;
/// The publisher and the node that owns it (the node must outlive the port).
type PublisherPort = (Publisher<Ipc, [u8], ()>, Node<Ipc>);

/// Quality of service of the per-actor services.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ShmOptions {
    /// Samples the subscriber may hold before the publisher blocks.
    pub buffer: usize,
    /// How long a publisher waits for room before declaring the receiver lost.
    pub backpressure_timeout_ms: u64,
}

impl Default for ShmOptions {
    fn default() -> Self {
        ShmOptions { buffer: 8, backpressure_timeout_ms: 10_000 }
    }
}

fn shm_err(e: impl std::fmt::Debug) -> TransportError {
    TransportError::Shm(format!("{e:?}"))
}

/// Per-actor service name under a pool-unique prefix.
pub fn service_name(prefix: &str, actor_id: u64) -> String {
    format!("metahrl/{prefix}/actor/{actor_id}/chunks")
}

fn node(name: &str) -> Result<Node<Ipc>, TransportError> {
    // iceoryx2 warns on stderr about running without a config file; that is intended here.
    set_log_level_from_env_or(LogLevel::Error);
    let node_name: NodeName = name.try_into().map_err(shm_err)?;
    let node = NodeBuilder::new()
        .name(&node_name)
        // The binary handles SIGINT/SIGTERM itself.
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(shm_err)?;
    // Shared memory left behind by killed actors (or a killed learner) would otherwise pile
    // up in /dev/shm; removing it is cheap and safe (only dead nodes are touched).
    let _ = node.try_cleanup_dead_nodes();
    Ok(node)
}

fn open_service(
    node: &Node<Ipc>,
    name: &str,
    opts: &ShmOptions,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], ()>, TransportError> {
    let service_name: ServiceName = name.try_into().map_err(shm_err)?;
    node.service_builder(&service_name)
        .publish_subscribe::<[u8]>()
        .max_publishers(1)
        .max_subscribers(1)
        .history_size(0)
        .subscriber_max_buffer_size(opts.buffer.max(1))
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(shm_err)
}

/// The actor's publisher.
pub struct ShmSender {
    inner: Mutex<PublisherPort>,
    max_len: usize,
    blocked_since: Arc<Mutex<Option<Instant>>>,
    timeout: Duration,
}

impl ShmSender {
    pub fn connect(service: &str, max_chunk_bytes: usize, opts: &ShmOptions) -> Result<Self, TransportError> {
        let node = node(&format!("metahrl-actor-{}", std::process::id()))?;
        let factory = open_service(&node, service, opts)?;
        let timeout = Duration::from_millis(opts.backpressure_timeout_ms);
        let blocked_since: Arc<Mutex<Option<Instant>>> = Arc::default();
        let since = blocked_since.clone();
        let publisher = factory
            .publisher_builder()
            .initial_max_slice_len(max_chunk_bytes)
            .allocation_strategy(AllocationStrategy::Static)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(move |_info: &iceoryx2::port::BackpressureInfo| {
                let mut since = since.lock().unwrap_or_else(|p| p.into_inner());
                let start = *since.get_or_insert_with(Instant::now);
                if start.elapsed() > timeout {
                    return BackpressureAction::DiscardDataAndFail;
                }
                drop(since);
                std::thread::sleep(Duration::from_micros(20));
                BackpressureAction::Retry
            })
            .create()
            .map_err(shm_err)?;
        Ok(ShmSender { inner: Mutex::new((publisher, node)), max_len: max_chunk_bytes, blocked_since, timeout })
    }
}

impl ChunkSender for ShmSender {
    fn send(&self, chunk: &pb::TrajectoryChunk) -> Result<(), TransportError> {
        let len = chunk.encoded_len();
        if len > self.max_len {
            return Err(TransportError::Oversized { size: len, max: self.max_len });
        }
        let guard = self.inner.lock().map_err(|_| TransportError::Closed("sender poisoned".into()))?;
        let mut sample = guard.0.loan_slice(len).map_err(shm_err)?;
        {
            let mut buf: &mut [u8] = sample.payload_mut();
            chunk.encode(&mut buf).expect("the slice was loaned with exactly encoded_len bytes");
        }
        *self.blocked_since.lock().unwrap_or_else(|p| p.into_inner()) = None;
        let delivered = sample.send().map_err(|e| match e {
            iceoryx2::port::SendError::ConnectionBrokenSinceSenderNoLongerExists => {
                TransportError::Closed(format!("{e:?}"))
            }
            _ => TransportError::Backpressure(self.timeout),
        })?;
        if delivered == 0 {
            // Nobody subscribed: the pool dropped this actor. Sending on would be silent loss.
            return Err(TransportError::Closed("no subscriber on the service".into()));
        }
        Ok(())
    }
}

/// The pool's receiver: one thread per attached actor.
pub struct ShmReceiver {
    opts: ShmOptions,
}

impl ShmReceiver {
    pub fn new(opts: ShmOptions) -> Self {
        ShmReceiver { opts }
    }
}

impl ChunkReceiver for ShmReceiver {
    fn attach(&self, actor_id: u64, service: &str, sink: ChunkSink) -> Result<Attachment, TransportError> {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel(1);
        let (opts, service, stop2) = (self.opts.clone(), service.to_string(), stop.clone());
        std::thread::Builder::new()
            .name(format!("shm-rx-{actor_id}"))
            .spawn(move || {
                let setup = (|| {
                    let node = node(&format!("metahrl-pool-{}-{actor_id}", std::process::id()))?;
                    let factory = open_service(&node, &service, &opts)?;
                    let sub = factory.subscriber_builder().buffer_size(opts.buffer.max(1)).create().map_err(shm_err)?;
                    Ok::<_, TransportError>((node, sub))
                })();
                let (_node, sub) = match setup {
                    Ok(x) => {
                        let _ = ready_tx.send(Ok(()));
                        x
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                let mut idle = 0u32;
                while !stop2.load(Ordering::Relaxed) {
                    match sub.receive() {
                        Ok(Some(sample)) => {
                            idle = 0;
                            sink(pb::TrajectoryChunk::decode(sample.payload()).map_err(|e| e.to_string()));
                        }
                        Ok(None) => {
                            // Spin briefly (latency under load), then back off to 1 ms sleeps:
                            // one polling thread per actor must not eat the cores the actors
                            // simulate on.
                            idle = idle.saturating_add(1);
                            if idle < 64 {
                                std::thread::yield_now();
                            } else {
                                let us = 20u64 << (idle - 64).min(6);
                                std::thread::sleep(Duration::from_micros(us.min(1000)));
                            }
                        }
                        Err(e) => {
                            tracing::warn!(actor_id, error = ?e, "iceoryx2 receive failed; detaching");
                            return;
                        }
                    }
                }
            })
            .map_err(|e| TransportError::Shm(e.to_string()))?;
        ready_rx.recv().map_err(|_| TransportError::Shm("receiver thread died during setup".into()))??;
        Ok(Attachment::on_drop(move || stop.store(true, Ordering::Relaxed)))
    }
}
