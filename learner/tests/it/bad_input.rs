//! Bad input is an error naming what was wrong, and never leaves NaN (or changed) weights.

use crate::common::{ToyEnv, ToySampler, rollout};
use metahrl_core::policy::Head;
use metahrl_core::task::RolloutLength;
use metahrl_core::trajectory::Trajectory;
use metahrl_learner::batch::normalize_advantages;
use metahrl_learner::{LearnerError, Ppo, PpoConfig, RolloutRequest, SampleError, Sampler};

fn cfg() -> PpoConfig {
    PpoConfig { seed: 1, hidden: vec![8], rollout_length: RolloutLength::Steps(40), ..PpoConfig::default() }
}

fn data(ppo: &Ppo<f32>, env: ToyEnv) -> Trajectory {
    let req = RolloutRequest {
        env: env.clone(),
        policy: std::sync::Arc::new(ppo.bundle()),
        seed: 4,
        length: RolloutLength::Steps(40),
        deterministic: false,
    };
    rollout(&env, &req)
}

fn point() -> ToyEnv {
    ToyEnv::Point { target: [0.2, 0.1], horizon: 15 }
}

/// Runs `update` on `traj` and checks the error message and that nothing changed.
fn rejects(ppo: &mut Ppo<f32>, traj: Trajectory, needle: &str) {
    let (p, c, it) = (ppo.policy.clone(), ppo.critic.clone(), ppo.iteration);
    let norm = ppo.normalizer();
    let err = ppo.update(&[traj], &norm).expect_err("bad input must be rejected");
    assert!(err.to_string().contains(needle), "error {err:?} should name {needle}");
    assert_eq!((&ppo.policy, &ppo.critic, ppo.iteration), (&p, &c, it), "state changed on error");
    assert!(ppo.policy.iter().chain(&ppo.critic).all(|x| x.is_finite()));
}

#[test]
fn mismatched_dimensions_are_named() {
    let mut ppo = Ppo::<f32>::new(cfg(), 4, Head::Gaussian { act_dim: 2 }).expect("valid");
    let mut t = data(&ppo, point());
    t.obs_dim = 3;
    rejects(&mut ppo, t, "obs_dim");
    let mut t = data(&ppo, point());
    t.act_dim = 3;
    rejects(&mut ppo, t, "act_dim");
    let mut t = data(&ppo, point());
    t.actions.pop();
    rejects(&mut ppo, t, "actions");
}

#[test]
fn nan_observations_rewards_and_values_are_named() {
    let mut ppo = Ppo::<f32>::new(cfg(), 4, Head::Gaussian { act_dim: 2 }).expect("valid");
    let mut t = data(&ppo, point());
    t.obs[13] = f32::NAN;
    rejects(&mut ppo, t, "obs: value 13 is not finite");
    let mut t = data(&ppo, point());
    t.rewards[2] = f32::INFINITY;
    rejects(&mut ppo, t, "rewards");
    let mut t = data(&ppo, point());
    t.values[0] = f32::NAN;
    rejects(&mut ppo, t, "values");
    // Still trains afterwards.
    let t = data(&ppo, point());
    let norm = ppo.normalizer();
    ppo.update(&[t], &norm).expect("good data is accepted");
}

#[test]
fn nan_advantages_are_named() {
    let mut adv = vec![1.0, f64::NAN, 0.5];
    let err = normalize_advantages(&mut adv).expect_err("NaN advantage");
    assert!(matches!(err, LearnerError::NonFinite { what: "advantages", index: 1 }), "{err:?}");
    // Finite rewards whose discounted sum overflows the compute type (f32) are named too.
    let mut ppo = Ppo::<f32>::new(cfg(), 4, Head::Gaussian { act_dim: 2 }).expect("valid");
    let mut t = data(&ppo, point());
    t.rewards.iter_mut().for_each(|r| *r = f32::MAX);
    rejects(&mut ppo, t, "returns is not finite");
}

#[test]
fn bad_categorical_actions_are_named() {
    let mut ppo = Ppo::<f32>::new(cfg(), 67, Head::Categorical { n: 4 }).expect("valid");
    let mut t = data(&ppo, ToyEnv::Choice { dim: 67, n: 4, horizon: 10 });
    t.actions[5] = 7.0;
    rejects(&mut ppo, t, "action at step 5 is 7");
}

#[test]
fn bad_config_is_named() {
    let err = Ppo::<f32>::new(PpoConfig { minibatch_size: 0, ..cfg() }, 4, Head::Gaussian { act_dim: 2 })
        .expect_err("zero minibatch");
    assert!(err.to_string().contains("minibatch_size"), "{err}");
    let err = Ppo::<f32>::new(PpoConfig { gamma: f64::NAN, ..cfg() }, 4, Head::Gaussian { act_dim: 2 })
        .expect_err("NaN gamma");
    assert!(err.to_string().contains("gamma"), "{err}");
    let err = serde_json::from_str::<PpoConfig>(r#"{"clip": 0.1}"#).expect_err("unknown field");
    assert!(err.to_string().contains("clip"), "{err}");
}

/// A sampler that loses a trajectory.
struct Lossy(ToySampler);

impl Sampler for Lossy {
    type Env = ToyEnv;
    fn sample(&mut self, r: &[RolloutRequest<ToyEnv>]) -> Result<Vec<Trajectory>, SampleError> {
        let mut v = self.0.sample(r)?;
        v.pop();
        Ok(v)
    }
}

#[test]
fn a_short_sampler_answer_is_an_error() {
    let mut ppo = Ppo::<f32>::new(cfg(), 4, Head::Gaussian { act_dim: 2 }).expect("valid");
    let err = ppo.step(&mut Lossy(ToySampler::default()), &|_| point()).expect_err("missing trajectory");
    assert!(matches!(err, LearnerError::SampleCount { expected: 2, got: 1 }), "{err:?}");
}

/// A sampler whose third trajectory carries a NaN observation.
struct Poisoned(ToySampler);

impl Sampler for Poisoned {
    type Env = ToyEnv;
    fn sample(&mut self, r: &[RolloutRequest<ToyEnv>]) -> Result<Vec<Trajectory>, SampleError> {
        let mut v = self.0.sample(r)?;
        v[2].obs[1] = f32::NAN;
        Ok(v)
    }
}

#[test]
fn maml_names_the_bad_task_and_keeps_its_weights() {
    let cfg = metahrl_learner::MamlConfig {
        hidden: vec![8],
        meta_batch: 4,
        inner_length: RolloutLength::Episodes(2),
        outer_length: RolloutLength::Episodes(2),
        ..Default::default()
    };
    let mut maml = metahrl_learner::Maml::<f64>::new(cfg, 2, Head::Gaussian { act_dim: 2 }).expect("valid");
    let before = maml.psi.clone();
    let nav = |_| ToyEnv::Nav { goal: [0.1, 0.2], horizon: 5, step: 0.1 };
    let err = maml.step(&mut Poisoned(ToySampler::default()), &nav).expect_err("NaN observation");
    assert!(err.to_string().contains("trajectory 2: obs: value 1 is not finite"), "{err}");
    assert_eq!(maml.psi, before);
    assert_eq!(maml.iteration, 0);
}
