//! The coordinator's side of the learner service (`metahrl.v1.Learner`): [`RemoteTrainer`], a
//! [`Trainer`] whose units run in other processes, on any number of learners.
//!
//! The coordinator keeps every piece of state that matters; the learners keep none. For each
//! unit it sends the unit's request, the files it reads and its last checkpoint, and follows
//! the stream: progress and checkpoints are recorded through the unit's [`Context`], output
//! files are written where the pipeline expects them. When the stream breaks (the learner
//! restarted, the network dropped), the unit is sent again with the newest checkpoint; a unit
//! is a pure function of its request and checkpoint, so the results do not depend on how often
//! that happens, nor on which learner runs it. The server side is `metahrl_trainer::service`.
//!
//! Learners: every address of every `--learner` URL ([`metahrl_serve::resolve`]; Docker's DNS
//! names each replica of a scaled service), resolved again each time a unit is assigned or
//! re-issued. A unit goes to the learner with the fewest units of this coordinator running
//! (ties: the first address in sorted order); a learner whose connection or stream failed is
//! left out for [`RemoteTrainer::down_for`], and the unit goes to another one meanwhile, or
//! waits for one to come back.

use std::collections::{BTreeMap, HashMap};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use metahrl_job::{Context, TrainError, Trainer, UnitOutcome, UnitRequest};
use metahrl_proto::pb;
use metahrl_proto::unit::MAX_MESSAGE_BYTES;
use metahrl_serve::resolve::{ResolveError, ServerAddr, ServerUrl, resolve_all};
use tonic::{Request, Status};
use tracing::{info, warn};

/// How often a unit waiting for the learner's next event looks for a cancel or shutdown.
const STOP_POLL: Duration = Duration::from_millis(100);

/// Why one attempt at a unit ended without an outcome.
enum Attempt {
    /// The unit itself failed, or the request is bad: retrying would fail the same way.
    Fatal(TrainError),
    /// The learner went away; retry from the newest checkpoint.
    Retry(String),
}

#[derive(Debug, thiserror::Error)]
pub enum LearnerSetError {
    #[error("no learner URL given")]
    Empty,
    #[error("learner {0}")]
    Url(#[from] ResolveError),
}

/// What the coordinator knows of one learner (one address).
#[derive(Debug, Default, Clone, PartialEq)]
struct Load {
    /// Units of this coordinator running there now.
    running: usize,
    /// Left out of assignments until then: its connection or stream failed.
    down_until: Option<Instant>,
}

/// The learners' loads by address; assignments are made under its lock.
#[derive(Debug, Default)]
struct Loads(BTreeMap<SocketAddr, Load>);

impl Loads {
    /// The learner for the next unit among `candidates` (sorted): not down, fewest running,
    /// the first of those. Counts the unit as running there.
    fn assign(&mut self, candidates: &[ServerAddr], now: Instant) -> Option<(ServerAddr, usize)> {
        // Forget learners that are gone from the names and idle, so the map stays small.
        self.0.retain(|addr, l| {
            l.running > 0 || l.down_until.is_some_and(|t| t > now) || candidates.iter().any(|c| c.addr == *addr)
        });
        let up = |c: &&ServerAddr| self.0.get(&c.addr).and_then(|l| l.down_until).is_none_or(|t| t <= now);
        let chosen = candidates.iter().filter(up).min_by_key(|c| self.0.get(&c.addr).map_or(0, |l| l.running))?.clone();
        let load = self.0.entry(chosen.addr).or_default();
        load.running += 1;
        load.down_until = None;
        Some((chosen, load.running))
    }

    fn finish(&mut self, addr: SocketAddr) {
        if let Some(l) = self.0.get_mut(&addr) {
            l.running = l.running.saturating_sub(1);
        }
    }

    fn mark_down(&mut self, addr: SocketAddr, until: Instant) {
        self.0.entry(addr).or_default().down_until = Some(until);
    }
}

/// A unit counted as running on a learner until dropped.
struct Assignment<'a> {
    loads: &'a Mutex<Loads>,
    learner: ServerAddr,
}

impl Drop for Assignment<'_> {
    fn drop(&mut self) {
        lock(self.loads).finish(self.learner.addr);
    }
}

fn lock(loads: &Mutex<Loads>) -> std::sync::MutexGuard<'_, Loads> {
    // The map stays consistent at every step, so a panic elsewhere leaves it usable.
    loads.lock().unwrap_or_else(|p| p.into_inner())
}

/// A [`Trainer`] in other processes: the coordinator's side of `metahrl.v1.Learner`, over a
/// set of learners. Its methods may be called from several threads at once, one unit each.
pub struct RemoteTrainer {
    urls: Vec<ServerUrl>,
    token: Option<String>,
    runtime: tokio::runtime::Handle,
    loads: Mutex<Loads>,
    /// Pause before trying again when no learner is up.
    pub retry_delay: Duration,
    /// How long a learner whose connection or stream failed gets no units.
    pub down_for: Duration,
}

impl RemoteTrainer {
    /// `urls`: the learners (`http://host:port`; a host may name several). `runtime` runs the
    /// gRPC client; units run on blocking threads, which wait on it.
    pub fn new(
        urls: &[String],
        token: Option<String>,
        runtime: tokio::runtime::Handle,
    ) -> Result<Self, LearnerSetError> {
        let urls = urls.iter().map(|u| ServerUrl::parse(u)).collect::<Result<Vec<_>, _>>()?;
        if urls.is_empty() {
            return Err(LearnerSetError::Empty);
        }
        Ok(RemoteTrainer {
            urls,
            token,
            runtime,
            loads: Mutex::default(),
            retry_delay: Duration::from_secs(1),
            down_for: Duration::from_secs(2),
        })
    }

    /// Resolves the learners again and assigns the unit to one; `Err` says why none is free.
    fn assign(&self) -> Result<(Assignment<'_>, usize), String> {
        let (candidates, errors) = self.runtime.block_on(resolve_all(&self.urls));
        let reasons = || errors.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("; ");
        if candidates.is_empty() {
            return Err(format!("no learner address resolved: {}", reasons()));
        }
        if !errors.is_empty() {
            warn!(errors = %reasons(), "some learner URLs did not resolve; using the others");
        }
        match lock(&self.loads).assign(&candidates, Instant::now()) {
            Some((learner, running)) => Ok((Assignment { loads: &self.loads, learner }, running)),
            None => Err(format!("all {} learner(s) are down", candidates.len())),
        }
    }

    /// Sleeps `retry_delay` in short slices, so a cancel or shutdown is seen promptly.
    fn pause(&self, ctx: &dyn Context) -> Result<(), TrainError> {
        let slices = (self.retry_delay.as_millis() / 50).max(1);
        for _ in 0..slices {
            if ctx.stop_requested() {
                return Err(TrainError::Stopped);
            }
            std::thread::sleep(self.retry_delay / slices as u32);
        }
        Ok(())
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
        // The pipeline's names, so that the learner's log lines of a unit read like the
        // coordinator's; outside a pipeline (no job) the request's own.
        let (job_id, key) = ctx.identity();
        let (job_id, name) = (job_id.to_owned(), if key.is_empty() { unit_name(&unit) } else { key.to_owned() });
        let mut attempts = 0u32;
        loop {
            if ctx.stop_requested() {
                return Err(TrainError::Stopped);
            }
            let (assignment, running) = match self.assign() {
                Ok(a) => a,
                Err(reason) => {
                    attempts += 1;
                    warn!(%job_id, unit = %name, attempts, %reason, "no learner available; waiting for one");
                    ctx.waiting(Some(format!(
                        "no learner available ({reason}); retrying every {} ms (attempt {attempts})",
                        self.retry_delay.as_millis()
                    )));
                    self.pause(ctx)?;
                    continue;
                }
            };
            let learner = &assignment.learner;
            ctx.waiting(None);
            // Re-read on every attempt: the newest checkpoint, whichever learner made it.
            let checkpoint =
                ctx.load_checkpoint()?.map(|(iteration, state)| pb::UnitCheckpoint { iteration, state: state.into() });
            info!(
                %job_id,
                unit = %name,
                learner = %learner.addr,
                attempt = attempts + 1,
                resumed = checkpoint.is_some(),
                learner_units = running,
                "unit assigned to a learner"
            );
            let request = pb::RunUnitRequest {
                job_id: job_id.clone(),
                unit: name.clone(),
                unit_request: Some(unit_request.clone()),
                inputs: inputs.clone(),
                checkpoint,
            };
            match self.runtime.block_on(self.attempt(&learner.url, request, &outputs, ctx)) {
                Ok(outcome) => return Ok(outcome),
                Err(Attempt::Fatal(e)) => return Err(e),
                Err(Attempt::Retry(reason)) => {
                    attempts += 1;
                    lock(&self.loads).mark_down(learner.addr, Instant::now() + self.down_for);
                    warn!(
                        %job_id,
                        unit = %name,
                        learner = %learner.addr,
                        attempts,
                        %reason,
                        down_ms = self.down_for.as_millis() as u64,
                        "learner unavailable; marked down, the unit goes again from its last checkpoint"
                    );
                    ctx.waiting(Some(format!(
                        "learner {} unavailable ({reason}); the unit goes again from its last checkpoint (attempt {attempts})",
                        learner.addr
                    )));
                }
            }
        }
    }

    async fn attempt(
        &self,
        url: &str,
        request: pb::RunUnitRequest,
        outputs: &HashMap<String, PathBuf>,
        ctx: &mut dyn Context,
    ) -> Result<UnitOutcome, Attempt> {
        let channel = tonic::transport::Endpoint::from_shared(url.to_owned())
            .map_err(|e| Attempt::Fatal(TrainError::Failed(format!("learner endpoint {url}: {e}"))))?
            .connect_timeout(Duration::from_secs(5))
            // A learner that vanished without closing the connection (host down, network cut)
            // is found by the pings, and its unit goes to another learner.
            .http2_keep_alive_interval(Duration::from_secs(20))
            .keep_alive_timeout(Duration::from_secs(20))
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
            // Dropping `stream` on an early return closes it, which stops the unit remotely
            // (the learner checks for a closed stream inside its long loops, too). Not only at
            // the next event: a unit may go minutes between events (a meta-test reports once),
            // so a cancel or shutdown is looked for while waiting.
            let next = loop {
                tokio::select! {
                    // Cancel-safe: the stream keeps any partly read message.
                    m = stream.message() => break m,
                    _ = tokio::time::sleep(STOP_POLL) => {
                        if ctx.stop_requested() {
                            return Err(Attempt::Fatal(TrainError::Stopped));
                        }
                    }
                }
            };
            let Some(ev) = next.map_err(status)? else {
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

/// A unit's name from its request alone, its initialisation included: the MAML and the
/// pre-trained unit of one skill are two units.
fn unit_name(unit: &UnitRequest) -> String {
    match unit {
        UnitRequest::TrainSkill(j) => {
            let init = match j.method {
                metahrl_job::SkillMethod::Maml(v) => metahrl_job::Init::Maml(v),
                metahrl_job::SkillMethod::Pretrain => metahrl_job::Init::Pretrained,
            };
            format!("train_skill/{}/{}", j.skill.name(), init.name())
        }
        UnitRequest::MetaTest(j) => format!("meta_test/{}/{}/{}", j.preset.name(), j.skill.name(), j.init.name()),
        UnitRequest::Master(j) => format!("master/{}/{}", j.setting.name(), j.init.name()),
        UnitRequest::Evaluate(j) => format!("evaluate/{}/{}", j.setting.name(), j.init.name()),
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

#[cfg(test)]
mod tests {
    use super::*;

    fn learners(n: u8) -> Vec<ServerAddr> {
        (1..=n)
            .map(|i| {
                let addr: SocketAddr = format!("10.0.0.{i}:50052").parse().expect("a socket address");
                ServerAddr { addr, url: format!("http://{addr}") }
            })
            .collect()
    }

    fn chosen(loads: &mut Loads, candidates: &[ServerAddr], now: Instant) -> Option<u8> {
        loads.assign(candidates, now).map(|(l, _)| match l.addr.ip() {
            std::net::IpAddr::V4(ip) => ip.octets()[3],
            std::net::IpAddr::V6(_) => unreachable!("the test uses IPv4"),
        })
    }

    #[test]
    fn units_go_to_the_least_busy_learner_first_address_on_ties() {
        let (mut loads, all, now) = (Loads::default(), learners(3), Instant::now());
        assert_eq!(chosen(&mut loads, &all, now), Some(1));
        assert_eq!(chosen(&mut loads, &all, now), Some(2));
        assert_eq!(chosen(&mut loads, &all, now), Some(3));
        assert_eq!(chosen(&mut loads, &all, now), Some(1));
        loads.finish(all[1].addr);
        assert_eq!(chosen(&mut loads, &all, now), Some(2));
    }

    #[test]
    fn a_learner_marked_down_gets_no_units_until_its_backoff_ends() {
        let (mut loads, all, now) = (Loads::default(), learners(2), Instant::now());
        loads.mark_down(all[0].addr, now + Duration::from_secs(2));
        assert_eq!(chosen(&mut loads, &all, now), Some(2));
        assert_eq!(chosen(&mut loads, &all, now), Some(2));
        loads.mark_down(all[1].addr, now + Duration::from_secs(2));
        assert_eq!(chosen(&mut loads, &all, now), None, "every learner is down");
        // Back after the backoff: the idle one first.
        assert_eq!(chosen(&mut loads, &all, now + Duration::from_secs(3)), Some(1));
    }

    #[test]
    fn learners_that_leave_the_names_are_forgotten_once_idle() {
        let (mut loads, all, now) = (Loads::default(), learners(2), Instant::now());
        assert_eq!(chosen(&mut loads, &all, now), Some(1));
        assert_eq!(chosen(&mut loads, &all[1..], now), Some(2));
        assert!(loads.0.contains_key(&all[0].addr), "still running a unit");
        loads.finish(all[0].addr);
        assert_eq!(chosen(&mut loads, &all[1..], now), Some(2));
        assert!(!loads.0.contains_key(&all[0].addr));
        // A learner never seen before counts as idle.
        assert_eq!(chosen(&mut loads, &learners(3)[2..], now), Some(3));
    }

    #[test]
    fn urls_are_checked_when_the_trainer_is_made() {
        let rt = tokio::runtime::Builder::new_current_thread().build().expect("a runtime");
        let ok = RemoteTrainer::new(&["http://learner:50052".into()], None, rt.handle().clone());
        assert!(ok.is_ok());
        assert!(matches!(RemoteTrainer::new(&[], None, rt.handle().clone()), Err(LearnerSetError::Empty)));
        let bad = RemoteTrainer::new(&["learner:50052".into()], None, rt.handle().clone());
        assert!(matches!(bad, Err(LearnerSetError::Url(_))));
    }
}
