//! The master's PPO before its first reward: a batch that pays nothing carries no information
//! about which choice is better, so a hundred such updates must leave the choice open, and the
//! first rewards must still be learned from. The tasks have the master's shape (a 4-way choice
//! from 67 observations, 4 episodes of 50 decisions per update).

use crate::common::{ToyEnv, ToySampler};
use metahrl_core::policy::Head;
use metahrl_learner::hyper::default_master_ppo;
use metahrl_learner::ppo::AdvantageNorm;
use metahrl_learner::{Ppo, PpoConfig};

const UNIFORM: f64 = std::f64::consts::LN_2 * 2.0;

/// The entropy of the choice (the mean over the update's minibatches) after 100 updates.
fn entropy_after_100_silent_updates(cfg: PpoConfig) -> f64 {
    let cfg = PpoConfig { rollouts_per_update: 4, ..cfg };
    let mut ppo = Ppo::<f32>::new(cfg, 67, Head::Categorical { n: 4 }).expect("valid config");
    let mut sampler = ToySampler::default();
    let env = |_| ToyEnv::Silent { dim: 67, horizon: 50 };
    let mut entropy = f64::NAN;
    for _ in 0..100 {
        entropy = ppo.step(&mut sampler, &env).expect("toy data is valid").entropy;
    }
    entropy
}

#[test]
fn the_masters_choice_stays_open_while_no_reward_arrives() {
    for seed in [1, 2] {
        let h = entropy_after_100_silent_updates(PpoConfig { seed, ..default_master_ppo() });
        // The initial policy is uniform to within its output layer's small weights.
        assert!((h - UNIFORM).abs() < 0.01, "seed {seed}: entropy {h:.3} after 100 updates without reward");
    }
}

#[test]
fn batch_normalised_steps_on_silent_batches_close_the_choice() {
    // Why the master does not step on a silent batch: its advantages are the critic's errors,
    // scaled to unit size by batch normalisation, and a hundred such steps make the choice
    // nearly deterministic (about 0.3) with nothing learned. Leaving the advantages unscaled
    // only slows this (Adam steps at full rate whatever the gradient's size).
    let cfg = PpoConfig { seed: 1, policy_step_without_reward: true, ..default_master_ppo() };
    assert_eq!(cfg.norm_adv, AdvantageNorm::Batch);
    let h = entropy_after_100_silent_updates(cfg);
    assert!(h < 1.0, "entropy {h:.3} after 100 updates without reward, from {UNIFORM:.3}");
}

#[test]
fn the_master_still_learns_from_its_rewards() {
    // The 4-way choice that pays 1 for the arg-max of the first 4 observations: 12.5 of 50 at
    // random, 50 always right; a batch without reward never happens here, so this is the
    // master's PPO as it learns once the goal has been found.
    let cfg = PpoConfig {
        seed: 3,
        hidden: vec![32, 32],
        rollouts_per_update: 4,
        adam: metahrl_learner::optim::AdamConfig { lr: 3e-3, ..Default::default() },
        ..default_master_ppo()
    };
    let mut ppo = Ppo::<f32>::new(cfg, 67, Head::Categorical { n: 4 }).expect("valid config");
    let mut sampler = ToySampler::default();
    let env = |_| ToyEnv::Choice { dim: 67, n: 4, horizon: 50 };
    let mut last = 0.0;
    for _ in 0..60 {
        let m = ppo.step(&mut sampler, &env).expect("toy data is valid");
        assert!(m.policy_stepped, "every batch here has rewards");
        last = m.episodic_return.expect("every episode ends at its time limit");
    }
    assert!(last > 30.0, "return {last:.1} of 50 after 60 updates (12.5 at random)");
}
