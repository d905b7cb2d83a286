//! The four locomotion skill tasks (+x, -x, +y, -y) on the open floor.
//!
//! Reward per step: the paper's direction reward from the centre-of-mass velocity after the
//! step ([`SkillDirection::reward`]), plus the optional rllab terms (off by default).

use metahrl_core::layout::{ACT_DIM, SKILL_OBS_DIM};
use metahrl_core::rng::Rng;
use metahrl_core::task::{SkillRewardOptions, SkillStart};
use metahrl_core::trajectory::EpisodeEnd;
use metahrl_core::{EnvConfig, SkillDirection};

use super::{Ant, Env, EnvError, EnvParams, ResetParams, Step, compile_ant};

/// When an episode ends early.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TerminationParams {
    /// Allowed torso heights (rllab: [0.2, 1.0]); outside it the ant "fell".
    pub z_range: [f64; 2],
    /// Also "fell" when the torso is upside down (its up axis points below the horizon). Our
    /// addition to rllab's height test: an upside-down torso can rest inside the height band.
    pub terminate_when_flipped: bool,
}

impl Default for TerminationParams {
    fn default() -> Self {
        TerminationParams { z_range: [0.2, 1.0], terminate_when_flipped: true }
    }
}

/// Terminal checks shared by the skill and maze tasks, after a step.
pub(crate) fn check_terminal(ant: &Ant, healthy: bool, t: &TerminationParams) -> Option<EpisodeEnd> {
    if !healthy {
        return Some(EpisodeEnd::Unstable);
    }
    let z = ant.torso_position()[2];
    if z < t.z_range[0] || z > t.z_range[1] || (t.terminate_when_flipped && ant.up_z() < 0.0) {
        return Some(EpisodeEnd::Fell);
    }
    None
}

/// rllab's control cost on actions in [-1, 1] (clipped as the simulator sees them).
pub(crate) fn ctrl_cost(action: &[f32]) -> f64 {
    action.iter().map(|&a| (a.clamp(-1.0, 1.0) as f64).powi(2)).sum()
}

/// One skill task on one ant.
pub struct SkillEnv {
    pub ant: Ant,
    pub direction: SkillDirection,
    pub reward: SkillRewardOptions,
    pub reset_params: ResetParams,
    /// Where episodes start: the reset pose, or a share of random states ([`SkillStart`]).
    pub start: SkillStart,
    pub termination: TerminationParams,
    pub max_steps: u32,
    steps: u32,
}

impl SkillEnv {
    pub fn new(
        config: &EnvConfig,
        params: &EnvParams,
        direction: SkillDirection,
        reward: SkillRewardOptions,
        max_steps: u32,
    ) -> Result<Self, EnvError> {
        let ant = compile_ant(config, params, &[])?;
        Ok(Self::with_ant(ant, params, direction, reward, max_steps))
    }

    /// Reuses an already compiled ant (the rollout's model cache).
    pub fn with_ant(
        ant: Ant,
        params: &EnvParams,
        direction: SkillDirection,
        reward: SkillRewardOptions,
        max_steps: u32,
    ) -> Self {
        let mut ant = ant;
        ant.track_contact_cost = reward.contact_cost_weight != 0.0;
        SkillEnv {
            ant,
            direction,
            reward,
            reset_params: params.reset,
            start: SkillStart::RESET,
            termination: params.termination,
            max_steps,
            steps: 0,
        }
    }

    /// The reward for a centre-of-mass velocity and the action that produced it.
    pub fn reward_for(&self, v: [f64; 2], action: &[f32]) -> f64 {
        let mut r = self.direction.reward_with_drift(v[0], v[1], self.reward.drift_weight);
        if self.reward.ctrl_cost_weight != 0.0 {
            r -= self.reward.ctrl_cost_weight * ctrl_cost(action);
        }
        if self.reward.contact_cost_weight != 0.0 {
            r -= self.reward.contact_cost_weight * self.ant.contact_cost();
        }
        r + self.reward.survive_bonus
    }
}

impl SkillEnv {
    /// Runs the ant for `n` env steps outside the episode, with actions from `act` on the
    /// skill observation: a takeover's prefix. Neither reward nor time limit counts it, so the
    /// episode that follows starts its clock at the state the prefix left. False if the ant
    /// fell (or the state went non-finite) during the prefix.
    pub fn run_prefix(&mut self, n: u32, act: &mut dyn FnMut(&[f32], &mut [f32])) -> bool {
        let (mut obs, mut action) = ([0f32; SKILL_OBS_DIM], [0f32; ACT_DIM]);
        for _ in 0..n {
            self.ant.observe(&mut obs);
            act(&obs, &mut action);
            let healthy = self.ant.step(&action);
            if check_terminal(&self.ant, healthy, &self.termination).is_some() {
                return false;
            }
        }
        self.steps = 0;
        true
    }
}

impl Env for SkillEnv {
    fn obs_dim(&self) -> usize {
        SKILL_OBS_DIM
    }

    fn reset(&mut self, rng: &mut Rng) {
        self.ant.reset(rng, &self.reset_params);
        // Only a task with random starts draws more, so the reset-pose draws stay as they were.
        if !self.start.is_reset() && rng.next_f64() < self.start.fraction {
            self.ant.randomize_start(rng, &self.start);
        }
        self.steps = 0;
    }

    fn observe(&self, out: &mut [f32]) {
        self.ant.observe(out);
    }

    fn step(&mut self, action: &[f32]) -> Step {
        debug_assert_eq!(action.len(), ACT_DIM);
        let healthy = self.ant.step(action);
        self.steps += 1;
        let reward = if healthy { self.reward_for(self.ant.com_velocity(), action) } else { 0.0 };
        let end = check_terminal(&self.ant, healthy, &self.termination)
            .or((self.steps >= self.max_steps).then_some(EpisodeEnd::TimeLimit));
        Step { reward, end }
    }

    fn steps(&self) -> u32 {
        self.steps
    }
}
