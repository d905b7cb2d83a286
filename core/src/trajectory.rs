//! What a rollout returns: flat per-step arrays plus one summary per episode.
//!
//! For skill tasks one step is one env step (obs 27, action 8). For maze tasks one step is one
//! master decision (obs 67, action = the chosen skill index as one f32, reward = the sum of env
//! rewards over the skill's h env steps); `EpisodeSummary::env_steps` counts env steps.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeEnd {
    /// The time limit: truncated, the value of the last state is bootstrapped.
    TimeLimit,
    /// The task's step budget ran out mid-episode: truncated too.
    RolloutEnd,
    /// Torso height left the allowed band (flipped or fallen): terminal.
    Fell,
    /// Non-finite physics state: terminal; no NaN is ever reported.
    Unstable,
    /// Maze goal reached: terminal, success.
    Goal,
}

impl EpisodeEnd {
    /// True when the episode truly ended (no bootstrap); false when it was cut short.
    pub fn is_terminal(self) -> bool {
        matches!(self, EpisodeEnd::Fell | EpisodeEnd::Unstable | EpisodeEnd::Goal)
    }

    pub fn name(self) -> &'static str {
        match self {
            EpisodeEnd::TimeLimit => "time_limit",
            EpisodeEnd::RolloutEnd => "rollout_end",
            EpisodeEnd::Fell => "fell",
            EpisodeEnd::Unstable => "unstable",
            EpisodeEnd::Goal => "goal",
        }
    }

    pub fn code(self) -> u8 {
        self as u8
    }

    pub fn from_code(code: u8) -> Option<Self> {
        [EpisodeEnd::TimeLimit, EpisodeEnd::RolloutEnd, EpisodeEnd::Fell, EpisodeEnd::Unstable, EpisodeEnd::Goal]
            .get(code as usize)
            .copied()
    }
}

/// One episode inside a trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// Index of the episode's first step in the trajectory arrays.
    pub start: u32,
    /// Number of steps (decisions) in the trajectory arrays.
    pub len: u32,
    /// Env steps simulated (equals `len` for skill tasks).
    pub env_steps: u32,
    /// Undiscounted sum of rewards.
    pub ret: f64,
    pub end: EpisodeEnd,
    /// V(s_T) of the state after the last step when truncated; 0 when terminal.
    pub bootstrap_value: f32,
}

/// A trajectory that breaks its own invariants.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryError {
    #[error("{field}: expected {expected} values, got {got}")]
    Length { field: &'static str, expected: usize, got: usize },
    #[error("{field}: value {index} is not finite")]
    NonFinite { field: &'static str, index: usize },
    #[error("episodes: {0}")]
    Episodes(String),
}

/// The result of one rollout task.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Trajectory {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Observation each step acted on, `len * obs_dim`.
    pub obs: Vec<f32>,
    /// Action taken (unclipped sample), `len * act_dim`.
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    /// Log-probability of the action under the acting policy.
    pub log_probs: Vec<f32>,
    /// Critic value of the observation.
    pub values: Vec<f32>,
    /// Episodes in order; together they cover every step exactly once.
    pub episodes: Vec<EpisodeSummary>,
}

fn check_len(field: &'static str, v: &[f32], expected: usize) -> Result<(), TrajectoryError> {
    if v.len() != expected {
        return Err(TrajectoryError::Length { field, expected, got: v.len() });
    }
    if let Some(index) = v.iter().position(|x| !x.is_finite()) {
        return Err(TrajectoryError::NonFinite { field, index });
    }
    Ok(())
}

impl Trajectory {
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        Trajectory { obs_dim, act_dim, ..Default::default() }
    }

    /// Number of steps.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Env steps simulated, over all episodes.
    pub fn env_steps(&self) -> u64 {
        self.episodes.iter().map(|e| e.env_steps as u64).sum()
    }

    /// Per-step done flags: 1 on the last step of every episode.
    pub fn dones(&self) -> Vec<u8> {
        let mut d = vec![0u8; self.len()];
        for e in &self.episodes {
            if e.len > 0 {
                d[(e.start + e.len - 1) as usize] = 1;
            }
        }
        d
    }

    /// Checks array lengths, finiteness and that the episodes tile the steps.
    pub fn validate(&self) -> Result<(), TrajectoryError> {
        let n = self.len();
        check_len("obs", &self.obs, n * self.obs_dim)?;
        check_len("actions", &self.actions, n * self.act_dim)?;
        check_len("rewards", &self.rewards, n)?;
        check_len("log_probs", &self.log_probs, n)?;
        check_len("values", &self.values, n)?;
        let mut next = 0u64;
        for (i, e) in self.episodes.iter().enumerate() {
            if e.start as u64 != next || e.len == 0 {
                return Err(TrajectoryError::Episodes(format!(
                    "episode {i} starts at {} with {} steps, expected start {next}",
                    e.start, e.len
                )));
            }
            if !e.ret.is_finite() || !e.bootstrap_value.is_finite() {
                return Err(TrajectoryError::Episodes(format!(
                    "episode {i} has a non-finite return or bootstrap value"
                )));
            }
            next += e.len as u64;
        }
        if next != n as u64 {
            return Err(TrajectoryError::Episodes(format!("episodes cover {next} steps of {n}")));
        }
        Ok(())
    }

    /// SHA-256 over a canonical little-endian encoding of every field: equal digests mean
    /// bit-identical trajectories.
    pub fn digest(&self) -> [u8; 32] {
        let mut h = Sha256::new();
        h.update((self.obs_dim as u64).to_le_bytes());
        h.update((self.act_dim as u64).to_le_bytes());
        for v in [&self.obs, &self.actions, &self.rewards, &self.log_probs, &self.values] {
            h.update((v.len() as u64).to_le_bytes());
            for x in v.iter() {
                h.update(x.to_le_bytes());
            }
        }
        h.update((self.episodes.len() as u64).to_le_bytes());
        for e in &self.episodes {
            h.update(e.start.to_le_bytes());
            h.update(e.len.to_le_bytes());
            h.update(e.env_steps.to_le_bytes());
            h.update(e.ret.to_le_bytes());
            h.update([e.end.code()]);
            h.update(e.bootstrap_value.to_le_bytes());
        }
        h.finalize().into()
    }
}

/// Lower-case hex of a digest, for logs and reports.
pub fn hex(digest: &[u8]) -> String {
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Trajectory {
        let mut t = Trajectory::new(2, 1);
        for i in 0..5 {
            t.obs.extend([i as f32, 1.0]);
            t.actions.push(0.5);
            t.rewards.push(1.0);
            t.log_probs.push(-1.0);
            t.values.push(0.0);
        }
        t.episodes.push(EpisodeSummary {
            start: 0,
            len: 3,
            env_steps: 3,
            ret: 3.0,
            end: EpisodeEnd::Fell,
            bootstrap_value: 0.0,
        });
        t.episodes.push(EpisodeSummary {
            start: 3,
            len: 2,
            env_steps: 2,
            ret: 2.0,
            end: EpisodeEnd::RolloutEnd,
            bootstrap_value: 0.3,
        });
        t
    }

    #[test]
    fn valid_trajectory_passes_and_digest_is_sensitive() {
        let t = sample();
        t.validate().unwrap();
        assert_eq!(t.dones(), vec![0, 0, 1, 0, 1]);
        let mut u = t.clone();
        assert_eq!(t.digest(), u.digest());
        u.obs[3] = f32::from_bits(u.obs[3].to_bits() ^ 1);
        assert_ne!(t.digest(), u.digest());
    }

    #[test]
    fn broken_trajectories_are_named() {
        let mut t = sample();
        t.actions.pop();
        assert!(matches!(t.validate(), Err(TrajectoryError::Length { field: "actions", .. })));
        let mut t = sample();
        t.rewards[1] = f32::NAN;
        assert!(matches!(t.validate(), Err(TrajectoryError::NonFinite { field: "rewards", index: 1 })));
        let mut t = sample();
        t.episodes[1].start = 4;
        assert!(matches!(t.validate(), Err(TrajectoryError::Episodes(_))));
        for code in 0..5 {
            assert_eq!(EpisodeEnd::from_code(code).unwrap().code(), code);
        }
        assert_eq!(EpisodeEnd::from_code(5), None);
    }
}
