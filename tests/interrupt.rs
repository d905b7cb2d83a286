//! Ctrl-C on `metahrl run`. The first stops at the unit's next step, resumable; a
//! second exits at once with 130, as a shell reports a SIGINT death.

use std::io::{BufRead as _, BufReader};
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// `metahrl run` of the tiny job, made long enough that it is still training when the test
/// signals it, with stderr read line by line on a thread.
fn start(artifacts: &Path) -> (Child, mpsc::Receiver<String>) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_metahrl"))
        .args(["run", "--job", "examples/tiny.json", "--threads", "1"])
        // Iterations of seconds (80 episodes of up to 1,000 steps each): a second SIGINT
        // always lands while the first waits for the step to end, and one alone ends well
        // within the bound below even when the two units at once each get one core.
        .args(["--set", "budget.meta_iterations=1000", "--set", "budget.meta_batch=20", "--set", "budget.k=2"])
        .args(["--set", "budget.k_prime=2", "--set", "budget.episode_length=1000"])
        .arg("--data-dir")
        .arg(artifacts)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the metahrl binary runs");
    let stderr = child.stderr.take().expect("piped");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines() {
            let Ok(line) = line else { break };
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    (child, rx)
}

/// Reads stderr until a line contains `needle`; returns every line read. Panics after
/// `within` (a liveness bound) or at the end of stderr.
fn wait_for(rx: &mpsc::Receiver<String>, needle: &str, within: Duration) -> Vec<String> {
    let deadline = Instant::now() + within;
    let mut seen = Vec::new();
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(line) => {
                let found = line.contains(needle);
                seen.push(line);
                if found {
                    return seen;
                }
            }
            Err(e) => panic!("no line with {needle:?} ({e}); stderr so far:\n{}", seen.join("\n")),
        }
    }
}

fn sigint(child: &Child) {
    let ok = Command::new("kill").args(["-INT", &child.id().to_string()]).status().expect("kill runs").success();
    assert!(ok, "kill -INT {}", child.id());
}

/// Waits for the process to exit, killing it after `within` (a liveness bound).
fn exit_within(child: &mut Child, within: Duration) -> Option<ExitStatus> {
    let deadline = Instant::now() + within;
    while Instant::now() < deadline {
        if let Some(status) = child.try_wait().expect("wait works") {
            return Some(status);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    let _ = child.wait();
    None
}

#[test]
fn a_second_ctrl_c_exits_at_once_and_one_alone_stops_resumably() {
    let dir = tempfile::tempdir().expect("a temp dir");

    // One SIGINT: the run stops at the unit's next step and says the job resumes.
    let (mut child, rx) = start(dir.path());
    wait_for(&rx, "job running", Duration::from_secs(120));
    std::thread::sleep(Duration::from_millis(500));
    sigint(&child);
    let status = exit_within(&mut child, Duration::from_secs(120)).expect("one SIGINT stops the run");
    let rest: Vec<String> = rx.iter().collect();
    assert_eq!(status.code(), Some(1), "{}", rest.join("\n"));
    assert!(rest.iter().any(|l| l.contains("resumes on the next run")), "{}", rest.join("\n"));

    // The same command resumes that job, and a second SIGINT exits it at once.
    let (mut child, rx) = start(dir.path());
    wait_for(&rx, "resuming the unfinished job of this spec", Duration::from_secs(120));
    wait_for(&rx, "job running", Duration::from_secs(120));
    sigint(&child);
    wait_for(&rx, "press Ctrl-C again", Duration::from_secs(10));
    sigint(&child);
    // A liveness bound: exiting at once takes milliseconds, a step of this job far less than
    // this bound too, so the exit code (130, not the clean stop's 1) is what tells.
    let status = exit_within(&mut child, Duration::from_secs(10)).expect("a second SIGINT exits");
    let rest: Vec<String> = rx.iter().collect();
    assert_eq!(status.code(), Some(130), "{}", rest.join("\n"));
    assert!(rest.iter().any(|l| l.contains("second signal (SIGINT): exiting now")), "{}", rest.join("\n"));
}
