//! The learner's long loops give up within one step when their stop check says so, whatever
//! their sizes (PPO's epochs x minibatches, MAML's outer steps x minibatches, meta-test's
//! updates), and leave the learner as it was: a cancelled unit resumes from its checkpoint.
//! The checks are counted, not timed: a check that says "stop" must be the last one asked.

use std::cell::Cell;

use crate::common::{ToyEnv, ToySampler, nav_goal};
use metahrl_core::policy::Head;
use metahrl_core::task::RolloutLength;
use metahrl_learner::{LearnerError, Maml, MamlConfig, MetaTestConfig, Ppo, PpoConfig, meta_test_or_stop};

fn nav(seed: u64) -> ToyEnv {
    ToyEnv::Nav { goal: nav_goal(seed), horizon: 10, step: 0.1 }
}

/// A stop check that says "stop" from its `at`-th call on (1-based), counting its calls.
struct StopAt {
    at: u64,
    calls: Cell<u64>,
}

impl StopAt {
    fn new(at: u64) -> Self {
        StopAt { at, calls: Cell::new(0) }
    }
    fn check(&self) -> bool {
        self.calls.set(self.calls.get() + 1);
        self.calls.get() >= self.at
    }
}

#[test]
fn a_ppo_update_of_many_minibatch_steps_stops_within_one() {
    // 100 epochs of 40 minibatches of 1: 4,000 steps in one update.
    let cfg = PpoConfig {
        seed: 4,
        hidden: vec![8],
        rollouts_per_update: 4,
        rollout_length: RolloutLength::Episodes(1),
        update_epochs: 100,
        minibatch_size: 1,
        target_kl: None,
        ..PpoConfig::default()
    };
    let mut ppo = Ppo::<f32>::new(cfg.clone(), 2, Head::Gaussian { act_dim: 2 }).unwrap();
    let before = (ppo.policy.clone(), ppo.iteration);
    let mut s = ToySampler::default();
    // Checks: one after sampling, then one before each minibatch step; stop at the 6th.
    let stop = StopAt::new(6);
    let e = ppo.step_or_stop(&mut s, &nav, &|| stop.check()).unwrap_err();
    assert!(matches!(e, LearnerError::Interrupted), "{e}");
    assert_eq!(stop.calls.get(), 6, "the update went on after its stop check said stop");
    assert_eq!((ppo.policy.clone(), ppo.iteration), before, "an interrupted update changes nothing");
    // And the same learner, not stopped, takes the whole update from where it was.
    let mut fresh = Ppo::<f32>::new(cfg, 2, Head::Gaussian { act_dim: 2 }).unwrap();
    let a = ppo.step(&mut ToySampler::default(), &nav).unwrap();
    fresh.step(&mut ToySampler::default(), &nav).unwrap();
    assert_eq!(a.minibatch_steps, 4_000);
    assert_eq!(ppo.policy, fresh.policy, "the interrupted learner's update differs from a fresh one's");
}

#[test]
fn a_maml_meta_step_of_many_outer_steps_stops_within_one() {
    let cfg = MamlConfig {
        seed: 8,
        hidden: vec![8],
        meta_batch: 4,
        inner_length: RolloutLength::Episodes(1),
        outer_length: RolloutLength::Episodes(1),
        outer_steps: 100,
        outer_minibatches: 4,
        outer_target_kl: None,
        ..MamlConfig::default()
    };
    let mut maml = Maml::<f64>::new(cfg, 2, Head::Gaussian { act_dim: 2 }).unwrap();
    let before = (maml.psi.clone(), maml.iteration);
    // Checks: before the inner sampling, before the outer sampling, then before each of the
    // 400 outer minibatch steps; stop at the 5th (the third outer step).
    for at in [1, 2, 5] {
        let stop = StopAt::new(at);
        let e = maml.step_or_stop(&mut ToySampler::default(), &nav, &|| stop.check()).unwrap_err();
        assert!(matches!(e, LearnerError::Interrupted), "{e}");
        assert_eq!(stop.calls.get(), at, "the meta-step went on after its stop check said stop");
        assert_eq!((maml.psi.clone(), maml.iteration), before, "an interrupted meta-step changes nothing");
    }
    let full = maml.step(&mut ToySampler::default(), &nav).unwrap();
    assert_eq!(full.outer_steps, 400);
}

#[test]
fn a_meta_test_of_many_updates_stops_within_one() {
    let cfg = PpoConfig { seed: 2, hidden: vec![8], ..PpoConfig::default() };
    let init = Ppo::<f32>::new(cfg, 2, Head::Gaussian { act_dim: 2 }).unwrap().bundle();
    let mt = MetaTestConfig {
        seed: 3,
        updates: 1_000,
        length: RolloutLength::Episodes(1),
        eval_length: RolloutLength::Episodes(1),
        ..MetaTestConfig::default()
    };
    let mut s = ToySampler::default();
    let stop = StopAt::new(3);
    let e = meta_test_or_stop(&mut s, &nav(1), &init, &mt, &|| stop.check()).unwrap_err();
    assert!(matches!(e, LearnerError::Interrupted), "{e}");
    assert_eq!(stop.calls.get(), 3);
    assert_eq!(s.steps, 2 * 10, "two updates' episodes of 10 steps, then the stop");
}
