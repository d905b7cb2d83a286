//! The Prometheus metrics of one process, through the official client (`prometheus-client`):
//! one [`Registry`] per process, encoded by the crate's text encoders, and the plain-HTTP
//! endpoint that serves it ([`serve_metrics`]).
//!
//! # Who exports what
//!
//! Every counter has exactly one owner, so that summing over the processes of a deployment never
//! counts a thing twice:
//!
//! | metric | owner |
//! | --- | --- |
//! | `metahrl_build_info{version}` (1), `process_*` | every process |
//! | `metahrl_jobs{state="queued"\|"running"}` | coordinator |
//! | `metahrl_job_units_done{job_id}`, `metahrl_job_units{job_id}` (the running job's units done, of its plan) | coordinator |
//! | `metahrl_unit_seconds{stage,outcome}` (histogram: one unit's wall time in this process) | coordinator |
//! | `metahrl_auth_refused_total{api="jobs"}` | coordinator |
//! | `metahrl_env_steps_total`, `metahrl_tasks_reissued_total` | the process that trains (*) |
//! | `metahrl_update_seconds` (histogram: time between two progress reports of a unit) | the process that trains (*) |
//! | `metahrl_task_queue_depth`, `metahrl_actors_alive`, `metahrl_policy_version_lag` | the process that trains (*) |
//! | `metahrl_auth_refused_total{api="learner"\|"actors"}` | learner |
//!
//! (*) The learner (`metahrl learner`), which sees the units' progress and the actor pool first
//! hand; a coordinator exports these only when it runs its trainer in-process (no learner,
//! [`Telemetry::coordinator`] with `trains_here`), never as a copy of a learner's.
//!
//! There are no pre-computed rates: the env steps per second of the run are
//! `rate(metahrl_env_steps_total[1m])`, the mean update time is
//! `rate(metahrl_update_seconds_sum[5m]) / rate(metahrl_update_seconds_count[5m])`.
//!
//! # Process metrics
//!
//! `prometheus-client` has no process collector, so [`ProcessCollector`] reads Linux's
//! `/proc/self` at each scrape, with the names and meanings of the Go and Python clients:
//! `process_resident_memory_bytes` and `process_virtual_memory_bytes` (`VmRSS`, `VmSize` of
//! `/proc/self/status`), `process_open_fds` (entries of `/proc/self/fd`), `process_max_fds`
//! (the soft `Max open files` of `/proc/self/limits`), `process_cpu_seconds_total` (user +
//! system time of `/proc/self/stat`, in USER_HZ = 100 ticks per second, the fixed kernel ABI
//! value that Prometheus' own procfs library assumes too) and `process_start_time_seconds`
//! (`starttime` of `/proc/self/stat` after `btime` of `/proc/stat`). A value that cannot be read
//! (another OS) is left out rather than reported as 0.
//!
//! # The endpoint
//!
//! `GET /metrics` answers the Prometheus text format (version 0.0.4), or OpenMetrics 1.0 when the
//! scraper's `Accept` asks for `application/openmetrics-text` (as Prometheus does); `HEAD
//! /metrics` the same headers without a body; `GET /healthz` 200 `ok`; other methods on those
//! paths 405, any other path 404. Connections are bounded by [`crate::listen::incoming`].

use std::fmt::Write as _;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use metahrl_job::{PoolStats, Progress};
use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric};
use prometheus_client::metrics::counter::{ConstCounter, Counter};
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::{ConstGauge, Gauge};
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

/// A counter handle: clones count into the same series.
pub type RefusalCounter = Counter;

/// The API whose refusals a [`RefusalCounter`] counts (`metahrl_auth_refused_total{api=...}`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Api {
    /// The coordinator's job API.
    Jobs,
    /// The learner service (`metahrl.v1.Learner`).
    Learner,
    /// The learner's actor gateway.
    Actors,
}

impl Api {
    pub fn name(self) -> &'static str {
        match self {
            Api::Jobs => "jobs",
            Api::Learner => "learner",
            Api::Actors => "actors",
        }
    }
}

type Label = [(&'static str, &'static str); 1];
type ScrapeHook = dyn Fn(&Telemetry) + Send + Sync;
type UnitLabels = [(&'static str, String); 2];
type JobLabel = [(&'static str, String); 1];
type HistogramFamily<L> = Family<L, Histogram, fn() -> Histogram>;

fn update_histogram() -> Histogram {
    // 50 ms .. 6.8 min: an iteration of a skill or of the master.
    Histogram::new(exponential_buckets(0.05, 2.0, 14))
}

fn unit_histogram() -> Histogram {
    // 1 s .. 9.1 h: a meta-test unit takes seconds, a paper-sized skill hours.
    Histogram::new(exponential_buckets(1.0, 2.0, 16))
}

/// What a coordinator or learner exports on `/metrics`. The handles of metrics that the
/// process does not own exist but are not registered, so feeding them is harmless and they
/// never appear.
pub struct Telemetry {
    registry: Registry,
    /// Run before each encoding, to copy counters kept elsewhere (the actor pool's refusals).
    scrape_hooks: Mutex<Vec<Box<ScrapeHook>>>,
    jobs: Family<Label, Gauge>,
    job_units_done: Family<JobLabel, Gauge>,
    job_units: Family<JobLabel, Gauge>,
    unit_seconds: HistogramFamily<UnitLabels>,
    refused: Family<Label, Counter>,
    env_steps: Counter,
    tasks_reissued: Counter,
    update_seconds: Histogram,
    queue_depth: Gauge,
    actors_alive: Gauge,
    policy_version_lag: Gauge,
}

impl std::fmt::Debug for Telemetry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Telemetry").finish_non_exhaustive()
    }
}

/// The previous progress report of a unit in this process, for the deltas of the counters and
/// the time between updates. Start one when the unit starts.
#[derive(Debug, Clone, Copy)]
pub struct ProgressClock {
    at: Instant,
    env_steps: u64,
    tasks_reissued: u64,
    /// The unit resumed from a checkpoint: its first report's steps and re-issued tasks
    /// include the earlier attempts', which were counted when they were done.
    resumed: bool,
}

impl ProgressClock {
    pub fn start() -> Self {
        ProgressClock { at: Instant::now(), env_steps: 0, tasks_reissued: 0, resumed: false }
    }

    /// Call when the unit loads a checkpoint: its next report only sets the baseline of the
    /// counters (the steps since the checkpoint are not counted; the earlier ones are not
    /// counted twice).
    pub fn resumed(&mut self) {
        self.resumed = true;
    }

    /// Call when the unit loads a checkpoint taken at `env_steps` (of the unit): counting goes
    /// on from there.
    pub fn resumed_at(&mut self, env_steps: u64) {
        self.env_steps = env_steps;
    }
}

impl Telemetry {
    fn unregistered() -> Telemetry {
        Telemetry {
            registry: Registry::default(),
            scrape_hooks: Mutex::new(Vec::new()),
            jobs: Family::default(),
            job_units_done: Family::default(),
            job_units: Family::default(),
            unit_seconds: Family::new_with_constructor(unit_histogram),
            refused: Family::default(),
            env_steps: Counter::default(),
            tasks_reissued: Counter::default(),
            update_seconds: update_histogram(),
            queue_depth: Gauge::default(),
            actors_alive: Gauge::default(),
            policy_version_lag: Gauge::default(),
        }
    }

    fn register_common(&mut self) {
        let build = Family::<[(&'static str, &'static str); 1], Gauge>::default();
        build.get_or_create(&[("version", env!("CARGO_PKG_VERSION"))]).set(1);
        self.registry.register("metahrl_build_info", "The metahrl version of this process; always 1", build);
        self.registry.register_collector(Box::new(ProcessCollector::new()));
    }

    fn register_training(&mut self) {
        let r = &mut self.registry;
        r.register("metahrl_env_steps", "Env steps done by training units in this process", self.env_steps.clone());
        r.register(
            "metahrl_tasks_reissued",
            "Rollout tasks re-issued after an actor was lost",
            self.tasks_reissued.clone(),
        );
        r.register(
            "metahrl_update_seconds",
            "Time between two progress reports (one iteration) of a unit",
            self.update_seconds.clone(),
        );
        r.register("metahrl_task_queue_depth", "Rollout tasks waiting for an actor", self.queue_depth.clone());
        r.register("metahrl_actors_alive", "Actors attached to the pool", self.actors_alive.clone());
        r.register(
            "metahrl_policy_version_lag",
            "Learner policy version minus the oldest version still in use",
            self.policy_version_lag.clone(),
        );
    }

    fn register_refusals(&mut self, apis: &[Api]) {
        // Created at 0, so `increase()` sees the first refusal.
        for api in apis {
            let _ = self.refused.get_or_create(&[("api", api.name())]);
        }
        self.registry.register(
            "metahrl_auth_refused",
            "Requests refused for a missing or wrong token, by API",
            self.refused.clone(),
        );
    }

    /// The coordinator's metrics: job states, unit durations, the job API's refusals; and the
    /// training metrics when `trains_here` (its trainer runs in this process, no learner).
    pub fn coordinator(trains_here: bool) -> Telemetry {
        let mut t = Telemetry::unregistered();
        t.register_common();
        for state in ["queued", "running"] {
            let _ = t.jobs.get_or_create(&[("state", state)]);
        }
        t.registry.register("metahrl_jobs", "Jobs by state", t.jobs.clone());
        t.registry.register("metahrl_job_units_done", "Units done of the running job", t.job_units_done.clone());
        t.registry.register("metahrl_job_units", "Units in the plan of the running job", t.job_units.clone());
        t.registry.register(
            "metahrl_unit_seconds",
            "Wall time of one unit in this process, by stage and outcome (done, stopped, failed)",
            t.unit_seconds.clone(),
        );
        t.register_refusals(&[Api::Jobs]);
        if trains_here {
            t.register_training();
        }
        t
    }

    /// The learner's metrics: training progress, the actor pool, and the refusals of the
    /// learner service and the actor gateway.
    pub fn learner() -> Telemetry {
        let mut t = Telemetry::unregistered();
        t.register_common();
        t.register_training();
        t.register_refusals(&[Api::Learner, Api::Actors]);
        t
    }

    /// The counter of `api`'s refused requests, for [`crate::auth::Interceptor::with_refusals`].
    pub fn refusals(&self, api: Api) -> RefusalCounter {
        self.refused.get_or_create_owned(&[("api", api.name())])
    }

    /// Runs `hook` before each scrape (to bring a counter or gauge kept elsewhere up to date).
    pub fn on_scrape(&self, hook: impl Fn(&Telemetry) + Send + Sync + 'static) {
        self.scrape_hooks.lock().unwrap_or_else(|p| p.into_inner()).push(Box::new(hook));
    }

    pub fn set_jobs(&self, queued: u64, running: u64) {
        self.jobs.get_or_create(&[("state", "queued")]).set(gauge(queued));
        self.jobs.get_or_create(&[("state", "running")]).set(gauge(running));
    }

    /// The running job's units done and planned (`job`: id, done, units), or no job: the
    /// series of a job no longer running go, so that the label's values stay the running ones.
    pub fn set_running_job_units(&self, job: Option<(&str, u64, u64)>) {
        self.job_units_done.clear();
        self.job_units.clear();
        if let Some((id, done, units)) = job {
            self.job_units_done.get_or_create(&[("job_id", id.to_owned())]).set(gauge(done));
            self.job_units.get_or_create(&[("job_id", id.to_owned())]).set(gauge(units));
        }
    }

    /// One unit's wall time in this process; `outcome` is `done`, `stopped` or `failed`.
    pub fn observe_unit(&self, stage: &str, outcome: &'static str, took: Duration) {
        self.unit_seconds
            .get_or_create(&[("stage", stage.to_owned()), ("outcome", outcome.to_owned())])
            .observe(took.as_secs_f64());
    }

    /// Feeds one progress report of a unit: the env steps and re-issued tasks since `last`,
    /// the time since it (an update), and the pool's gauges. After [`ProgressClock::resumed`]
    /// the first report sets the baseline only (see there).
    pub fn report_progress(&self, last: &mut ProgressClock, progress: &Progress) {
        let now = Instant::now();
        let count = !std::mem::take(&mut last.resumed);
        if count {
            self.env_steps.inc_by(progress.env_steps.saturating_sub(last.env_steps));
        }
        self.update_seconds.observe(now.duration_since(last.at).as_secs_f64());
        last.at = now;
        last.env_steps = progress.env_steps;
        if let Some(pool) = &progress.pool {
            self.set_pool(pool);
            if count {
                self.tasks_reissued.inc_by(pool.tasks_reissued.saturating_sub(last.tasks_reissued));
            }
            last.tasks_reissued = pool.tasks_reissued;
        }
    }

    fn set_pool(&self, p: &PoolStats) {
        self.queue_depth.set(gauge(p.queue_depth));
        self.actors_alive.set(gauge(p.actors_alive));
        self.policy_version_lag.set(gauge(p.policy_version_lag));
    }

    fn run_hooks(&self) {
        for hook in self.scrape_hooks.lock().unwrap_or_else(|p| p.into_inner()).iter() {
            hook(self);
        }
    }

    /// The Prometheus text exposition format, version 0.0.4.
    pub fn encode_prometheus(&self) -> String {
        self.run_hooks();
        let mut out = String::new();
        prometheus_client::encoding::prometheus_text::encode(&mut out, &self.registry)
            .expect("writing to a String does not fail");
        out
    }

    /// The OpenMetrics 1.0 text format (ends with `# EOF`).
    pub fn encode_openmetrics(&self) -> String {
        self.run_hooks();
        let mut out = String::new();
        prometheus_client::encoding::text::encode(&mut out, &self.registry).expect("writing to a String does not fail");
        out
    }
}

fn gauge(v: u64) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

/// `Content-Type` of [`Telemetry::encode_prometheus`].
pub const PROMETHEUS_CONTENT_TYPE: &str = prometheus_client::encoding::prometheus_text::CONTENT_TYPE;
/// `Content-Type` of [`Telemetry::encode_openmetrics`].
pub const OPENMETRICS_CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// The `process_*` metrics from Linux's `/proc/self`, read at each scrape (see the module docs).
#[derive(Debug, Default)]
pub struct ProcessCollector {}

/// Kernel clock ticks per second of `/proc/*/stat` times (USER_HZ, fixed by the ABI).
const USER_HZ: f64 = 100.0;

/// A value of `/proc/self/status` in bytes (`VmRSS:    1234 kB`).
fn status_bytes(status: &str, key: &str) -> Option<i64> {
    let line = status.lines().find(|l| l.starts_with(key))?;
    let kb: i64 = line[key.len()..].trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kb * 1024)
}

/// Fields of `/proc/self/stat` after the command name, from field 3 (`state`) on.
fn stat_fields(stat: &str) -> Option<Vec<&str>> {
    let after = stat.rfind(')')?;
    Some(stat[after + 1..].split_whitespace().collect())
}

fn max_fds(limits: &str) -> Option<i64> {
    let line = limits.lines().find(|l| l.starts_with("Max open files"))?;
    line["Max open files".len()..].split_whitespace().next()?.parse().ok()
}

impl ProcessCollector {
    pub fn new() -> Self {
        ProcessCollector {}
    }

    fn cpu_seconds(stat: &[&str]) -> Option<f64> {
        // utime and stime are fields 14 and 15, i.e. 11 and 12 after `state` (field 3).
        let utime: f64 = stat.get(11)?.parse().ok()?;
        let stime: f64 = stat.get(12)?.parse().ok()?;
        Some((utime + stime) / USER_HZ)
    }

    fn start_time(stat: &[&str]) -> Option<f64> {
        let ticks: f64 = stat.get(19)?.parse().ok()?; // field 22
        let proc_stat = std::fs::read_to_string("/proc/stat").ok()?;
        let btime: f64 = proc_stat.lines().find_map(|l| l.strip_prefix("btime "))?.trim().parse().ok()?;
        Some(btime + ticks / USER_HZ)
    }
}

impl Collector for ProcessCollector {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let mut gauge = |name: &str, help: &str, v: Option<i64>| -> Result<(), std::fmt::Error> {
            if let Some(v) = v {
                let g = ConstGauge::new(v);
                g.encode(encoder.encode_descriptor(name, help, None, g.metric_type())?)?;
            }
            Ok(())
        };
        let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
        gauge("process_resident_memory_bytes", "Resident memory size in bytes.", status_bytes(&status, "VmRSS:"))?;
        gauge("process_virtual_memory_bytes", "Virtual memory size in bytes.", status_bytes(&status, "VmSize:"))?;
        let fds = std::fs::read_dir("/proc/self/fd").ok().map(|d| d.count() as i64);
        gauge("process_open_fds", "Number of open file descriptors.", fds)?;
        let limits = std::fs::read_to_string("/proc/self/limits").unwrap_or_default();
        gauge("process_max_fds", "Maximum number of open file descriptors.", max_fds(&limits))?;
        let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
        let fields = stat_fields(&stat).unwrap_or_default();
        if let Some(secs) = ProcessCollector::start_time(&fields) {
            let g = ConstGauge::new(secs);
            let help = "Start time of the process since unix epoch in seconds.";
            g.encode(encoder.encode_descriptor("process_start_time_seconds", help, None, g.metric_type())?)?;
        }
        if let Some(secs) = ProcessCollector::cpu_seconds(&fields) {
            let c = ConstCounter::new(secs);
            let help = "Total user and system CPU time spent in seconds.";
            c.encode(encoder.encode_descriptor("process_cpu_seconds", help, None, c.metric_type())?)?;
        }
        Ok(())
    }
}

/// The parsed request line and the one header that matters here.
struct Request {
    method: String,
    path: String,
    openmetrics: bool,
}

/// Reads a request head (up to 8 KiB, until the blank line).
async fn read_request(sock: &mut (impl tokio::io::AsyncRead + Unpin)) -> Option<Request> {
    use tokio::io::AsyncReadExt;
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    while !buf.windows(4).any(|w| w == b"\r\n\r\n") && !buf.windows(2).any(|w| w == b"\n\n") {
        if buf.len() >= 8 * 1024 {
            break;
        }
        let n = sock.read(&mut chunk).await.ok()?;
        if n == 0 {
            break;
        }
        buf.extend_from_slice(&chunk[..n]);
    }
    let head = String::from_utf8_lossy(&buf);
    let mut lines = head.lines();
    let mut first = lines.next()?.split_whitespace();
    let (method, target) = (first.next()?.to_owned(), first.next()?);
    let path = target.split('?').next().unwrap_or("").to_owned();
    let openmetrics = lines.any(|l| {
        l.split_once(':').is_some_and(|(k, v)| {
            k.trim().eq_ignore_ascii_case("accept") && v.to_ascii_lowercase().contains("application/openmetrics-text")
        })
    });
    Some(Request { method, path, openmetrics })
}

fn response(status: &str, content_type: &str, body: &str, head_only: bool, extra: &str) -> String {
    let mut out = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\n{extra}Connection: close\r\n\r\n",
        body.len()
    );
    if !head_only {
        let _ = out.write_str(body);
    }
    out
}

/// The answer to one request (see the module docs).
fn answer(telemetry: &Telemetry, req: &Request) -> String {
    let head_only = req.method == "HEAD";
    let known = matches!(req.path.as_str(), "/metrics" | "/healthz");
    if !known {
        return response("404 Not Found", "text/plain; charset=utf-8", "not found\n", head_only, "");
    }
    if req.method != "GET" && req.method != "HEAD" {
        return response("405 Method Not Allowed", "text/plain; charset=utf-8", "", false, "Allow: GET, HEAD\r\n");
    }
    if req.path == "/healthz" {
        return response("200 OK", "text/plain; charset=utf-8", "ok\n", head_only, "");
    }
    let (body, content_type) = if req.openmetrics {
        (telemetry.encode_openmetrics(), OPENMETRICS_CONTENT_TYPE)
    } else {
        (telemetry.encode_prometheus(), PROMETHEUS_CONTENT_TYPE)
    };
    response("200 OK", content_type, &body, head_only, "")
}

/// Most open connections of a `/metrics` endpoint.
pub const METRICS_MAX_CONNECTIONS: usize = 32;
/// Most connections of one peer to a `/metrics` endpoint that have not sent their request; a
/// scraper or probe uses one at a time.
pub const METRICS_MAX_CONNECTIONS_PER_PEER: usize = 8;

/// Serves `/metrics` and `/healthz` until `shutdown` resolves; a request that does not arrive
/// within a few seconds is dropped.
pub async fn serve_metrics(
    listener: tokio::net::TcpListener,
    telemetry: std::sync::Arc<Telemetry>,
    shutdown: impl std::future::Future<Output = ()>,
) {
    use tokio::io::AsyncWriteExt;
    use tokio_stream::StreamExt as _;
    tokio::pin!(shutdown);
    // Bounded, and accept errors back off (see crate::listen); each request has 5 s anyway.
    // A connection is idle until its request has arrived, so that a flood of silent ones
    // from one peer closes its own oldest instead of locking out scrapes and `/healthz`.
    let limits = crate::listen::Limits {
        max_connections: METRICS_MAX_CONNECTIONS,
        handshake_timeout: Duration::from_secs(5),
        tcp_keepalive: Duration::from_secs(60),
    };
    let fairness = crate::listen::Fairness {
        idle_timeout: Duration::from_secs(5),
        max_connections_per_peer: METRICS_MAX_CONNECTIONS_PER_PEER,
        // The endpoint has no token: nobody could use a reserved place.
        reserved_connections: 0,
        // The request's own deadline.
        first_request_grace: Duration::from_secs(5),
    };
    let mut incoming = crate::listen::Connections::new(limits, fairness, "metrics").incoming(listener);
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
            let read = tokio::time::timeout(Duration::from_secs(5), read_request(&mut sock)).await;
            let Ok(Some(req)) = read else { return };
            // Answering: not idle, so not closed to make room for a newer connection.
            let _answering = sock.connection().map(|c| c.open_stream());
            let response = answer(&telemetry, &req);
            let _ = sock.write_all(response.as_bytes()).await;
            let _ = sock.shutdown().await;
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;
    use std::time::SystemTime;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    fn parse(text: &str) -> prometheus_parse::Scrape {
        prometheus_parse::Scrape::parse(text.lines().map(|l| Ok(l.to_owned()))).expect("parses")
    }

    fn value(scrape: &prometheus_parse::Scrape, name: &str, label: Option<(&str, &str)>) -> Option<f64> {
        scrape.samples.iter().find_map(|s| {
            let labelled = label.is_none_or(|(k, v)| s.labels.get(k) == Some(v));
            if s.metric != name || !labelled {
                return None;
            }
            match s.value {
                prometheus_parse::Value::Counter(v)
                | prometheus_parse::Value::Gauge(v)
                | prometheus_parse::Value::Untyped(v) => Some(v),
                _ => None,
            }
        })
    }

    /// Every sample line belongs to a family announced by a `# TYPE` line (the parser crate
    /// itself accepts samples of unknown families as untyped).
    fn all_typed(text: &str) {
        let mut families = Vec::new();
        for line in text.lines() {
            if let Some(rest) = line.strip_prefix("# TYPE ") {
                families.push(rest.split_whitespace().next().unwrap().to_owned());
            } else if !line.starts_with('#') && !line.is_empty() {
                let name = line.split(['{', ' ']).next().unwrap();
                let known = families.iter().any(|f| {
                    name == f
                        || [f.clone() + "_bucket", f.clone() + "_sum", f.clone() + "_count", f.clone() + "_total"]
                            .contains(&name.to_owned())
                });
                assert!(known, "{line} has no # TYPE:\n{text}");
            }
        }
    }

    #[test]
    fn the_coordinator_exports_states_units_refusals_and_no_training_counters() {
        let t = Telemetry::coordinator(false);
        t.set_jobs(2, 1);
        t.observe_unit("skills", "done", Duration::from_secs(3));
        t.refusals(Api::Jobs).inc();
        t.report_progress(&mut ProgressClock::start(), &Progress { env_steps: 10, ..Default::default() });
        let text = t.encode_prometheus();
        all_typed(&text);
        let s = parse(&text);
        assert_eq!(value(&s, "metahrl_jobs", Some(("state", "queued"))), Some(2.0));
        assert_eq!(value(&s, "metahrl_jobs", Some(("state", "running"))), Some(1.0));
        assert_eq!(value(&s, "metahrl_auth_refused_total", Some(("api", "jobs"))), Some(1.0));
        assert_eq!(value(&s, "metahrl_build_info", Some(("version", env!("CARGO_PKG_VERSION")))), Some(1.0));
        let unit = s.samples.iter().find(|x| x.metric == "metahrl_unit_seconds").expect("unit histogram");
        assert_eq!(unit.labels.get("stage"), Some("skills"));
        assert!(matches!(&unit.value, prometheus_parse::Value::Histogram(b) if b.len() == 17), "{unit:?}");
        assert!(value(&s, "process_resident_memory_bytes", None).unwrap() > 0.0);
        assert!(value(&s, "process_open_fds", None).unwrap() > 0.0);
        assert!(value(&s, "process_cpu_seconds_total", None).is_some());
        assert!(value(&s, "process_max_fds", None).unwrap() > 0.0);
        let start = value(&s, "process_start_time_seconds", None).unwrap();
        let now = SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).unwrap().as_secs_f64();
        assert!(start > now - 86_400.0 * 7.0 && start <= now + 1.0, "{start} vs {now}");
        assert!(!text.contains("metahrl_env_steps"), "the learner owns env steps:\n{text}");
        assert!(!text.contains("per_second"), "no pre-computed rates:\n{text}");
    }

    #[test]
    fn the_learner_exports_training_and_pool_metrics() {
        let t = Telemetry::learner();
        let mut clock = ProgressClock::start();
        let pool = PoolStats { queue_depth: 3, actors_alive: 2, tasks_reissued: 4, policy_version_lag: 1 };
        t.report_progress(&mut clock, &Progress { env_steps: 100, pool: Some(pool), ..Default::default() });
        let pool = PoolStats { tasks_reissued: 5, ..pool };
        t.report_progress(&mut clock, &Progress { env_steps: 250, pool: Some(pool), ..Default::default() });
        t.refusals(Api::Actors).inc_by(2);
        let text = t.encode_prometheus();
        all_typed(&text);
        let s = parse(&text);
        assert_eq!(value(&s, "metahrl_env_steps_total", None), Some(250.0));
        assert_eq!(value(&s, "metahrl_tasks_reissued_total", None), Some(5.0));
        assert_eq!(value(&s, "metahrl_actors_alive", None), Some(2.0));
        assert_eq!(value(&s, "metahrl_task_queue_depth", None), Some(3.0));
        assert_eq!(value(&s, "metahrl_policy_version_lag", None), Some(1.0));
        assert_eq!(value(&s, "metahrl_auth_refused_total", Some(("api", "actors"))), Some(2.0));
        assert_eq!(value(&s, "metahrl_auth_refused_total", Some(("api", "learner"))), Some(0.0));
        assert!(text.contains("metahrl_update_seconds_count 2\n"), "{text}");
        assert!(!text.contains("metahrl_jobs"), "the coordinator owns job states:\n{text}");
        let om = t.encode_openmetrics();
        assert!(om.ends_with("# EOF\n") && om.contains("# TYPE metahrl_env_steps counter\n"), "{om}");
    }

    #[test]
    fn scrape_hooks_run_before_encoding() {
        let t = Telemetry::learner();
        let actors = t.refusals(Api::Actors);
        let kept_elsewhere = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let k = kept_elsewhere.clone();
        t.on_scrape(move |_| {
            actors
                .inner()
                .fetch_max(k.load(std::sync::atomic::Ordering::Relaxed), std::sync::atomic::Ordering::Relaxed);
        });
        kept_elsewhere.store(7, std::sync::atomic::Ordering::Relaxed);
        let s = parse(&t.encode_prometheus());
        assert_eq!(value(&s, "metahrl_auth_refused_total", Some(("api", "actors"))), Some(7.0));
    }

    async fn request(addr: std::net::SocketAddr, head: &str) -> String {
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        s.write_all(head.as_bytes()).await.unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).await.unwrap();
        out
    }

    #[tokio::test]
    async fn the_endpoint_answers_get_head_healthz_and_404() {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let t = Arc::new(Telemetry::coordinator(false));
        t.set_jobs(1, 0);
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve_metrics(listener, t, async move {
            let _ = rx.await;
        }));

        let get = request(addr, "GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n").await;
        let (head, body) = get.split_once("\r\n\r\n").unwrap();
        assert!(
            head.starts_with("HTTP/1.1 200 OK") && head.contains("Content-Type: text/plain; version=0.0.4"),
            "{head}"
        );
        assert!(head.contains(&format!("Content-Length: {}", body.len())), "{head}");
        all_typed(body);
        assert_eq!(value(&parse(body), "metahrl_jobs", Some(("state", "queued"))), Some(1.0));

        let head = request(addr, "HEAD /metrics HTTP/1.1\r\nHost: x\r\n\r\n").await;
        assert!(head.starts_with("HTTP/1.1 200 OK") && head.ends_with("\r\n\r\n"), "headers only: {head}");
        assert!(!head.contains("Content-Length: 0\r\n"), "{head}");

        let om =
            request(addr, "GET /metrics HTTP/1.1\r\nAccept: application/openmetrics-text;version=1.0.0\r\n\r\n").await;
        assert!(om.contains("Content-Type: application/openmetrics-text") && om.ends_with("# EOF\n"), "{om}");

        let health = request(addr, "GET /healthz HTTP/1.1\r\n\r\n").await;
        assert!(health.starts_with("HTTP/1.1 200 OK") && health.ends_with("\r\n\r\nok\n"), "{health}");
        assert!(request(addr, "GET /other HTTP/1.1\r\n\r\n").await.starts_with("HTTP/1.1 404"));
        assert!(request(addr, "POST /metrics HTTP/1.1\r\n\r\n").await.starts_with("HTTP/1.1 405"));
        let _ = tx.send(());
        server.await.unwrap();
    }
}
