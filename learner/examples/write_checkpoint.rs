//! Writes a fresh PPO skill-policy checkpoint (obs 27, act 8) to the given directory, to check
//! the format from Python by hand:
//! `cargo run --release -p metahrl-learner --example write_checkpoint -- /tmp/ckpt` then
//! `python3 -c "from safetensors.numpy import load_file; print(load_file('/tmp/ckpt/weights.safetensors'))"`.

use metahrl_core::policy::Head;
use metahrl_learner::{Ppo, PpoConfig};

fn main() -> Result<(), metahrl_learner::LearnerError> {
    let dir = std::env::args().nth(1).unwrap_or_else(|| "ckpt".into());
    let ppo = Ppo::<f32>::new(PpoConfig::default(), 27, Head::Gaussian { act_dim: 8 })?;
    ppo.save(std::path::Path::new(&dir))?;
    println!("{dir}: first weight {}", ppo.policy[0]);
    Ok(())
}
