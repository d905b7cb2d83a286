//! MAML adapts on the MAML paper's 2-D navigation (goal per task, unobserved; reward minus the
//! distance): after meta-training, ONE adaptation step on new goals beats one step from a
//! policy pre-trained with PPO on the same goal distribution (a new goal every episode).

use crate::common::{ToyEnv, ToySampler, nav_goal};
use metahrl_core::policy::Head;
use metahrl_core::task::RolloutLength;
use metahrl_learner::optim::AdamConfig;
use metahrl_learner::{Maml, MamlConfig, MamlOrder, MetaTestConfig, Ppo, PpoConfig, meta_test};

const HORIZON: u32 = 16;

fn nav(seed: u64) -> ToyEnv {
    ToyEnv::Nav { goal: nav_goal(seed), horizon: HORIZON, step: 0.1 }
}

/// Mean over `goals` new goals of meta-test returns after 0 and 1 updates at `lr`.
fn one_step(sampler: &mut ToySampler, init: &metahrl_core::task::PolicyBundle, lr: f64) -> (f64, f64) {
    let goals = 20;
    let (mut r0, mut r1) = (0.0, 0.0);
    for g in 0..goals {
        let env = nav(1_000_000 + g);
        let cfg = MetaTestConfig {
            seed: 77 + g,
            updates: 1,
            lr,
            length: RolloutLength::Episodes(20),
            eval_length: RolloutLength::Episodes(20),
            gamma: 0.99,
            ..MetaTestConfig::default()
        };
        let rep = meta_test(sampler, &env, init, &cfg).expect("toy data is valid");
        r0 += rep.returns[0] / goals as f64;
        r1 += rep.returns[1] / goals as f64;
    }
    (r0, r1)
}

fn maml_cfg(order: MamlOrder) -> MamlConfig {
    MamlConfig {
        seed: 5,
        hidden: vec![32, 32],
        meta_batch: 10,
        inner_length: RolloutLength::Episodes(10),
        outer_length: RolloutLength::Episodes(10),
        inner_lr: 0.1,
        // The spec's 5e-4 is for the Ant's hours-long runs; this test has seconds.
        outer_adam: AdamConfig { lr: 1e-2, ..AdamConfig::default() },
        gamma: 0.99,
        order,
        normalize_obs: false,
        ..MamlConfig::default()
    }
}

#[test]
fn one_step_after_maml_beats_one_step_after_pretraining() {
    let iterations = 60;
    let mut sampler = ToySampler::default();
    let mut maml = Maml::<f64>::new(maml_cfg(MamlOrder::SecondOrder), 2, Head::Gaussian { act_dim: 2 }).expect("valid");
    for i in 0..iterations {
        let m = maml.step(&mut sampler, &nav).expect("toy data is valid");
        if i % 10 == 0 {
            eprintln!("maml {i}: pre {:?} post {:?}", m.pre_adaptation_return, m.post_adaptation_return);
        }
    }
    let maml_steps = sampler.steps;

    // Pre-trained baseline with the same sample budget.
    let cfg = PpoConfig {
        seed: 5,
        hidden: vec![32, 32],
        rollouts_per_update: 10,
        rollout_length: RolloutLength::Episodes(1),
        adam: AdamConfig { lr: 3e-3, ..AdamConfig::default() },
        gamma: 0.99,
        normalize_obs: false,
        ..PpoConfig::default()
    };
    let mut ppo = Ppo::<f32>::new(cfg, 2, Head::Gaussian { act_dim: 2 }).expect("valid");
    let mut ps = ToySampler::default();
    while ps.steps < maml_steps {
        ppo.step(&mut ps, &nav).expect("toy data is valid");
    }

    let mut eval = ToySampler::default();
    let (m0, m1) = one_step(&mut eval, &maml.bundle(), 0.1);
    let (p0, p1) = one_step(&mut eval, &ppo.bundle(), 0.1);
    eprintln!("maml: {m0:.2} -> {m1:.2}; pretrained: {p0:.2} -> {p1:.2} ({maml_steps} samples each)");
    assert!(m1 > m0 + 1.0, "the adaptation step must help MAML's init: {m0:.2} -> {m1:.2}");
    assert!(m1 > p1 + 1.0, "one step after MAML {m1:.2} vs after pre-training {p1:.2}");
}

/// `adaptation/inner_kl` measures the inner step: nothing without one, growing with alpha
/// (about as its square, a step being small); meta-test reports the same for each update.
#[test]
fn the_adaptation_kl_measures_the_inner_step() {
    let kl_at = |inner_lr: f64| {
        let cfg = MamlConfig { inner_lr, ..maml_cfg(MamlOrder::SecondOrder) };
        let mut maml = Maml::<f64>::new(cfg, 2, Head::Gaussian { act_dim: 2 }).expect("valid");
        maml.step(&mut ToySampler::default(), &nav).expect("toy data is valid").adaptation_kl
    };
    let (k0, k1, k2) = (kl_at(0.0), kl_at(0.01), kl_at(0.1));
    // Actors record log-probs in f32: a zero step leaves only their rounding.
    assert!(k0.abs() < 1e-9, "no step, KL {k0:e}");
    assert!(k1 > 0.0 && k2 > 30.0 * k1 && k2 < 300.0 * k1, "alpha 0.01: {k1:e}, 0.1: {k2:e}");

    let init = Maml::<f64>::new(maml_cfg(MamlOrder::SecondOrder), 2, Head::Gaussian { act_dim: 2 }).expect("valid");
    let cfg = |lr: f64| MetaTestConfig { seed: 3, updates: 3, lr, gamma: 0.99, ..MetaTestConfig::default() };
    let small = meta_test(&mut ToySampler::default(), &nav(9), &init.bundle(), &cfg(0.01)).expect("valid");
    let large = meta_test(&mut ToySampler::default(), &nav(9), &init.bundle(), &cfg(0.1)).expect("valid");
    assert_eq!(small.step_kl.len(), 3);
    assert!(small.step_kl.iter().zip(&large.step_kl).all(|(s, l)| *s > 0.0 && l > s), "{small:?} {large:?}");
}

/// A warm start ships `init`'s policy and normaliser as MAML's first bundle, and refuses a
/// policy of another shape or a MAML that has already stepped.
#[test]
fn a_warm_start_begins_from_the_given_policy() {
    let mut sampler = ToySampler::default();
    let cfg = PpoConfig { seed: 2, hidden: vec![32, 32], rollouts_per_update: 4, ..PpoConfig::default() };
    let mut ppo = Ppo::<f32>::new(cfg, 2, Head::Gaussian { act_dim: 2 }).expect("valid");
    for _ in 0..3 {
        ppo.step(&mut sampler, &nav).expect("toy data is valid");
    }
    let init = ppo.bundle();
    let mut cfg = maml_cfg(MamlOrder::SecondOrder);
    cfg.normalize_obs = true;
    let mut maml = Maml::<f64>::new(cfg.clone(), 2, Head::Gaussian { act_dim: 2 }).expect("valid");
    assert_ne!(maml.bundle().policy.params, init.policy.params);
    maml.warm_start(&init).expect("same shapes");
    let b = maml.bundle();
    assert_eq!(b.policy.params, init.policy.params);
    for (x, y) in b.normalizer.inv_std.iter().zip(&init.normalizer.inv_std) {
        assert!((x - y).abs() <= 1e-5 * y.abs(), "{x} vs {y}");
    }
    assert_eq!(b.normalizer.mean, init.normalizer.mean);

    let wider = Maml::<f64>::new(MamlConfig { hidden: vec![16], ..cfg.clone() }, 2, Head::Gaussian { act_dim: 2 });
    let e = wider.expect("valid").warm_start(&init).unwrap_err();
    assert!(e.to_string().contains("warm_start"), "{e}");
    maml.step(&mut sampler, &nav).expect("toy data is valid");
    assert!(maml.warm_start(&init).unwrap_err().to_string().contains("warm_start"));
}

/// `eval_every_update` (Figure 2 on as many episodes at every point as at the last) evaluates
/// each point on its own fresh episodes and changes nothing else: the same update batches, so
/// the same fine-tuned policy, final evaluation and step KLs as without it.
#[test]
fn evaluating_every_update_leaves_the_updates_alone() {
    let init = Maml::<f64>::new(maml_cfg(MamlOrder::SecondOrder), 2, Head::Gaussian { act_dim: 2 }).expect("valid");
    let cfg = |every: bool| MetaTestConfig {
        seed: 4,
        updates: 3,
        lr: 0.05,
        length: RolloutLength::Episodes(2),
        eval_length: RolloutLength::Episodes(30),
        eval_every_update: every,
        gamma: 0.99,
        ..MetaTestConfig::default()
    };
    let mut counted = ToySampler::default();
    let batches = meta_test(&mut counted, &nav(9), &init.bundle(), &cfg(false)).expect("valid");
    let steps_batches = counted.steps;
    let mut counted = ToySampler::default();
    let every = meta_test(&mut counted, &nav(9), &init.bundle(), &cfg(true)).expect("valid");
    assert_eq!(every.policy, batches.policy);
    assert_eq!(every.final_episode_returns, batches.final_episode_returns);
    assert_eq!(every.step_kl, batches.step_kl);
    assert_eq!(every.returns.len(), 4);
    assert_eq!(every.returns[3], batches.returns[3], "the last point is the evaluation either way");
    assert!(every.returns[..3].iter().zip(&batches.returns[..3]).all(|(e, b)| e != b), "{every:?} {batches:?}");
    // Each earlier point cost 30 more episodes of HORIZON steps (the toy's episodes never end early).
    assert_eq!(counted.steps - steps_batches, 3 * 30 * u64::from(HORIZON));
}

/// Each rule runs in meta-training and meta-test: the KL-normalised step lands on its target
/// (closed-form KL of the first step, every task) in both, with a rate of its own per task;
/// Meta-SGD's rates start at the inner learning rate and move with the outer steps.
#[test]
fn the_inner_rules_do_what_they_say_in_training_and_meta_test() {
    use metahrl_learner::InnerRule;
    let kl_target = 0.01;
    let rule = InnerRule::KlNormalized { kl_target, max_lr: 10.0 };
    let cfg = MamlConfig { inner_rule: rule, ..maml_cfg(MamlOrder::SecondOrder) };
    let mut maml = Maml::<f64>::new(cfg, 2, Head::Gaussian { act_dim: 2 }).expect("valid");
    let mut sampler = ToySampler::default();
    for _ in 0..3 {
        let m = maml.step(&mut sampler, &nav).expect("toy data is valid");
        let exact = m.inner_kl_exact.expect("the KL rule reports its KL");
        assert!((exact - kl_target).abs() < 1e-9, "training step KL {exact}");
        assert!(m.inner_lr.is_some_and(|lr| lr > 0.0 && lr < 10.0), "{m:?}");
        assert!(m.named().iter().any(|(k, _)| *k == "adaptation/inner_kl_exact"));
    }
    let cfg = MetaTestConfig { seed: 3, updates: 3, gamma: 0.99, inner_rule: rule, ..MetaTestConfig::default() };
    let rep = meta_test(&mut ToySampler::default(), &nav(9), &maml.bundle(), &cfg).expect("valid");
    assert_eq!(rep.step_kl_exact.len(), 3);
    assert!(rep.step_kl_exact.iter().all(|k| (k - kl_target).abs() < 1e-9), "{:?}", rep.step_kl_exact);
    assert!(rep.step_lr.iter().all(|&lr| lr != cfg.lr), "the rule's own rates: {:?}", rep.step_lr);
    // The vanilla meta-test takes `lr` and reports no rule metric in training.
    let plain = MetaTestConfig { inner_rule: InnerRule::Vanilla, ..cfg.clone() };
    let rep = meta_test(&mut ToySampler::default(), &nav(9), &maml.bundle(), &plain).expect("valid");
    assert_eq!(rep.step_lr, vec![plain.lr; 3]);
    let mut vanilla = Maml::<f64>::new(maml_cfg(MamlOrder::SecondOrder), 2, Head::Gaussian { act_dim: 2 }).expect("ok");
    let m = vanilla.step(&mut ToySampler::default(), &nav).expect("toy data is valid");
    assert!(m.inner_lr.is_none() && m.inner_kl_exact.is_none());
    // Meta-SGD at meta-test is refused (its rates are not in a policy file).
    let sgd = MetaTestConfig { inner_rule: InnerRule::MetaSgd, ..cfg };
    let e = meta_test(&mut ToySampler::default(), &nav(9), &maml.bundle(), &sgd).unwrap_err();
    assert!(e.to_string().contains("inner_rule"), "{e}");

    let cfg = MamlConfig { inner_rule: InnerRule::MetaSgd, ..maml_cfg(MamlOrder::SecondOrder) };
    let mut sgd = Maml::<f64>::new(cfg, 2, Head::Gaussian { act_dim: 2 }).expect("valid");
    assert_eq!(sgd.inner_lrs, vec![0.1; sgd.psi.len()]);
    let m = sgd.step(&mut ToySampler::default(), &nav).expect("toy data is valid");
    assert!(sgd.inner_lrs.iter().all(|&a| a != 0.1), "every rate moved");
    assert!(m.inner_lr.is_some());
    // A categorical policy cannot take the Gaussian KL rule.
    let cat = MamlConfig { inner_rule: rule, ..maml_cfg(MamlOrder::SecondOrder) };
    let e = Maml::<f64>::new(cat, 2, Head::Categorical { n: 3 }).unwrap_err();
    assert!(e.to_string().contains("inner_rule"), "{e}");
}
