//! How well a skill policy walks: episodes of a skill task watched from outside, measuring the
//! centre-of-mass velocity along the skill's direction and across it at every step (the
//! trajectory itself only carries rewards). A pure function of its inputs and seed.

use metahrl_core::layout::{ACT_DIM, SKILL_OBS_DIM};
use metahrl_core::policy::Actor;
use metahrl_core::rng::{Rng, derive_seed};
use metahrl_core::task::{PolicyBundle, SkillRewardOptions};
use metahrl_core::trajectory::EpisodeEnd;
use metahrl_core::{EnvConfig, SkillDirection};
use serde::Serialize;

use crate::env::{Env, EnvError, EnvParams, SkillEnv};

/// The velocity components that matter for `direction`: (along, across).
pub fn along_across(direction: SkillDirection, v: [f64; 2]) -> (f64, f64) {
    match direction {
        SkillDirection::PlusX => (v[0], v[1]),
        SkillDirection::MinusX => (-v[0], v[1]),
        SkillDirection::PlusY => (v[1], v[0]),
        SkillDirection::MinusY => (-v[1], v[0]),
    }
}

/// What an evaluation found, over all its episodes.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SkillEval {
    pub episodes: u32,
    /// Mean over every env step of the centre-of-mass velocity along the skill's direction (m/s).
    pub forward_velocity_m_s: f64,
    /// Mean over every env step of |centre-of-mass velocity across the direction| (m/s).
    pub perp_velocity_m_s: f64,
    /// Mean over episodes of |displacement across the direction| / duration (m/s): the drift
    /// that the per-step figure's gait oscillation does not show.
    pub perp_drift_m_s: f64,
    /// Mean and std of the episodes' returns (the task's reward, as training pays it).
    pub return_mean: f64,
    pub return_std: f64,
    pub episode_length_mean: f64,
    /// Episodes that reached the time limit.
    pub time_limit_fraction: f64,
}

/// Runs `episodes` episodes of `direction` with `bundle`: episode `e` in `config(e)`, its reset
/// noise and actions from `derive_seed(seed, [e])`; `deterministic` uses the mean action.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_skill(
    bundle: &PolicyBundle,
    direction: SkillDirection,
    reward: SkillRewardOptions,
    config: impl Fn(u64) -> EnvConfig,
    episodes: u32,
    max_steps: u32,
    seed: u64,
    deterministic: bool,
) -> Result<SkillEval, EnvError> {
    let mut actor = Actor::from_bundle(bundle).map_err(|e| EnvError::Maze(format!("policy: {e}")))?;
    let params = EnvParams::default();
    let dt = params.ant.timestep;
    let (mut steps, mut along, mut across) = (0u64, 0.0, 0.0);
    let (mut returns, mut drift, mut lengths, mut time_limit) = (Vec::new(), 0.0, 0.0, 0u32);
    for e in 0..u64::from(episodes) {
        let mut rng = Rng::new(derive_seed(seed, &[e]));
        let mut env = SkillEnv::new(&config(e), &params, direction, reward, max_steps)?;
        env.reset(&mut rng);
        let start = env.ant.com_position();
        let (mut obs, mut action, mut ret) = ([0f32; SKILL_OBS_DIM], [0f32; ACT_DIM], 0.0);
        env.observe(&mut obs);
        let end = loop {
            actor.act_gaussian(&obs, &mut rng, deterministic, &mut action);
            let step = env.step(&action);
            ret += step.reward;
            let (a, c) = along_across(direction, env.ant.com_velocity());
            along += a;
            across += c.abs();
            steps += 1;
            env.observe(&mut obs);
            if let Some(end) = step.end {
                break end;
            }
        };
        let end_pos = env.ant.com_position();
        let (_, c) = along_across(direction, [end_pos[0] - start[0], end_pos[1] - start[1]]);
        drift += c.abs() / (f64::from(env.steps()) * dt);
        lengths += f64::from(env.steps());
        time_limit += u32::from(end == EpisodeEnd::TimeLimit);
        returns.push(ret);
    }
    let n = f64::from(episodes.max(1));
    let mean = returns.iter().sum::<f64>() / n;
    let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n;
    let s = steps.max(1) as f64;
    Ok(SkillEval {
        episodes,
        forward_velocity_m_s: along / s,
        perp_velocity_m_s: across / s,
        perp_drift_m_s: drift / n,
        return_mean: mean,
        return_std: var.sqrt(),
        episode_length_mean: lengths / n,
        time_limit_fraction: f64::from(time_limit) / n,
    })
}

/// How a skill policy's episodes end (`metahrl episodes`): at the time limit, or with the torso
/// leaving its height band (above or below), upside down, or numerically unstable.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct EpisodeEnds {
    pub episodes: u32,
    pub time_limit: u32,
    pub ends: EndCounts,
    pub mean_episode_steps: f64,
    pub mean_return: f64,
    pub std_return: f64,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct EndCounts {
    pub time_limit: u32,
    pub torso_above_band: u32,
    pub torso_below_band: u32,
    pub upside_down: u32,
    pub unstable: u32,
}

/// Runs `episodes` episodes of `direction` with `bundle`, episode `e` in `config(e, rng)`
/// (drawn from the episode's RNG before its reset) with time limit `max_steps`. The loop is
/// the skill rollout's (reset from the episode's seeded RNG, sampled actions), watched from
/// outside so that the torso's height at the end is seen: the trajectory only says "fell".
pub fn episode_ends(
    bundle: &PolicyBundle,
    direction: SkillDirection,
    reward: SkillRewardOptions,
    config: impl Fn(&mut Rng) -> EnvConfig,
    episodes: u32,
    max_steps: u32,
    seed: u64,
) -> Result<EpisodeEnds, EnvError> {
    let mut actor = Actor::from_bundle(bundle).map_err(|e| EnvError::Maze(format!("policy: {e}")))?;
    let params = EnvParams::default();
    let band = params.termination.z_range;
    let mut ends = EndCounts::default();
    let (mut steps, mut returns) = (Vec::new(), Vec::new());
    for e in 0..episodes {
        let mut rng = Rng::new(derive_seed(seed, &[u64::from(e)]));
        let mut env = SkillEnv::new(&config(&mut rng), &params, direction, reward, max_steps)?;
        env.reset(&mut rng);
        let (mut obs, mut action, mut ret) = ([0f32; SKILL_OBS_DIM], [0f32; ACT_DIM], 0.0);
        env.observe(&mut obs);
        let end = loop {
            actor.act_gaussian(&obs, &mut rng, false, &mut action);
            let step = env.step(&action);
            ret += step.reward;
            env.observe(&mut obs);
            if let Some(end) = step.end {
                break end;
            }
        };
        let z = env.ant.torso_position()[2];
        match end {
            EpisodeEnd::Fell if z > band[1] => ends.torso_above_band += 1,
            EpisodeEnd::Fell if z < band[0] => ends.torso_below_band += 1,
            EpisodeEnd::Fell => ends.upside_down += 1,
            EpisodeEnd::Unstable => ends.unstable += 1,
            _ => ends.time_limit += 1,
        }
        steps.push(f64::from(env.steps()));
        returns.push(ret);
    }
    let mean = |v: &[f64]| if v.is_empty() { 0.0 } else { v.iter().sum::<f64>() / v.len() as f64 };
    let (mean_return, mean_steps) = (mean(&returns), mean(&steps));
    let std_return =
        (returns.iter().map(|r| (r - mean_return).powi(2)).sum::<f64>() / returns.len().max(1) as f64).sqrt();
    Ok(EpisodeEnds { episodes, time_limit: max_steps, ends, mean_episode_steps: mean_steps, mean_return, std_return })
}
