//! What the coordinator tells a learner about each unit: the job's id and the unit's full
//! name, so that the learner's `unit starts job_id=... unit=...` lines say which job and which
//! unit. The learner logged an empty `job_id=`, and the MAML and the pre-trained unit of one
//! skill under the same name (`train_skill/+x`).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::common::{TestServer, authed, tiny_spec};
use metahrl_proto::pb;
use tonic::{Request, Response, Status};

const TOKEN: &str = "names";

/// A learner that records every unit it is asked to run and refuses it.
#[derive(Clone, Default)]
struct Recorder(Arc<Mutex<Vec<(String, String)>>>);

#[tonic::async_trait]
impl pb::learner_server::Learner for Recorder {
    type RunUnitStream = tokio_stream::wrappers::ReceiverStream<Result<pb::UnitEvent, Status>>;

    async fn run_unit(&self, request: Request<pb::RunUnitRequest>) -> Result<Response<Self::RunUnitStream>, Status> {
        let r = request.into_inner();
        self.0.lock().unwrap_or_else(|p| p.into_inner()).push((r.job_id, r.unit));
        Err(Status::aborted("recorded, not run"))
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learner_is_told_the_job_id_and_the_units_full_name() {
    let learner = Recorder::default();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let served = learner.clone();
    tokio::spawn(async move {
        tonic::transport::Server::builder()
            .add_service(pb::learner_server::LearnerServer::new(served))
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener))
            .await
    });
    let trainer = metahrl_coordinator::learner_client::RemoteTrainer::new(
        &[format!("http://{addr}")],
        None,
        tokio::runtime::Handle::current(),
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    // One unit at a time: the first is the plan's first, skills/+x with MAML.
    let server = TestServer::start_with(dir.path(), Arc::new(trainer), Some(TOKEN), |c| c.concurrent_units = 1).await;
    let mut c = server.client().await;
    let req = pb::SubmitJobRequest { spec: Some(pb::JobSpec::from(&tiny_spec(1))), preset: String::new() };
    let id = c.submit_job(authed(req, TOKEN)).await.unwrap().into_inner().job_id;
    let mut asked = Vec::new();
    for _ in 0..500 {
        asked = learner.0.lock().unwrap_or_else(|p| p.into_inner()).clone();
        if !asked.is_empty() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(asked.first(), Some(&(id.clone(), "skills/+x/maml_second_order".to_owned())), "{asked:?}");
    drop(c);
    server.stop().await;
}
