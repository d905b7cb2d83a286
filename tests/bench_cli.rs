//! `metahrl bench learner --torch PY`: a PyTorch reference that cannot run is an error naming the
//! flag, before any of the (long) bench runs.

use std::process::Command;

fn bench_with(python: &str) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_metahrl"))
        .args(["bench", "learner", "--json", "--repeats", "1", "--torch", python])
        .output()
        .expect("the metahrl binary runs");
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn a_missing_python_is_named() {
    let (ok, stderr) = bench_with("/nonexistent/python");
    assert!(!ok);
    assert!(stderr.contains("--torch: cannot run /nonexistent/python"), "{stderr}");
}

#[test]
fn a_failing_baseline_is_an_error() {
    // `false` reads no script and exits 1, as a Python without torch would.
    let (ok, stderr) = bench_with("false");
    assert!(!ok);
    assert!(stderr.contains("--torch"), "{stderr}");
}

/// `metahrl bench learn` on a budget of a few hundred env steps: every key the learning issue
/// names is there, and a bad hyperparameter is refused naming its flag.
#[test]
fn bench_learn_reports_its_keys_and_names_bad_flags() {
    let out = Command::new(env!("CARGO_BIN_EXE_metahrl"))
        .args(["bench", "learn", "--json", "--job", "examples/tiny.json", "--ppo-env-steps", "300"])
        .args(["--maml-env-steps", "300", "--eval-episodes", "2", "--adapt-configs", "1", "--threads", "1"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("the metahrl binary runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
    for key in [
        "ppo.eval_forward_velocity_m_s",
        "ppo.eval_perp_velocity_m_s",
        "ppo.peak_return",
        "ppo.final_return",
        "ppo.approx_kl_max_tenth",
        "ppo.env_steps",
        "maml.eval_forward_velocity_after_adaptation_m_s",
        "maml.pre_adaptation_return_last_tenth",
        "maml.post_adaptation_return_last_tenth",
        "maml.env_steps",
    ] {
        let (run, k) = key.split_once('.').unwrap();
        assert!(v[run][k].is_number(), "{key} in {v}");
    }
    assert!(v["ppo"]["env_steps"].as_u64().unwrap() >= 300);
    let out = Command::new(env!("CARGO_BIN_EXE_metahrl"))
        .args(["bench", "learn", "--job", "examples/tiny.json", "--ppo", r#"{"target_kl": -1}"#])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("the metahrl binary runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("--ppo") && stderr.contains("target_kl"), "{stderr}");
}
