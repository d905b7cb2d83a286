//! Nothing wrong reported as success. A lost database, a damaged checkpoint and a
//! job directory of another spec must not lead to a `succeeded` job with wrong results; lists
//! are paged and the queue is bounded.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use crate::common::{FakeTrainer, TestServer, authed, tiny_spec, watch_to_end};
use metahrl_coordinator::service::CoordinatorService;
use metahrl_coordinator::{Coordinator, CoordinatorError, SubmitError};
use metahrl_proto::pb;
use metahrl_proto::pb::coordinator_server::Coordinator as _;
use tonic::Code;

const TOKEN: &str = "s3cret";

fn submit_req(spec: &metahrl_coordinator::JobSpec) -> pb::SubmitJobRequest {
    pb::SubmitJobRequest { spec: Some(pb::JobSpec::from(spec)), preset: String::new() }
}

/// Submits `spec` and stops the server while the job's first unit is past `iteration`, so that
/// its checkpoints are on disk. Returns the job id.
async fn stop_mid_unit(dir: &Path, spec: &metahrl_coordinator::JobSpec, iteration: u64) -> String {
    // Every recorded step goes to the watcher: the stop is at a step inside a unit, which the
    // default interval (one message a second for steps alone) would skip.
    let every_step = |c: &mut metahrl_coordinator::CoordinatorConfig| c.watch_interval_ms = 0;
    let trainer = Arc::new(FakeTrainer::new(Duration::from_millis(25)));
    let server = TestServer::start_with(dir, trainer, Some(TOKEN), every_step).await;
    let mut c = server.client().await;
    let id = c.submit_job(authed(submit_req(spec), TOKEN)).await.unwrap().into_inner().job_id;
    let mut stream = c.watch_job(authed(pb::WatchJobRequest { job_id: id.clone() }, TOKEN)).await.unwrap().into_inner();
    while let Some(p) = stream.message().await.unwrap() {
        if p.unit_index == 0 && p.iteration >= iteration {
            break;
        }
    }
    drop(stream);
    drop(c);
    server.stop().await;
    id
}

/// The first unit's checkpoint under the job's directory (`skills/+x/maml_second_order`; the
/// unit running beside it has one too).
fn the_checkpoint(dir: &Path, id: &str) -> PathBuf {
    let ck = dir.join("jobs").join(id).join("checkpoints").join("skills__px__maml_second_order").join("checkpoint.bin");
    assert!(ck.exists(), "{}", ck.display());
    ck
}

/// Deleting or truncating `coordinator.redb` made the next job reuse
/// `job-000001`, resume the dead job's checkpoints and report `succeeded`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lost_database_is_refused_at_start_naming_the_job_directory() {
    let dir = tempfile::tempdir().unwrap();
    let id = stop_mid_unit(dir.path(), &tiny_spec(5), 3).await;
    let job_dir = dir.path().join("jobs").join(&id);
    let db = dir.path().join("coordinator.redb");
    for lose in ["delete", "truncate"] {
        match lose {
            "delete" => std::fs::remove_file(&db).unwrap(),
            _ => std::fs::write(&db, b"").unwrap(),
        }
        let err = Coordinator::open(dir.path().into(), Arc::new(FakeTrainer::default())).unwrap_err();
        assert!(matches!(err, CoordinatorError::StaleDataDir { .. }), "{lose}: {err}");
        assert!(err.to_string().contains(&job_dir.display().to_string()), "{lose}: {err}");
        // The server refuses to start too, before it takes a job.
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let config =
            metahrl_coordinator::CoordinatorConfig { data_dir: dir.path().into(), no_auth: true, ..Default::default() };
        let err = metahrl_coordinator::run(config, listener, None, Arc::new(FakeTrainer::default()), None, async {})
            .await
            .unwrap_err();
        assert!(err.to_string().contains(&job_dir.display().to_string()), "{lose}: {err}");
    }
    // Moving the old directory away is the documented way out.
    std::fs::rename(&job_dir, dir.path().join("old-job-000001")).unwrap();
    Coordinator::open(dir.path().into(), Arc::new(FakeTrainer::default())).unwrap();
}

/// Every file under `dir`, recursively.
fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let path = entry.path();
        if path.is_dir() { out.extend(files_under(&path)) } else { out.push(path) }
    }
    out
}

/// One flipped bit in a checkpoint resumed silently and finished `succeeded`
/// with another digest. Now the damaged checkpoint is set aside, the unit resumes from the
/// previous one, and the results are those of an undisturbed run. The damaged file is kept
/// for inspection after its unit is done (it was set aside in the unit's checkpoint
/// directory, removed with it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flipped_bit_in_a_checkpoint_never_changes_the_results_and_the_damaged_file_is_kept() {
    let spec = tiny_spec(13);
    let undisturbed = crate::common::undisturbed_results(submit_req(&spec), TOKEN).await;

    let dir = tempfile::tempdir().unwrap();
    let id = stop_mid_unit(dir.path(), &spec, 3).await;
    let ck = the_checkpoint(dir.path(), &id);
    let mut bytes = std::fs::read(&ck).unwrap();
    // A digit of the first weight in the fake trainer's state: still a valid number, so the
    // damage is silent unless something checks.
    let at = bytes.windows(5).position(|w| w == b"\"w\":[").expect("the fake's state") + 5;
    let digit = (at..bytes.len()).find(|&i| bytes[i].is_ascii_digit() && bytes[i] != b'9').unwrap();
    bytes[digit] ^= 0x01;
    std::fs::write(&ck, &bytes).unwrap();

    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let mut c = server.client().await;
    assert_eq!(watch_to_end(&mut c, &id, TOKEN).await.last().unwrap().status, "succeeded");
    let resumed =
        c.get_results(authed(pb::GetResultsRequest { job_id: id.clone() }, TOKEN)).await.unwrap().into_inner();
    assert_eq!(resumed.results_digest, undisturbed.results_digest);
    drop(c);
    server.stop().await;
    let job_dir = dir.path().join("jobs").join(&id);
    let kept: Vec<PathBuf> =
        files_under(&job_dir).into_iter().filter(|p| std::fs::read(p).is_ok_and(|b| b == bytes)).collect();
    let expected = job_dir
        .join(metahrl_coordinator::SET_ASIDE_DIR)
        .join("checkpoints")
        .join("skills__px__maml_second_order")
        .join("checkpoint.corrupt.1");
    assert_eq!(kept, vec![expected], "the damaged checkpoint, kept once, where docs/job-api.md says");
    assert!(!ck.parent().unwrap().exists(), "the done unit's checkpoints are removed");
}

/// A finished skill policy damaged before the units that read it ran once failed the job. Now
/// the reader's failure sets the file aside as `.corrupt.1`, the skill unit that wrote it runs
/// again, and the job succeeds with the results of an undisturbed run.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_damaged_finished_policy_reruns_the_unit_that_wrote_it() {
    let spec = tiny_spec(21);
    let undisturbed = crate::common::undisturbed_results(submit_req(&spec), TOKEN).await;

    let dir = tempfile::tempdir().unwrap();
    // Stopped once a skill is trained, long before the masters (which read every skill) start.
    let server =
        TestServer::start(dir.path(), Arc::new(FakeTrainer::new(Duration::from_millis(25))), Some(TOKEN)).await;
    let mut c = server.client().await;
    let id = c.submit_job(authed(submit_req(&spec), TOKEN)).await.unwrap().into_inner().job_id;
    let mut stream = c.watch_job(authed(pb::WatchJobRequest { job_id: id.clone() }, TOKEN)).await.unwrap().into_inner();
    while let Some(p) = stream.message().await.unwrap() {
        if p.units_done >= 1 {
            break;
        }
    }
    drop(stream);
    drop(c);
    server.stop().await;
    let skills = dir.path().join("jobs").join(&id).join("policies").join("skills");
    let damaged: Vec<PathBuf> = std::fs::read_dir(&skills).unwrap().map(|e| e.unwrap().path()).collect();
    assert!(!damaged.is_empty(), "a skill policy is written");
    for p in &damaged {
        std::fs::write(p, b"damaged").unwrap();
    }

    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let mut c = server.client().await;
    let end = watch_to_end(&mut c, &id, TOKEN).await.pop().unwrap();
    assert_eq!(end.status, "succeeded");
    let resumed =
        c.get_results(authed(pb::GetResultsRequest { job_id: id.clone() }, TOKEN)).await.unwrap().into_inner();
    assert_eq!(resumed.results_digest, undisturbed.results_digest);
    for p in &damaged {
        assert_eq!(std::fs::read(p.with_extension("corrupt.1")).unwrap(), b"damaged", "{} set aside", p.display());
        assert_ne!(std::fs::read(p).unwrap(), b"damaged", "{} written again", p.display());
    }
    drop(c);
    server.stop().await;
}

/// A job directory bound to another spec (a replaced database whose ids collide) fails the job
/// with a message naming the identity file; it never resumes the other job's checkpoints.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_directory_of_another_spec_fails_the_job() {
    let dir = tempfile::tempdir().unwrap();
    let id = stop_mid_unit(dir.path(), &tiny_spec(6), 3).await;
    let identity = dir.path().join("jobs").join(&id).join(metahrl_coordinator::job_files::IDENTITY_FILE);
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&identity).unwrap()).unwrap();
    assert_eq!(v["job_id"], id.as_str());
    assert_eq!(v["spec_digest"], tiny_spec(6).digest().as_str());
    v["spec_digest"] = tiny_spec(7).digest().into();
    std::fs::write(&identity, serde_json::to_vec(&v).unwrap()).unwrap();

    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let mut c = server.client().await;
    assert_eq!(watch_to_end(&mut c, &id, TOKEN).await.last().unwrap().status, "failed");
    let job = c.get_job(authed(pb::GetJobRequest { job_id: id.clone() }, TOKEN)).await.unwrap().into_inner();
    assert!(job.error.contains(&identity.display().to_string()), "{}", job.error);
    drop(c);
    server.stop().await;
}

/// ListJobs once returned every job in one message (4.9 MB after 6,000).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn list_jobs_is_paged() {
    const JOBS: usize = 1234;
    let dir = tempfile::tempdir().unwrap();
    // No scheduler: the jobs stay queued, and the service is called in-process.
    let coordinator = Coordinator::open(dir.path().into(), Arc::new(FakeTrainer::default())).unwrap();
    coordinator.set_queue_limit(JOBS);
    for i in 0..JOBS {
        // The largest job message: the longest name and description accepted.
        let mut spec = tiny_spec(i as u64);
        spec.name = "n".repeat(metahrl_job::MAX_NAME_LEN);
        spec.description = "d".repeat(metahrl_job::MAX_DESCRIPTION_LEN);
        coordinator.submit(spec).unwrap();
    }
    let svc = CoordinatorService { inner: coordinator };
    let list = |page_size: u32, page_token: String| {
        let svc = svc.clone();
        async move {
            svc.list_jobs(tonic::Request::new(pb::ListJobsRequest { page_size, page_token }))
                .await
                .map(|r| r.into_inner())
        }
    };
    // An old client (no fields): the first page of the default size, and a token for more.
    let first = list(0, String::new()).await.unwrap();
    assert_eq!(first.jobs.len(), metahrl_coordinator::service::DEFAULT_PAGE_SIZE);
    assert_eq!(first.jobs[0].job_id, "job-000001");
    assert!(!first.next_page_token.is_empty());
    // Every job exactly once, in order, with the largest pages.
    let max = metahrl_coordinator::service::MAX_PAGE_SIZE as u32;
    let mut seen = Vec::new();
    let mut token = String::new();
    let mut pages = 0;
    loop {
        let page = list(max, token).await.unwrap();
        pages += 1;
        // The largest page of the largest jobs stays under the default 4 MiB client limit.
        assert!(prost::Message::encoded_len(&page) < 4 << 20, "{} bytes", prost::Message::encoded_len(&page));
        seen.extend(page.jobs.into_iter().map(|j| j.job_id));
        if page.next_page_token.is_empty() {
            break;
        }
        token = page.next_page_token;
    }
    assert_eq!(pages, JOBS.div_ceil(max as usize));
    let expected: Vec<String> = (1..=JOBS).map(|n| format!("job-{n:06}")).collect();
    assert_eq!(seen, expected);
    // A page that ends exactly at the last job says so.
    let page = list(4, format!("job-{:06}", JOBS - 4)).await.unwrap();
    assert_eq!(page.jobs.len(), 4);
    assert!(page.next_page_token.is_empty());
    for (size, token, field) in [(max + 1, String::new(), "page_size"), (10, "../x".to_owned(), "page_token")] {
        let status = list(size, token).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument);
        assert!(status.message().starts_with(field), "{}", status.message());
    }
}

/// A bounded queue: past the limit a submission is refused with ResourceExhausted, and a
/// finished (here cancelled) job frees its place.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_queue_is_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let coordinator = Coordinator::open(dir.path().into(), Arc::new(FakeTrainer::default())).unwrap();
    coordinator.set_queue_limit(3);
    let ids: Vec<String> = (0..3).map(|i| coordinator.submit(tiny_spec(i)).unwrap().id).collect();
    let err = coordinator.submit(tiny_spec(9)).unwrap_err();
    assert!(matches!(err, SubmitError::QueueFull { unfinished: 3, limit: 3 }), "{err}");
    let svc = CoordinatorService { inner: coordinator.clone() };
    let status = svc.submit_job(tonic::Request::new(submit_req(&tiny_spec(9)))).await.unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    coordinator.cancel(&ids[0]).unwrap();
    coordinator.submit(tiny_spec(9)).unwrap();
    drop(svc);
    drop(coordinator);
    // The limit survives a restart (the count is rebuilt from the records) and is configurable.
    let coordinator = Coordinator::open(dir.path().into(), Arc::new(FakeTrainer::default())).unwrap();
    coordinator.set_queue_limit(3);
    assert!(matches!(coordinator.submit(tiny_spec(10)), Err(SubmitError::QueueFull { unfinished: 3, .. })));
    let config: metahrl_coordinator::CoordinatorConfig =
        serde_json::from_str(r#"{"no_auth": true, "max_queued_jobs": 7}"#).unwrap();
    assert_eq!(config.max_queued_jobs, 7);
    let config: metahrl_coordinator::CoordinatorConfig = serde_json::from_str(r#"{"no_auth": true}"#).unwrap();
    assert_eq!(config.max_queued_jobs, metahrl_coordinator::DEFAULT_MAX_QUEUED_JOBS);
}
