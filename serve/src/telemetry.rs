//! Counters and gauges for the Prometheus `/metrics` endpoint (plain HTTP on its own port),
//! fed by the pipeline from the progress the trainer reports.

use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};

use metahrl_job::PoolStats;

#[derive(Debug, Default)]
pub struct Telemetry {
    env_steps_total: AtomicU64,
    /// f64 bits.
    env_steps_per_s: AtomicU64,
    queue_depth: AtomicU64,
    actors_alive: AtomicU64,
    tasks_reissued_total: AtomicU64,
    policy_version_lag: AtomicU64,
    jobs_queued: AtomicU64,
    jobs_running: AtomicU64,
}

impl Telemetry {
    pub fn add_env_steps(&self, n: u64) {
        self.env_steps_total.fetch_add(n, Ordering::Relaxed);
    }

    pub fn set_env_steps_per_s(&self, v: f64) {
        self.env_steps_per_s.store(v.to_bits(), Ordering::Relaxed);
    }

    pub fn set_pool(&self, p: &PoolStats) {
        self.queue_depth.store(p.queue_depth, Ordering::Relaxed);
        self.actors_alive.store(p.actors_alive, Ordering::Relaxed);
        self.policy_version_lag.store(p.policy_version_lag, Ordering::Relaxed);
    }

    pub fn add_tasks_reissued(&self, n: u64) {
        self.tasks_reissued_total.fetch_add(n, Ordering::Relaxed);
    }

    pub fn set_jobs(&self, queued: u64, running: u64) {
        self.jobs_queued.store(queued, Ordering::Relaxed);
        self.jobs_running.store(running, Ordering::Relaxed);
    }

    /// The Prometheus text exposition format (version 0.0.4).
    pub fn render(&self) -> String {
        let mut out = String::new();
        let mut metric = |name: &str, kind: &str, help: &str, value: String| {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {value}");
        };
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        metric(
            "metahrl_env_steps_total",
            "counter",
            "Env steps reported by training units.",
            get(&self.env_steps_total).to_string(),
        );
        metric(
            "metahrl_env_steps_per_second",
            "gauge",
            "Env steps per second of the running unit.",
            f64::from_bits(get(&self.env_steps_per_s)).to_string(),
        );
        metric(
            "metahrl_task_queue_depth",
            "gauge",
            "Rollout tasks waiting for an actor.",
            get(&self.queue_depth).to_string(),
        );
        metric("metahrl_actors_alive", "gauge", "Actors attached to the pool.", get(&self.actors_alive).to_string());
        metric(
            "metahrl_tasks_reissued_total",
            "counter",
            "Rollout tasks re-issued after an actor was lost.",
            get(&self.tasks_reissued_total).to_string(),
        );
        metric(
            "metahrl_policy_version_lag",
            "gauge",
            "Learner policy version minus the oldest version still in use.",
            get(&self.policy_version_lag).to_string(),
        );
        metric("metahrl_jobs_queued", "gauge", "Jobs waiting to run.", get(&self.jobs_queued).to_string());
        metric("metahrl_jobs_running", "gauge", "Jobs running.", get(&self.jobs_running).to_string());
        out
    }
}

/// Serves `GET /metrics` until `shutdown` resolves. Anything else gets 404; a request that does
/// not arrive within a few seconds is dropped.
pub async fn serve_metrics(
    listener: tokio::net::TcpListener,
    telemetry: std::sync::Arc<Telemetry>,
    shutdown: impl std::future::Future<Output = ()>,
) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    use tokio_stream::StreamExt as _;
    tokio::pin!(shutdown);
    // Bounded, and accept errors back off (see crate::listen); each request has 5 s anyway.
    let limits = crate::listen::Limits {
        max_connections: 32,
        handshake_timeout: std::time::Duration::from_secs(5),
        tcp_keepalive: std::time::Duration::from_secs(60),
    };
    let mut incoming = crate::listen::incoming(listener, limits, "metrics");
    loop {
        let mut sock = tokio::select! {
            _ = &mut shutdown => return,
            accepted = incoming.next() => match accepted {
                Some(Ok(a)) => a,
                Some(Err(e)) => {
                    tracing::warn!(error = %e, "metrics accept failed");
                    continue;
                }
                None => return,
            },
        };
        let telemetry = telemetry.clone();
        tokio::spawn(async move {
            let mut buf = [0u8; 2048];
            let read = tokio::time::timeout(std::time::Duration::from_secs(5), sock.read(&mut buf)).await;
            let Ok(Ok(n)) = read else { return };
            let head = String::from_utf8_lossy(&buf[..n]);
            let path = head.split_whitespace().nth(1).unwrap_or("");
            let response = if head.starts_with("GET ") && (path == "/metrics" || path.starts_with("/metrics?")) {
                let body = telemetry.render();
                format!(
                    "HTTP/1.1 200 OK\r\nContent-Type: text/plain; version=0.0.4\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                    body.len()
                )
            } else {
                "HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nConnection: close\r\n\r\n".to_owned()
            };
            let _ = sock.write_all(response.as_bytes()).await;
            let _ = sock.shutdown().await;
        });
    }
}
