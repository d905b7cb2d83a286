//! Save, load, continue: bit-identical to never having stopped (PPO and MAML).

use std::path::PathBuf;

use crate::common::{ToyEnv, ToySampler, nav_goal};
use metahrl_core::policy::Head;
use metahrl_core::task::RolloutLength;
use metahrl_learner::{InnerRule, Maml, MamlConfig, Ppo, PpoConfig};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("metahrl-learner-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn point(seed: u64) -> ToyEnv {
    ToyEnv::Point { target: nav_goal(seed), horizon: 20 }
}

fn nav(seed: u64) -> ToyEnv {
    ToyEnv::Nav { goal: nav_goal(seed), horizon: 10, step: 0.1 }
}

fn assert_same_ppo(a: &Ppo<f32>, b: &Ppo<f32>) {
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a.policy), bits(&b.policy), "policy");
    assert_eq!(bits(&a.critic), bits(&b.critic), "critic");
    assert_eq!(bits(&a.adam_policy.m), bits(&b.adam_policy.m), "adam m");
    assert_eq!(bits(&a.adam_critic.v), bits(&b.adam_critic.v), "adam v");
    assert_eq!(a.adam_policy.step, b.adam_policy.step);
    assert_eq!(a.obs_rms, b.obs_rms, "normaliser");
    assert_eq!(a.iteration, b.iteration);
    assert_eq!(a.bundle(), b.bundle());
}

#[test]
fn ppo_resume_is_bit_identical() {
    let cfg = PpoConfig {
        seed: 9,
        hidden: vec![16, 16],
        rollouts_per_update: 3,
        rollout_length: RolloutLength::Steps(50),
        ..PpoConfig::default()
    };
    let mut s = ToySampler::default();
    let mut straight = Ppo::<f32>::new(cfg.clone(), 4, Head::Gaussian { act_dim: 2 }).expect("valid");
    for _ in 0..5 {
        straight.step(&mut s, &point).expect("valid data");
    }
    let mut first = Ppo::<f32>::new(cfg, 4, Head::Gaussian { act_dim: 2 }).expect("valid");
    for _ in 0..3 {
        first.step(&mut s, &point).expect("valid data");
    }
    let dir = tmp("ppo");
    first.save(&dir).expect("save");
    drop(first);
    let mut resumed = Ppo::<f32>::load(&dir).expect("load");
    for _ in 0..2 {
        resumed.step(&mut s, &point).expect("valid data");
    }
    assert_same_ppo(&straight, &resumed);
    assert!(dir.join("weights.safetensors").exists() && dir.join("state.json").exists());
    // A checkpoint in f32 is not silently read as f64.
    let err = Ppo::<f64>::load(&dir).expect_err("dtype mismatch");
    assert!(err.to_string().contains("policy.layers.0.weight"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Under every inner rule (Meta-SGD's learned rates and their Adam state included).
#[test]
fn maml_resume_is_bit_identical() {
    let rules = [InnerRule::Vanilla, InnerRule::KlNormalized { kl_target: 0.02, max_lr: 10.0 }, InnerRule::MetaSgd];
    for (r, inner_rule) in rules.into_iter().enumerate() {
        let cfg = MamlConfig {
            seed: 3,
            hidden: vec![8],
            meta_batch: 3,
            inner_length: RolloutLength::Episodes(3),
            outer_length: RolloutLength::Episodes(3),
            outer_steps: 2,
            inner_rule,
            ..MamlConfig::default()
        };
        let mut s = ToySampler::default();
        let mut straight = Maml::<f64>::new(cfg.clone(), 2, Head::Gaussian { act_dim: 2 }).expect("valid");
        for _ in 0..4 {
            straight.step(&mut s, &nav).expect("valid data");
        }
        let mut first = Maml::<f64>::new(cfg, 2, Head::Gaussian { act_dim: 2 }).expect("valid");
        for _ in 0..2 {
            first.step(&mut s, &nav).expect("valid data");
        }
        let dir = tmp(&format!("maml-{r}"));
        first.save(&dir).expect("save");
        let mut resumed = Maml::<f64>::load(&dir).expect("load");
        for _ in 0..2 {
            resumed.step(&mut s, &nav).expect("valid data");
        }
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&straight.psi), bits(&resumed.psi), "{inner_rule:?}: psi");
        assert_eq!(bits(&straight.adam.m), bits(&resumed.adam.m), "adam m");
        assert_eq!(bits(&straight.adam.v), bits(&resumed.adam.v), "adam v");
        assert_eq!(bits(&straight.inner_lrs), bits(&resumed.inner_lrs), "{inner_rule:?}: inner rates");
        assert_eq!(straight.adam_lrs, resumed.adam_lrs, "{inner_rule:?}: the rates' Adam");
        assert_eq!(straight.obs_rms, resumed.obs_rms, "normaliser");
        assert_eq!(straight.iteration, resumed.iteration);
        assert_eq!(straight.inner_lrs.is_empty(), inner_rule != InnerRule::MetaSgd, "{inner_rule:?}");
        // The vanilla rule's state.json is as it was before the rules existed.
        let state = std::fs::read_to_string(dir.join("state.json")).expect("written");
        assert_eq!(state.contains("inner_rule"), inner_rule != InnerRule::Vanilla, "{state}");
        assert_eq!(state.contains("adam_lrs_step"), inner_rule == InnerRule::MetaSgd, "{state}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn maml_does_not_depend_on_the_thread_count() {
    let cfg = MamlConfig {
        seed: 4,
        hidden: vec![8],
        meta_batch: 5,
        inner_length: RolloutLength::Episodes(2),
        outer_length: RolloutLength::Episodes(2),
        outer_steps: 2,
        ..MamlConfig::default()
    };
    let run = |threads| {
        let mut m =
            Maml::<f64>::new(MamlConfig { threads, ..cfg.clone() }, 2, Head::Gaussian { act_dim: 2 }).expect("valid");
        let mut s = ToySampler::default();
        for _ in 0..2 {
            m.step(&mut s, &nav).expect("valid data");
        }
        m.psi.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
    };
    assert_eq!(run(1), run(3));
}
