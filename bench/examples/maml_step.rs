//! Profiling aid for `perf record`: the bench's second-order MAML meta-step (f32, or f64 as the
//! pipeline runs it), or its PPO update, ITERS times:
//! `cargo run --release -p metahrl-bench --example maml_step [ITERS] [ppo|f64]`.
use metahrl_bench::{maml_tasks, synthetic_trajectory};
use metahrl_core::policy::{Actor, Head};
use metahrl_core::rng::Rng;
use metahrl_learner::{Maml, MamlConfig, Ppo, PpoConfig};

fn main() -> Result<(), metahrl_learner::LearnerError> {
    let iters: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(10);
    let mode = std::env::args().nth(2).unwrap_or_default();
    let t;
    if mode == "ppo" {
        let mut ppo = Ppo::<f32>::new(PpoConfig::default(), 27, Head::Gaussian { act_dim: 8 })?;
        let bundle = ppo.bundle();
        let mut actor = Actor::new(bundle.policy, bundle.critic, bundle.normalizer.clone())
            .expect("a learner's own bundle is consistent");
        let traj = synthetic_trajectory(&mut actor, &mut Rng::new(3), 2048, 1000);
        t = std::time::Instant::now();
        for _ in 0..iters {
            ppo.update(std::slice::from_ref(&traj), &bundle.normalizer)?;
        }
    } else if mode == "f64" {
        t = maml_steps::<f64>(iters)?;
    } else {
        t = maml_steps::<f32>(iters)?;
    }
    println!("{:.4} s per step", t.elapsed().as_secs_f64() / iters as f64);
    Ok(())
}

/// Times `iters` meta-steps (after the tasks are built); returns when the timing started.
fn maml_steps<T: metahrl_learner::scalar::Scalar>(
    iters: usize,
) -> Result<std::time::Instant, metahrl_learner::LearnerError> {
    let mut maml = Maml::<T>::new(MamlConfig::default(), 27, Head::Gaussian { act_dim: 8 })?;
    let tasks = maml_tasks(&maml, 20, 4000)?;
    let t = std::time::Instant::now();
    for _ in 0..iters {
        let (g, _) = maml.meta_grad_mean(&tasks)?;
        let cfg = maml.cfg.outer_adam;
        maml.adam.update(&cfg, &mut maml.psi, &g);
    }
    Ok(t)
}
