//! The PPO and MAML options the Ant needs, each held to its behaviour: the KL stop stops, the
//! schedule reaches its end, reward scaling is in the checkpoint and out of the reports,
//! normalisers stay frozen at evaluation, the project's skill defaults learn, and MAML's outer
//! loop obeys its own KL stop and minibatches without depending on the thread count.

use crate::common::{ToyEnv, ToySampler, nav_goal};
use metahrl_core::policy::Head;
use metahrl_core::task::RolloutLength;
use metahrl_learner::optim::AdamConfig;
use metahrl_learner::ppo::{AdvantageNorm, LrSchedule, WeightInit};
use metahrl_learner::{Hyperparameters, Maml, MamlConfig, MetaTestConfig, Ppo, PpoConfig, meta_test};

fn point(seed: u64) -> ToyEnv {
    ToyEnv::Point { target: nav_goal(seed), horizon: 20 }
}

fn nav(seed: u64) -> ToyEnv {
    ToyEnv::Nav { goal: nav_goal(seed), horizon: 10, step: 0.1 }
}

fn base(seed: u64) -> PpoConfig {
    PpoConfig {
        seed,
        hidden: vec![16, 16],
        rollouts_per_update: 4,
        rollout_length: RolloutLength::Episodes(1),
        minibatch_size: 16,
        ..PpoConfig::default()
    }
}

fn gaussian(cfg: PpoConfig) -> Ppo<f32> {
    Ppo::<f32>::new(cfg, 4, Head::Gaussian { act_dim: 2 }).expect("valid config")
}

#[test]
fn the_kl_stop_stops_and_keeps_the_update_small() {
    // A step size that overshoots: without a stop, the update moves far from the sampler.
    let loud = PpoConfig { adam: AdamConfig { lr: 3e-2, ..AdamConfig::default() }, ..base(2) };
    let mut free = gaussian(loud.clone());
    let mut stopped = gaussian(PpoConfig { target_kl: Some(0.005), ..loud });
    let mut s = ToySampler::default();
    let a = free.step(&mut s, &point).unwrap();
    let b = stopped.step(&mut s, &point).unwrap();
    let full = loud_steps(&base(2));
    assert!(!a.stopped_early && a.minibatch_steps == full, "{a:?}");
    assert!(b.stopped_early && b.minibatch_steps < full, "{b:?}");
    assert!(b.final_kl < a.final_kl, "stopped {} vs free {}", b.final_kl, a.final_kl);
    // SB3's threshold: the stop fires only past 1.5 x target, measured before each step.
    assert!(b.final_kl < 0.1, "{}", b.final_kl);
}

/// Minibatch steps of one full update: epochs x ceil(80 samples / minibatch).
fn loud_steps(cfg: &PpoConfig) -> usize {
    cfg.update_epochs * (4 * 20usize).div_ceil(cfg.minibatch_size)
}

#[test]
fn the_linear_schedule_reaches_its_end() {
    let cfg = PpoConfig { lr_schedule: LrSchedule::Linear, total_updates: 4, ..base(3) };
    assert_eq!(cfg.lr_at(0), cfg.adam.lr);
    assert_eq!(cfg.lr_at(2), cfg.adam.lr / 2.0);
    assert_eq!(cfg.lr_at(4), 0.0);
    assert_eq!(cfg.lr_at(9), 0.0, "past its length the schedule stays at its end");
    let mut ppo = gaussian(cfg.clone());
    let mut s = ToySampler::default();
    let rates: Vec<f64> = (0..4).map(|_| ppo.step(&mut s, &point).unwrap().learning_rate).collect();
    assert_eq!(rates, vec![cfg.adam.lr, 0.75 * cfg.adam.lr, 0.5 * cfg.adam.lr, 0.25 * cfg.adam.lr]);
    // A linear schedule without its length is refused by name.
    let err = Ppo::<f32>::new(PpoConfig { total_updates: 0, ..cfg }, 4, Head::Gaussian { act_dim: 2 }).unwrap_err();
    assert!(err.to_string().contains("total_updates"), "{err}");
}

#[test]
fn reward_scaling_is_checkpointed_and_reports_stay_in_env_units() {
    let on = PpoConfig { normalize_reward: true, norm_adv: AdvantageNorm::Minibatch, ..base(4) };
    let mut scaled = gaussian(on.clone());
    let mut plain = gaussian(base(4));
    let mut s = ToySampler::default();
    // Same seed, same first policy, same first batch: the same return is reported.
    let a = scaled.step(&mut s, &point).unwrap();
    let b = plain.step(&mut s, &point).unwrap();
    assert_eq!(a.episodic_return, b.episodic_return);
    assert_ne!(scaled.policy, plain.policy, "scaling changed the update");
    assert!(scaled.ret_rms.count > 80.0 && plain.ret_rms.count < 1.0, "{:?} {:?}", scaled.ret_rms, plain.ret_rms);
    // The statistics survive a checkpoint, and the resumed learner goes on bit for bit.
    let dir = std::env::temp_dir().join(format!("metahrl-ppo-options-{}", std::process::id()));
    scaled.save(&dir).unwrap();
    let mut resumed = Ppo::<f32>::load(&dir).unwrap();
    assert_eq!(resumed.ret_rms, scaled.ret_rms);
    assert_eq!(resumed.cfg, on);
    scaled.step(&mut s, &point).unwrap();
    resumed.step(&mut s, &point).unwrap();
    assert_eq!(resumed.policy, scaled.policy);
    assert_eq!(resumed.ret_rms, scaled.ret_rms);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn normalisers_stay_frozen_at_evaluation() {
    let mut ppo = gaussian(base(5));
    let mut s = ToySampler::default();
    for _ in 0..3 {
        ppo.step(&mut s, &point).unwrap();
    }
    let rms = ppo.obs_rms.clone();
    let init = ppo.bundle();
    // Meta-test and every evaluation act with the bundle's frozen normaliser, and change
    // neither it nor the learner's statistics.
    let cfg = MetaTestConfig { seed: 1, updates: 2, length: RolloutLength::Episodes(3), ..MetaTestConfig::default() };
    let report = meta_test(&mut s, &point(9), &init, &cfg).unwrap();
    assert_eq!(report.policy.normalizer, init.normalizer);
    assert_ne!(report.policy.policy.params, init.policy.params, "meta-test did update");
    assert_eq!(ppo.obs_rms, rms);
    assert_eq!(ppo.bundle().normalizer, init.normalizer);
}

#[test]
fn log_std_stays_inside_its_bounds() {
    let cfg =
        PpoConfig { log_std_bounds: [-0.05, 0.05], adam: AdamConfig { lr: 3e-2, ..AdamConfig::default() }, ..base(6) };
    let mut ppo = gaussian(cfg);
    let mut s = ToySampler::default();
    for _ in 0..3 {
        let m = ppo.step(&mut s, &point).unwrap();
        assert!(m.log_std_mean.abs() <= 0.05 + 1e-7, "{}", m.log_std_mean);
    }
    let n = ppo.policy.len();
    assert!(ppo.policy[n - 2..].iter().all(|x| x.abs() <= 0.05 + 1e-7));
    let err = Ppo::<f32>::new(
        PpoConfig { init_log_std: 1.0, log_std_bounds: [-1.0, 0.5], ..base(6) },
        4,
        Head::Gaussian { act_dim: 2 },
    )
    .unwrap_err();
    assert!(err.to_string().contains("init_log_std"), "{err}");
}

#[test]
fn the_batch_can_be_given_in_env_steps() {
    let cfg = PpoConfig { batch_env_steps: 50, rollouts_per_update: 2, ..base(7) };
    let mut ppo = gaussian(cfg);
    let mut s = ToySampler::default();
    let m = ppo.step(&mut s, &point).unwrap();
    assert_eq!(m.samples, 50, "2 rollouts of 25 decisions");
}

#[test]
fn the_skill_defaults_learn_the_point_task() {
    // The project's skill PPO (reward scaling, minibatch advantages, orthogonal init, KL stop)
    // on the toy task that plain PPO is tested on.
    let d = Hyperparameters::default().skill_ppo;
    assert!(d.normalize_reward && d.target_kl.is_some() && d.init == WeightInit::Orthogonal);
    for seed in [1, 2] {
        let cfg = PpoConfig {
            seed,
            hidden: vec![32, 32],
            rollouts_per_update: 8,
            adam: AdamConfig { lr: 3e-3, ..AdamConfig::default() },
            gamma: 0.99,
            ..d.clone()
        };
        let mut ppo = gaussian(cfg);
        let mut s = ToySampler::default();
        let mut returns = Vec::new();
        for _ in 0..60 {
            let m = ppo.step(&mut s, &point).unwrap();
            assert!(m.approx_kl < 0.1, "seed {seed}: approx_kl {}", m.approx_kl);
            returns.push(m.episodic_return.unwrap());
        }
        let last = returns[55..].iter().sum::<f64>() / 5.0;
        assert!(last > -7.0, "seed {seed}: last return {last:.2}");
    }
}

fn maml(cfg: MamlConfig) -> Maml<f64> {
    Maml::<f64>::new(cfg, 2, Head::Gaussian { act_dim: 2 }).expect("valid config")
}

fn maml_base() -> MamlConfig {
    MamlConfig {
        seed: 8,
        hidden: vec![8],
        meta_batch: 6,
        inner_length: RolloutLength::Episodes(2),
        outer_length: RolloutLength::Episodes(2),
        outer_steps: 4,
        outer_adam: AdamConfig { lr: 3e-2, ..AdamConfig::default() },
        ..MamlConfig::default()
    }
}

#[test]
fn maml_outer_kl_stop_and_minibatches() {
    let mut s = ToySampler::default();
    let full = maml(maml_base()).step(&mut s, &nav).unwrap();
    assert_eq!(full.outer_steps, 4);
    let mb = maml(MamlConfig { outer_minibatches: 3, ..maml_base() }).step(&mut s, &nav).unwrap();
    assert_eq!(mb.outer_steps, 12, "4 epochs x 3 groups of 2 tasks");
    let stopped = maml(MamlConfig { outer_target_kl: Some(1e-6), ..maml_base() }).step(&mut s, &nav).unwrap();
    assert!(stopped.outer_steps < 4 && stopped.outer_steps >= 1, "{stopped:?}");
    // Minibatched outer steps are summed in a seeded order, whatever the thread count.
    let run = |threads| {
        let mut m = maml(MamlConfig { outer_minibatches: 3, threads, ..maml_base() });
        let mut s = ToySampler::default();
        for _ in 0..2 {
            m.step(&mut s, &nav).unwrap();
        }
        m.psi.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
    };
    assert_eq!(run(1), run(2));
    // More groups than tasks: one task per group.
    let many = maml(MamlConfig { outer_minibatches: 50, ..maml_base() }).step(&mut s, &nav).unwrap();
    assert_eq!(many.outer_steps, 24, "4 epochs x 6 single-task groups");
    let err = Maml::<f64>::new(MamlConfig { outer_minibatches: 0, ..maml_base() }, 2, Head::Gaussian { act_dim: 2 })
        .unwrap_err();
    assert!(err.to_string().contains("outer_minibatches"), "{err}");
}

/// A PPO warm start ships `init`'s policy, critic and normaliser as its first bundle, keeps
/// its own critic when `init`'s has another shape, and refuses a policy of another shape or a
/// learner that has already updated.
#[test]
fn a_ppo_warm_start_continues_the_given_policy() {
    let mut sampler = ToySampler::default();
    let on_nav = |cfg: PpoConfig| Ppo::<f32>::new(cfg, 2, Head::Gaussian { act_dim: 2 }).expect("valid config");
    let cfg = PpoConfig { normalize_obs: true, ..base(2) };
    let mut trained = on_nav(cfg.clone());
    for _ in 0..3 {
        trained.step(&mut sampler, &nav).expect("toy data is valid");
    }
    let init = trained.bundle();
    let mut ppo = on_nav(PpoConfig { seed: 9, ..cfg.clone() });
    assert_ne!(ppo.bundle().policy.params, init.policy.params);
    ppo.warm_start(&init).expect("same shapes");
    let b = ppo.bundle();
    assert_eq!(
        (&b.policy.params, &b.critic.params, &b.normalizer.mean),
        (&init.policy.params, &init.critic.params, &init.normalizer.mean)
    );
    for (x, y) in b.normalizer.inv_std.iter().zip(&init.normalizer.inv_std) {
        assert!((x - y).abs() <= 1e-5 * y.abs(), "{x} vs {y}");
    }
    // A critic of another shape (MAML ships a zero critic) leaves the fresh one in place.
    let mut other = init.clone();
    other.critic = metahrl_core::policy::Mlp::new(metahrl_core::policy::MlpShape::new(2, &[], 1), vec![0.0; 3])
        .expect("2 weights and a bias");
    let mut fresh = on_nav(PpoConfig { seed: 9, ..cfg.clone() });
    let critic_before = fresh.bundle().critic.params;
    fresh.warm_start(&other).expect("the policy fits");
    assert_eq!(fresh.bundle().critic.params, critic_before);
    assert_eq!(fresh.bundle().policy.params, init.policy.params);

    let wider = Ppo::<f32>::new(PpoConfig { hidden: vec![16], ..cfg }, 2, Head::Gaussian { act_dim: 2 });
    assert!(wider.expect("valid").warm_start(&init).unwrap_err().to_string().contains("warm_start"));
    ppo.step(&mut sampler, &nav).expect("toy data is valid");
    assert!(ppo.warm_start(&init).unwrap_err().to_string().contains("warm_start"));
}
