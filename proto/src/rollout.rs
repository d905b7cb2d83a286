//! Rollout tasks, policy bundles and trajectory chunks between the wire and `metahrl-core`.
//!
//! Weights and per-step arrays travel as packed little-endian `bytes` (one memcpy-like pass
//! each way, no per-value varints). A policy travels once per actor: afterwards the task names
//! it by [`bundle_digest`], the SHA-256 of its encoding, which is what actors cache it by.
//! Every conversion from the wire validates and names the offending field.

use std::sync::Arc;

use bytes::Bytes;
use metahrl_core::maze::{MazeLayout, MazeSpec, SkillStall};
use metahrl_core::policy::{Head, Mlp, MlpShape, ObsNormalizer, PolicyNet};
use metahrl_core::task::{
    PAPER_DRIFT_WEIGHT, PolicyBundle, RolloutLength, SkillRewardOptions, SkillStart, Takeover, TaskKind,
};
use metahrl_core::trajectory::{EpisodeEnd, EpisodeSummary};
use metahrl_core::{EnvConfig, RolloutTask, SkillDirection, Trajectory};
use prost::Message;
use sha2::{Digest, Sha256};

use crate::convert::FieldError;
use crate::pb;

/// Packs f32 values little-endian.
pub fn pack_f32(v: &[f32]) -> Bytes {
    let mut out = Vec::with_capacity(v.len() * 4);
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
    Bytes::from(out)
}

/// Unpacks little-endian f32 values, refusing a byte count that is not a multiple of 4.
pub fn unpack_f32(field: &str, b: &[u8]) -> Result<Vec<f32>, FieldError> {
    if !b.len().is_multiple_of(4) {
        return Err(FieldError::new(field, format!("{} bytes is not a whole number of f32", b.len())));
    }
    Ok(b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

fn finite(field: &str, v: &[f32]) -> Result<(), FieldError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(FieldError::new(format!("{field}[{i}]"), "not finite")),
        None => Ok(()),
    }
}

fn mlp_to_wire(shape: &MlpShape, params: &[f32]) -> pb::MlpWeights {
    pb::MlpWeights { sizes: shape.sizes.iter().map(|&s| s as u32).collect(), params: pack_f32(params) }
}

fn shape_from_wire(field: &str, m: &pb::MlpWeights) -> Result<MlpShape, FieldError> {
    if m.sizes.len() < 2 || m.sizes.contains(&0) || m.sizes.iter().any(|&s| s > 65_536) {
        return Err(FieldError::new(format!("{field}.sizes"), format!("bad layer sizes {:?}", m.sizes)));
    }
    Ok(MlpShape { sizes: m.sizes.iter().map(|&s| s as usize).collect() })
}

impl From<&PolicyBundle> for pb::PolicyBundle {
    fn from(b: &PolicyBundle) -> Self {
        let head = match b.policy.head {
            Head::Gaussian { act_dim } => pb::policy_bundle::Head::GaussianActDim(act_dim as u32),
            Head::Categorical { n } => pb::policy_bundle::Head::CategoricalN(n as u32),
        };
        pb::PolicyBundle {
            version: b.version,
            policy: Some(mlp_to_wire(&b.policy.shape, &b.policy.params)),
            head: Some(head),
            critic: Some(mlp_to_wire(&b.critic.shape, &b.critic.params)),
            norm_mean: pack_f32(&b.normalizer.mean),
            norm_inv_std: pack_f32(&b.normalizer.inv_std),
            norm_clip: b.normalizer.clip,
        }
    }
}

impl TryFrom<&pb::PolicyBundle> for PolicyBundle {
    type Error = FieldError;

    fn try_from(m: &pb::PolicyBundle) -> Result<Self, FieldError> {
        let pm = m.policy.as_ref().ok_or_else(|| FieldError::new("policy", "missing"))?;
        let head = match m.head {
            Some(pb::policy_bundle::Head::GaussianActDim(d)) => Head::Gaussian { act_dim: d as usize },
            Some(pb::policy_bundle::Head::CategoricalN(n)) => Head::Categorical { n: n as usize },
            None => return Err(FieldError::new("head", "missing")),
        };
        let params = unpack_f32("policy.params", &pm.params)?;
        let policy = PolicyNet::new(shape_from_wire("policy", pm)?, head, params)
            .map_err(|e| FieldError::new("policy", e.to_string()))?;
        let cm = m.critic.as_ref().ok_or_else(|| FieldError::new("critic", "missing"))?;
        let critic = Mlp::new(shape_from_wire("critic", cm)?, unpack_f32("critic.params", &cm.params)?)
            .map_err(|e| FieldError::new("critic", e.to_string()))?;
        let dim = policy.shape.input();
        if critic.shape.input() != dim || critic.shape.output() != 1 {
            return Err(FieldError::new("critic.sizes", format!("expected {dim} inputs and 1 output")));
        }
        let mean = unpack_f32("norm_mean", &m.norm_mean)?;
        let inv_std = unpack_f32("norm_inv_std", &m.norm_inv_std)?;
        for (field, v) in [("norm_mean", &mean), ("norm_inv_std", &inv_std)] {
            if v.len() != dim {
                return Err(FieldError::new(field, format!("expected {dim} values, got {}", v.len())));
            }
            finite(field, v)?;
        }
        // +inf is the identity normaliser's clip; NaN or a non-positive clip is not a normaliser.
        if m.norm_clip.is_nan() || m.norm_clip <= 0.0 {
            return Err(FieldError::new("norm_clip", format!("must be positive, got {}", m.norm_clip)));
        }
        Ok(PolicyBundle {
            version: m.version,
            policy,
            critic,
            normalizer: ObsNormalizer { mean, inv_std, clip: m.norm_clip },
        })
    }
}

/// SHA-256 of a bundle's encoding: the key actors cache bundles by.
pub fn bundle_digest(m: &pb::PolicyBundle) -> [u8; 32] {
    Sha256::digest(m.encode_to_vec()).into()
}

/// Resolves a [`pb::PolicySlot`]: decodes a shipped bundle, or looks a digest up in the
/// caller's cache. Returns the digest too, so the caller can cache what it decoded.
pub fn resolve_slot(
    field: &str,
    slot: Option<&pb::PolicySlot>,
    cache: &mut dyn FnMut(&[u8]) -> Option<Arc<PolicyBundle>>,
) -> Result<([u8; 32], Arc<PolicyBundle>), FieldError> {
    match slot.and_then(|s| s.slot.as_ref()) {
        Some(pb::policy_slot::Slot::Bundle(b)) => {
            let bundle = PolicyBundle::try_from(b).map_err(|e| e.within(field))?;
            Ok((bundle_digest(b), Arc::new(bundle)))
        }
        Some(pb::policy_slot::Slot::CachedDigest(d)) => {
            let digest: [u8; 32] =
                d[..].try_into().map_err(|_| FieldError::new(format!("{field}.cached_digest"), "expected 32 bytes"))?;
            let bundle = cache(&digest)
                .ok_or_else(|| FieldError::new(format!("{field}.cached_digest"), "not in this actor's cache"))?;
            Ok((digest, bundle))
        }
        None => Err(FieldError::new(field, "missing")),
    }
}

/// A maze layout on the wire: 1 (Maze 1), 2 (Maze 2) or 3 with the grid's rows.
fn layout_to_wire(layout: &MazeLayout) -> (u32, Vec<String>) {
    match layout {
        MazeLayout::Maze1 => (1, Vec::new()),
        MazeLayout::Maze2 => (2, Vec::new()),
        MazeLayout::Grid(rows) => (3, rows.clone()),
    }
}

/// A maze's geometry from the wire, validated; errors name the field under `prefix`
/// (`maze.grid[2]`, `skill.arena.cell_size`).
fn maze_from_wire(
    prefix: &str,
    id: u32,
    grid: &[String],
    cell_size: f64,
    wall_height: f64,
    skill_stall: Option<SkillStall>,
) -> Result<MazeSpec, FieldError> {
    let layout = match id {
        1 => MazeLayout::Maze1,
        2 => MazeLayout::Maze2,
        3 => MazeLayout::Grid(grid.to_vec()),
        n => return Err(FieldError::new(format!("{prefix}.maze"), format!("expected 1, 2 or 3, got {n}"))),
    };
    if id != 3 && !grid.is_empty() {
        return Err(FieldError::new(format!("{prefix}.grid"), "is only read for maze 3 (a user's grid)"));
    }
    let maze = MazeSpec { layout, cell_size, wall_height, skill_stall };
    maze.validate().map_err(|e| {
        // The wire spells the job file's nested fields flat: `grid[2]`, `stall_window`.
        let field = match e.field.as_str() {
            f if f.starts_with("layout.") => f.replacen("layout.", "", 1),
            "skill_stall.window" => "stall_window".into(),
            "skill_stall.min_progress_m" => "stall_min_progress_m".into(),
            _ => e.field,
        };
        FieldError::new(format!("{prefix}.{field}"), e.reason)
    })?;
    Ok(maze)
}

/// The wire form of a task with every policy inlined or referenced: `slot` decides per bundle.
pub fn task_to_wire(t: &RolloutTask, slot: &mut dyn FnMut(&PolicyBundle) -> pb::PolicySlot) -> pb::RolloutTask {
    let kind = match &t.kind {
        TaskKind::Skill { direction, reward, start, takeover, arena } => pb::rollout_task::Kind::Skill(pb::SkillKind {
            direction: direction.name().to_string(),
            ctrl_cost_weight: reward.ctrl_cost_weight,
            contact_cost_weight: reward.contact_cost_weight,
            survive_bonus: reward.survive_bonus,
            drift_weight: (reward.drift_weight != PAPER_DRIFT_WEIGHT).then_some(reward.drift_weight),
            start: (!start.is_reset()).then_some(pb::SkillStart {
                fraction: start.fraction,
                heading_range: start.heading_range,
                speed: start.speed,
                joint_spread: start.joint_spread,
                joint_speed: start.joint_speed,
            }),
            takeover: takeover.as_ref().map(|t| pb::Takeover {
                fraction: t.fraction,
                min_steps: t.steps[0],
                max_steps: t.steps[1],
                skills: t.skills.iter().map(|s| slot(s)).collect(),
            }),
            arena: arena.as_ref().map(|a| {
                let (maze, grid) = layout_to_wire(&a.layout);
                pb::Arena { maze, grid, cell_size: a.cell_size, wall_height: a.wall_height }
            }),
        }),
        TaskKind::Maze { maze, skill_horizon, skills, deterministic_skills } => {
            let (id, grid) = layout_to_wire(&maze.layout);
            pb::rollout_task::Kind::Maze(pb::MazeKind {
                maze: id,
                skill_horizon: *skill_horizon,
                skills: skills.iter().map(|s| slot(s)).collect(),
                deterministic_skills: *deterministic_skills,
                grid,
                cell_size: maze.cell_size,
                wall_height: maze.wall_height,
                stall_window: maze.skill_stall.map_or(0, |s| s.window),
                stall_min_progress_m: maze.skill_stall.map_or(0.0, |s| s.min_progress_m),
            })
        }
    };
    let length = match t.length {
        RolloutLength::Episodes(n) => pb::rollout_task::Length::Episodes(n),
        RolloutLength::Steps(n) => pb::rollout_task::Length::Steps(n),
    };
    pb::RolloutTask {
        task_id: t.task_id,
        seed: t.seed,
        env: Some(pb::EnvConfig::from(&t.env)),
        kind: Some(kind),
        policy: Some(slot(&t.policy)),
        length: Some(length),
        max_episode_steps: t.max_episode_steps,
        deterministic: t.deterministic,
    }
}

/// A slot that always inlines the bundle.
pub fn inline_slot(b: &PolicyBundle) -> pb::PolicySlot {
    pb::PolicySlot { slot: Some(pb::policy_slot::Slot::Bundle(pb::PolicyBundle::from(b))) }
}

/// A validated task from the wire; `cache` resolves policies sent by digest, and `decoded`
/// is told about every bundle that arrived inline (so the actor can cache it).
pub fn task_from_wire(
    m: &pb::RolloutTask,
    cache: &mut dyn FnMut(&[u8]) -> Option<Arc<PolicyBundle>>,
    decoded: &mut dyn FnMut([u8; 32], &Arc<PolicyBundle>),
) -> Result<RolloutTask, FieldError> {
    let env = EnvConfig::try_from(m.env.as_ref().ok_or_else(|| FieldError::new("env", "missing"))?)
        .map_err(|e| e.within("env"))?;
    let mut resolve = |field: &str, slot: Option<&pb::PolicySlot>| -> Result<Arc<PolicyBundle>, FieldError> {
        let (digest, bundle) = resolve_slot(field, slot, cache)?;
        if matches!(slot.and_then(|s| s.slot.as_ref()), Some(pb::policy_slot::Slot::Bundle(_))) {
            decoded(digest, &bundle);
        }
        Ok(bundle)
    };
    let policy = resolve("policy", m.policy.as_ref())?;
    let kind = match m.kind.as_ref() {
        Some(pb::rollout_task::Kind::Skill(s)) => {
            let direction = SkillDirection::from_name(&s.direction).ok_or_else(|| {
                FieldError::new("skill.direction", format!("expected +x, -x, +y or -y, got {:?}", s.direction))
            })?;
            let reward = SkillRewardOptions {
                ctrl_cost_weight: s.ctrl_cost_weight,
                contact_cost_weight: s.contact_cost_weight,
                survive_bonus: s.survive_bonus,
                drift_weight: s.drift_weight.unwrap_or(PAPER_DRIFT_WEIGHT),
            };
            for (f, v) in [
                ("skill.ctrl_cost_weight", reward.ctrl_cost_weight),
                ("skill.contact_cost_weight", reward.contact_cost_weight),
                ("skill.survive_bonus", reward.survive_bonus),
                ("skill.drift_weight", reward.drift_weight),
            ] {
                if !v.is_finite() {
                    return Err(FieldError::new(f, "not finite"));
                }
            }
            if !matches!(policy.policy.head, Head::Gaussian { .. }) {
                return Err(FieldError::new("policy.head", "a skill task needs a Gaussian policy"));
            }
            let start = match &s.start {
                None => SkillStart::RESET,
                Some(p) => {
                    let start = SkillStart {
                        fraction: p.fraction,
                        heading_range: p.heading_range,
                        speed: p.speed,
                        joint_spread: p.joint_spread,
                        joint_speed: p.joint_speed,
                    };
                    start.validate().map_err(|(f, reason)| FieldError::new(format!("skill.start.{f}"), reason))?;
                    start
                }
            };
            let takeover = match &s.takeover {
                None => None,
                Some(t) => {
                    let mut skills = Vec::with_capacity(t.skills.len());
                    for (i, slot) in t.skills.iter().enumerate() {
                        let bundle = resolve(&format!("skill.takeover.skills[{i}]"), Some(slot))?;
                        if !matches!(bundle.policy.head, Head::Gaussian { .. }) {
                            return Err(FieldError::new(
                                format!("skill.takeover.skills[{i}].head"),
                                "a takeover skill needs a Gaussian policy",
                            ));
                        }
                        skills.push(bundle);
                    }
                    let takeover = Takeover { fraction: t.fraction, steps: [t.min_steps, t.max_steps], skills };
                    takeover
                        .validate()
                        .map_err(|(f, reason)| FieldError::new(format!("skill.takeover.{f}"), reason))?;
                    Some(Arc::new(takeover))
                }
            };
            let arena = match &s.arena {
                None => None,
                Some(a) => Some(maze_from_wire("skill.arena", a.maze, &a.grid, a.cell_size, a.wall_height, None)?),
            };
            TaskKind::Skill { direction, reward, start, takeover, arena }
        }
        Some(pb::rollout_task::Kind::Maze(mz)) => {
            let stall = match (mz.stall_window, mz.stall_min_progress_m) {
                (0, 0.0) => None,
                (0, _) => {
                    return Err(FieldError::new("maze.stall_min_progress_m", "is only read with a stall_window"));
                }
                (window, min_progress_m) => Some(SkillStall { window, min_progress_m }),
            };
            let maze = maze_from_wire("maze", mz.maze, &mz.grid, mz.cell_size, mz.wall_height, stall)?;
            if mz.skill_horizon == 0 {
                return Err(FieldError::new("maze.skill_horizon", "must be positive"));
            }
            if mz.skills.len() != 4 {
                return Err(FieldError::new("maze.skills", format!("expected 4 skills, got {}", mz.skills.len())));
            }
            let mut skills = Vec::with_capacity(4);
            for (i, s) in mz.skills.iter().enumerate() {
                skills.push(resolve(&format!("maze.skills[{i}]"), Some(s))?);
            }
            if !matches!(policy.policy.head, Head::Categorical { n: 4 }) {
                return Err(FieldError::new("policy.head", "a maze task needs a categorical master over 4 skills"));
            }
            let skills: [Arc<PolicyBundle>; 4] = skills.try_into().expect("exactly 4 skills were checked above");
            TaskKind::Maze {
                maze,
                skill_horizon: mz.skill_horizon,
                skills,
                deterministic_skills: mz.deterministic_skills,
            }
        }
        None => return Err(FieldError::new("kind", "missing")),
    };
    let length = match m.length {
        Some(pb::rollout_task::Length::Episodes(n)) if n > 0 => RolloutLength::Episodes(n),
        Some(pb::rollout_task::Length::Steps(n)) if n > 0 => RolloutLength::Steps(n),
        Some(_) => return Err(FieldError::new("length", "must be positive")),
        None => return Err(FieldError::new("length", "missing")),
    };
    if m.max_episode_steps == 0 {
        return Err(FieldError::new("max_episode_steps", "must be positive"));
    }
    Ok(RolloutTask {
        task_id: m.task_id,
        seed: m.seed,
        env,
        kind,
        policy,
        length,
        max_episode_steps: m.max_episode_steps,
        deterministic: m.deterministic,
    })
}

/// Who sent a chunk and for which attempt at which task.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkHeader {
    pub actor_id: u64,
    pub task_id: u64,
    pub attempt: u64,
    pub policy_version: u64,
}

/// Bytes of one step in a chunk (5 f32 arrays and the done byte, plus per-field overhead
/// amortised away), for sizing chunks below a byte budget.
pub fn step_bytes(obs_dim: usize, act_dim: usize) -> usize {
    4 * (obs_dim + act_dim + 3) + 1
}

/// Headroom of every chunk for the header fields and the six length prefixes.
const CHUNK_OVERHEAD: usize = 256;
/// Upper bound of one encoded episode summary (tag, length and six fields).
const EPISODE_BYTES: usize = 48;

fn episodes_to_wire(t: &Trajectory) -> Vec<pb::EpisodeSummary> {
    t.episodes
        .iter()
        .map(|e| pb::EpisodeSummary {
            start: e.start,
            len: e.len,
            env_steps: e.env_steps,
            ret: e.ret,
            end: e.end.code() as u32,
            bootstrap_value: e.bootstrap_value,
        })
        .collect()
}

/// Cuts a trajectory into chunks while it is still being produced: [`ChunkStream::next_full`]
/// hands out full chunks as soon as enough steps are final, [`ChunkStream::finish`] the rest,
/// the last chunk with the episode summaries. Where the cuts fall does not change what the
/// pool assembles: chunks are consecutive ranges of the same arrays.
#[derive(Debug, Clone)]
pub struct ChunkStream {
    header: ChunkHeader,
    max_chunk_bytes: usize,
    sent: usize,
}

impl ChunkStream {
    pub fn new(header: ChunkHeader, max_chunk_bytes: usize) -> Self {
        ChunkStream { header, max_chunk_bytes, sent: 0 }
    }

    /// Steps handed out so far.
    pub fn sent(&self) -> usize {
        self.sent
    }

    fn steps_per_chunk(&self, t: &Trajectory, episodes: usize) -> usize {
        let budget = self.max_chunk_bytes.saturating_sub(CHUNK_OVERHEAD + episodes * EPISODE_BYTES);
        budget / step_bytes(t.obs_dim, t.act_dim)
    }

    /// The next full chunk of `t`, if its first `settled` steps hold a chunk's worth not yet
    /// handed out. `settled` steps are final: their arrays no longer change, and step i among
    /// them is done exactly when an episode in `t.episodes` ends at i (the open episode's
    /// steps before its newest one cannot be its last).
    pub fn next_full(&mut self, t: &Trajectory, settled: usize) -> Option<pb::TrajectoryChunk> {
        let per_chunk = self.steps_per_chunk(t, 0).max(1);
        if settled.min(t.len()) < self.sent + per_chunk {
            return None;
        }
        let end = self.sent + per_chunk;
        Some(self.chunk(t, end, false))
    }

    /// The remaining chunks of the finished trajectory `t` (at least one; `t` must extend
    /// the trajectory given to `next_full`): the last one
    /// carries the episode summaries and the total step count, and its steps are few enough
    /// that the summaries fit beside them.
    pub fn finish(mut self, t: &Trajectory) -> Vec<pb::TrajectoryChunk> {
        let n = t.len();
        assert!(self.sent <= n, "the finished trajectory extends the one whose steps were streamed");
        let per_chunk = self.steps_per_chunk(t, 0).max(1);
        let last_room = self.steps_per_chunk(t, t.episodes.len());
        let mut out = Vec::with_capacity((n - self.sent).div_ceil(per_chunk) + 1);
        // Full chunks until what is left fits beside the summaries (with summaries too big
        // for any step, the last chunk carries none).
        while n - self.sent > last_room {
            let end = (self.sent + per_chunk).min(n - last_room);
            out.push(self.chunk(t, end, false));
        }
        out.push(self.chunk(t, n, true));
        out
    }

    fn chunk(&mut self, t: &Trajectory, end: usize, last: bool) -> pb::TrajectoryChunk {
        let first = self.sent;
        let mut dones = vec![0u8; end - first];
        // Episodes are sorted by start; only those ending inside [first, end) matter.
        let from = t.episodes.partition_point(|e| ((e.start + e.len) as usize) <= first);
        for e in &t.episodes[from..] {
            let stop = (e.start + e.len) as usize;
            if stop > end {
                break;
            }
            if e.len > 0 {
                dones[stop - 1 - first] = 1;
            }
        }
        self.sent = end;
        let h = self.header;
        pb::TrajectoryChunk {
            actor_id: h.actor_id,
            task_id: h.task_id,
            attempt: h.attempt,
            policy_version: h.policy_version,
            first_step: first as u32,
            steps: (end - first) as u32,
            obs_dim: t.obs_dim as u32,
            act_dim: t.act_dim as u32,
            obs: pack_f32(&t.obs[first * t.obs_dim..end * t.obs_dim]),
            actions: pack_f32(&t.actions[first * t.act_dim..end * t.act_dim]),
            rewards: pack_f32(&t.rewards[first..end]),
            dones: Bytes::from(dones),
            log_probs: pack_f32(&t.log_probs[first..end]),
            values: pack_f32(&t.values[first..end]),
            last,
            total_steps: if last { end as u32 } else { 0 },
            episodes: if last { episodes_to_wire(t) } else { Vec::new() },
        }
    }
}

/// Splits a finished trajectory into chunks of at most `max_chunk_bytes` encoded bytes each
/// (at least one step per chunk, unless the trajectory is empty). The last chunk carries the
/// episode summaries.
pub fn trajectory_to_chunks(t: &Trajectory, h: ChunkHeader, max_chunk_bytes: usize) -> Vec<pb::TrajectoryChunk> {
    ChunkStream::new(h, max_chunk_bytes).finish(t)
}

/// Checks one chunk on its own: every array has the length its step count implies, and the
/// values are finite. Returns the unpacked arrays.
pub fn chunk_arrays(c: &pb::TrajectoryChunk) -> Result<ChunkArrays, FieldError> {
    let n = c.steps as usize;
    let (od, ad) = (c.obs_dim as usize, c.act_dim as usize);
    if od == 0 || od > 4096 || ad == 0 || ad > 4096 {
        return Err(FieldError::new("obs_dim", format!("bad dims {od} x {ad}")));
    }
    let take = |field: &str, b: &[u8], per_step: usize| -> Result<Vec<f32>, FieldError> {
        let v = unpack_f32(field, b)?;
        if v.len() != n * per_step {
            return Err(FieldError::new(
                field,
                format!("expected {} values for {n} steps, got {}", n * per_step, v.len()),
            ));
        }
        finite(field, &v)?;
        Ok(v)
    };
    let arrays = ChunkArrays {
        obs: take("obs", &c.obs, od)?,
        actions: take("actions", &c.actions, ad)?,
        rewards: take("rewards", &c.rewards, 1)?,
        log_probs: take("log_probs", &c.log_probs, 1)?,
        values: take("values", &c.values, 1)?,
        dones: c.dones.to_vec(),
    };
    if arrays.dones.len() != n {
        return Err(FieldError::new("dones", format!("expected {n} bytes, got {}", arrays.dones.len())));
    }
    if arrays.dones.iter().any(|&d| d > 1) {
        return Err(FieldError::new("dones", "values must be 0 or 1"));
    }
    Ok(arrays)
}

/// The unpacked arrays of one chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkArrays {
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub log_probs: Vec<f32>,
    pub values: Vec<f32>,
    pub dones: Vec<u8>,
}

/// Episode summaries from the wire.
pub fn episodes_from_wire(v: &[pb::EpisodeSummary]) -> Result<Vec<EpisodeSummary>, FieldError> {
    v.iter()
        .enumerate()
        .map(|(i, e)| {
            let end = u8::try_from(e.end)
                .ok()
                .and_then(EpisodeEnd::from_code)
                .ok_or_else(|| FieldError::new(format!("episodes[{i}].end"), format!("unknown code {}", e.end)))?;
            Ok(EpisodeSummary {
                start: e.start,
                len: e.len,
                env_steps: e.env_steps,
                ret: e.ret,
                end,
                bootstrap_value: e.bootstrap_value,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use metahrl_core::rng::Rng;

    fn bundle(version: u64, head: Head, out: usize) -> PolicyBundle {
        let shape = MlpShape::new(3, &[4], out);
        let mut rng = Rng::new(version);
        let mut params = shape.init(&mut rng, 0.01);
        if let Head::Gaussian { act_dim } = head {
            params.extend(std::iter::repeat_n(-0.5, act_dim));
        }
        let cshape = MlpShape::new(3, &[4], 1);
        let critic = Mlp::new(cshape.clone(), cshape.init(&mut rng, 1.0)).unwrap();
        PolicyBundle {
            version,
            policy: PolicyNet::new(shape, head, params).unwrap(),
            critic,
            normalizer: ObsNormalizer::identity(3),
        }
    }

    fn skill_task() -> RolloutTask {
        RolloutTask {
            task_id: 7,
            seed: 99,
            env: EnvConfig::default(),
            kind: TaskKind::Skill {
                direction: SkillDirection::MinusY,
                reward: SkillRewardOptions::default(),
                start: SkillStart::RESET,
                takeover: None,
                arena: None,
            },
            policy: Arc::new(bundle(3, Head::Gaussian { act_dim: 2 }, 2)),
            length: RolloutLength::Steps(10),
            max_episode_steps: 1000,
            deterministic: false,
        }
    }

    #[test]
    fn tasks_round_trip_inline_and_by_digest() {
        let t = skill_task();
        let wire = task_to_wire(&t, &mut inline_slot);
        let mut seen = Vec::new();
        let back = task_from_wire(&wire, &mut |_| None, &mut |d, b| seen.push((d, b.clone()))).unwrap();
        assert_eq!(back, t);
        assert_eq!(seen.len(), 1);
        let (digest, cached) = seen[0].clone();
        let by_ref = task_to_wire(&t, &mut |_| pb::PolicySlot {
            slot: Some(pb::policy_slot::Slot::CachedDigest(Bytes::copy_from_slice(&digest))),
        });
        let back =
            task_from_wire(&by_ref, &mut |d| (d == digest).then(|| cached.clone()), &mut |_, _| panic!("no inline"))
                .unwrap();
        assert_eq!(back, t);
        let err = task_from_wire(&by_ref, &mut |_| None, &mut |_, _| {}).unwrap_err();
        assert_eq!(err.field, "policy.cached_digest");

        let master = Arc::new(bundle(4, Head::Categorical { n: 4 }, 4));
        let skill = Arc::new(bundle(1, Head::Gaussian { act_dim: 2 }, 2));
        let maze = RolloutTask {
            kind: TaskKind::Maze {
                maze: MazeSpec {
                    layout: MazeLayout::Maze2,
                    cell_size: 3.0,
                    wall_height: 0.5,
                    skill_stall: Some(SkillStall { window: 50, min_progress_m: 0.25 }),
                },
                skill_horizon: 200,
                skills: [skill.clone(), skill.clone(), skill.clone(), skill],
                deterministic_skills: true,
            },
            policy: master,
            ..skill_task()
        };
        let wire = task_to_wire(&maze, &mut inline_slot);
        assert_eq!(task_from_wire(&wire, &mut |_| None, &mut |_, _| {}).unwrap(), maze);
        // A user's grid, and a skill task with random starts, cross the wire as they are.
        let mut grid = maze.clone();
        if let TaskKind::Maze { maze: spec, .. } = &mut grid.kind {
            spec.layout = MazeLayout::Grid(vec!["1 1 1 1".into(), "1 r g 1".into(), "1 1 1 1".into()]);
        }
        let wire = task_to_wire(&grid, &mut inline_slot);
        assert_eq!(task_from_wire(&wire, &mut |_| None, &mut |_, _| {}).unwrap(), grid);
        let start = SkillStart { fraction: 0.5, heading_range: 3.0, speed: 2.0, joint_spread: 1.0, joint_speed: 4.0 };
        let mut random = skill_task();
        random.kind = TaskKind::Skill {
            direction: SkillDirection::PlusX,
            reward: SkillRewardOptions::RLLAB,
            start,
            takeover: None,
            arena: None,
        };
        let wire = task_to_wire(&random, &mut inline_slot);
        assert_eq!(task_from_wire(&wire, &mut |_| None, &mut |_, _| {}).unwrap(), random);
        // The drift weight travels only where it is not the paper's 2.
        let Some(pb::rollout_task::Kind::Skill(s)) = &wire.kind else { panic!("a skill task") };
        assert_eq!(s.drift_weight, None);
        let mut drift = skill_task();
        if let TaskKind::Skill { reward, .. } = &mut drift.kind {
            reward.drift_weight = 3.0;
        }
        let wire = task_to_wire(&drift, &mut inline_slot);
        assert_eq!(task_from_wire(&wire, &mut |_| None, &mut |_, _| {}).unwrap(), drift);
        // A takeover carries its frozen skills like the maze does, inline or by digest.
        let frozen: Vec<_> = (10..13).map(|v| Arc::new(bundle(v, Head::Gaussian { act_dim: 2 }, 2))).collect();
        let mut takeover = skill_task();
        takeover.kind = TaskKind::Skill {
            direction: SkillDirection::MinusX,
            reward: SkillRewardOptions::default(),
            start: SkillStart::RESET,
            takeover: Some(Arc::new(Takeover { fraction: 0.5, steps: [50, 300], skills: frozen })),
            arena: None,
        };
        let wire = task_to_wire(&takeover, &mut inline_slot);
        let mut inlined = 0;
        assert_eq!(task_from_wire(&wire, &mut |_| None, &mut |_, _| inlined += 1).unwrap(), takeover);
        assert_eq!(inlined, 4, "the policy and the three frozen skills");
        // An arena's walls cross the wire as a maze's do, and are left out when there are none.
        let Some(pb::rollout_task::Kind::Skill(s)) = &wire.kind else { panic!("a skill task") };
        assert_eq!(s.arena, None);
        let mut walled = skill_task();
        let corridor = MazeSpec {
            layout: MazeLayout::Grid(vec!["1 1 1 1".into(), "1 r 0 g".into(), "1 1 1 1".into()]),
            cell_size: 2.0,
            wall_height: 1.0,
            skill_stall: None,
        };
        if let TaskKind::Skill { arena, .. } = &mut walled.kind {
            *arena = Some(corridor);
        }
        let wire = task_to_wire(&walled, &mut inline_slot);
        assert_eq!(task_from_wire(&wire, &mut |_| None, &mut |_, _| {}).unwrap(), walled);
    }

    #[test]
    fn bad_mazes_and_starts_name_the_field() {
        let master = Arc::new(bundle(4, Head::Categorical { n: 4 }, 4));
        let skill = Arc::new(bundle(1, Head::Gaussian { act_dim: 2 }, 2));
        let maze = RolloutTask {
            kind: TaskKind::Maze {
                maze: MazeSpec::default(),
                skill_horizon: 200,
                skills: [skill.clone(), skill.clone(), skill.clone(), skill],
                deterministic_skills: false,
            },
            policy: master,
            ..skill_task()
        };
        let base = task_to_wire(&maze, &mut inline_slot);
        let with = |f: &dyn Fn(&mut pb::MazeKind)| {
            let mut m = base.clone();
            if let Some(pb::rollout_task::Kind::Maze(mz)) = m.kind.as_mut() {
                f(mz);
            }
            task_from_wire(&m, &mut |_| None, &mut |_, _| {}).unwrap_err().field
        };
        assert_eq!(with(&|m| m.cell_size = 0.0), "maze.cell_size");
        assert_eq!(with(&|m| m.wall_height = f64::INFINITY), "maze.wall_height");
        assert_eq!(with(&|m| m.maze = 9), "maze.maze");
        assert_eq!(with(&|m| m.stall_min_progress_m = 0.5), "maze.stall_min_progress_m");
        assert_eq!(
            with(&|m| {
                m.stall_window = 20;
                m.stall_min_progress_m = f64::NAN;
            }),
            "maze.stall_min_progress_m"
        );
        assert_eq!(
            with(&|m| {
                m.stall_window = 20_000;
                m.stall_min_progress_m = 0.5;
            }),
            "maze.stall_window"
        );
        assert_eq!(
            with(&|m| {
                m.maze = 3;
                m.grid = vec!["r 0 0".into(), "0 0".into()];
            }),
            "maze.grid[1]"
        );
        let mut m = task_to_wire(&skill_task(), &mut inline_slot);
        if let Some(pb::rollout_task::Kind::Skill(s)) = m.kind.as_mut() {
            s.start = Some(pb::SkillStart { fraction: 2.0, ..Default::default() });
        }
        assert_eq!(task_from_wire(&m, &mut |_| None, &mut |_, _| {}).unwrap_err().field, "skill.start.fraction");
        let takeover = |t: pb::Takeover| {
            let mut m = task_to_wire(&skill_task(), &mut inline_slot);
            if let Some(pb::rollout_task::Kind::Skill(s)) = m.kind.as_mut() {
                s.takeover = Some(t);
            }
            task_from_wire(&m, &mut |_| None, &mut |_, _| {}).unwrap_err().field
        };
        let frozen = inline_slot(&bundle(5, Head::Gaussian { act_dim: 2 }, 2));
        let ok = pb::Takeover { fraction: 0.5, min_steps: 1, max_steps: 10, skills: vec![frozen] };
        assert_eq!(takeover(pb::Takeover { fraction: f64::NAN, ..ok.clone() }), "skill.takeover.fraction");
        assert_eq!(takeover(pb::Takeover { min_steps: 0, ..ok.clone() }), "skill.takeover.steps");
        assert_eq!(takeover(pb::Takeover { min_steps: 20, ..ok.clone() }), "skill.takeover.steps");
        assert_eq!(takeover(pb::Takeover { skills: vec![], ..ok.clone() }), "skill.takeover.skills");
        let master = inline_slot(&bundle(6, Head::Categorical { n: 4 }, 4));
        assert_eq!(takeover(pb::Takeover { skills: vec![master], ..ok }), "skill.takeover.skills[0].head");
        let arena = |a: pb::Arena| {
            let mut m = task_to_wire(&skill_task(), &mut inline_slot);
            if let Some(pb::rollout_task::Kind::Skill(s)) = m.kind.as_mut() {
                s.arena = Some(a);
            }
            task_from_wire(&m, &mut |_| None, &mut |_, _| {}).unwrap_err().field
        };
        let ok = pb::Arena { maze: 3, grid: vec!["1 r 0 g".into()], cell_size: 2.0, wall_height: 1.0 };
        assert_eq!(arena(pb::Arena { cell_size: 0.0, ..ok.clone() }), "skill.arena.cell_size");
        assert_eq!(arena(pb::Arena { maze: 0, ..ok.clone() }), "skill.arena.maze");
        assert_eq!(arena(pb::Arena { grid: vec!["1 0 0 g".into()], ..ok }), "skill.arena.grid");
    }

    #[test]
    fn bad_tasks_name_the_field() {
        let t = skill_task();
        let base = task_to_wire(&t, &mut inline_slot);
        let check = |m: pb::RolloutTask, field: &str| {
            let err = task_from_wire(&m, &mut |_| None, &mut |_, _| {}).unwrap_err();
            assert_eq!(err.field, field, "{err}");
        };
        let mut m = base.clone();
        m.env.as_mut().unwrap().ankle_scale.pop();
        check(m, "env.ankle_scale");
        let mut m = base.clone();
        if let Some(pb::rollout_task::Kind::Skill(s)) = m.kind.as_mut() {
            s.direction = "up".into();
        }
        check(m, "skill.direction");
        let mut m = base.clone();
        if let Some(pb::policy_slot::Slot::Bundle(b)) = m.policy.as_mut().unwrap().slot.as_mut() {
            b.norm_mean = Bytes::from_static(&[0, 0, 0]);
        }
        check(m, "policy.norm_mean");
        let mut m = base.clone();
        m.length = Some(pb::rollout_task::Length::Steps(0));
        check(m, "length");
        let mut m = base;
        m.kind = None;
        check(m, "kind");
    }

    #[test]
    fn chunks_cover_the_trajectory_and_check_lengths() {
        let mut t = Trajectory::new(3, 2);
        for i in 0..50 {
            t.obs.extend([i as f32, 0.5, -1.0]);
            t.actions.extend([0.1, 0.2]);
            t.rewards.push(1.0);
            t.log_probs.push(-0.3);
            t.values.push(0.2);
        }
        t.episodes.push(EpisodeSummary {
            start: 0,
            len: 50,
            env_steps: 50,
            ret: 50.0,
            end: EpisodeEnd::RolloutEnd,
            bootstrap_value: 0.1,
        });
        let h = ChunkHeader { actor_id: 1, task_id: 2, attempt: 0, policy_version: 3 };
        let chunks = trajectory_to_chunks(&t, h, 512);
        assert!(chunks.len() > 1);
        let mut steps = 0;
        for c in &chunks {
            assert!(c.encoded_len() <= 512, "{}", c.encoded_len());
            assert_eq!(c.first_step, steps);
            let a = chunk_arrays(c).unwrap();
            assert_eq!(a.obs.len(), c.steps as usize * 3);
            steps += c.steps;
        }
        assert!(chunks.last().unwrap().last);
        assert_eq!(episodes_from_wire(&chunks.last().unwrap().episodes).unwrap(), t.episodes);
        let mut bad = chunks[0].clone();
        bad.actions = bad.actions.slice(4..);
        assert_eq!(chunk_arrays(&bad).unwrap_err().field, "actions");
        let mut bad = chunks[0].clone();
        bad.rewards = pack_f32(&vec![f32::NAN; bad.steps as usize]);
        assert_eq!(chunk_arrays(&bad).unwrap_err().field, "rewards[0]");
    }

    /// Reassembles chunks the way the pool does, checking their order and sizes.
    fn assemble(chunks: &[pb::TrajectoryChunk], od: usize, ad: usize, max: usize) -> (Trajectory, Vec<u8>) {
        let mut t = Trajectory::new(od, ad);
        let mut dones = Vec::new();
        for (i, c) in chunks.iter().enumerate() {
            assert!(c.encoded_len() <= max, "chunk {i}: {} bytes", c.encoded_len());
            assert_eq!(c.first_step as usize, t.len());
            assert_eq!(c.last, i + 1 == chunks.len());
            let a = chunk_arrays(c).unwrap();
            t.obs.extend(a.obs);
            t.actions.extend(a.actions);
            t.rewards.extend(a.rewards);
            t.log_probs.extend(a.log_probs);
            t.values.extend(a.values);
            dones.extend(a.dones);
            if c.last {
                assert_eq!(c.total_steps as usize, t.len());
                t.episodes = episodes_from_wire(&c.episodes).unwrap();
            }
        }
        (t, dones)
    }

    #[test]
    fn streamed_chunks_assemble_into_the_finished_trajectory() {
        // Many short episodes, so the summaries take real room in the last chunk.
        let (od, ad, max) = (3, 2, 1024);
        let mut full = Trajectory::new(od, ad);
        let mut rng = Rng::new(5);
        let mut streamed = Vec::new();
        let h = ChunkHeader { actor_id: 1, task_id: 2, attempt: 3, policy_version: 4 };
        let mut stream = ChunkStream::new(h, max);
        for ep in 0..30u32 {
            let start = full.len();
            for _ in 0..(ep % 7 + 1) {
                // The rollout reports before each step, as `rollout::run_streaming` does.
                streamed.extend(stream.next_full(&full, full.len()));
                for _ in 0..od {
                    full.obs.push(rng.uniform(-1.0, 1.0) as f32);
                }
                full.actions.extend([rng.uniform(-1.0, 1.0) as f32, 0.5]);
                full.rewards.push(rng.uniform(-1.0, 1.0) as f32);
                full.log_probs.push(-1.0);
                full.values.push(0.25);
            }
            let len = (full.len() - start) as u32;
            full.episodes.push(EpisodeSummary {
                start: start as u32,
                len,
                env_steps: len,
                ret: 0.0,
                end: EpisodeEnd::TimeLimit,
                bootstrap_value: 0.0,
            });
        }
        assert!(streamed.len() >= 3, "{} chunks streamed", streamed.len());
        assert!(stream.sent() < full.len());
        streamed.extend(stream.finish(&full));
        let (got, dones) = assemble(&streamed, od, ad, max);
        assert_eq!(got, full);
        assert_eq!(dones, full.dones());
        let (once, once_dones) = assemble(&trajectory_to_chunks(&full, h, max), od, ad, max);
        assert_eq!((once, once_dones), (full.clone(), full.dones()));

        // An empty trajectory still ends with one (empty) last chunk.
        let empty = Trajectory::new(od, ad);
        let chunks = trajectory_to_chunks(&empty, h, max);
        assert_eq!(chunks.len(), 1);
        assert!(chunks[0].last && chunks[0].steps == 0);
    }
}
