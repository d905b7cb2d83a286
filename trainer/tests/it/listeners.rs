//! The actor gateway's connection rules: connections that never speak, or speak and then sit
//! idle, are closed and bounded, so they cannot starve the pool of descriptors or keep actors
//! out; the batch still runs.

use std::time::Duration;

use metahrl_actor::fixtures::skill_tasks;
use metahrl_actor::transport::TransportKind;
use metahrl_actor::worker::{self, ActorConfig};
use metahrl_trainer::pool::{Pool, PoolConfig, PoolError};
use tokio::io::AsyncReadExt;

const LIMIT: Duration = Duration::from_secs(60);

/// `pool` serving on 127.0.0.1:0 until [`Gateway::stop`].
struct Gateway {
    addr: std::net::SocketAddr,
    stop: tokio::sync::oneshot::Sender<()>,
    server: tokio::task::JoinHandle<Result<(), PoolError>>,
}

impl Gateway {
    async fn start(pool: &Pool) -> Gateway {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let p = pool.clone();
        let server = tokio::spawn(async move {
            p.serve(listener, async {
                let _ = stop_rx.await;
            })
            .await
        });
        Gateway { addr, stop, server }
    }

    /// Stops the server and checks that it ended cleanly.
    async fn stop(self) {
        self.stop.send(()).unwrap();
        tokio::time::timeout(LIMIT, self.server).await.unwrap().unwrap().unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_connections_are_closed_and_cannot_starve_the_actor_gateway() {
    let pool = Pool::new(PoolConfig {
        token: Some("tok".into()),
        heartbeat_interval_ms: 100,
        heartbeat_timeout_ms: 600,
        max_connections: 8,
        handshake_timeout_ms: 300,
        ..Default::default()
    })
    .unwrap();
    let gateway = Gateway::start(&pool).await;
    let addr = gateway.addr;
    // Many more silent connections than the limit, before any actor arrives.
    let mut idle = Vec::new();
    for _ in 0..40 {
        idle.push(tokio::net::TcpStream::connect(addr).await.unwrap());
    }
    // An actor still gets in (it waits at most for the silent ones to time out) and the batch
    // completes with the right trajectories.
    let (actor_stop, actor_rx) = tokio::sync::watch::channel(false);
    let config = ActorConfig {
        learner: format!("http://{addr}"),
        token: Some("tok".into()),
        name: "patient".into(),
        worker_threads: 1,
        transport: TransportKind::Grpc,
        pull_wait_ms: 200,
        reconnect_initial_ms: 20,
        reconnect_max_ms: 200,
        ..Default::default()
    };
    let actor = tokio::spawn(worker::run(config, worker::synthetic_rollout(), actor_rx));
    let tasks = skill_tasks(3, 100, 100, 17);
    let want: Vec<_> = tasks.iter().map(|t| worker::synthetic_trajectory(t).digest()).collect();
    let got = tokio::time::timeout(LIMIT, pool.run(tasks))
        .await
        .expect("the batch completes despite the idle connections")
        .unwrap();
    assert_eq!(got.iter().map(|t| t.digest()).collect::<Vec<_>>(), want);
    // Every silent connection is closed by the server (EOF or reset), none stays open.
    for mut s in idle {
        let mut buf = Vec::new();
        let r = tokio::time::timeout(Duration::from_secs(20), s.read_to_end(&mut buf)).await;
        assert!(r.is_ok(), "a silent connection is still open after 20 s");
    }
    actor_stop.send(true).unwrap();
    let res = tokio::time::timeout(LIMIT, actor).await.unwrap().unwrap();
    assert!(res.is_ok(), "{res:?}");
    gateway.stop().await;
}

/// The HTTP/2 client preface: a connection that sent it has passed the handshake deadline.
const PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";

/// Connections that sent the preface and then nothing passed the gateway's handshake deadline
/// and held every place for as long as they liked: actors waited behind them and the batch
/// never ran. Now one address holds at most its cap of connections that have not presented the
/// token (its oldest idle one making room), idle ones are closed, and an actor gets in.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_preface_flood_cannot_hold_the_actor_gateway() {
    use tokio::io::AsyncWriteExt;
    let pool = Pool::new(PoolConfig {
        token: Some("tok".into()),
        heartbeat_interval_ms: 100,
        heartbeat_timeout_ms: 600,
        max_connections: 16,
        max_connections_per_peer: 4,
        ..Default::default()
    })
    .unwrap();
    let gateway = Gateway::start(&pool).await;
    let addr = gateway.addr;
    let mut flood = Vec::new();
    for _ in 0..40 {
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        // The server may already have closed it to make room for a later one.
        let _ = s.write_all(PREFACE).await;
        flood.push(s);
    }
    let (actor_stop, actor_rx) = tokio::sync::watch::channel(false);
    let config = ActorConfig {
        learner: format!("http://{addr}"),
        token: Some("tok".into()),
        name: "behind-the-flood".into(),
        worker_threads: 1,
        transport: TransportKind::Grpc,
        pull_wait_ms: 200,
        reconnect_initial_ms: 20,
        reconnect_max_ms: 200,
        ..Default::default()
    };
    let actor = tokio::spawn(worker::run(config, worker::synthetic_rollout(), actor_rx));
    let tasks = skill_tasks(3, 100, 100, 19);
    let want: Vec<_> = tasks.iter().map(|t| worker::synthetic_trajectory(t).digest()).collect();
    let got =
        tokio::time::timeout(LIMIT, pool.run(tasks)).await.expect("the batch completes through the flood").unwrap();
    assert_eq!(got.iter().map(|t| t.digest()).collect::<Vec<_>>(), want);
    // The oldest of the flood made room; the actor, which presented the token, was not closed.
    let mut buf = Vec::new();
    let oldest = tokio::time::timeout(Duration::from_secs(20), flood[0].read_to_end(&mut buf)).await;
    assert!(oldest.is_ok(), "the oldest idle connection of the peer still holds its place");
    actor_stop.send(true).unwrap();
    let res = tokio::time::timeout(LIMIT, actor).await.unwrap().unwrap();
    assert!(res.is_ok(), "{res:?}");
    gateway.stop().await;
}

/// A gateway connection with no call in progress is closed after the idle timeout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_connection_to_the_actor_gateway_is_closed() {
    use tokio::io::AsyncWriteExt;
    let pool = Pool::new(PoolConfig { token: Some("tok".into()), idle_timeout_ms: 300, ..Default::default() }).unwrap();
    let gateway = Gateway::start(&pool).await;
    let addr = gateway.addr;
    let mut idle = tokio::net::TcpStream::connect(addr).await.unwrap();
    idle.write_all(PREFACE).await.unwrap();
    let mut buf = Vec::new();
    let closed = tokio::time::timeout(Duration::from_secs(20), idle.read_to_end(&mut buf)).await;
    assert!(closed.is_ok(), "an idle connection that sent the preface is still open");
    gateway.stop().await;
}

/// The HTTP answer to `method` of `path` with `content_type` (none if `None`), the shared
/// token and `body`: its HTTP status and its gRPC status, from the headers or the trailers, if
/// it has one.
async fn raw(
    addr: std::net::SocketAddr,
    method: &str,
    path: &str,
    content_type: Option<&str>,
    body: Vec<u8>,
) -> (tonic::codegen::http::StatusCode, Option<tonic::Code>) {
    use metahrl_serve::fixtures;
    let mut channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}")).unwrap().connect_lazy();
    let uri = format!("http://{addr}{path}");
    let token = [(metahrl_actor::transport::grpc::TOKEN_KEY, "right")];
    let request = fixtures::request(method, &uri, content_type, &token, body);
    let (code, status) = tokio::time::timeout(LIMIT, fixtures::call(&mut channel, request))
        .await
        .expect("the gateway answers within the limit")
        .expect("the gateway answers");
    (code, status.map(|s| s.code()))
}

/// The gateway answered a request that was not gRPC (a GET, a JSON body, none at all) as if it
/// were, a body the actor got wrong `Internal`, as if the gateway had failed, and had no health
/// service; the job API says 405, 415 and `InvalidArgument`, and answers health checks.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_gateway_refuses_what_is_not_grpc_and_malformed_bodies_are_invalid_argument() {
    let pool = Pool::new(PoolConfig { token: Some("right".into()), ..Default::default() }).unwrap();
    let gateway = Gateway::start(&pool).await;
    let status = metahrl_serve::health::check(&format!("http://{}", gateway.addr), "", LIMIT)
        .await
        .expect("the gateway answers health checks");
    assert_eq!(status, metahrl_serve::health::ServingStatus::Serving);
    let pull = "/metahrl.v1.ActorGateway/PullTask";
    let push = "/metahrl.v1.ActorGateway/PushChunks";
    for path in [pull, push, "/grpc.health.v1.Health/Check"] {
        for method in ["GET", "PUT", "DELETE"] {
            let (code, _) = raw(gateway.addr, method, path, Some("application/grpc"), vec![0; 5]).await;
            assert_eq!(code.as_u16(), 405, "{method} {path}");
        }
        for content_type in [Some("application/json"), None] {
            let (code, _) = raw(gateway.addr, "POST", path, content_type, vec![0; 5]).await;
            assert_eq!(code.as_u16(), 415, "{path} {content_type:?}");
        }
        // Field 1 with wire type 7, which does not exist; a frame cut short.
        for body in [vec![0, 0, 0, 0, 2, 0x0f, 0x01], vec![0, 0, 0, 0, 100, b'a']] {
            let (_, status) = raw(gateway.addr, "POST", path, Some("application/grpc"), body.clone()).await;
            assert_eq!(status, Some(tonic::Code::InvalidArgument), "{path} {body:?}");
        }
    }
    // Two messages where the call takes one.
    let (_, status) = raw(gateway.addr, "POST", pull, Some("application/grpc"), vec![0; 10]).await;
    assert_eq!(status, Some(tonic::Code::InvalidArgument));
    gateway.stop().await;
}
