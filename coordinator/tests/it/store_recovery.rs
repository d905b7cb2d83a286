//! The job database after a crash. redb repairs a file that was not closed cleanly
//! (rolling back a torn or corrupt newest commit); the coordinator says so, naming the file.

use std::io::Write;
use std::sync::{Arc, Mutex};

use metahrl_coordinator::store::Store;

/// Set in the child process: the database it opens and abandons.
const CRASH_ENV: &str = "METAHRL_TEST_ABANDON_DB";

#[derive(Clone, Default)]
struct Captured(Arc<Mutex<Vec<u8>>>);

impl Write for Captured {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// The child's half of the test below: open the database, commit a job, and exit without
/// closing it (no destructors run), as a SIGKILL would. Does nothing in a normal test run.
#[test]
fn child_abandons_an_open_database() {
    let Some(path) = std::env::var_os(CRASH_ENV) else { return };
    let store = Store::open(std::path::Path::new(&path)).unwrap();
    store.create_job(crate::common::tiny_spec(1), 0, 1).unwrap();
    std::process::exit(0);
}

#[test]
fn a_repair_on_open_is_logged_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("coordinator.redb");
    let status = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "store_recovery::child_abandons_an_open_database", "--test-threads", "1"])
        .env(CRASH_ENV, &path)
        .status()
        .unwrap();
    assert!(status.success());
    let logs = Captured::default();
    let writer = logs.clone();
    let subscriber = tracing_subscriber::fmt().with_writer(move || writer.clone()).with_ansi(false).finish();
    let store = tracing::subscriber::with_default(subscriber, || Store::open(&path)).unwrap();
    // The repaired file still holds the committed job.
    assert_eq!(store.list().unwrap().len(), 1);
    let text = String::from_utf8(logs.0.lock().unwrap().clone()).unwrap();
    let file = path.display().to_string();
    assert!(text.lines().any(|l| l.contains("WARN") && l.contains("database repaired") && l.contains(&file)), "{text}");
    // A clean close and reopen is not a repair.
    drop(store);
    let logs = Captured::default();
    let writer = logs.clone();
    let subscriber = tracing_subscriber::fmt().with_writer(move || writer.clone()).with_ansi(false).finish();
    tracing::subscriber::with_default(subscriber, || Store::open(&path)).unwrap();
    let text = String::from_utf8(logs.0.lock().unwrap().clone()).unwrap();
    assert!(!text.contains("repair"), "{text}");
}
