//! The learner service's messages (`learner.proto`) to and from the units of `metahrl-job`:
//! what a unit reports while it runs.

use metahrl_job::{PoolStats, Progress};

use crate::pb;

/// Policies are ~100 KB and checkpoints ~1 MB; this leaves room for much larger networks.
pub const MAX_MESSAGE_BYTES: usize = 256 << 20;

impl From<&Progress> for pb::UnitProgress {
    fn from(p: &Progress) -> Self {
        pb::UnitProgress {
            iteration: p.iteration,
            env_steps: p.env_steps,
            metrics: p.metrics.iter().map(|(name, value)| pb::Metric { name: name.clone(), value: *value }).collect(),
            pool: p.pool.map(|s| pb::PoolStats {
                queue_depth: s.queue_depth,
                actors_alive: s.actors_alive,
                tasks_reissued: s.tasks_reissued,
                policy_version_lag: s.policy_version_lag,
            }),
        }
    }
}

impl From<pb::UnitProgress> for Progress {
    fn from(p: pb::UnitProgress) -> Self {
        Progress {
            iteration: p.iteration,
            env_steps: p.env_steps,
            metrics: p.metrics.into_iter().map(|m| (m.name, m.value)).collect(),
            pool: p.pool.map(|s| PoolStats {
                queue_depth: s.queue_depth,
                actors_alive: s.actors_alive,
                tasks_reissued: s.tasks_reissued,
                policy_version_lag: s.policy_version_lag,
            }),
        }
    }
}
