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

/// `metahrl bench train` on `tiny`'s 50-step episodes, units of two updates and one
/// meta-iteration: both kinds report their rates against both bounds, from costs that were
/// measured (positive and finite).
#[test]
fn bench_train_reports_both_bounds() {
    let out = Command::new(env!("CARGO_BIN_EXE_metahrl"))
        .args(["bench", "train", "--json", "--job", "examples/tiny.json", "--runs", "1"])
        .args(["--updates", "2", "--maml-iterations", "1"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("the metahrl binary runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
    let positive = |x: &serde_json::Value| x.as_f64().is_some_and(|f| f.is_finite() && f > 0.0);
    for key in [
        "ppo_fraction_of_2core_bound",
        "maml_fraction_of_2core_bound",
        "ppo_fraction_of_contended_bound",
        "maml_fraction_of_contended_bound",
    ] {
        assert!(positive(&v[key]), "{key} in {v}");
    }
    for kind in ["ppo", "maml"] {
        let run = &v[kind]["runs"][0];
        for key in ["two_core_bound_env_steps_per_s", "contended_two_core_bound_env_steps_per_s", "both_cores_slowdown"]
        {
            assert!(positive(&run[key]), "{kind}.runs[0].{key} in {v}");
        }
        let contended = run["contended_costs_us_per_env_step"].as_array().expect("two contended costs");
        assert!(contended.len() == 2 && contended.iter().all(positive), "{kind}: {contended:?}");
    }
}

/// `bench adapt` pairs its evaluations: a zero step leaves every figure exactly as it was, a
/// real step moves the policy (KL above zero); and `bench learn --maml-warm-start` names the
/// policy it started from.
#[test]
fn bench_adapt_pairs_before_and_after_and_warm_starts_are_labelled() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let prefix = dir.path().join("tiny");
    let run = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_metahrl"))
            .args(args)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .output()
            .expect("the metahrl binary runs");
        let log = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{log}");
        // stderr is a pipe here, as in a redirected `run.log`: plain text, no colour codes.
        assert!(!log.is_empty() && !log.contains('\x1b'), "{log}");
        serde_json::from_slice::<serde_json::Value>(&out.stdout).expect("one JSON line")
    };
    let prefix_s = prefix.to_str().expect("a UTF-8 temp path");
    let learn = ["bench", "learn", "--json", "--job", "examples/tiny.json", "--method", "ppo"];
    run(&[&learn[..], &["--ppo-env-steps", "300", "--eval-episodes", "1", "--threads", "1", "--policy-out", prefix_s]]
        .concat());
    let policy = format!("{prefix_s}-ppo.safetensors");
    let v = run(&[
        "bench",
        "adapt",
        "--json",
        "--job",
        "examples/tiny.json",
        "--policy",
        &policy,
        "--lrs",
        "0,0.1",
        "--configs",
        "2",
        "--eval-episodes",
        "4",
        "--threads",
        "1",
    ]);
    let rows = v["rows"].as_array().expect("one row per step size");
    assert_eq!(rows.len(), 2, "{v}");
    assert_eq!(rows[0]["return_gain"].as_f64(), Some(0.0), "{v}");
    assert_eq!(rows[0]["return_before"], rows[0]["return_after"], "{v}");
    assert!(rows[0]["step_kl"].as_f64().unwrap().abs() < 1e-9, "{v}");
    assert!(rows[1]["step_kl"].as_f64().unwrap() > 0.0, "{v}");
    assert_eq!(rows[0]["return_before"], rows[1]["return_before"], "the same episodes before: {v}");

    // On a test preset, with the meta-test's rule patched to the KL-normalised step: every
    // update lands on its KL target (f64), and the body is the preset's, not the drawn ones.
    let adapt = ["bench", "adapt", "--json", "--job", "examples/tiny.json", "--policy", &policy, "--configs", "2"];
    let kl = r#"{"inner_rule": {"rule": "kl_normalized", "kl_target": 0.004}}"#;
    let v_preset =
        run(&[&adapt[..], &["--config", "difficult", "--meta-test", kl, "--eval-episodes", "4", "--threads", "1"]]
            .concat());
    let row = &v_preset["rows"][0];
    assert_eq!(v_preset["config"].as_str(), Some("difficult"), "{v_preset}");
    assert_eq!(v_preset["inner_rule"]["rule"].as_str(), Some("kl_normalized"), "{v_preset}");
    assert!((row["step_kl_exact"].as_f64().unwrap() - 0.004).abs() < 1e-6, "{v_preset}");
    assert_ne!(row["return_before"], rows[0]["return_before"], "another body than the drawn ones: {v_preset}");

    let v = run(&[
        "bench",
        "learn",
        "--json",
        "--job",
        "examples/tiny.json",
        "--method",
        "maml",
        "--maml-env-steps",
        "300",
        "--eval-episodes",
        "2",
        "--adapt-configs",
        "1",
        "--threads",
        "1",
        "--maml-warm-start",
        &policy,
    ]);
    assert_eq!(v["maml"]["warm_start"].as_str(), Some(policy.as_str()), "{v}");
}

/// `metahrl run --set`: a field the job does not have, or a bad value, is refused naming it
/// before anything runs; a good one is the job that runs.
#[test]
fn run_overrides_are_validated_and_applied() {
    use std::io::BufRead as _;
    let dir = tempfile::tempdir().expect("a temp dir");
    let run = |set: &[&str]| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_metahrl"));
        cmd.args(["run", "--job", "examples/tiny.json", "--threads", "1", "--data-dir"])
            .arg(dir.path())
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .env("RUST_BACKTRACE", "0");
        for s in set {
            cmd.args(["--set", s]);
        }
        cmd
    };
    for (set, named) in [
        ("budget.bogus=1", "bogus"),
        ("budget.meta_iterations=0", "budget.meta_iterations"),
        ("budget.inner_lr=fast", "inner_lr"),
        ("hyperparameters.maml.outer_stepz=3", "outer_stepz"),
        ("budget", "PATH=VALUE"),
    ] {
        let out = run(&[set]).output().expect("the metahrl binary runs");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains("--set") && stderr.contains(named), "{set}: {stderr}");
    }
    // The first line `run` prints names the job it is running: the overridden one.
    let mut child = run(&["name=renamed", "hyperparameters.maml.outer_steps=3"])
        .stderr(std::process::Stdio::piped())
        .stdout(std::process::Stdio::null())
        .spawn()
        .expect("the metahrl binary runs");
    let stderr = child.stderr.take().expect("piped");
    let first = std::io::BufReader::new(stderr).lines().next().expect("a line").expect("UTF-8");
    let _ = child.kill();
    let _ = child.wait();
    assert!(first.contains("job \"renamed\""), "{first}");
}

/// Enum-like flags list their values in `--help` and name the flag and the values when given
/// another.
#[test]
fn enum_like_flags_list_their_values() {
    let cli = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_metahrl")).args(args).env("RUST_BACKTRACE", "0").output().expect("runs")
    };
    let help = String::from_utf8_lossy(&cli(&["bench", "learn", "--help"]).stdout).into_owned();
    assert!(help.contains("[possible values: ppo, maml, both]"), "{help}");
    assert!(help.contains("[possible values: +x, -x, +y, -y]"), "{help}");
    let out = cli(&["bench", "adapt", "--policy", "p", "--config", "nominl"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("--config") && stderr.contains("training, nominal"), "{stderr}");
    let out = cli(&["bench", "adapt", "--policy", "p", "--meta-test", r#"{"inner_rul": 1}"#]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("--meta-test") && stderr.contains("inner_rul"), "{stderr}");
    let out = cli(&["actor", "--transport", "shm"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("--transport") && stderr.contains("grpc, iceoryx2"), "{stderr}");
}
