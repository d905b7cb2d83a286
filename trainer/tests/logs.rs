//! What the logs must say: an actor refused at the gateway (wrong or missing shared token) is
//! logged with its peer address and the reason, and counted, and the token itself never reaches
//! the log; an actor that never reached its pool says so, with the address, instead of "lost".

use std::io::Write;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use metahrl_actor::transport::grpc::request;
use metahrl_actor::worker::{self, ActorConfig};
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

impl Captured {
    fn lines_with(&self, needle: &str) -> Vec<String> {
        let text = String::from_utf8(self.0.lock().unwrap().clone()).unwrap();
        text.lines().filter(|l| l.contains(needle)).map(str::to_owned).collect()
    }
}

/// The process's log, installed once. Global: the handlers run on the runtimes' worker threads.
fn logs() -> &'static Captured {
    static LOGS: OnceLock<Captured> = OnceLock::new();
    LOGS.get_or_init(|| {
        let logs = Captured::default();
        let writer = logs.clone();
        tracing_subscriber::fmt().with_writer(move || writer.clone()).with_ansi(false).init();
        logs
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refused_actors_are_logged_with_peer_and_reason() {
    let logs = logs();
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_actor_that_never_reached_its_pool_says_so_not_lost() {
    let logs = logs();
    // A port nobody listens on.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let learner = format!("http://127.0.0.1:{port}");
    let config = ActorConfig {
        learner: learner.clone(),
        token: Some("tok".into()),
        name: "stranded".into(),
        worker_threads: 1,
        reconnect_initial_ms: 10,
        reconnect_max_ms: 20,
        ..Default::default()
    };
    let (stop, rx) = tokio::sync::watch::channel(false);
    let actor = tokio::spawn(worker::run(config, worker::synthetic_rollout(), rx));
    let wanted = format!("could not reach the pool at {learner}; retrying");
    tokio::time::timeout(Duration::from_secs(30), async {
        while logs.lines_with(&wanted).len() < 2 {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await
    .expect("the actor retries and says it could not reach the pool");
    stop.send(true).unwrap();
    assert!(tokio::time::timeout(Duration::from_secs(30), actor).await.unwrap().unwrap().is_ok());
    let stranded = logs.lines_with("name=\"stranded\"");
    assert!(stranded.iter().all(|l| !l.contains("lost the pool")), "{stranded:?}");
}
