//! The job API through the installed grpcurl 1.8.6 (reflection v1alpha, JSON bodies), as a user
//! would drive it: list services without a token, submit `examples/quick.json` with `-d @`,
//! and the error codes of a bad body and a missing token.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;

use crate::common::{FakeTrainer, TestServer};

const TOKEN: &str = "tok";

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// grpcurl, or `None` on a machine where `scripts/setup.sh` never ran. Where setup ran (it
/// installs MuJoCo and grpcurl together) a missing grpcurl is a failure, not a skip.
fn grpcurl() -> Option<PathBuf> {
    let bin = repo().join(".tools/bin/grpcurl");
    if bin.exists() {
        return Some(bin);
    }
    assert!(!repo().join(".mujoco/lib").exists(), "setup ran but {} is missing", bin.display());
    eprintln!("SKIPPED: grpcurl not installed and setup never ran (run scripts/setup.sh)");
    None
}

struct Out {
    ok: bool,
    stdout: String,
    stderr: String,
}

async fn run(bin: &Path, args: Vec<String>, stdin: Option<String>) -> Out {
    let bin = bin.to_path_buf();
    tokio::task::spawn_blocking(move || {
        let mut child = Command::new(bin)
            .args(&args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("grpcurl runs");
        {
            use std::io::Write as _;
            let mut input = child.stdin.take().expect("stdin was piped");
            if let Some(s) = stdin {
                input.write_all(s.as_bytes()).expect("write grpcurl stdin");
            }
        }
        let out = child.wait_with_output().expect("grpcurl finishes");
        Out {
            ok: out.status.success(),
            stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
            stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
        }
    })
    .await
    .expect("the blocking task is not cancelled")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpcurl_lists_submits_and_gets_error_codes() {
    let Some(bin) = grpcurl() else { return };
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    drop(server.client().await);
    let addr = server.addr.to_string();
    let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();

    let list = run(&bin, s(&["-plaintext", &addr, "list"]), None).await;
    assert!(list.ok, "{}", list.stderr);
    assert!(list.stdout.contains("metahrl.v1.Coordinator"), "{}", list.stdout);
    let desc = run(&bin, s(&["-plaintext", &addr, "describe", "metahrl.v1.JobSpec"]), None).await;
    assert!(desc.ok && desc.stdout.contains("table1_presets"), "{}{}", desc.stdout, desc.stderr);

    let auth = format!("authorization: Bearer {TOKEN}");
    let body = std::fs::read_to_string(repo().join("examples/quick.json")).unwrap();
    let submit = run(
        &bin,
        s(&["-plaintext", "-H", &auth, "-d", "@", &addr, "metahrl.v1.Coordinator/SubmitJob"]),
        Some(body.clone()),
    )
    .await;
    assert!(submit.ok, "{}", submit.stderr);
    assert!(submit.stdout.contains("\"jobId\": \"job-000001\""), "{}", submit.stdout);
    let get = run(
        &bin,
        s(&["-plaintext", "-H", &auth, "-d", r#"{"job_id":"job-000001"}"#, &addr, "metahrl.v1.Coordinator/GetJob"]),
        None,
    )
    .await;
    assert!(get.ok && get.stdout.contains("\"name\": \"quick\""), "{}{}", get.stdout, get.stderr);
    let results = run(
        &bin,
        s(&["-plaintext", "-H", &auth, "-d", r#"{"job_id":"job-000001"}"#, &addr, "metahrl.v1.Coordinator/GetResults"]),
        None,
    )
    .await;
    assert!(results.ok, "{}", results.stderr);
    let by_name = run(
        &bin,
        s(&["-plaintext", "-H", &auth, "-d", r#"{"preset":"quick"}"#, &addr, "metahrl.v1.Coordinator/SubmitJob"]),
        None,
    )
    .await;
    assert!(by_name.ok && by_name.stdout.contains("job-000002"), "{}{}", by_name.stdout, by_name.stderr);

    let bad = body.replace("\"meta_batch\": 8", "\"meta_batch\": -8");
    assert_ne!(bad, body);
    let refused =
        run(&bin, s(&["-plaintext", "-H", &auth, "-d", "@", &addr, "metahrl.v1.Coordinator/SubmitJob"]), Some(bad))
            .await;
    assert!(!refused.ok);
    assert!(
        refused.stderr.contains("InvalidArgument") && refused.stderr.contains("budget.meta_batch"),
        "{}",
        refused.stderr
    );
    // Hyperparameters travel as a JSON object (google.protobuf.Struct): a bad one is named by
    // its path, a good partial one is accepted.
    let with_hyper = |h: serde_json::Value| {
        let mut v: serde_json::Value = serde_json::from_str(&body).expect("the example is JSON");
        v["spec"]["hyperparameters"] = h;
        v.to_string()
    };
    let bad = with_hyper(serde_json::json!({"skill_ppo": {"adam": {"lr": -1.0}}}));
    let refused =
        run(&bin, s(&["-plaintext", "-H", &auth, "-d", "@", &addr, "metahrl.v1.Coordinator/SubmitJob"]), Some(bad))
            .await;
    assert!(!refused.ok);
    assert!(
        refused.stderr.contains("InvalidArgument") && refused.stderr.contains("hyperparameters.skill_ppo.adam.lr"),
        "{}",
        refused.stderr
    );
    let good = with_hyper(serde_json::json!({"skill_ppo": {"target_kl": 0.01, "update_epochs": 5}}));
    let accepted =
        run(&bin, s(&["-plaintext", "-H", &auth, "-d", "@", &addr, "metahrl.v1.Coordinator/SubmitJob"]), Some(good))
            .await;
    assert!(accepted.ok && accepted.stdout.contains("\"update_epochs\": 5"), "{}{}", accepted.stdout, accepted.stderr);

    let anonymous = run(&bin, s(&["-plaintext", "-d", "{}", &addr, "metahrl.v1.Coordinator/ListJobs"]), None).await;
    assert!(!anonymous.ok);
    assert!(anonymous.stderr.contains("Unauthenticated"), "{}", anonymous.stderr);

    for id in ["job-000001", "job-000002"] {
        let body = format!(r#"{{"job_id":"{id}"}}"#);
        let cancel =
            run(&bin, s(&["-plaintext", "-H", &auth, "-d", &body, &addr, "metahrl.v1.Coordinator/CancelJob"]), None)
                .await;
        assert!(cancel.ok, "{}", cancel.stderr);
    }
    server.stop().await;
}
