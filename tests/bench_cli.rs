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
