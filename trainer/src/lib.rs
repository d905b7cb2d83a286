//! `metahrl-trainer`: the learner service, the process `metahrl learner` runs (and the trainer
//! `metahrl run` embeds). It runs a job's units, one at a time, with the learner crate's
//! algorithms, sampling Ant rollouts on worker threads or through the actor pool.
//!
//! - [`AntTrainer`] (`ant_trainer.rs`): the [`metahrl_job::Trainer`] of the MuJoCo Ant; its
//!   units read top to bottom in one file each:
//!   - `skills.rs`: Algorithm 1 (MAML) and the pre-trained baseline;
//!   - `meta_test.rs`: Table 1 and Figure 2's fine-tuning and evaluation;
//!   - `master.rs`: Algorithm 2 (fine-tune and freeze the skills, PPO on the master) and the
//!     Table 2 evaluation.
//! - [`sampler`]: the learner's `Sampler` over Ant rollouts: [`LocalSampler`] (threads in this
//!   process) and [`PoolSampler`] (the actor pool).
//! - [`pool`]: the actor gateway (`metahrl.v1.ActorGateway`): registration, task issue and
//!   re-issue, chunk assembly over gRPC or shared memory.
//! - [`policy_file`]: trained policies as safetensors files.
//! - [`LearnerService`] (`service.rs`): `metahrl.v1.Learner`, the gRPC face a coordinator drives; [`run`] serves it
//!   (with the actor gateway and `/metrics`) until a shutdown future resolves.
//! - [`meta_test_once`]: `metahrl meta-test`, one meta-test of a policy file for a person.

mod ant_trainer;
mod master;
mod meta_test;
pub mod policy_file;
pub mod pool;
pub mod sampler;
mod service;
mod skills;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

pub use ant_trainer::{AntSampler, AntTrainer};
pub use master::{MasterRun, fine_tune, fine_tune_once, train_master_once};
pub use meta_test::meta_test_once;
use metahrl_serve::Auth;
pub use pool::{Pool, PoolConfig};
pub use sampler::{AntEnv, LocalSampler, PoolSampler};
pub use service::LearnerService;
use tokio::net::TcpListener;
use tracing::{error, info};

/// How a learner process samples.
#[derive(Debug)]
pub enum Sampling {
    /// Rollouts on this many threads in this process; no actor gateway.
    Local { threads: usize },
    /// Through actors attached to the gateway on `listener`.
    Actors { pool: PoolConfig, listener: TcpListener },
}

/// What `metahrl learner` runs with.
pub struct LearnerConfig {
    /// Who may drive units (the coordinator's token).
    pub auth: Auth,
    /// Unit scratch files: inputs, outputs, the trainer's checkpoint staging.
    pub scratch: PathBuf,
    pub sampling: Sampling,
    /// The Prometheus `/metrics` endpoint, if any.
    pub metrics: Option<TcpListener>,
}

#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    #[error("actor gateway: {0}")]
    Pool(#[from] pool::PoolError),
    #[error("gRPC server: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("the actor gateway stopped while the learner ran: {0}")]
    GatewayStopped(String),
}

/// Serves `metahrl.v1.Learner` on `listener` (and the actor gateway and `/metrics` when
/// configured) until `shutdown` resolves. A unit running then stops at its next step and its
/// stream ends `Unavailable`, so the coordinator runs it again from its last checkpoint.
pub async fn run(
    config: LearnerConfig,
    listener: TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), LearnerError> {
    // Replicas of a scaled learner service share their scratch volume and, in containers,
    // often their pid too: each process keeps its files in a directory of its own, removed
    // when it stops.
    let scratch = config.scratch.join(format!("learner-{}", pool::process_tag()));
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let stopped = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|s| *s).await;
    };
    let mut tasks = Vec::new();
    let mut pool_refusals = None;
    // The actor gateway ending before the shutdown (an error, a panic) would leave units
    // waiting for rollouts that can never arrive: the learner stops too, with an error, so
    // that its units go to another learner or to this one restarted.
    let (gateway_end_tx, gateway_end) = tokio::sync::oneshot::channel::<String>();
    let trainer: Arc<dyn metahrl_job::Trainer> = match config.sampling {
        Sampling::Local { threads } => AntTrainer::new(LocalSampler::new(threads.max(1)), scratch.clone()),
        Sampling::Actors { pool, listener: actors } => {
            let pool = Pool::new(pool)?;
            pool_refusals = Some(pool.clone());
            info!(addr = %local_addr(&actors), "actor gateway listening");
            let (p, rx) = (pool.clone(), stop_rx.clone());
            let gateway = tokio::spawn(async move { p.serve(actors, stopped(rx)).await });
            tasks.push(tokio::spawn(async move {
                let why = match gateway.await {
                    Ok(Ok(())) => return,
                    Ok(Err(e)) => e.to_string(),
                    Err(e) => format!("its task failed: {e}"),
                };
                error!(reason = %why, "actor gateway stopped; the learner stops too");
                let _ = gateway_end_tx.send(why);
            }));
            let sampler = PoolSampler::new(pool, tokio::runtime::Handle::current()).with_shutdown(stop_rx.clone());
            AntTrainer::new(sampler, scratch.clone())
        }
    };
    let service = LearnerService::new(trainer, scratch.clone(), stop_rx.clone());
    if let Some(pool) = pool_refusals {
        // The pool counts the actor gateway's refusals itself; copied at each scrape.
        let actors = service.telemetry.refusals(metahrl_serve::Api::Actors);
        service.telemetry.on_scrape(move |_| {
            actors.inner().fetch_max(pool.counters().auth_refused, std::sync::atomic::Ordering::Relaxed);
        });
    }
    if let Some(l) = config.metrics {
        let (t, rx) = (service.telemetry.clone(), stop_rx.clone());
        tasks.push(tokio::spawn(metahrl_serve::serve_metrics(l, t, stopped(rx))));
    }
    let gateway_failed = Arc::new(std::sync::Mutex::new(None));
    let shutdown = {
        let gateway_failed = gateway_failed.clone();
        async move {
            tokio::select! {
                _ = shutdown => info!("shutdown signal: stopping"),
                // Without a gateway the sender is gone at once and this branch is disabled.
                Ok(why) = gateway_end => {
                    *gateway_failed.lock().unwrap_or_else(|p| p.into_inner()) = Some(why);
                }
            }
            let _ = stop_tx.send(true);
        }
    };
    service::serve(service, config.auth, listener, shutdown).await?;
    for t in tasks {
        let _ = t.await;
    }
    let _ = std::fs::remove_dir_all(&scratch);
    match gateway_failed.lock().unwrap_or_else(|p| p.into_inner()).take() {
        Some(why) => Err(LearnerError::GatewayStopped(why)),
        None => Ok(()),
    }
}

fn local_addr(l: &TcpListener) -> String {
    l.local_addr().map_or_else(|_| "?".to_owned(), |a: SocketAddr| a.to_string())
}
