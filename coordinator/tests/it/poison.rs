//! A poison job: one request that would take the service down. Refused at submit when its
//! cost is over the coordinator's limits; failed, not resumed, when a unit aborts the process
//! that runs it anyway; and cancellable offline on the data directory.

use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus};
use std::sync::Arc;
use std::time::Duration;

use metahrl_coordinator::Coordinator;
use metahrl_job::{
    Context, EvaluateMaster, EvaluationOutcome, MasterTraining, MetaTest, MetaTestOutcome, SkillTraining, TrainError,
    Trainer,
};
use metahrl_proto::pb;
use metahrl_proto::pb::coordinator_client::CoordinatorClient;
use tonic::Code;

use crate::common::{FakeTrainer, TestServer, authed, tiny_spec};

const TOKEN: &str = "poison";
const DIR_ENV: &str = "METAHRL_TEST_POISON_DIR";

fn with_hyper(v: serde_json::Value) -> pb::SubmitJobRequest {
    let mut m = pb::JobSpec::from(&tiny_spec(1));
    m.hyperparameters = Some(metahrl_proto::convert::json_to_struct(&v));
    pb::SubmitJobRequest { spec: Some(m), preset: String::new() }
}

/// The adversarial round's poison bodies, refused with `InvalidArgument` naming the field and
/// its bound, and nothing is created; a coordinator with a smaller memory limit says its own.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_poison_job_is_refused_at_submit_naming_the_field_and_the_limit() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let mut c = server.client().await;
    let cases = [
        (serde_json::json!({"maml": {"hidden": [100_000_000]}}), "hyperparameters.maml.hidden[0]", "at most 4096"),
        (serde_json::json!({"maml": {"hidden": vec![64; 2000]}}), "hyperparameters.maml.hidden", "at most 8"),
        (
            serde_json::json!({"skill_ppo": {"update_epochs": 1_000_000_000u64}}),
            "hyperparameters.skill_ppo.update_epochs",
            "at most 100",
        ),
        (
            serde_json::json!({"maml": {"outer_steps": 1_000_000_000_000u64}}),
            "hyperparameters.maml.outer_steps",
            "at most 100",
        ),
        // Taken and dropped without a word: the trainer sets it for each unit.
        (serde_json::json!({"maml": {"threads": 8}}), "hyperparameters.maml.threads", "--threads"),
        // Each value within its maximum; together tens of GiB.
        (
            serde_json::json!({"maml": {"hidden": [4096, 4096, 4096, 4096]}}),
            "hyperparameters.maml.hidden",
            "max_job_memory_bytes = 8589934592",
        ),
    ];
    for (patch, field, limit) in cases {
        let status = c.submit_job(authed(with_hyper(patch.clone()), TOKEN)).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{patch}: {status:?}");
        assert!(status.message().starts_with(&format!("{field}:")), "{patch}: {}", status.message());
        assert!(status.message().contains(limit), "{patch}: {}", status.message());
    }
    let list = c.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN)).await.unwrap().into_inner();
    assert!(list.jobs.is_empty(), "no job was created");
    drop(c);
    server.stop().await;

    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start_with(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN), |c| {
        c.max_job_memory_bytes = 1 << 20;
    })
    .await;
    let mut c = server.client().await;
    let req = pb::SubmitJobRequest { spec: Some(pb::JobSpec::from(&tiny_spec(1))), preset: String::new() };
    let status = c.submit_job(authed(req, TOKEN)).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(status.message().contains("max_job_memory_bytes = 1048576"), "{}", status.message());
    drop(c);
    server.stop().await;
}

/// A trainer whose every unit aborts the process, as a failed allocation does.
struct Aborting;

impl Trainer for Aborting {
    fn train_skill(&self, _: &SkillTraining, _: &mut dyn Context) -> Result<(), TrainError> {
        std::process::abort()
    }
    fn meta_test(&self, _: &MetaTest, _: &mut dyn Context) -> Result<MetaTestOutcome, TrainError> {
        std::process::abort()
    }
    fn train_master(&self, _: &MasterTraining, _: &mut dyn Context) -> Result<(), TrainError> {
        std::process::abort()
    }
    fn evaluate_master(&self, _: &EvaluateMaster, _: &mut dyn Context) -> Result<EvaluationOutcome, TrainError> {
        std::process::abort()
    }
}

/// Not a test on its own: the body of the child process. Without the variable it does nothing.
#[test]
#[ignore = "run only as the child process of a_job_that_aborts_the_process_is_failed_not_resumed_forever"]
fn aborting_child_server() {
    let Ok(dir) = std::env::var(DIR_ENV) else { return };
    let dir = PathBuf::from(dir);
    let rt = tokio::runtime::Runtime::new().expect("child runtime");
    rt.block_on(async move {
        let server = TestServer::start(&dir, Arc::new(Aborting), Some(TOKEN)).await;
        drop(server.client().await);
        let tmp = dir.join("addr.tmp");
        std::fs::write(&tmp, server.addr.to_string()).expect("write address");
        std::fs::rename(&tmp, dir.join("addr")).expect("publish address");
        std::future::pending::<()>().await;
    });
}

fn spawn_child(dir: &Path) -> std::process::Child {
    let _ = std::fs::remove_file(dir.join("addr"));
    Command::new(std::env::current_exe().expect("test binary path"))
        .args(["poison::aborting_child_server", "--exact", "--ignored", "--nocapture"])
        .env(DIR_ENV, dir)
        .spawn()
        .expect("spawn the child coordinator")
}

fn wait_with_timeout(child: &mut std::process::Child, limit: Duration) -> Option<ExitStatus> {
    let start = std::time::Instant::now();
    while start.elapsed() < limit {
        if let Some(s) = child.try_wait().expect("wait for the child") {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    None
}

fn queue_tiny_job(dir: &Path) -> String {
    let c = Coordinator::open(dir.to_path_buf(), Arc::new(FakeTrainer::default())).unwrap();
    c.submit(tiny_spec(3)).unwrap().id
}

/// The crash loop of the adversarial round: every start of the coordinator resumed the job
/// and died again. The run and two resumes die; the next start fails the job with the reason
/// and serves on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_that_aborts_the_process_is_failed_not_resumed_forever() {
    let dir = tempfile::tempdir().unwrap();
    let id = queue_tiny_job(dir.path());
    for start in 1..=3 {
        let mut child = spawn_child(dir.path());
        let status = wait_with_timeout(&mut child, Duration::from_secs(60));
        let Some(status) = status else {
            let _ = child.kill();
            panic!("start {start}: the child should have aborted in its first unit");
        };
        assert!(!status.success(), "start {start}: {status:?}");
    }
    let mut child = spawn_child(dir.path());
    let mut client = None;
    for _ in 0..1500 {
        if let Some(s) = child.try_wait().unwrap() {
            panic!("the fourth start died too ({s:?}): the job was resumed again");
        }
        if let Ok(addr) = std::fs::read_to_string(dir.path().join("addr")) {
            client = Some(CoordinatorClient::connect(format!("http://{addr}")).await.unwrap());
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut c = client.expect("the fourth start serves");
    let mut job = None;
    for _ in 0..500 {
        let j = c.get_job(authed(pb::GetJobRequest { job_id: id.clone() }, TOKEN)).await.unwrap().into_inner();
        if j.status == "failed" {
            job = Some(j);
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let alive = child.try_wait().unwrap().is_none();
    let _ = child.kill();
    let _ = child.wait();
    let job = job.expect("the job is failed");
    assert!(alive, "the coordinator serves on");
    assert!(job.error.contains("died 3 times"), "{}", job.error);
    assert!(job.error.contains("skills/"), "names the unit: {}", job.error);
}

/// `metahrl coordinator --cancel JOB`: a queued or running job is cancelled in the data
/// directory with no coordinator running; with one running the database is refused, not
/// shared.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_is_cancelled_offline_on_the_data_directory() {
    let dir = tempfile::tempdir().unwrap();
    let queued = queue_tiny_job(dir.path());
    let r = metahrl_coordinator::cancel_offline(dir.path().to_path_buf(), &queued).unwrap();
    assert_eq!(r.status.name(), "cancelled");

    // A job left running by a process that died.
    let running = queue_tiny_job(dir.path());
    {
        let c = Coordinator::open(dir.path().to_path_buf(), Arc::new(FakeTrainer::default())).unwrap();
        c.store.update(&running, None, |r| r.status = metahrl_coordinator::store::JobStatus::Running).unwrap();
    }
    let r = metahrl_coordinator::cancel_offline(dir.path().to_path_buf(), &running).unwrap();
    assert_eq!(r.status.name(), "cancelled");
    assert!(metahrl_coordinator::cancel_offline(dir.path().to_path_buf(), "job-999999").is_err());

    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    drop(server.client().await);
    let e = metahrl_coordinator::cancel_offline(dir.path().to_path_buf(), &running).unwrap_err();
    assert!(e.to_string().contains("coordinator.redb"), "{e}");
    let mut c = server.client().await;
    for id in [&queued, &running] {
        let j = c.get_job(authed(pb::GetJobRequest { job_id: id.clone() }, TOKEN)).await.unwrap().into_inner();
        assert_eq!(j.status, "cancelled", "{id}");
    }
    drop(c);
    server.stop().await;
}

/// A user's own configuration that would not make a MuJoCo model (a friction under MuJoCo's
/// minimum, a vanishing ankle), refused at submit naming the value's field instead of failing
/// the job after its skills trained; an empty name is refused; the value is shown as given.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn what_a_unit_will_need_is_checked_at_submit() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let mut c = server.client().await;
    let inline = |name: &str, friction: [f64; 2], ankle: f64| -> metahrl_core::config::TestConfig {
        let v = serde_json::json!({
            "name": name, "friction": friction, "torso_scale": 1.0, "ankle_scale": [ankle, ankle, ankle, ankle],
        });
        serde_json::from_value(v).expect("the shape of an inline configuration")
    };
    let wire = |edit: &dyn Fn(&mut metahrl_coordinator::JobSpec)| {
        let mut spec = tiny_spec(1);
        edit(&mut spec);
        pb::JobSpec::from(&spec)
    };
    let cases = [
        (
            wire(&|s| s.table1_presets.push(inline("slippery", [5e-324, 1.0], 1.0))),
            "table1_presets[2].friction[0]",
            "5e-324 is too small",
        ),
        (
            wire(&|s| s.table2_presets.push(inline("thin", [1.0, 1.0], 1e-300))),
            "table2_presets[2].ankle_scale[0]",
            "1e-300 is too small",
        ),
        (wire(&|s| s.name = String::new()), "name", "empty"),
        (wire(&|s| s.name = "  ".into()), "name", "empty"),
        (wire(&|s| s.table1_presets.push(inline("", [1.0, 1.0], 1.0))), "table1_presets[2].name", "\"\""),
    ];
    for (spec, field, shown) in cases {
        let req = pb::SubmitJobRequest { spec: Some(spec), preset: String::new() };
        let status = c.submit_job(authed(req, TOKEN)).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{field}: {status:?}");
        assert!(status.message().starts_with(&format!("{field}:")), "{field}: {}", status.message());
        assert!(status.message().contains(shown), "{field}: {}", status.message());
        assert!(!status.message().contains("NaN"), "{field}: {}", status.message());
    }
    // A configuration of the user's that compiles is accepted.
    let m = wire(&|s| s.table2_presets.push(inline("sticky", [0.9, 0.9], 0.9)));
    let req = pb::SubmitJobRequest { spec: Some(m), preset: String::new() };
    c.submit_job(authed(req, TOKEN)).await.expect("a valid own configuration");
    drop(c);
    server.stop().await;
}
