//! The coordinator's side of the learner service (`metahrl.v1.Learner`): [`RemoteTrainer`], a
//! [`Trainer`] whose units run in another process.
//!
//! The coordinator keeps every piece of state that matters; the learner keeps none. For each
//! unit it sends the unit's request, the files it reads and its last checkpoint, and follows
//! the stream: progress and checkpoints are recorded through the unit's [`Context`], output
//! files are written where the pipeline expects them. When the stream breaks (the learner
//! restarted, the network dropped), the unit is sent again with the newest checkpoint; a unit
//! is a pure function of its request and checkpoint, so the results do not depend on how often
//! that happens. The server side is `metahrl_trainer::service`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use metahrl_job::{Context, TrainError, Trainer, UnitOutcome, UnitRequest};
use metahrl_proto::pb;
use metahrl_proto::unit::MAX_MESSAGE_BYTES;
use tonic::{Request, Status};
use tracing::warn;

/// Why one attempt at a unit ended without an outcome.
enum Attempt {
    /// The unit itself failed, or the request is bad: retrying would fail the same way.
    Fatal(TrainError),
    /// The learner went away; retry from the newest checkpoint.
    Retry(String),
}

/// A [`Trainer`] in another process: the coordinator's side of `metahrl.v1.Learner`.
pub struct RemoteTrainer {
    endpoint: String,
    token: Option<String>,
    runtime: tokio::runtime::Handle,
    /// Pause between attempts when the learner is unreachable.
    pub retry_delay: Duration,
}

impl RemoteTrainer {
    /// `runtime` runs the gRPC client; units run on blocking threads, which wait on it.
    pub fn new(endpoint: String, token: Option<String>, runtime: tokio::runtime::Handle) -> Self {
        RemoteTrainer { endpoint, token, runtime, retry_delay: Duration::from_secs(1) }
    }

    fn run(&self, unit: UnitRequest, ctx: &mut dyn Context) -> Result<UnitOutcome, TrainError> {
        let mut inputs = Vec::new();
        for path in unit.inputs() {
            let data = std::fs::read(path).map_err(|e| TrainError::Failed(format!("input {}: {e}", path.display())))?;
            inputs.push(pb::UnitFile { name: path.display().to_string(), data: data.into() });
        }
        let outputs: HashMap<String, PathBuf> =
            unit.outputs().into_iter().map(|p| (p.display().to_string(), p.clone())).collect();
        let unit_request = pb::UnitRequest::from(&unit);
        let mut attempts = 0u32;
        loop {
            if ctx.stop_requested() {
                return Err(TrainError::Stopped);
            }
            let checkpoint =
                ctx.load_checkpoint()?.map(|(iteration, state)| pb::UnitCheckpoint { iteration, state: state.into() });
            let request = pb::RunUnitRequest {
                job_id: String::new(),
                unit: unit_name(&unit),
                unit_request: Some(unit_request.clone()),
                inputs: inputs.clone(),
                checkpoint,
            };
            match self.runtime.block_on(self.attempt(request, &outputs, ctx)) {
                Ok(outcome) => return Ok(outcome),
                Err(Attempt::Fatal(e)) => return Err(e),
                Err(Attempt::Retry(reason)) => {
                    attempts += 1;
                    warn!(endpoint = %self.endpoint, attempts, %reason, "learner unavailable; retrying the unit from its last checkpoint");
                    // Sleep in short slices so a cancel or shutdown is seen promptly.
                    let slices = (self.retry_delay.as_millis() / 50).max(1);
                    for _ in 0..slices {
                        if ctx.stop_requested() {
                            return Err(TrainError::Stopped);
                        }
                        std::thread::sleep(self.retry_delay / slices as u32);
                    }
                }
            }
        }
    }

    async fn attempt(
        &self,
        request: pb::RunUnitRequest,
        outputs: &HashMap<String, PathBuf>,
        ctx: &mut dyn Context,
    ) -> Result<UnitOutcome, Attempt> {
        let channel = tonic::transport::Endpoint::from_shared(self.endpoint.clone())
            .map_err(|e| Attempt::Fatal(TrainError::Failed(format!("learner endpoint {}: {e}", self.endpoint))))?
            .connect_timeout(Duration::from_secs(5))
            .connect()
            .await
            .map_err(|e| Attempt::Retry(format!("connecting: {e}")))?;
        let mut client = pb::learner_client::LearnerClient::new(channel)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let mut req = Request::new(request);
        if let Some(t) = &self.token {
            let value = format!("Bearer {t}")
                .parse()
                .map_err(|_| Attempt::Fatal(TrainError::Failed("the learner token is not valid header text".into())))?;
            req.metadata_mut().insert("authorization", value);
        }
        let status = |s: Status| match s.code() {
            tonic::Code::Aborted | tonic::Code::InvalidArgument | tonic::Code::Unauthenticated => {
                Attempt::Fatal(TrainError::Failed(format!("learner: {}", s.message())))
            }
            _ => Attempt::Retry(format!("{}: {}", s.code(), s.message())),
        };
        let mut stream = client.run_unit(req).await.map_err(status)?.into_inner();
        let fatal = |e: TrainError| match e {
            TrainError::Stopped => Attempt::Fatal(TrainError::Stopped),
            e => Attempt::Fatal(e),
        };
        loop {
            // Dropping `stream` on an early return closes it, which stops the unit remotely.
            let Some(ev) = stream.message().await.map_err(status)? else {
                return Err(Attempt::Retry("the stream ended without an outcome".into()));
            };
            match ev.event {
                Some(pb::unit_event::Event::Progress(p)) => ctx.report(p.into()).map_err(fatal)?,
                Some(pb::unit_event::Event::Checkpoint(c)) => {
                    ctx.save_checkpoint(c.iteration, &c.state).map_err(fatal)?
                }
                Some(pb::unit_event::Event::Output(f)) => {
                    let path = outputs.get(&f.name).ok_or_else(|| {
                        Attempt::Fatal(TrainError::Failed(format!("learner sent an unexpected output {}", f.name)))
                    })?;
                    write_atomic(path, &f.data).map_err(|e| Attempt::Fatal(e.into()))?;
                }
                Some(pb::unit_event::Event::Outcome(o)) => {
                    // A learner that sends a bad outcome would send it again: not retried.
                    return UnitOutcome::try_from(&o).map_err(|e| {
                        Attempt::Fatal(TrainError::Failed(format!(
                            "learner sent a bad outcome: {}",
                            e.within("outcome")
                        )))
                    });
                }
                None => return Err(Attempt::Fatal(TrainError::Failed("learner sent an empty event".into()))),
            }
        }
    }
}

fn unit_name(unit: &UnitRequest) -> String {
    match unit {
        UnitRequest::TrainSkill(j) => format!("train_skill/{}", j.skill.name()),
        UnitRequest::MetaTest(j) => format!("meta_test/{}/{}", j.preset.name(), j.skill.name()),
        UnitRequest::Master(j) => format!("master/{}", j.setting.name()),
        UnitRequest::Evaluate(j) => format!("evaluate/{}", j.setting.name()),
    }
}

fn write_atomic(path: &Path, data: &[u8]) -> std::io::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    metahrl_core::fs::write_atomic(path, data)
}

impl Trainer for RemoteTrainer {
    fn train_skill(&self, job: &metahrl_job::SkillTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        self.run(UnitRequest::TrainSkill(job.clone()), ctx).map(|_| ())
    }

    fn meta_test(
        &self,
        job: &metahrl_job::MetaTest,
        ctx: &mut dyn Context,
    ) -> Result<metahrl_job::MetaTestOutcome, TrainError> {
        match self.run(UnitRequest::MetaTest(job.clone()), ctx)? {
            UnitOutcome::MetaTest(o) => Ok(o),
            other => Err(TrainError::Failed(format!("learner returned {other:?} for a meta-test"))),
        }
    }

    fn train_master(&self, job: &metahrl_job::MasterTraining, ctx: &mut dyn Context) -> Result<(), TrainError> {
        self.run(UnitRequest::Master(job.clone()), ctx).map(|_| ())
    }

    fn evaluate_master(
        &self,
        job: &metahrl_job::EvaluateMaster,
        ctx: &mut dyn Context,
    ) -> Result<metahrl_job::EvaluationOutcome, TrainError> {
        match self.run(UnitRequest::Evaluate(job.clone()), ctx)? {
            UnitOutcome::Evaluate(o) => Ok(o),
            other => Err(TrainError::Failed(format!("learner returned {other:?} for an evaluation"))),
        }
    }
}
