//! CancelJob stops a running unit within one step of the learner's long loops, whatever the
//! job's budget: a meta-test of a thousand updates (which reports only at its end) cancelled
//! during its first batch samples no second one, and the job reads `cancelled`.
//!
//! The bound counts batches, not seconds: the test's sampler cancels the job itself, from
//! inside the meta-test's first batch, and counts the batches the unit asks for afterwards.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use metahrl_coordinator::{Coordinator, JobSpec};
use metahrl_core::{EnvConfig, Trajectory};
use metahrl_job::Trainer;
use metahrl_learner::sampler::{RolloutRequest, SampleError, Sampler};
use metahrl_trainer::{AntEnv, AntSampler, AntTrainer, LocalSampler};

/// Rollouts on one thread; the first batch in `target` (the meta-test's configuration) calls
/// `on_target`, and every batch there is counted.
#[derive(Clone)]
struct Watch {
    inner: LocalSampler,
    target: EnvConfig,
    batches: Arc<AtomicU64>,
    on_target: Arc<OnceLock<Box<dyn Fn() + Send + Sync>>>,
}

impl Sampler for Watch {
    type Env = AntEnv;

    fn sample(&mut self, requests: &[RolloutRequest<AntEnv>]) -> Result<Vec<Trajectory>, SampleError> {
        let out = self.inner.sample(requests)?;
        if requests.iter().any(|r| r.env.config == self.target) && self.batches.fetch_add(1, Ordering::SeqCst) == 0 {
            let cancel = self.on_target.get().expect("the test sets the callback before the job runs");
            cancel();
        }
        Ok(out)
    }
}

impl AntSampler for Watch {}

fn spec() -> JobSpec {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let text =
        std::fs::read_to_string(root.join("examples/tiny.json")).expect("examples/tiny.json is in the repository");
    let mut v: serde_json::Value = serde_json::from_str(&text).expect("tiny.json is JSON");
    let s = &mut v["spec"];
    s["name"] = "cancel-meta-test".into();
    s["stages"] = serde_json::json!(["skills", "meta_test"]);
    s["skills"] = serde_json::json!(["+x"]);
    s["table2_presets"] = serde_json::json!([]);
    let b = &mut s["budget"];
    // Short skills (one MAML iteration, one PPO update), then a meta-test at the largest
    // number of updates a job may ask for: before the fix it ran all of them after a cancel.
    b["meta_iterations"] = 1.into();
    b["pretrain_iterations"] = 1.into();
    b["episode_length"] = 20.into();
    b["meta_test_updates"] = metahrl_job::limits::MAX_META_TEST_UPDATES.into();
    b["meta_test_eval_episodes"] = 1.into();
    serde_json::from_value(v["spec"].take()).expect("the modified tiny job is a spec")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_stops_a_long_meta_test_within_one_update() {
    let dir = tempfile::tempdir().unwrap();
    let spec = spec();
    let target = spec.table1_presets[0].config();
    let batches = Arc::new(AtomicU64::new(0));
    let on_target: Arc<OnceLock<Box<dyn Fn() + Send + Sync>>> = Arc::default();
    let sampler = Watch { inner: LocalSampler::new(1), target, batches: batches.clone(), on_target: on_target.clone() };
    let trainer: Arc<dyn Trainer> = AntTrainer::new(sampler, dir.path().join("scratch"));
    let coordinator = Coordinator::open(dir.path().join("data"), trainer).unwrap();
    coordinator.set_concurrent_units(1);
    let id = coordinator.submit(spec).unwrap().id;
    let weak = Arc::downgrade(&coordinator);
    let job = id.clone();
    let _ = on_target.set(Box::new(move || {
        let c = weak.upgrade().expect("the coordinator outlives its running job");
        let r = c.cancel(&job).expect("the job exists");
        assert_eq!(r.status.name(), "running", "a running job is cancelled at its unit's next check");
    }));
    tokio::spawn(coordinator.clone().scheduler());
    // A liveness bound only (the assertions below count batches): the skills take seconds.
    let deadline = Instant::now() + Duration::from_secs(600);
    let record = loop {
        let r = coordinator.store.get(&id).unwrap().expect("the job exists");
        if r.status.is_terminal() {
            break r;
        }
        assert!(Instant::now() < deadline, "the job did not end: {:?}", r.progress);
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    coordinator.begin_shutdown();
    assert_eq!(record.status.name(), "cancelled", "{:?}", record.error);
    assert_eq!(
        batches.load(Ordering::SeqCst),
        1,
        "the meta-test went on sampling after the cancel (of {} updates)",
        metahrl_job::limits::MAX_META_TEST_UPDATES
    );
    assert!(record.results.table1.is_empty(), "a cancelled meta-test has no row");
    assert_eq!(record.units_done(), 2, "both skills units finished before the cancel");
}
