//! What a rollout is asked to do. A [`RolloutTask`] is everything an actor needs and nothing
//! it may remember: the trajectory it returns is a pure function of the task.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::config::EnvConfig;
use crate::maze::MazeSpec;
use crate::policy::{Mlp, ObsNormalizer, PolicyNet};

/// The four skills, in the order the master indexes them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum SkillDirection {
    #[serde(rename = "+x")]
    PlusX,
    #[serde(rename = "-x")]
    MinusX,
    #[serde(rename = "+y")]
    PlusY,
    #[serde(rename = "-y")]
    MinusY,
}

impl SkillDirection {
    pub const ALL: [SkillDirection; 4] =
        [SkillDirection::PlusX, SkillDirection::MinusX, SkillDirection::PlusY, SkillDirection::MinusY];

    pub fn name(self) -> &'static str {
        match self {
            SkillDirection::PlusX => "+x",
            SkillDirection::MinusX => "-x",
            SkillDirection::PlusY => "+y",
            SkillDirection::MinusY => "-y",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|d| d.name() == name)
    }

    pub fn index(self) -> usize {
        self as usize
    }

    /// The component of the planar vector (x, y) along the direction: how far a displacement
    /// (or velocity) goes the skill's way.
    pub fn along(self, x: f64, y: f64) -> f64 {
        match self {
            SkillDirection::PlusX => x,
            SkillDirection::MinusX => -x,
            SkillDirection::PlusY => y,
            SkillDirection::MinusY => -y,
        }
    }

    /// The paper's reward: velocity along the direction minus twice the drift across it.
    /// `r_+x = v_x - 2|v_y|`, `r_-x = -v_x - 2|v_y|`, `r_+y = v_y - 2|v_x|`, `r_-y = -v_y - 2|v_x|`.
    pub fn reward(self, vx: f64, vy: f64) -> f64 {
        self.reward_with_drift(vx, vy, PAPER_DRIFT_WEIGHT)
    }

    /// The velocity reward with another weight on the drift across the direction.
    pub fn reward_with_drift(self, vx: f64, vy: f64, drift_weight: f64) -> f64 {
        match self {
            SkillDirection::PlusX => vx - drift_weight * vy.abs(),
            SkillDirection::MinusX => -vx - drift_weight * vy.abs(),
            SkillDirection::PlusY => vy - drift_weight * vx.abs(),
            SkillDirection::MinusY => -vy - drift_weight * vx.abs(),
        }
    }
}

/// A policy as shipped to actors: versioned weights, critic and frozen normaliser.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyBundle {
    /// Increases with every learner update; actors cache bundles by (policy id, version).
    pub version: u64,
    pub policy: PolicyNet,
    pub critic: Mlp,
    pub normalizer: ObsNormalizer,
}

/// Reward terms the skill tasks add to the paper's velocity reward. The default is the
/// authors' own: the paper *modified* rllab's Ant reward, replacing its forward term, and their
/// published `ant_env.py` keeps rllab's control cost, contact cost and survival bonus.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SkillRewardOptions {
    /// rllab: 0.5 * 1e-2 * sum((a / half_range)^2), here on actions in [-1, 1].
    pub ctrl_cost_weight: f64,
    /// rllab: 0.5 * 1e-3 * sum(clip(cfrc_ext, -1, 1)^2).
    pub contact_cost_weight: f64,
    /// rllab: 0.05 per step alive.
    pub survive_bonus: f64,
    /// Weight of the drift across the direction in the velocity term: the paper writes 2
    /// (`v_x - 2|v_y|`), the authors' published PPO code uses 3. Left out of the serialised form
    /// at the paper's value, so that jobs written before the field keep their digests.
    #[serde(skip_serializing_if = "is_paper_drift_weight")]
    pub drift_weight: f64,
}

/// The paper's weight on the drift across a skill's direction.
pub const PAPER_DRIFT_WEIGHT: f64 = 2.0;

fn is_paper_drift_weight(w: &f64) -> bool {
    *w == PAPER_DRIFT_WEIGHT
}

impl SkillRewardOptions {
    /// rllab's Ant terms, as the authors kept them (the default).
    pub const RLLAB: SkillRewardOptions = SkillRewardOptions {
        ctrl_cost_weight: 0.005,
        contact_cost_weight: 0.0005,
        survive_bonus: 0.05,
        drift_weight: PAPER_DRIFT_WEIGHT,
    };
    /// The paper's velocity formula alone (a narrower reading; label it wherever it is used).
    pub const VELOCITY_ONLY: SkillRewardOptions = SkillRewardOptions {
        ctrl_cost_weight: 0.0,
        contact_cost_weight: 0.0,
        survive_bonus: 0.0,
        drift_weight: PAPER_DRIFT_WEIGHT,
    };

    /// A short label for reports: `rllab`, `velocity only` or the three weights.
    pub fn label(&self) -> String {
        let terms = Self { drift_weight: PAPER_DRIFT_WEIGHT, ..*self };
        let label = if terms == Self::RLLAB {
            "rllab terms (the authors')".into()
        } else if terms == Self::VELOCITY_ONLY {
            "velocity only (no rllab terms)".into()
        } else {
            format!(
                "custom: ctrl {}, contact {}, survive {}",
                self.ctrl_cost_weight, self.contact_cost_weight, self.survive_bonus
            )
        };
        if self.drift_weight == PAPER_DRIFT_WEIGHT {
            label
        } else {
            format!("{label}, drift weight {} (the paper's 2)", self.drift_weight)
        }
    }
}

impl Default for SkillRewardOptions {
    fn default() -> Self {
        Self::RLLAB
    }
}

/// Where a skill episode starts. The default is the spec's reset pose (standing, heading +x,
/// at rest, small noise) for every episode. A hierarchy starts each skill from wherever the
/// previous one left the ant (moving, turned, mid-stride), a state a skill trained from the
/// reset pose alone has never seen; with `fraction > 0` that share of episodes starts instead
/// from a random state of that kind, drawn after the reset noise from the episode's RNG.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SkillStart {
    /// Share of episodes (0 to 1) that start from a random state rather than the reset pose.
    pub fraction: f64,
    /// Heading (yaw) uniform in `[-heading_range, heading_range]` rad.
    pub heading_range: f64,
    /// Planar velocity of the torso: speed uniform in `[0, speed]` m/s, direction uniform.
    pub speed: f64,
    /// Hinge angles uniform within this share (0 to 1) of each joint's range around its
    /// middle, hinge velocities uniform in `[-joint_speed, joint_speed]` rad/s.
    pub joint_spread: f64,
    pub joint_speed: f64,
}

impl SkillStart {
    /// The reset pose only (the spec; the default).
    pub const RESET: SkillStart =
        SkillStart { fraction: 0.0, heading_range: 0.0, speed: 0.0, joint_spread: 0.0, joint_speed: 0.0 };

    pub fn is_reset(&self) -> bool {
        self.fraction == 0.0
    }

    /// Checks each field; the error names it (`fraction`).
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        let fields = [
            ("fraction", self.fraction, 1.0),
            ("heading_range", self.heading_range, std::f64::consts::PI),
            ("speed", self.speed, 10.0),
            ("joint_spread", self.joint_spread, 1.0),
            ("joint_speed", self.joint_speed, 50.0),
        ];
        for (field, v, max) in fields {
            if !(v.is_finite() && (0.0..=max).contains(&v)) {
                return Err((field, format!("{v} is outside 0..={max}")));
            }
        }
        Ok(())
    }

    /// `reset pose` or the fields, for reports.
    pub fn label(&self) -> String {
        if self.is_reset() {
            "reset pose".into()
        } else {
            format!(
                "{:.0}% random starts (heading +-{} rad, speed <= {} m/s, joints {} of range, <= {} rad/s)",
                self.fraction * 100.0,
                self.heading_range,
                self.speed,
                self.joint_spread,
                self.joint_speed
            )
        }
    }
}

impl Default for SkillStart {
    fn default() -> Self {
        Self::RESET
    }
}

/// Episodes that start where another skill left the ant. In a hierarchy a skill takes over
/// from whatever state the previous skill's gait leaves behind (moving, turned, mid-stride,
/// often crouched); random states ([`SkillStart`]) are not those states. With a takeover, a
/// share `fraction` of episodes begins with a frozen skill drawn uniformly from `skills`
/// acting (sampled actions) for a number of env steps uniform in `steps`; the trained skill's
/// episode, its reward, time limit and recorded steps start from the state that prefix left.
/// A prefix that ends in a fall is dropped and the episode starts from a fresh reset pose.
/// All draws come from the episode's RNG after the reset (and the random start, if any), so a
/// task without a takeover draws exactly what it always did.
#[derive(Debug, Clone, PartialEq)]
pub struct Takeover {
    pub fraction: f64,
    /// Prefix length in env steps, uniform in `[steps[0], steps[1]]`.
    pub steps: [u32; 2],
    /// The frozen skills that run the prefixes (Gaussian policies on the skill observation).
    pub skills: Vec<Arc<PolicyBundle>>,
}

impl Takeover {
    /// The longest prefix accepted: ten 1,000-step skill episodes.
    pub const MAX_STEPS: u32 = 10_000;

    /// Checks each field; the error names it (`steps`).
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        if !(self.fraction.is_finite() && (0.0..=1.0).contains(&self.fraction)) {
            return Err(("fraction", format!("{} is outside 0..=1", self.fraction)));
        }
        let [lo, hi] = self.steps;
        if lo == 0 || lo > hi || hi > Self::MAX_STEPS {
            return Err(("steps", format!("[{lo}, {hi}]: expected 1 <= min <= max <= {}", Self::MAX_STEPS)));
        }
        if self.skills.is_empty() && self.fraction > 0.0 {
            return Err(("skills", "no frozen skill to run the prefixes".into()));
        }
        Ok(())
    }
}

/// What the environment is.
#[derive(Debug, Clone, PartialEq)]
pub enum TaskKind {
    /// A locomotion skill on the empty floor (or among `arena`'s walls); the task's policy is a
    /// Gaussian skill policy.
    Skill {
        direction: SkillDirection,
        reward: SkillRewardOptions,
        start: SkillStart,
        /// Episodes that start after another frozen skill ran (none: every episode starts
        /// from the reset pose or `start`'s random state).
        takeover: Option<Arc<Takeover>>,
        /// Walls around every episode of the task (and its takeover prefixes): a maze's wall
        /// cells, the ant starting at the centre of its start cell; the goal plays no part.
        /// None: the open floor of the paper's skills.
        arena: Option<MazeSpec>,
    },
    /// The maze; the task's policy is the categorical master over the four frozen skills
    /// (indexed by [`SkillDirection::index`]), each run for `skill_horizon` env steps.
    Maze { maze: MazeSpec, skill_horizon: u32, skills: [Arc<PolicyBundle>; 4], deterministic_skills: bool },
}

/// How much to collect.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum RolloutLength {
    /// Whole episodes (each ends by termination or the time limit).
    Episodes(u32),
    /// A fixed number of policy decisions; the last episode may be cut (truncated).
    Steps(u32),
}

/// One unit of actor work.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutTask {
    /// Unique within a job; results are consumed in task-id order.
    pub task_id: u64,
    /// Seeds reset noise and action sampling of every episode in the task.
    pub seed: u64,
    pub env: EnvConfig,
    pub kind: TaskKind,
    /// The acting policy (skill or master).
    pub policy: Arc<PolicyBundle>,
    pub length: RolloutLength,
    /// Time limit in env steps (1000 for skills, 10,000 for the maze by default).
    pub max_episode_steps: u32,
    /// Act with the mean (Gaussian) or arg-max (categorical) instead of sampling.
    pub deterministic: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_drift_weight_is_left_out_at_the_papers_value_and_labelled_otherwise() {
        let paper = SkillRewardOptions::RLLAB;
        assert!(!serde_json::to_string(&paper).unwrap().contains("drift_weight"));
        assert_eq!(paper.label(), "rllab terms (the authors')");
        let three = SkillRewardOptions { drift_weight: 3.0, ..paper };
        let json = serde_json::to_string(&three).unwrap();
        assert!(json.contains("\"drift_weight\":3.0"), "{json}");
        assert_eq!(serde_json::from_str::<SkillRewardOptions>(&json).unwrap(), three);
        assert_eq!(serde_json::from_str::<SkillRewardOptions>(r#"{"drift_weight": 3}"#).unwrap(), three);
        assert!(three.label().contains("drift weight 3"), "{}", three.label());
    }

    #[test]
    fn rewards_follow_the_paper() {
        let (vx, vy) = (0.7, -0.2);
        assert_eq!(SkillDirection::PlusX.reward(vx, vy), 0.7 - 0.4);
        assert_eq!(SkillDirection::MinusX.reward(vx, vy), -0.7 - 0.4);
        assert_eq!(SkillDirection::PlusY.reward(vx, vy), -0.2 - 1.4);
        assert_eq!(SkillDirection::MinusY.reward(vx, vy), 0.2 - 1.4);
        // The authors' code weights the drift by 3; the paper's formula is the weight-2 case.
        assert_eq!(SkillDirection::PlusX.reward_with_drift(vx, vy, 3.0), 0.7 - 3.0 * 0.2);
        assert_eq!(SkillDirection::MinusY.reward_with_drift(vx, vy, 3.0), 0.2 - 3.0 * 0.7);
        for d in SkillDirection::ALL {
            assert_eq!(d.reward_with_drift(vx, vy, PAPER_DRIFT_WEIGHT), d.reward(vx, vy));
        }
        for d in SkillDirection::ALL {
            assert_eq!(SkillDirection::from_name(d.name()), Some(d));
            assert_eq!(SkillDirection::ALL[d.index()], d);
        }
    }
}
