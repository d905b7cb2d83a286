//! Fixtures the tests and the benchmarks share: seeded +x skill tasks with the paper's 3x64
//! policy, and `metahrl actor` processes that are killed when dropped.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;

use metahrl_core::layout::{ACT_DIM, HIDDEN, SKILL_OBS_DIM};
use metahrl_core::policy::{Head, Mlp, MlpShape, ObsNormalizer, PolicyNet};
use metahrl_core::rng::{Rng, derive_seed};
use metahrl_core::task::{PolicyBundle, RolloutLength, SkillRewardOptions, TaskKind};
use metahrl_core::{EnvConfig, RolloutTask, SkillDirection};

use crate::transport::TransportKind;

/// A skill policy bundle with the paper's 3x64 networks, seeded.
pub fn skill_bundle(version: u64, seed: u64) -> PolicyBundle {
    let shape = MlpShape::new(SKILL_OBS_DIM, &HIDDEN, ACT_DIM);
    let mut rng = Rng::new(seed);
    let mut params = shape.init(&mut rng, 0.01);
    params.extend(std::iter::repeat_n(-0.5f32, ACT_DIM));
    let cshape = MlpShape::new(SKILL_OBS_DIM, &HIDDEN, 1);
    let critic = Mlp::new(cshape.clone(), cshape.init(&mut rng, 1.0)).expect("init yields the shape's parameter count");
    PolicyBundle {
        version,
        policy: PolicyNet::new(shape, Head::Gaussian { act_dim: ACT_DIM }, params)
            .expect("init yields the shape's parameter count"),
        critic,
        normalizer: ObsNormalizer::identity(SKILL_OBS_DIM),
    }
}

/// `n` +x skill tasks sharing one policy, `steps` decisions each, seeds derived from `seed`.
pub fn skill_tasks(n: usize, steps: u32, max_episode_steps: u32, seed: u64) -> Vec<RolloutTask> {
    let policy = Arc::new(skill_bundle(1, seed));
    (0..n as u64)
        .map(|i| RolloutTask {
            task_id: i,
            seed: derive_seed(seed, &[i]),
            env: EnvConfig::default(),
            kind: TaskKind::Skill {
                direction: SkillDirection::PlusX,
                reward: SkillRewardOptions::default(),
                start: metahrl_core::task::SkillStart::RESET,
                takeover: None,
                arena: None,
            },
            policy: policy.clone(),
            length: RolloutLength::Steps(steps),
            max_episode_steps,
            deterministic: false,
        })
        .collect()
}

/// Spawns `metahrl actor` processes; killed on drop.
pub struct ActorProcs(pub Vec<Child>);

impl Drop for ActorProcs {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Starts `n` actor processes of the `metahrl` binary `exe` against `learner` (one worker
/// each unless `workers` says more).
pub fn spawn_actors(
    exe: &Path,
    learner: &str,
    token: &str,
    transport: TransportKind,
    n: usize,
    workers: usize,
    extra: &[&str],
) -> std::io::Result<ActorProcs> {
    let mut procs = ActorProcs(Vec::new());
    for i in 0..n {
        let child = Command::new(exe)
            .args(["actor", "--learner", learner, "--token", token, "--transport", transport.name()])
            .args(["--workers", &workers.to_string(), "--name", &format!("actor-{i}")])
            .args(extra)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .spawn()?;
        procs.0.push(child);
    }
    Ok(procs)
}
