//! The product end to end, as processes: `metahrl coordinator`, `metahrl learner` and two
//! `metahrl actor`s on ephemeral loopback ports, driven with the installed grpcurl the way a
//! user drives them. The reference for every result is `metahrl run` (the embedded pipeline)
//! on the same job file: distributed and embedded must agree bit for bit, also when the
//! coordinator and the learner are SIGKILLed mid-job and restarted, and with two learners
//! sharing the job's units, one of them SIGKILLed mid-unit.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

const TOKEN: &str = "e2e-job-token";
const ACTOR_TOKEN: &str = "e2e-actor-token";

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn metahrl() -> &'static str {
    env!("CARGO_BIN_EXE_metahrl")
}

/// grpcurl, or `None` where `scripts/setup.sh` never ran. Where setup ran (it installs MuJoCo
/// and grpcurl together) a missing grpcurl is a failure, not a skip.
fn grpcurl() -> Option<PathBuf> {
    let bin = repo().join(".tools/bin/grpcurl");
    if bin.exists() {
        return Some(bin);
    }
    assert!(!repo().join(".mujoco/lib").exists(), "setup ran but {} is missing", bin.display());
    eprintln!("SKIPPED: grpcurl not installed and setup never ran (run scripts/setup.sh)");
    None
}

/// Ports for children to bind a moment later: free now, distinct from each other and from every
/// port this test binary handed out before. A port that `bind(0)` returned and that was dropped
/// can come back from the next `bind(0)` before its child has bound it (one run gave a learner's
/// actor port to the other learner too), and the tests here run side by side.
fn free_ports<const N: usize>() -> [u16; N] {
    static HANDED_OUT: Mutex<BTreeSet<u16>> = Mutex::new(BTreeSet::new());
    let mut handed_out = HANDED_OUT.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    // Held until all N are chosen, so the kernel cannot return one of them twice.
    let mut held = Vec::new();
    let mut ports = [0; N];
    for port in &mut ports {
        loop {
            let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
            let p = listener.local_addr().unwrap().port();
            held.push(listener);
            if handed_out.insert(p) {
                *port = p;
                break;
            }
        }
    }
    ports
}

/// A child process that is killed when the test lets go of it.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Proc {
    fn sigkill(mut self) {
        self.0.kill().expect("SIGKILL the child");
        self.0.wait().expect("reap the child");
    }
}

fn spawn(args: &[&str], log: &Path) -> Proc {
    let out = std::fs::File::create(log).unwrap();
    let child = Command::new(metahrl())
        .args(args)
        .env("METAHRL_TOKEN", TOKEN)
        .env("METAHRL_ACTOR_TOKEN", ACTOR_TOKEN)
        .env("RUST_LOG", "info")
        .stdin(Stdio::null())
        .stdout(out.try_clone().unwrap())
        .stderr(out)
        .spawn()
        .expect("metahrl starts");
    Proc(child)
}

struct Cluster {
    dir: PathBuf,
    api: String,
    learner_port: u16,
    actor_port: u16,
    coordinator: Option<Proc>,
    learner: Option<Proc>,
    _actors: Vec<Proc>,
}

impl Cluster {
    fn start(dir: &Path) -> Cluster {
        let [api_port, learner_port, actor_port] = free_ports();
        let mut c = Cluster {
            dir: dir.to_path_buf(),
            api: format!("127.0.0.1:{api_port}"),
            learner_port,
            actor_port,
            coordinator: None,
            learner: None,
            _actors: Vec::new(),
        };
        c.start_learner();
        c.start_coordinator();
        let pool = format!("http://127.0.0.1:{}", c.actor_port);
        for i in 0..2 {
            let name = format!("actor-{i}");
            let log = dir.join(format!("{name}.log"));
            c._actors.push(spawn(&["actor", "--learner", &pool, "--threads", "1", "--name", &name], &log));
        }
        c.wait_for_api();
        c
    }

    fn start_learner(&mut self) {
        let n = std::fs::read_dir(&self.dir).unwrap().count();
        let (listen, actors) = (format!("127.0.0.1:{}", self.learner_port), format!("127.0.0.1:{}", self.actor_port));
        let scratch = self.dir.join("learner");
        let log = self.dir.join(format!("learner-{n}.log"));
        let args = ["learner", "--listen", &listen, "--actor-listen", &actors, "--data-dir", scratch.to_str().unwrap()];
        self.learner = Some(spawn(&args, &log));
    }

    fn start_coordinator(&mut self) {
        let n = std::fs::read_dir(&self.dir).unwrap().count();
        let learner = format!("http://127.0.0.1:{}", self.learner_port);
        let data = self.dir.join("coordinator");
        let log = self.dir.join(format!("coordinator-{n}.log"));
        let args = ["coordinator", "--listen", &self.api, "--data-dir", data.to_str().unwrap(), "--learner", &learner];
        self.coordinator = Some(spawn(&args, &log));
    }

    fn wait_for_api(&self) {
        let deadline = Instant::now() + Duration::from_secs(30);
        while std::net::TcpStream::connect(&self.api).is_err() {
            assert!(Instant::now() < deadline, "the coordinator never listened on {}", self.api);
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn grpcurl(&self, bin: &Path, token: Option<&str>, method: &str, body: &str) -> (bool, String, String) {
        let mut cmd = Command::new(bin);
        cmd.arg("-plaintext");
        if let Some(t) = token {
            cmd.arg("-H").arg(format!("authorization: Bearer {t}"));
        }
        if !body.is_empty() {
            cmd.arg("-d").arg("@");
        }
        cmd.arg(&self.api);
        if !method.is_empty() {
            cmd.arg(method);
        }
        let mut child =
            cmd.stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("grpcurl runs");
        {
            use std::io::Write as _;
            let mut stdin = child.stdin.take().expect("stdin was piped");
            stdin.write_all(body.as_bytes()).unwrap();
        }
        let out = child.wait_with_output().unwrap();
        let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
        (out.status.success(), text(&out.stdout), text(&out.stderr))
    }

    fn call(&self, bin: &Path, method: &str, body: &str) -> serde_json::Value {
        let (ok, out, err) = self.grpcurl(bin, Some(TOKEN), method, body);
        assert!(ok, "{method} failed: {err}");
        serde_json::from_str(&out).unwrap_or_else(|e| panic!("{method} printed {out:?}: {e}"))
    }

    fn job(&self, bin: &Path, id: &str) -> serde_json::Value {
        self.call(bin, "metahrl.v1.Coordinator/GetJob", &format!(r#"{{"job_id": "{id}"}}"#))
    }

    /// Polls the job until `done` holds for it; panics after `timeout`.
    fn wait(
        &self,
        bin: &Path,
        id: &str,
        timeout: Duration,
        done: impl Fn(&serde_json::Value) -> bool,
    ) -> serde_json::Value {
        let deadline = Instant::now() + timeout;
        loop {
            let job = self.job(bin, id);
            if done(&job) {
                return job;
            }
            let status = job["status"].as_str().unwrap_or_default().to_owned();
            assert!(status == "queued" || status == "running", "job ended early: {job}\n{}", self.log_tails());
            assert!(Instant::now() < deadline, "timed out; last state {job}\n{}", self.log_tails());
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// The last lines of every process's log, for a failure message: the cluster's directory
    /// goes with the test, and a stall must be readable from CI's output alone.
    fn log_tails(&self) -> String {
        let mut logs: Vec<PathBuf> = std::fs::read_dir(&self.dir)
            .map(|d| {
                d.filter_map(|e| Some(e.ok()?.path())).filter(|p| p.extension().is_some_and(|x| x == "log")).collect()
            })
            .unwrap_or_default();
        logs.sort();
        let mut out = String::new();
        for path in logs {
            let text = std::fs::read_to_string(&path).unwrap_or_default();
            let lines: Vec<&str> = text.lines().collect();
            out += &format!("--- {} (last 25 of {} lines)\n", path.display(), lines.len());
            for l in &lines[lines.len().saturating_sub(25)..] {
                out += l;
                out.push('\n');
            }
        }
        out
    }
}

/// The embedded run's digest of the same job file, `units` units at once.
fn embedded_digest(job: &Path, dir: &Path, units: u32) -> String {
    let units = units.to_string();
    let (job, data_dir) = (job.to_str().unwrap(), dir.to_str().unwrap());
    let out = Command::new(metahrl())
        .args(["run", "--job", job, "--data-dir", data_dir, "--threads", "2", "--concurrent-units", &units])
        .output()
        .expect("metahrl run starts");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "metahrl run failed: {stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let line = stdout.lines().find_map(|l| l.strip_prefix("results_digest: ")).expect("run prints the digest");
    assert_eq!(line.len(), 64, "{line}");
    check_tensorboard(&dir.join("jobs/job-000001/tensorboard"));
    line.to_owned()
}

/// The run's event files through TensorBoard's own reader, where `.venv-tb` exists
/// (`scripts/setup_tensorboard.sh`; the Rust reader checks them in every run).
fn check_tensorboard(dir: &Path) {
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv-tb/bin/python");
    if !python.exists() {
        eprintln!("check_tensorboard: no .venv-tb, TensorBoard's reader not run");
        return;
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/check_tensorboard.py");
    let out = Command::new(python).arg(script).arg(dir).output().expect("python starts");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.lines().any(|l| l.contains("skills/+x/") && l.contains("charts/episodic_return")), "{stdout}");
}

/// `metahrl meta-test` and `metahrl render --master-dir` on the files a finished run left in
/// `dir`: they load them, run, and refuse bad arguments by name.
fn check_diagnosis_tools(job: &Path, dir: &Path) {
    let policies = dir.join("jobs/job-000001/policies");
    let meta_test = |extra: &[&str]| {
        let policy = policies.join("skills/px__pretrained.safetensors");
        let mut args = vec!["meta-test", "--job", job.to_str().unwrap(), "--policy", policy.to_str().unwrap()];
        args.extend_from_slice(extra);
        Command::new(metahrl()).args(&args).output().expect("metahrl meta-test starts")
    };
    let out = meta_test(&["--skill=+x", "--preset", "asymmetric_ankles", "--lr", "0.1"]);
    assert!(out.status.success(), "meta-test: {}", String::from_utf8_lossy(&out.stderr));
    let line: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
    // tiny.json: 2 updates, then 4 evaluation episodes.
    assert_eq!(line["outcome"]["reward_after_update"].as_array().map(Vec::len), Some(3), "{line}");
    assert_eq!(line["outcome"]["eval_episodes"], 4, "{line}");
    assert_eq!(line["lr"], 0.1, "{line}");
    assert!(line.get("walk").is_none(), "no walk unless asked: {line}");
    // How the fine-tuned policy walks (a return alone can hide a skill that stands still): the
    // same outcome, and a pure function of the seed like the rest.
    let walk_args = ["--skill=+x", "--preset", "asymmetric_ankles", "--lr", "0.1", "--walk-episodes", "3"];
    let out = meta_test(&walk_args);
    assert!(out.status.success(), "meta-test --walk-episodes: {}", String::from_utf8_lossy(&out.stderr));
    let walked: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
    assert_eq!(walked["outcome"], line["outcome"], "the walk does not change the meta-test");
    let walk = &walked["walk"];
    assert_eq!(walk["episodes"], 3, "{walked}");
    assert!(walk["forward_velocity_m_s"].as_f64().is_some_and(f64::is_finite), "{walked}");
    assert!(walk["perp_velocity_m_s"].as_f64().is_some_and(|v| v.is_finite() && v >= 0.0), "{walked}");
    let length = walk["episode_length_mean"].as_f64().unwrap();
    assert!(length > 0.0 && length <= 50.0, "tiny.json's skill episodes are 50 steps: {walked}");
    assert_eq!(meta_test(&walk_args).stdout, out.stdout, "the same seed, the same line");
    let out = meta_test(&["--skill=+x", "--preset", "asymmetric_ankles", "--walk-episodes", "0"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--walk-episodes"));
    let out = meta_test(&["--skill=+z", "--preset", "asymmetric_ankles"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--skill"));
    let out = meta_test(&["--skill=+x", "--preset", "moon"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--preset"));
    // Your own robot, inline: named in the output with its values.
    let mine = r#"{"name": "my_robot", "friction": [0.6, 0.2], "torso_scale": 0.9, "ankle_scale": [1, 1, 1, 0.5]}"#;
    let out = meta_test(&["--skill=+x", "--config", mine]);
    assert!(out.status.success(), "meta-test --config: {}", String::from_utf8_lossy(&out.stderr));
    let line: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
    assert_eq!(line["preset"], "my_robot", "{line}");
    assert_eq!(line["config"]["ankle_scale"], serde_json::json!([1.0, 1.0, 1.0, 0.5]), "{line}");
    let out = meta_test(&["--skill=+x", "--config", &mine.replace("0.9", "-0.9")]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("torso_scale"));
    let out = meta_test(&["--skill=+x"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--config"));

    let out = Command::new(metahrl())
        .args(["episodes", "--policy", policies.join("skills/py__maml_second_order.safetensors").to_str().unwrap()])
        .args(["--skill=+y", "--episodes", "6", "--steps", "40", "--walk"])
        .output()
        .expect("metahrl episodes starts");
    assert!(out.status.success(), "episodes: {}", String::from_utf8_lossy(&out.stderr));
    let line: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
    assert_eq!(line["walk"]["episodes"], 6, "{line}");
    assert!(line["walk"]["forward_velocity_m_s"].as_f64().is_some_and(f64::is_finite), "{line}");
    let ends: u64 = line["ends"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
    assert_eq!(ends, 6, "every episode ends one way: {line}");
    assert!(line["mean_episode_steps"].as_f64().unwrap() <= 40.0, "{line}");

    let master = policies.join("master/low_friction__maml_second_order");
    let png = dir.join("maze.png");
    let out = Command::new(metahrl())
        .args(["render", "--master-dir", master.to_str().unwrap(), "--preset", "low_friction"])
        .args(["--steps", "200", "--skill-horizon", "50", "--episodes", "3", "--maze-out", png.to_str().unwrap()])
        .output()
        .expect("metahrl render starts");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "render: {stdout}{}", String::from_utf8_lossy(&out.stderr));
    let drawn: Vec<PathBuf> =
        ["maze-success.png", "maze-failure.png"].iter().map(|f| dir.join(f)).filter(|p| p.exists()).collect();
    assert!(!drawn.is_empty() && stdout.contains("episodes reached the goal"), "{stdout}");
    for p in drawn {
        assert!(std::fs::read(&p).unwrap().starts_with(b"\x89PNG"), "{}", p.display());
    }
    // The same skills sequenced by the oracle: every decision names a skill, files say so.
    let out = Command::new(metahrl())
        .args(["render", "--master-dir", master.to_str().unwrap(), "--preset", "low_friction", "--oracle"])
        .args(["--steps", "100", "--skill-horizon", "25", "--episodes", "1", "--maze-out", png.to_str().unwrap()])
        .output()
        .expect("metahrl render starts");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && stdout.contains("maze-oracle-"), "oracle: {stdout}");
    // An episode of a trained skill, filmed: an animated PNG of several frames.
    let video = dir.join("px.png");
    let out = Command::new(metahrl())
        .args(["render", "--video", video.to_str().unwrap(), "--skill=+x", "--policy"])
        .arg(policies.join("skills/px__maml_second_order.safetensors"))
        .args(["--steps", "40", "--every", "10", "--width", "64", "--height", "48"])
        .output()
        .expect("metahrl render starts");
    assert!(out.status.success(), "render --video: {}", String::from_utf8_lossy(&out.stderr));
    let apng = std::fs::read(&video).unwrap();
    let frames = apng.windows(4).filter(|w| w == b"fcTL").count();
    assert!(apng.starts_with(b"\x89PNG") && apng.windows(4).any(|w| w == b"acTL") && frames >= 2, "{frames} frames");
    // A user's maze setting: its hierarchy, drawn in its own configuration.
    let sticky = r#"{"name": "sticky_x", "friction": [0.8, 0.1], "torso_scale": 1.0, "ankle_scale": [1, 1, 1, 1], "ctrl_range": 40}"#;
    let out = Command::new(metahrl())
        .args(["render", "--master-dir", policies.join("master/sticky_x__maml_second_order").to_str().unwrap()])
        .args(["--config", sticky, "--steps", "100", "--skill-horizon", "50", "--episodes", "1"])
        .args(["--maze-out", dir.join("sticky.png").to_str().unwrap()])
        .output()
        .expect("metahrl render starts");
    assert!(out.status.success(), "render --config: {}", String::from_utf8_lossy(&out.stderr));
    let missing = Command::new(metahrl())
        .args(["render", "--master-dir", dir.join("nowhere").to_str().unwrap(), "--preset", "low_friction"])
        .output()
        .unwrap();
    assert!(!missing.status.success() && String::from_utf8_lossy(&missing.stderr).contains("nowhere"));
}

fn field<'a>(v: &'a serde_json::Value, path: &[&str]) -> &'a serde_json::Value {
    path.iter().fold(v, |v, k| &v[*k])
}

fn number(v: &serde_json::Value) -> u64 {
    // proto3 JSON writes 64-bit integers as strings and leaves zero values out.
    match v {
        serde_json::Value::String(s) => s.parse().unwrap(),
        serde_json::Value::Number(n) => n.as_u64().unwrap(),
        _ => 0,
    }
}

#[test]
fn distributed_job_through_grpcurl_equals_the_embedded_run() {
    let Some(bin) = grpcurl() else { return };
    let tmp = tempfile::tempdir().unwrap();
    // tiny.json with a user's own configuration beside the preset in each table:
    // the same job file runs embedded and is the body submitted through grpcurl.
    let mut job: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(repo().join("examples/tiny.json")).unwrap()).unwrap();
    job["spec"]["table1_presets"] = serde_json::json!(["asymmetric_ankles", {
        "name": "short_ankle", "friction": [0.6, 0.2], "torso_scale": 0.9, "ankle_scale": [1, 1, 1, 0.5]
    }]);
    job["spec"]["table2_presets"] = serde_json::json!([{
        "name": "sticky_x", "friction": [0.8, 0.1], "torso_scale": 1.0, "ankle_scale": [1, 1, 1, 1], "ctrl_range": 40
    }, "low_friction"]);
    let job_file = tmp.path().join("mixed.json");
    std::fs::write(&job_file, serde_json::to_string_pretty(&job).unwrap()).unwrap();
    // One unit at a time, in plan order; the cluster runs two at once (the default).
    let reference = embedded_digest(&job_file, &tmp.path().join("embedded"), 1);
    check_diagnosis_tools(&job_file, &tmp.path().join("embedded"));

    let cluster_dir = tmp.path().join("cluster");
    std::fs::create_dir_all(&cluster_dir).unwrap();
    let c = Cluster::start(&cluster_dir);

    let (ok, services, err) = c.grpcurl(&bin, None, "list", "");
    assert!(ok, "list: {err}");
    assert!(services.lines().any(|l| l == "metahrl.v1.Coordinator"), "{services}");
    // grpc.health.v1 without a token, through reflection and through `metahrl health`, on the
    // coordinator and the learner (compose's healthchecks are the latter).
    assert!(services.lines().any(|l| l == "grpc.health.v1.Health"), "{services}");
    let (ok, health, err) =
        c.grpcurl(&bin, None, "grpc.health.v1.Health/Check", r#"{"service": "metahrl.v1.Coordinator"}"#);
    assert!(ok && health.contains("SERVING"), "{health} {err}");
    let learner = format!("http://127.0.0.1:{}", c.learner_port);
    for (addr, service) in [(format!("http://{}", c.api), "metahrl.v1.Coordinator"), (learner, "metahrl.v1.Learner")] {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let out = Command::new(metahrl()).args(["health", "--addr", &addr, "--service", service]).output().unwrap();
            if out.status.success() {
                assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "SERVING");
                break;
            }
            assert!(Instant::now() < deadline, "{addr}: {}", String::from_utf8_lossy(&out.stderr));
            std::thread::sleep(Duration::from_millis(200));
        }
    }
    let api = format!("http://{}", c.api);
    let out = Command::new(metahrl()).args(["health", "--addr", &api, "--service", "nope"]).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("nope"), "an unknown service");

    let body = std::fs::read_to_string(&job_file).unwrap();
    let (ok, _, err) = c.grpcurl(&bin, None, "metahrl.v1.Coordinator/SubmitJob", &body);
    assert!(!ok && err.contains("Unauthenticated"), "without a token: {err}");
    let bad = body.replace(r#""meta_batch": 2"#, r#""meta_batch": -2"#);
    assert_ne!(bad, body);
    let (ok, _, err) = c.grpcurl(&bin, Some(TOKEN), "metahrl.v1.Coordinator/SubmitJob", &bad);
    assert!(!ok && err.contains("InvalidArgument") && err.contains("meta_batch"), "bad spec: {err}");
    let mut bad: serde_json::Value = serde_json::from_str(&body).unwrap();
    bad["spec"]["table1_presets"][1]["ankle_scale"][3] = serde_json::json!(0);
    let (ok, _, err) = c.grpcurl(&bin, Some(TOKEN), "metahrl.v1.Coordinator/SubmitJob", &bad.to_string());
    assert!(!ok && err.contains("InvalidArgument") && err.contains("table1_presets[1].ankle_scale[3]"), "{err}");

    let job = c.call(&bin, "metahrl.v1.Coordinator/SubmitJob", &body);
    let id = job["jobId"].as_str().expect("a job id").to_owned();
    // WatchJob streams until the job ends; grpcurl prints one JSON object per message.
    let (ok, watched, err) =
        c.grpcurl(&bin, Some(TOKEN), "metahrl.v1.Coordinator/WatchJob", &format!(r#"{{"job_id": "{id}"}}"#));
    assert!(ok, "watch: {err}");
    assert!(watched.matches("\"stage\"").count() > 5, "progress while it ran: {watched}");
    let job = c.job(&bin, &id);
    assert_eq!(job["status"], "succeeded", "{job}");

    let results = c.call(&bin, "metahrl.v1.Coordinator/GetResults", &format!(r#"{{"job_id": "{id}"}}"#));
    assert_eq!(results["table1"].as_array().map(Vec::len), Some(16), "2 configs x 4 skills x 2 inits: {results}");
    assert_eq!(results["table2"].as_array().map(Vec::len), Some(4), "{results}");
    let names: Vec<&str> =
        results["table2"].as_array().unwrap().iter().map(|r| r["setting"].as_str().unwrap()).collect();
    assert!(names.contains(&"sticky_x") && names.contains(&"low_friction"), "{names:?}");
    let sticky = results["table2"].as_array().unwrap().iter().find(|r| r["setting"] == "sticky_x").unwrap();
    assert_eq!(sticky["env"]["ctrlRange"], 40.0, "a user's configuration is named with its values: {sticky}");
    assert_eq!(results["resultsDigest"].as_str(), Some(reference.as_str()), "distributed vs embedded");
    let report = PathBuf::from(job["artifactsDir"].as_str().unwrap()).join("report.md");
    assert!(std::fs::read_to_string(&report).unwrap().contains("## Table 2"));
}

/// tiny.json with longer MAML units (20 meta-iterations of 100-step episodes, K = K' = 2),
/// checkpointed every 2 iterations and without the maze stages, so that a process killed
/// mid-job lands inside a unit and its resume goes through a checkpoint. Returns the job and
/// its file in `dir`.
fn long_units_job(dir: &Path) -> (serde_json::Value, PathBuf) {
    let mut job: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(repo().join("examples/tiny.json")).unwrap()).unwrap();
    job["spec"]["budget"]["meta_iterations"] = 20.into();
    job["spec"]["budget"]["k"] = 2.into();
    job["spec"]["budget"]["k_prime"] = 2.into();
    job["spec"]["budget"]["episode_length"] = 100.into();
    job["spec"]["budget"]["checkpoint_every"] = 2.into();
    job["spec"]["stages"] = serde_json::json!(["skills", "meta_test"]);
    job["spec"]["table2_presets"] = serde_json::json!([]);
    let job_file = dir.join("job.json");
    std::fs::write(&job_file, job.to_string()).unwrap();
    (job, job_file)
}

#[test]
fn killed_coordinator_and_learner_resume_to_the_same_results() {
    let Some(bin) = grpcurl() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let (job, job_file) = long_units_job(tmp.path());
    // Four units at once embedded; two (the default) in the cluster, through the kills.
    let reference = embedded_digest(&job_file, &tmp.path().join("embedded"), 4);

    let cluster_dir = tmp.path().join("cluster");
    std::fs::create_dir_all(&cluster_dir).unwrap();
    let mut c = Cluster::start(&cluster_dir);
    let submitted = c.call(&bin, "metahrl.v1.Coordinator/SubmitJob", &job.to_string());
    let id = submitted["jobId"].as_str().unwrap().to_owned();

    // Mid-way through a unit, past its second checkpoint.
    let at = c.wait(&bin, &id, Duration::from_secs(120), |j| number(field(j, &["progress", "iteration"])) >= 5);
    let (it, total) =
        (number(field(&at, &["progress", "iteration"])), number(field(&at, &["progress", "iterationsTotal"])));
    assert!(it < total, "the kill lands inside a unit: {at}");
    c.coordinator.take().unwrap().sigkill();
    c.start_coordinator();
    c.wait_for_api();

    // Inside a later training unit: kill the learner; the coordinator retries the unit.
    c.wait(&bin, &id, Duration::from_secs(180), |j| {
        number(field(j, &["progress", "unitIndex"])) >= 4 && number(field(j, &["progress", "iteration"])) >= 3
    });
    c.learner.take().unwrap().sigkill();
    c.start_learner();

    let done = c.wait(&bin, &id, Duration::from_secs(300), |j| j["status"] == "succeeded");
    let results = c.call(&bin, "metahrl.v1.Coordinator/GetResults", &format!(r#"{{"job_id": "{id}"}}"#));
    assert_eq!(results["resultsDigest"].as_str(), Some(reference.as_str()), "{done}");
    let logs: String =
        std::fs::read_dir(&cluster_dir).unwrap().filter_map(|e| std::fs::read_to_string(e.ok()?.path()).ok()).collect();
    assert!(logs.contains("learner unavailable"), "the coordinator saw the learner go and retried");
}

#[test]
fn two_learners_share_a_job_and_one_killed_changes_nothing() {
    let Some(bin) = grpcurl() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let (job, job_file) = long_units_job(tmp.path());
    let reference = embedded_digest(&job_file, &tmp.path().join("embedded"), 1);

    let dir = tmp.path().join("cluster");
    std::fs::create_dir_all(&dir).unwrap();
    // Both learners on one scratch directory, as replicas on one volume are.
    let scratch = dir.join("learner");
    let [l0_port, l1_port, a0_port, a1_port, api_port] = free_ports();
    let (learner_ports, actor_ports) = ([l0_port, l1_port], [a0_port, a1_port]);
    let mut learners: Vec<Option<Proc>> = (0..2)
        .map(|i| {
            let (listen, actors) = (format!("127.0.0.1:{}", learner_ports[i]), format!("127.0.0.1:{}", actor_ports[i]));
            let args =
                ["learner", "--listen", &listen, "--actor-listen", &actors, "--data-dir", scratch.to_str().unwrap()];
            Some(spawn(&args, &dir.join(format!("learner-{i}.log"))))
        })
        .collect();
    // Each actor serves both pools (comma-separated); the coordinator takes the flag twice.
    let pools = actor_ports.map(|p| format!("http://127.0.0.1:{p}")).join(",");
    let _actors: Vec<Proc> = (0..2)
        .map(|i| {
            let name = format!("actor-{i}");
            spawn(&["actor", "--learner", &pools, "--threads", "1", "--name", &name], &dir.join(format!("{name}.log")))
        })
        .collect();
    let api = format!("127.0.0.1:{api_port}");
    let data = dir.join("coordinator");
    let [l0, l1] = learner_ports.map(|p| format!("http://127.0.0.1:{p}"));
    let args =
        ["coordinator", "--listen", &api, "--data-dir", data.to_str().unwrap(), "--learner", &l0, "--learner", &l1];
    let c = Cluster {
        dir: dir.clone(),
        api: api.clone(),
        learner_port: learner_ports[0],
        actor_port: actor_ports[0],
        coordinator: Some(spawn(&args, &dir.join("coordinator.log"))),
        learner: None,
        _actors: Vec::new(),
    };
    c.wait_for_api();
    let submitted = c.call(&bin, "metahrl.v1.Coordinator/SubmitJob", &job.to_string());
    let id = submitted["jobId"].as_str().unwrap().to_owned();

    // Two units at once go to different learners; kill the second while it runs one.
    let log = |i: usize| std::fs::read_to_string(dir.join(format!("learner-{i}.log"))).unwrap_or_default();
    let running = |i: usize| {
        let l = log(i);
        l.matches("unit starts").count() > l.matches("unit done").count() + l.matches("unit ended early").count()
    };
    // Both actors must have joined both pools before the kill, or the check below that each
    // actor serves both would race the kill (an actor's reconnect backoff can outlast it).
    let actor_log = |i: usize| std::fs::read_to_string(dir.join(format!("actor-{i}.log"))).unwrap_or_default();
    let joined = |i: usize, port: u16| {
        let pool = format!("pool=127.0.0.1:{port}");
        actor_log(i).lines().any(|l| l.contains("registered") && l.contains(&pool))
    };
    let all_joined = || (0..2).all(|i| actor_ports.iter().all(|&p| joined(i, p)));
    let deadline = Instant::now() + Duration::from_secs(120);
    while !(all_joined() && running(0) && running(1)) {
        assert!(
            Instant::now() < deadline,
            "two units never ran at once with both actors in both pools:\n{}\n{}\n{}\n{}",
            log(0),
            log(1),
            actor_log(0),
            actor_log(1)
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    learners[1].take().unwrap().sigkill();

    let done = c.wait(&bin, &id, Duration::from_secs(300), |j| j["status"] == "succeeded");
    let results = c.call(&bin, "metahrl.v1.Coordinator/GetResults", &format!(r#"{{"job_id": "{id}"}}"#));
    assert_eq!(results["resultsDigest"].as_str(), Some(reference.as_str()), "{done}");
    let coordinator = std::fs::read_to_string(dir.join("coordinator.log")).unwrap();
    let down = format!("learner=127.0.0.1:{}", learner_ports[1]);
    assert!(
        coordinator.lines().any(|l| l.contains("learner unavailable") && l.contains(&down)),
        "the coordinator saw the killed learner go: {coordinator}"
    );
}

/// A user's own maze as a job field, end to end: tiny.json with a 3 x 4 grid of 3 m cells and
/// low walls, and skills trained partly from random starts, runs through every stage; the
/// resolved job keeps both; `bench maze` measures the run's hierarchy with both oracles and its
/// master; a bad grid is refused before anything runs, naming the field.
#[test]
fn a_users_maze_runs_end_to_end_and_the_maze_bench_reads_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut job: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(repo().join("examples/tiny.json")).unwrap()).unwrap();
    let grid = serde_json::json!(["1 1 1 1", "1 r 0 1", "1 1 g 1", "1 1 1 1"]);
    job["spec"]["maze"] = serde_json::json!({"layout": {"grid": grid}, "cell_size": 3.0, "wall_height": 0.5});
    job["spec"]["hyperparameters"] =
        serde_json::json!({"skill_start": {"fraction": 0.5, "heading_range": 0.5, "speed": 1.0}});
    let file = dir.path().join("my-maze.json");
    std::fs::write(&file, job.to_string()).unwrap();
    let data = dir.path().join("data");
    embedded_digest(&file, &data, 1);
    let job_dir = data.join("jobs/job-000001");
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(job_dir.join("results.json")).unwrap()).unwrap();
    assert_eq!(results["spec"]["maze"]["layout"]["grid"], grid, "the resolved job keeps the maze");
    assert_eq!(results["spec"]["maze"]["cell_size"], 3.0);
    assert_eq!(results["spec"]["hyperparameters"]["skill_start"]["fraction"], 0.5);
    assert!(results["results"]["table2"].as_array().is_some_and(|t| !t.is_empty()), "{results}");

    let out = Command::new(metahrl())
        .args(["bench", "maze", "--json", "--run", data.to_str().unwrap(), "--episodes", "3", "--threads", "2"])
        .output()
        .expect("metahrl bench maze starts");
    assert!(out.status.success(), "bench maze: {}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
    assert_eq!(report["maze"], "grid 4x4, 3 m cells, 0.5 m walls", "{report}");
    for arm in ["cell-oracle", "waypoint-oracle", "master"] {
        let cell = &report["arms"][arm]["low_friction"]["maml_second_order"];
        assert_eq!(cell["episodes"], 3, "{arm}: {report}");
        let ends: u64 = cell["ends"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
        assert_eq!(ends, 3, "every episode ends one way: {cell}");
        // r, the free cell, g: three cells on the path.
        assert_eq!(cell["furthest_cell"]["path_cells"], 3, "{cell}");
        assert_eq!(cell["skills"], "kept", "the run kept its fine-tuned skills: {cell}");
    }

    // A master trained apart from the pipeline, in a larger maze: its curve has a row per
    // update, and the directory it writes is a run whose master `bench maze` evaluates there.
    let masters = dir.path().join("masters");
    let out = Command::new(metahrl())
        .args(["bench", "master", "--json", "--run", data.to_str().unwrap(), "--out", masters.to_str().unwrap()])
        .args(["--settings", "low_friction", "--inits", "maml_second_order", "--updates", "2"])
        .args(["--episodes-per-update", "2", "--max-steps", "300", "--maze", r#"{"cell_size": 4}"#, "--threads", "2"])
        .output()
        .expect("metahrl bench master starts");
    assert!(out.status.success(), "bench master: {}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
    let cell = &report["settings"]["low_friction"]["maml_second_order"];
    let curve = cell["curve"].as_array().expect("a curve");
    assert_eq!(curve.len(), 2, "{report}");
    for row in curve {
        let s = row["success_rate"].as_f64().expect("every update ends its 2 episodes");
        assert!((0.0..=1.0).contains(&s) && row["entropy"].as_f64().unwrap() <= 4f64.ln() + 1e-6, "{row}");
    }
    assert!(cell["env_steps"].as_u64().unwrap() >= 2, "{cell}");
    let out = Command::new(metahrl())
        .args(["bench", "maze", "--json", "--run", masters.to_str().unwrap(), "--arms", "master,waypoint-oracle"])
        .args(["--episodes", "2", "--max-steps", "300", "--threads", "2"])
        .output()
        .expect("metahrl bench maze starts");
    assert!(out.status.success(), "bench maze on the masters: {}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
    assert_eq!(report["maze"], "grid 4x4, 4 m cells, 0.5 m walls", "the directory keeps the maze trained on: {report}");
    let cell = &report["arms"]["master"]["low_friction"]["maml_second_order"];
    assert_eq!((cell["episodes"].as_u64(), cell["skills"].as_str()), (Some(2), Some("kept")), "{report}");

    job["spec"]["maze"]["layout"]["grid"] = serde_json::json!(["1 1 1 1", "1 r 0 1", "1 g g 1"]);
    std::fs::write(&file, job.to_string()).unwrap();
    let out = Command::new(metahrl())
        .args(["run", "--job", file.to_str().unwrap(), "--data-dir", dir.path().join("bad").to_str().unwrap()])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("maze.layout.grid[2]") && stderr.contains("second goal"),
        "{stderr}"
    );
}
