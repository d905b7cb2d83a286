//! Issue 17: an actor refused at the gateway (wrong or missing shared token) is logged with
//! its peer address and the reason, and counted; the token itself never reaches the log.

use std::io::Write;
use std::sync::{Arc, Mutex};

use metahrl_actor::transport::grpc::request;
use metahrl_proto::pb;
use metahrl_proto::pb::actor_gateway_client::ActorGatewayClient;
use metahrl_trainer::pool::{Pool, PoolConfig};

/// Every log line of the process, for the assertions.
#[derive(Clone, Default)]
struct Captured(Arc<Mutex<Vec<u8>>>);

impl Write for Captured {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refused_actors_are_logged_with_peer_and_reason() {
    let logs = Captured::default();
    let writer = logs.clone();
    // Global: the gateway's handlers run on the runtime's worker threads.
    tracing_subscriber::fmt().with_writer(move || writer.clone()).with_ansi(false).init();
    let pool = Pool::new(PoolConfig { token: Some("right".into()), ..Default::default() }).unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let p = pool.clone();
    tokio::spawn(async move { p.serve(listener, std::future::pending()).await });
    let mut client = ActorGatewayClient::connect(format!("http://{addr}")).await.unwrap();
    for token in [Some("wrong-guess"), None] {
        let err = client.register(request(pb::RegisterRequest::default(), token).unwrap()).await.unwrap_err();
        assert_eq!(err.code(), tonic::Code::Unauthenticated);
    }
    assert_eq!(pool.counters().auth_refused, 2);
    let text = String::from_utf8(logs.0.lock().unwrap().clone()).unwrap();
    let refused: Vec<&str> = text.lines().filter(|l| l.contains("refused an actor")).collect();
    assert_eq!(refused.len(), 2, "{text}");
    assert!(refused.iter().all(|l| l.contains("peer=127.0.0.1:") && l.contains("call=\"Register\"")), "{text}");
    assert!(refused[0].contains("wrong shared token"), "{text}");
    assert!(refused[1].contains("missing shared token"), "{text}");
    assert!(!text.contains("wrong-guess"), "the presented token was logged: {text}");
}
