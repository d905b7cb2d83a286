//! PPO learns the toy tasks: a 2-D point reaching an observed target (Gaussian head) and a
//! 4-way choice from a 67-dim observation (categorical head, the master's shape).

use crate::common::{ToyEnv, ToySampler};
use metahrl_core::policy::Head;
use metahrl_core::rng::Rng;
use metahrl_core::task::RolloutLength;
use metahrl_learner::{Ppo, PpoConfig};

fn point_target(seed: u64) -> ToyEnv {
    let mut r = Rng::new(seed);
    ToyEnv::Point { target: [r.uniform(-0.5, 0.5) as f32, r.uniform(-0.5, 0.5) as f32], horizon: 30 }
}

/// Mean episodic return over the last 5 updates.
fn train(cfg: PpoConfig, obs_dim: usize, head: Head, env: impl Fn(u64) -> ToyEnv, updates: usize) -> (f64, f64) {
    let mut ppo = Ppo::<f32>::new(cfg, obs_dim, head).expect("valid config");
    let mut sampler = ToySampler::default();
    let mut returns = Vec::new();
    for _ in 0..updates {
        let m = ppo.step(&mut sampler, &env).expect("toy data is valid");
        for (name, v) in m.named() {
            assert!(v.is_finite(), "{name} = {v}");
        }
        returns.push(m.episodic_return.expect("every episode ends at the time limit"));
    }
    let first = returns[..5].iter().sum::<f64>() / 5.0;
    let last = returns[returns.len() - 5..].iter().sum::<f64>() / 5.0;
    (first, last)
}

#[test]
fn ppo_reaches_the_target_for_three_seeds() {
    // Random policy: about -22 per episode; walking straight to the target: about -4.
    for seed in [1, 2, 3] {
        let cfg = PpoConfig {
            seed,
            hidden: vec![32, 32],
            rollouts_per_update: 8,
            rollout_length: RolloutLength::Episodes(1),
            adam: metahrl_learner::optim::AdamConfig { lr: 3e-3, ..Default::default() },
            gamma: 0.99,
            ..PpoConfig::default()
        };
        let (first, last) = train(cfg, 4, Head::Gaussian { act_dim: 2 }, point_target, 60);
        eprintln!("seed {seed}: return {first:.2} -> {last:.2}");
        assert!(last > -10.0, "seed {seed}: return {first:.2} -> {last:.2}, threshold -10");
    }
}

#[test]
fn ppo_learns_the_categorical_choice() {
    // Random choice: 16 * 1/4 = 4 per episode; always right: 16.
    let cfg = PpoConfig {
        seed: 4,
        hidden: vec![32, 32],
        rollouts_per_update: 4,
        rollout_length: RolloutLength::Episodes(4),
        adam: metahrl_learner::optim::AdamConfig { lr: 3e-3, ..Default::default() },
        ..PpoConfig::default()
    };
    let env = |_| ToyEnv::Choice { dim: 67, n: 4, horizon: 16 };
    let (first, last) = train(cfg, 67, Head::Categorical { n: 4 }, env, 80);
    eprintln!("choice: return {first:.2} -> {last:.2}");
    assert!(last > 10.0, "return {first:.2} -> {last:.2}, threshold 10");
}
