//! `metahrl job` against an in-process coordinator on 127.0.0.1:0 that trains the tiny job
//! (examples/tiny.json) with MuJoCo in this process: `submit` prints the id alone, `watch`
//! follows it to `succeeded` (exit 0) while WatchJob sends a few hundred messages at most and
//! ends on GetJob's state, `results` prints the tables, `fetch` copies the job directory byte for
//! byte over FetchJobFiles, whose bad input is refused naming the field; a cancelled job's
//! watch exits 3, a wrong token 2.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;

use metahrl_proto::pb;
use metahrl_proto::pb::coordinator_client::CoordinatorClient;
use metahrl_trainer::{AntTrainer, LocalSampler};
use tonic::Code;

const TOKEN: &str = "job-client-token";

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// `metahrl job ARGS` in `cwd` (so that no deploy/metahrl.env of the checkout is read), with
/// only the environment given.
fn job(cwd: &Path, args: &[&str], env: &[(&str, &str)]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_metahrl"))
        .arg("job")
        .args(args)
        .current_dir(cwd)
        .env_remove("METAHRL_ADDR")
        .env_remove("METAHRL_TOKEN")
        .envs(env.iter().copied())
        .output()
        .expect("metahrl starts")
}

async fn job_async(cwd: &Path, args: &[&str], env: &[(&str, &str)]) -> Output {
    let (cwd, args, env): (PathBuf, Vec<String>, Vec<(String, String)>) = (
        cwd.to_owned(),
        args.iter().map(|s| s.to_string()).collect(),
        env.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect(),
    );
    tokio::task::spawn_blocking(move || {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let env: Vec<(&str, &str)> = env.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
        job(&cwd, &args, &env)
    })
    .await
    .expect("the client's thread does not panic")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn authed<T>(message: T) -> tonic::Request<T> {
    let mut r = tonic::Request::new(message);
    r.metadata_mut().insert("authorization", format!("Bearer {TOKEN}").parse().expect("ASCII"));
    r
}

/// Every regular file under `root`, by path relative to it.
fn tree(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let entry = entry.unwrap();
            let kind = entry.file_type().unwrap();
            if kind.is_dir() {
                walk(root, &entry.path(), out);
            } else if kind.is_file() {
                let rel = entry.path().strip_prefix(root).unwrap().to_owned();
                out.insert(rel, std::fs::read(entry.path()).unwrap());
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(root, root, &mut out);
    out
}

async fn scrape(addr: SocketAddr) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n").await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    out
}

/// A coordinator in this process on 127.0.0.1:0 that trains with MuJoCo on 2 threads.
struct Stack {
    addr: SocketAddr,
    metrics_addr: SocketAddr,
    data: PathBuf,
    stop: tokio::sync::oneshot::Sender<()>,
    server: tokio::task::JoinHandle<Result<(), metahrl_coordinator::CoordinatorError>>,
}

impl Stack {
    async fn start(data: PathBuf) -> (Stack, CoordinatorClient<tonic::transport::Channel>) {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let metrics = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let (addr, metrics_addr) = (listener.local_addr().unwrap(), metrics.local_addr().unwrap());
        let config = metahrl_coordinator::CoordinatorConfig {
            listen: addr,
            metrics_listen: Some(metrics_addr),
            data_dir: data.clone(),
            token: Some(TOKEN.into()),
            trains_here: true,
            ..Default::default()
        };
        let trainer = AntTrainer::new(LocalSampler::new(2), data.join("scratch"));
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server =
            tokio::spawn(metahrl_coordinator::run(config, listener, Some(metrics), trainer, None, async move {
                let _ = stopped.await;
            }));
        let url = format!("http://{addr}");
        let client = loop {
            if let Ok(c) = CoordinatorClient::connect(url.clone()).await {
                break c;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        };
        (Stack { addr, metrics_addr, data, stop, server }, client)
    }

    async fn stop(self) {
        let _ = self.stop.send(());
        tokio::time::timeout(Duration::from_secs(60), self.server).await.expect("the server stops").unwrap().unwrap();
    }
}

/// Every WatchJob message of job `id` until it ends: how many, their encoded bytes, the last.
async fn count_watch(
    mut client: CoordinatorClient<tonic::transport::Channel>,
    id: String,
) -> (usize, usize, pb::JobProgress) {
    use prost::Message as _;
    let mut stream = client.watch_job(authed(pb::WatchJobRequest { job_id: id })).await.unwrap().into_inner();
    let (mut n, mut bytes, mut last) = (0usize, 0usize, None);
    while let Some(m) = stream.message().await.unwrap() {
        n += 1;
        bytes += m.encoded_len();
        assert!(m.metrics.is_empty(), "WatchJob messages carry latest_metrics only");
        last = Some(m);
    }
    (n, bytes, last.expect("at least one message"))
}

/// Steps the job recorded (distinct unit and iteration of metrics.csv): one WatchJob message
/// each, before WatchJob sent only what changed.
fn recorded_steps(job_dir: &Path) -> usize {
    std::fs::read_to_string(job_dir.join("metrics.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.splitn(5, ',').take(4).collect::<Vec<_>>().join(","))
        .collect::<std::collections::BTreeSet<_>>()
        .len()
}

/// The job the WatchJob firehose was measured on (deploy/tiny-job.json: 2,182 messages, 3.9 MB
/// in 3.5 minutes) sends a few hundred messages now, and ends on GetJob's state.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_deploy_tiny_jobs_watch_is_a_few_hundred_messages() {
    let tmp = tempfile::tempdir().unwrap();
    let (stack, mut client) = Stack::start(tmp.path().join("data")).await;
    let url = format!("http://{}", stack.addr);
    let tiny = repo().join("deploy/tiny-job.json");
    let out = job_async(tmp.path(), &["submit", tiny.to_str().unwrap(), "--addr", &url, "--token", TOKEN], &[]).await;
    assert!(out.status.success(), "submit: {}", text(&out.stderr));
    let id = text(&out.stdout).trim().to_owned();
    let (n, bytes, last) = tokio::time::timeout(Duration::from_secs(1800), count_watch(client.clone(), id.clone()))
        .await
        .expect("the job ends within 30 minutes");
    let got = client.get_job(authed(pb::GetJobRequest { job_id: id.clone() })).await.unwrap().into_inner();
    let p = got.progress.clone().unwrap();
    assert_eq!(got.status, "succeeded", "{}", got.error);
    assert_eq!((last.status.as_str(), last.units_done, last.units_total), ("succeeded", p.units_done, p.units_total));
    assert_eq!(last.env_steps, p.env_steps);
    let steps = recorded_steps(&stack.data.join("jobs").join(&id));
    eprintln!("WatchJob of deploy/tiny-job.json: {n} messages, {bytes} bytes; the job recorded {steps} steps");
    assert!(n <= 400, "{n} WatchJob messages for the tiny job ({steps} recorded steps)");
    stack.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submit_watch_results_fetch_the_tiny_job() {
    let tmp = tempfile::tempdir().unwrap();
    let (stack, mut client) = Stack::start(tmp.path().join("data")).await;
    let (data, metrics_addr) = (stack.data.clone(), stack.metrics_addr);
    let url = format!("http://{}", stack.addr);
    let cwd = tmp.path();
    let with_token = [("METAHRL_ADDR", url.as_str()), ("METAHRL_TOKEN", TOKEN)];

    // submit: the id alone on stdout.
    let tiny = repo().join("examples/tiny.json");
    let out = job_async(cwd, &["submit", tiny.to_str().unwrap()], &with_token).await;
    assert!(out.status.success(), "submit: {}", text(&out.stderr));
    let id = text(&out.stdout).trim().to_owned();
    assert_eq!(text(&out.stdout), format!("{id}\n"));
    assert!(id.starts_with("job-"), "{id}");

    // A second job waits behind the first: cancelled at once, its watch exits 3.
    let out = job_async(cwd, &["submit", "quick"], &with_token).await;
    assert!(out.status.success(), "submit quick: {}", text(&out.stderr));
    let queued = text(&out.stdout).trim().to_owned();
    let out = job_async(cwd, &["cancel", &queued], &with_token).await;
    assert_eq!(text(&out.stdout), format!("{queued} cancelled\n"), "{}", text(&out.stderr));
    let out = job_async(cwd, &["watch", &queued], &with_token).await;
    assert_eq!(out.status.code(), Some(3), "{}{}", text(&out.stdout), text(&out.stderr));

    // A wrong token: exit 2, saying why.
    let out = job_async(cwd, &["list", "--addr", &url, "--token", "wrong"], &[]).await;
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out.stderr).contains("Unauthenticated"), "{}", text(&out.stderr));

    // Every WatchJob message of the run, counted beside the client's watch.
    let counted = tokio::spawn(count_watch(client.clone(), id.clone()));
    // The running job's units on /metrics.
    let gauge = format!("metahrl_job_units_done{{job_id=\"{id}\"}}");
    let mut seen_gauge = false;
    for _ in 0..600 {
        if scrape(metrics_addr).await.contains(&gauge) {
            seen_gauge = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(seen_gauge, "{gauge} while the job runs");

    // watch, the token from an env file: lines on a non-terminal stdout, exit 0.
    let env_file = tmp.path().join("metahrl.env");
    std::fs::write(&env_file, format!("# the job API\nMETAHRL_TOKEN={TOKEN}\n")).unwrap();
    let watch = tokio::time::timeout(
        Duration::from_secs(1200),
        job_async(cwd, &["watch", &id, "--addr", &url, "--env-file", env_file.to_str().unwrap()], &[]),
    )
    .await
    .expect("the tiny job ends within 20 minutes");
    let lines = text(&watch.stdout);
    assert_eq!(watch.status.code(), Some(0), "{lines}{}", text(&watch.stderr));
    let last_line = lines.lines().last().expect("progress lines");
    let (n, bytes, last) = counted.await.unwrap();
    let got = client.get_job(authed(pb::GetJobRequest { job_id: id.clone() })).await.unwrap().into_inner();
    let p = got.progress.clone().unwrap();
    assert_eq!((last.status.as_str(), last.units_done, last.units_total), ("succeeded", p.units_done, p.units_total));
    assert_eq!((got.status.as_str(), p.units_done), ("succeeded", p.units_total));
    let head = format!("succeeded units={0}/{0} env_steps={1}", p.units_total, p.env_steps);
    assert!(last_line.starts_with(&head), "{last_line:?}, expected {head:?}");
    let steps = recorded_steps(&data.join("jobs").join(&id));
    eprintln!(
        "WatchJob of {id}: {n} messages, {bytes} bytes; the job recorded {steps} steps (one message each before); \
         the client printed {} lines",
        lines.lines().count()
    );
    assert!(n <= 300, "{n} WatchJob messages for the tiny job");
    assert!(n >= 2 && lines.lines().count() >= 2, "a start and an end at least");

    // results: the tables as text, and the message as JSON with the same digest.
    let results = client.get_results(authed(pb::GetResultsRequest { job_id: id.clone() })).await.unwrap().into_inner();
    assert_eq!(results.results_digest.len(), 64);
    let out = job_async(cwd, &["results", &id], &with_token).await;
    let shown = text(&out.stdout);
    assert!(out.status.success(), "{}", text(&out.stderr));
    for part in ["Table 1", "Figure 2", "Table 2", results.results_digest.as_str(), "asymmetric_ankles", "low_friction"]
    {
        assert!(shown.contains(part), "{part} in:\n{shown}");
    }
    let out = job_async(cwd, &["results", &id, "--json"], &with_token).await;
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).expect("results --json is JSON");
    assert_eq!(json["results_digest"], results.results_digest.as_str());
    assert_eq!(json["table2"].as_array().map(Vec::len), Some(results.table2.len()));
    assert!(json["table2"][0]["successes"].is_u64(), "zeros too: {json}");

    // fetch: the job directory, byte for byte, into DIR/ID.
    let into = tmp.path().join("fetched");
    let out = job_async(cwd, &["fetch", &id, into.to_str().unwrap()], &with_token).await;
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(text(&out.stdout), format!("{}\n", into.join(&id).display()));
    let original = tree(&data.join("jobs").join(&id));
    let fetched = tree(&into.join(&id));
    assert!(original.contains_key(Path::new("report.md")) && original.len() > 10, "{:?}", original.keys());
    assert_eq!(fetched.keys().collect::<Vec<_>>(), original.keys().collect::<Vec<_>>());
    for (path, bytes) in &original {
        assert!(fetched[path] == *bytes, "{} differs", path.display());
    }
    // One file only.
    let one = tmp.path().join("one");
    let out = job_async(cwd, &["fetch", &id, one.to_str().unwrap(), "--path", "report.md"], &with_token).await;
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(tree(&one.join(&id)).keys().collect::<Vec<_>>(), vec![Path::new("report.md")]);

    // Bad FetchJobFiles input, refused naming the field.
    let fetch = |job_id: &str, path: &str| {
        let mut c = client.clone();
        let req = authed(pb::FetchJobFilesRequest { job_id: job_id.into(), path: path.into() });
        async move { c.fetch_job_files(req).await.map(|_| ()) }
    };
    for (job_id, path, code, field) in [
        ("", "", Code::InvalidArgument, "job_id:"),
        ("../jobs", "", Code::InvalidArgument, "job_id:"),
        ("job-999999", "", Code::NotFound, ""),
        (id.as_str(), "../../coordinator.redb", Code::InvalidArgument, "path:"),
        (id.as_str(), "/etc/passwd", Code::InvalidArgument, "path:"),
        (id.as_str(), "no/such/file", Code::NotFound, "path:"),
    ] {
        let status = fetch(job_id, path).await.expect_err("refused");
        assert_eq!(status.code(), code, "{job_id:?} {path:?}: {status:?}");
        assert!(status.message().starts_with(field), "{job_id:?} {path:?}: {}", status.message());
    }

    // list: both jobs.
    let out = job_async(cwd, &["list"], &with_token).await;
    let listed = text(&out.stdout);
    assert!(listed.lines().any(|l| l.starts_with(&format!("{id}\tsucceeded\t"))), "{listed}");
    assert!(listed.lines().any(|l| l.starts_with(&format!("{queued}\tcancelled\t"))), "{listed}");

    // The job no longer runs: its units' series are gone.
    let mut gone = false;
    for _ in 0..100 {
        if !scrape(metrics_addr).await.contains(&gauge) {
            gone = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(gone, "{gauge} after the job ended");

    drop(client);
    stack.stop().await;
}
