//! The job API end to end, in-process: a server on 127.0.0.1:0 with the fake trainer.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use crate::common::{FakeTrainer, TestServer, authed, http_get, tiny_spec, watch_to_end};
use metahrl_proto::pb;
use tonic::Code;

const TOKEN: &str = "s3cret";

fn submit_req(spec: &metahrl_coordinator::JobSpec) -> pb::SubmitJobRequest {
    pb::SubmitJobRequest { spec: Some(pb::JobSpec::from(spec)), preset: String::new() }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submit_watch_results_and_reports() {
    let dir = tempfile::tempdir().unwrap();
    // The fake trainer runs in this process, so this coordinator owns the training metrics.
    let trains_here = |c: &mut metahrl_coordinator::CoordinatorConfig| c.trains_here = true;
    let server = TestServer::start_with(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN), trains_here).await;
    let mut c = server.client().await;
    let spec = tiny_spec(3);
    let job = c.submit_job(authed(submit_req(&spec), TOKEN)).await.unwrap().into_inner();
    assert_eq!(job.job_id, "job-000001");
    assert_eq!(job.planned_env_steps, spec.planned_env_steps().total);

    let progress = watch_to_end(&mut c, &job.job_id, TOKEN).await;
    let last = progress.last().unwrap();
    assert_eq!(last.status, "succeeded");
    // 4 skills x 3 inits, 2 presets x 4 skills x 3 inits, 2 settings x 3 inits twice.
    assert_eq!(last.units_total, 12 + 24 + 6 + 6);
    assert_eq!(last.unit_index, last.units_total);
    assert_eq!(last.units_done, last.units_total);
    assert!(last.running.is_empty(), "{:?}", last.running);
    // Two units at once (the default): some report saw both running.
    assert!(progress.iter().any(|p| p.running.len() == 2), "no two units ran at once");
    assert!(progress.windows(2).all(|w| w[0].env_steps <= w[1].env_steps), "env steps never go back");
    assert!(last.env_steps > 0);

    let got = c.get_job(authed(pb::GetJobRequest { job_id: job.job_id.clone() }, TOKEN)).await.unwrap().into_inner();
    assert_eq!(got.status, "succeeded");
    assert_eq!(metahrl_coordinator::JobSpec::try_from(got.spec.as_ref().unwrap()).unwrap(), spec);
    let list = c.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN)).await.unwrap().into_inner();
    assert_eq!(list.jobs.len(), 1);

    let res =
        c.get_results(authed(pb::GetResultsRequest { job_id: job.job_id.clone() }, TOKEN)).await.unwrap().into_inner();
    assert_eq!(res.table1.len(), 24);
    assert_eq!(res.figure2.len(), 24);
    assert!(res.figure2.iter().all(|f| f.reward.len() == 5));
    assert_eq!(res.table2.len(), 6);
    for r in &res.table2 {
        assert_eq!(r.episodes, 8);
        assert!((r.success_fraction - f64::from(r.successes) / 8.0).abs() < 1e-12);
        assert_eq!(r.env.as_ref().unwrap().friction.len(), 2);
    }

    let jobdir = dir.path().join("jobs").join(&job.job_id);
    let report = std::fs::read_to_string(jobdir.join("report.md")).unwrap();
    assert!(report.contains("## Table 1") && report.contains("## Table 2"), "{report}");
    assert!(report.contains("1562.55") && report.contains("0.81"), "paper numbers beside ours");
    assert!(!report.contains("| - |"), "every cell filled:\n{report}");
    let csv = std::fs::read_to_string(jobdir.join("metrics.csv")).unwrap();
    assert!(csv.starts_with("unit_index,unit,stage,iteration,env_steps,unit_env_steps,metric,value\n"));
    assert!(csv.contains(",skills/+x/maml_second_order,skills,1,") && csv.contains("charts/episodic_return"));
    // The same scalars as TensorBoard runs, one per unit.
    let events = std::fs::read(
        jobdir.join("tensorboard/skills/+x/maml_second_order").join(metahrl_coordinator::tensorboard::FILE_NAME),
    )
    .unwrap();
    let events = metahrl_coordinator::tensorboard::decode(&events).unwrap();
    let tags: Vec<String> = events
        .iter()
        .filter_map(|e| match &e.what {
            Some(metahrl_proto::tensorboard::event::What::Summary(s)) => Some(s.value.iter().map(|v| v.tag.clone())),
            _ => None,
        })
        .flatten()
        .collect();
    assert!(events.len() > 1 && tags.iter().any(|t| t == "charts/episodic_return"), "{tags:?}");
    for png in ["figure2_low_friction_big_torso.png", "figure2_asymmetric_ankles.png", "training_curves.png"] {
        let bytes = std::fs::read(jobdir.join(png)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{png}");
    }

    let metrics = http_get(server.metrics_addr, "/metrics").await;
    assert!(metrics.starts_with("HTTP/1.1 200"), "{metrics}");
    let steps: u64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("metahrl_env_steps_total "))
        .and_then(|v| v.parse().ok())
        .expect("env steps counter");
    assert!(steps > 0);
    assert!(metrics.contains("metahrl_actors_alive 2"));
    assert!(metrics.contains("metahrl_tasks_reissued_total") && metrics.contains("metahrl_policy_version_lag"));
    assert!(http_get(server.metrics_addr, "/other").await.starts_with("HTTP/1.1 404"));
    drop(c);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn invalid_specs_are_refused_by_field_and_nothing_is_created() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let mut c = server.client().await;
    let base = pb::JobSpec::from(&tiny_spec(1));
    let mut cases: Vec<(pb::SubmitJobRequest, &str)> = Vec::new();
    let mut m = base.clone();
    m.table1_presets[0] = "on_the_moon".into();
    cases.push((pb::SubmitJobRequest { spec: Some(m), preset: String::new() }, "table1_presets[0]"));
    let mut m = base.clone();
    m.budget.as_mut().unwrap().k = -4;
    cases.push((pb::SubmitJobRequest { spec: Some(m), preset: String::new() }, "budget.k"));
    let mut m = base.clone();
    m.budget.as_mut().unwrap().episode_length = 10_000_000;
    cases.push((pb::SubmitJobRequest { spec: Some(m), preset: String::new() }, "budget.episode_length"));
    let mut m = base.clone();
    m.name = "x".repeat(10_000);
    cases.push((pb::SubmitJobRequest { spec: Some(m), preset: String::new() }, "name"));
    // A newline or an escape sequence would forge lines of the logs and reports it is shown in.
    for name in ["two\nlines", "red\u{1b}[31m"] {
        let mut m = base.clone();
        m.name = name.into();
        cases.push((pb::SubmitJobRequest { spec: Some(m), preset: String::new() }, "name"));
    }
    let mut m = base.clone();
    m.stages = vec!["evaluate".into()];
    cases.push((pb::SubmitJobRequest { spec: Some(m), preset: String::new() }, "stages"));
    // Hyperparameters arrive as a google.protobuf.Struct (a JSON object through grpcurl).
    let hyper = |v: serde_json::Value| {
        let mut m = base.clone();
        m.hyperparameters = Some(metahrl_proto::convert::json_to_struct(&v));
        pb::SubmitJobRequest { spec: Some(m), preset: String::new() }
    };
    cases.push((hyper(serde_json::json!({"skill_ppo": {"adam": {"lr": -1.0}}})), "hyperparameters.skill_ppo.adam.lr"));
    cases.push((hyper(serde_json::json!({"skill_ppo": {"target_kll": 0.02}})), "hyperparameters.skill_ppo.target_kll"));
    cases.push((hyper(serde_json::json!({"maml": {"outer_steps": 0}})), "hyperparameters.maml.outer_steps"));
    cases.push((hyper(serde_json::json!({"master_ppo": {"seed": 3}})), "hyperparameters.master_ppo.seed"));
    cases.push((hyper(serde_json::json!({"meta_test": {"gamma": 2.0}})), "hyperparameters.meta_test.gamma"));
    cases.push((
        hyper(serde_json::json!({"maml": {"inner_rule": {"rule": "kl_normalized", "kl_target": -1.0}}})),
        "hyperparameters.maml.inner_rule.kl_target",
    ));
    cases.push((
        hyper(serde_json::json!({"meta_test": {"inner_rule": {"rule": "meta_sgd"}}})),
        "hyperparameters.meta_test.inner_rule",
    ));
    cases.push((pb::SubmitJobRequest { spec: None, preset: "huge".into() }, "preset"));
    cases.push((pb::SubmitJobRequest { spec: Some(base.clone()), preset: "quick".into() }, "preset"));
    cases.push((pb::SubmitJobRequest { spec: None, preset: String::new() }, "spec"));
    for (req, field) in cases {
        let status = c.submit_job(authed(req, TOKEN)).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{field}: {status:?}");
        assert!(status.message().starts_with(&format!("{field}:")), "{field}: {}", status.message());
    }
    // An oversized request never reaches validation.
    let mut m = base.clone();
    m.description = "x".repeat(metahrl_coordinator::MAX_REQUEST_BYTES + 1);
    let status =
        c.submit_job(authed(pb::SubmitJobRequest { spec: Some(m), preset: String::new() }, TOKEN)).await.unwrap_err();
    assert_eq!(status.code(), Code::OutOfRange);
    // It says which limit, and that no field can be named: the request was not decoded.
    let limit = format!("over the server's limit of {} bytes", metahrl_coordinator::MAX_REQUEST_BYTES);
    assert!(status.message().starts_with("request: ") && status.message().contains(&limit), "{}", status.message());
    assert!(status.message().contains("refused whole"), "{}", status.message());
    let list = c.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN)).await.unwrap().into_inner();
    assert!(list.jobs.is_empty(), "no job was created");
    assert!(!dir.path().join("jobs").exists(), "no job directory was created");
    let status = c.get_job(authed(pb::GetJobRequest { job_id: "job-999999".into() }, TOKEN)).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound);
    let status = c.get_job(authed(pb::GetJobRequest { job_id: "../etc".into() }, TOKEN)).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    drop(c);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn missing_or_wrong_token_is_unauthenticated() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    let mut c = server.client().await;
    let status = c.list_jobs(pb::ListJobsRequest::default()).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated);
    let status = c.list_jobs(authed(pb::ListJobsRequest::default(), "wrong")).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated);
    let status = c.submit_job(authed(submit_req(&tiny_spec(1)), "s3cre")).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated);
    assert!(c.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN)).await.is_ok());
    drop(c);
    server.stop().await;
    // A token is required unless authentication is disabled explicitly.
    let config = metahrl_coordinator::CoordinatorConfig { data_dir: dir.path().into(), ..Default::default() };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let err = metahrl_coordinator::run(config, listener, None, Arc::new(FakeTrainer::default()), None, async {})
        .await
        .unwrap_err();
    assert!(err.to_string().contains("token"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_running_and_queued_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let server =
        TestServer::start(dir.path(), Arc::new(FakeTrainer::new(Duration::from_millis(20))), Some(TOKEN)).await;
    let mut c = server.client().await;
    let a = c.submit_job(authed(submit_req(&tiny_spec(1)), TOKEN)).await.unwrap().into_inner().job_id;
    let b = c.submit_job(authed(submit_req(&tiny_spec(2)), TOKEN)).await.unwrap().into_inner().job_id;
    // Queued: cancelled at once.
    let job = c.cancel_job(authed(pb::CancelJobRequest { job_id: b.clone() }, TOKEN)).await.unwrap().into_inner();
    assert_eq!(job.status, "cancelled");
    // Running: cancelled at its next step.
    let mut stream = c.watch_job(authed(pb::WatchJobRequest { job_id: a.clone() }, TOKEN)).await.unwrap().into_inner();
    while let Some(p) = stream.message().await.unwrap() {
        if p.status == "running" && p.iteration > 0 {
            break;
        }
    }
    // The answer says the cancel is under way, not that the job runs on.
    let job = c.cancel_job(authed(pb::CancelJobRequest { job_id: a.clone() }, TOKEN)).await.unwrap().into_inner();
    assert!(["cancelling", "cancelled"].contains(&job.status.as_str()), "CancelJob answered {:?}", job.status);
    let progress = watch_to_end(&mut c, &a, TOKEN).await;
    let last = progress.last().unwrap();
    assert_eq!(last.status, "cancelled");
    assert!(last.unit_index < last.units_total);
    // An ended job lists no running units.
    let job = c.get_job(authed(pb::GetJobRequest { job_id: a.clone() }, TOKEN)).await.unwrap().into_inner();
    assert_eq!(job.status, "cancelled");
    assert!(job.progress.unwrap().running.is_empty(), "a cancelled job lists running units");
    let list = c.list_jobs(authed(pb::ListJobsRequest::default(), TOKEN)).await.unwrap().into_inner();
    assert!(list.jobs.iter().all(|j| j.status == "cancelled"));
    drop(c);
    server.stop().await;
}

async fn results_of(server: &TestServer, job_id: &str) -> pb::JobResults {
    let mut c = server.client().await;
    c.get_results(authed(pb::GetResultsRequest { job_id: job_id.into() }, TOKEN)).await.unwrap().into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn restart_mid_job_resumes_and_matches_an_undisturbed_run() {
    let spec = tiny_spec(11);
    // Undisturbed.
    let dir_a = tempfile::tempdir().unwrap();
    let fake_a = Arc::new(FakeTrainer::default());
    let server = TestServer::start(dir_a.path(), fake_a.clone(), Some(TOKEN)).await;
    let mut c = server.client().await;
    let id = c.submit_job(authed(submit_req(&spec), TOKEN)).await.unwrap().into_inner().job_id;
    assert_eq!(watch_to_end(&mut c, &id, TOKEN).await.last().unwrap().status, "succeeded");
    let undisturbed = results_of(&server, &id).await;
    drop(c);
    server.stop().await;
    let full_iterations = fake_a.iterations_run.load(Ordering::SeqCst);

    // Interrupted in the middle of a unit, twice (skills, then master), then run to the end.
    let dir_b = tempfile::tempdir().unwrap();
    let fake_b = Arc::new(FakeTrainer::new(Duration::from_millis(3)));
    let mut submitted = None;
    for stop_at in [("skills", 7u32), ("master", 38u32)] {
        // Every recorded step goes to the watcher, which stops at one inside a unit.
        let every_step = |c: &mut metahrl_coordinator::CoordinatorConfig| c.watch_interval_ms = 0;
        let server = TestServer::start_with(dir_b.path(), fake_b.clone(), Some(TOKEN), every_step).await;
        let mut c = server.client().await;
        let id = match &submitted {
            None => c.submit_job(authed(submit_req(&spec), TOKEN)).await.unwrap().into_inner().job_id,
            Some(id) => String::clone(id),
        };
        submitted = Some(id.clone());
        let mut stream =
            c.watch_job(authed(pb::WatchJobRequest { job_id: id.clone() }, TOKEN)).await.unwrap().into_inner();
        while let Some(p) = stream.message().await.unwrap() {
            assert_ne!(p.status, "succeeded", "the job must not finish before the stop");
            if p.stage == stop_at.0 && p.unit_index >= stop_at.1 && p.iteration >= 3 {
                break;
            }
        }
        drop(stream);
        drop(c);
        server.stop().await;
    }
    let id = submitted.unwrap();
    let server = TestServer::start(dir_b.path(), fake_b.clone(), Some(TOKEN)).await;
    let mut c = server.client().await;
    let job = c.get_job(authed(pb::GetJobRequest { job_id: id.clone() }, TOKEN)).await.unwrap().into_inner();
    assert_ne!(job.status, "queued", "the job was running when stopped");
    assert_eq!(watch_to_end(&mut c, &id, TOKEN).await.last().unwrap().status, "succeeded");
    let resumed = results_of(&server, &id).await;
    assert_eq!(resumed.table1, undisturbed.table1);
    assert_eq!(resumed.figure2, undisturbed.figure2);
    assert_eq!(resumed.table2, undisturbed.table2);
    // Nothing completed was redone, and each stop lost at most the steps since a checkpoint.
    let resumed_iterations = fake_b.iterations_run.load(Ordering::SeqCst);
    assert!(resumed_iterations >= full_iterations);
    assert!(resumed_iterations <= full_iterations + 2 * 2, "{resumed_iterations} vs {full_iterations}");
    // The policies on disk are the same bytes.
    let policy = |d: &std::path::Path| {
        std::fs::read(d.join("jobs").join(&id).join("policies/master/difficult__pretrained/master.safetensors"))
            .unwrap()
    };
    assert_eq!(policy(dir_a.path()), policy(dir_b.path()));
    drop(c);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_v1_and_v1alpha_list_the_job_api_without_a_token() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(dir.path(), Arc::new(FakeTrainer::default()), Some(TOKEN)).await;
    drop(server.client().await);
    let url = format!("http://{}", server.addr);
    let v1 = {
        use tonic_reflection::pb::v1::ServerReflectionRequest;
        use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
        let channel = tonic::transport::Endpoint::from_shared(url.clone()).unwrap().connect().await.unwrap();
        let mut c = ServerReflectionClient::new(channel);
        let req = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut resp = c.server_reflection_info(tokio_stream::iter(vec![req])).await.unwrap().into_inner();
        match resp.message().await.unwrap().unwrap().message_response {
            Some(MessageResponse::ListServicesResponse(l)) => l.service.into_iter().map(|s| s.name).collect::<Vec<_>>(),
            other => panic!("unexpected {other:?}"),
        }
    };
    let v1alpha = {
        use tonic_reflection::pb::v1alpha::ServerReflectionRequest;
        use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse;
        let channel = tonic::transport::Endpoint::from_shared(url.clone()).unwrap().connect().await.unwrap();
        let mut c = ServerReflectionClient::new(channel);
        let req = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut resp = c.server_reflection_info(tokio_stream::iter(vec![req])).await.unwrap().into_inner();
        match resp.message().await.unwrap().unwrap().message_response {
            Some(MessageResponse::ListServicesResponse(l)) => l.service.into_iter().map(|s| s.name).collect::<Vec<_>>(),
            other => panic!("unexpected {other:?}"),
        }
    };
    for names in [&v1, &v1alpha] {
        assert!(names.iter().any(|n| n == metahrl_coordinator::SERVICE_NAME), "{names:?}");
        assert!(!names.iter().any(|n| n == "metahrl.v1.ActorGateway"), "{names:?}");
    }
    server.stop().await;
}

/// WatchJob sent one message per recorded step, each with the step's metrics: thousands for a
/// small job. It sends the state at once, a change of status or units at once, and steps and
/// metrics at most once per interval; the last message is GetJob's final state, and the
/// latest value of each metric is there without the steps' lists.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn watch_sends_what_changed_and_ends_on_the_final_state() {
    let mut counts = Vec::new();
    for every_step in [true, false] {
        let dir = tempfile::tempdir().unwrap();
        let trainer = Arc::new(FakeTrainer::new(Duration::from_millis(5)));
        let server = TestServer::start_with(dir.path(), trainer, Some(TOKEN), |c| {
            if every_step {
                c.watch_interval_ms = 0;
            }
        })
        .await;
        let mut c = server.client().await;
        let id = c.submit_job(authed(submit_req(&tiny_spec(8)), TOKEN)).await.unwrap().into_inner().job_id;
        let started = std::time::Instant::now();
        let watched = watch_to_end(&mut c, &id, TOKEN).await;
        let seconds = started.elapsed().as_secs();
        let last = watched.last().unwrap();
        let job = c.get_job(authed(pb::GetJobRequest { job_id: id.clone() }, TOKEN)).await.unwrap().into_inner();
        let p = job.progress.unwrap();
        assert_eq!(job.status, "succeeded");
        assert_eq!(
            (last.status.as_str(), last.units_done, last.units_total),
            ("succeeded", p.units_done, p.units_total)
        );
        assert_eq!((last.env_steps, &last.latest_metrics), (p.env_steps, &p.latest_metrics));
        assert!(watched.iter().all(|m| m.metrics.is_empty()), "WatchJob carries latest_metrics only");
        assert!(!p.metrics.is_empty(), "GetJob keeps the last step's metrics");
        let names: Vec<&str> = last.latest_metrics.iter().map(|m| m.name.as_str()).collect();
        for name in ["charts/episodic_return", "eval/success_fraction", "losses/approx_kl"] {
            assert!(names.contains(&name), "{name} in {names:?}");
        }
        let units = u64::from(last.units_total);
        if !every_step {
            // Each unit starts and ends once; the steps add one a second.
            let bound = 2 * units + seconds + 3;
            assert!(watched.len() as u64 <= bound, "{} messages for {units} units in {seconds} s", watched.len());
        }
        counts.push(watched.len());
        drop(c);
        server.stop().await;
    }
    eprintln!("WatchJob messages of tiny_spec(8): every step {}, what changed {}", counts[0], counts[1]);
    assert!(counts[1] < counts[0], "every step {} against changes {}", counts[0], counts[1]);
}
