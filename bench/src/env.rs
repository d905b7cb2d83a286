//! `metahrl bench env`: env steps per second, single thread, for the skill task and the maze
//! task (sensor every step), each three ways on the same compiled model in the same run:
//! random actions, a 3x64 tanh Gaussian policy choosing every action (normaliser, policy
//! forward, sampling; plus the critic's value for the skill task, which PPO needs per step,
//! but not in the maze, where frozen skills act and only the master needs values), and a bare
//! `mj_step` loop. The three are interleaved in
//! rounds so that machine load affects them alike.

use std::time::Instant;

use metahrl_core::EnvConfig;
use metahrl_core::SkillDirection;
use metahrl_core::layout::{ACT_DIM, HIDDEN, MASTER_OBS_DIM, SKILL_OBS_DIM};
use metahrl_core::policy::{Actor, Head, Mlp, MlpShape, ObsNormalizer, PolicyNet};
use metahrl_core::rng::Rng;
use metahrl_core::task::SkillRewardOptions;
use serde::Serialize;

use metahrl_actor::env::{Ant, Env, EnvError, EnvParams, MazeEnv, SkillEnv};

/// Steps per round and rounds per measurement.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EnvBenchConfig {
    pub steps_per_round: u32,
    pub rounds: u32,
}

impl Default for EnvBenchConfig {
    fn default() -> Self {
        EnvBenchConfig { steps_per_round: 2000, rounds: 5 }
    }
}

/// The three rates for one task, and their ratios.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TaskRates {
    pub env_steps_per_s: f64,
    pub env_steps_per_s_with_policy: f64,
    pub raw_mj_steps_per_s: f64,
    /// `env_steps_per_s_with_policy / raw_mj_steps_per_s` (target >= 0.9).
    pub ratio_with_policy: f64,
    /// `env_steps_per_s / raw_mj_steps_per_s`.
    pub ratio_random: f64,
}

/// What `metahrl bench env --json` prints: the skill task's figures at the top level, the
/// maze task's under `maze`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EnvBench {
    pub env_steps_per_s: f64,
    pub env_steps_per_s_with_policy: f64,
    pub raw_mj_steps_per_s: f64,
    pub ratio_with_policy: f64,
    pub ratio_random: f64,
    pub maze: TaskRates,
    pub steps_per_measurement: u64,
    pub threads: u32,
}

fn policy_actor(obs_dim: usize, rng: &mut Rng) -> Actor {
    let shape = MlpShape::new(obs_dim, &HIDDEN, ACT_DIM);
    let mut params = shape.init(rng, 0.01);
    params.extend(std::iter::repeat_n(-0.5f32, ACT_DIM));
    let policy = PolicyNet::new(shape, Head::Gaussian { act_dim: ACT_DIM }, params)
        .expect("init produces exactly the parameters the shape needs");
    let cshape = MlpShape::new(obs_dim, &HIDDEN, 1);
    let critic = Mlp::new(cshape.clone(), cshape.init(rng, 1.0)).expect("init fits its own shape");
    // A non-trivial normaliser, so its cost is real.
    let normalizer = ObsNormalizer {
        mean: (0..obs_dim).map(|_| rng.uniform(-0.1, 0.1) as f32).collect(),
        inv_std: (0..obs_dim).map(|_| rng.uniform(0.5, 2.0) as f32).collect(),
        clip: 10.0,
    };
    Actor::new(policy, critic, normalizer).expect("shapes are built to match")
}

/// Random actions, or the policy's, for `steps` env steps; resets when an episode ends.
/// How actions are chosen in a timed loop.
enum Acting<'a> {
    Random,
    /// The policy, and the critic's value too when `with_value` (as skill rollouts need it;
    /// frozen skills in the maze do not).
    Policy {
        actor: &'a mut Actor,
        with_value: bool,
    },
}

fn run_env<E: Env>(env: &mut E, steps: u32, acting: &mut Acting, rng: &mut Rng, obs: &mut [f32]) -> f64 {
    let mut action = [0.0f32; ACT_DIM];
    let start = Instant::now();
    for _ in 0..steps {
        match acting {
            // The skill acts on its own 27 values (the head of the maze observation).
            Acting::Policy { actor, with_value: true } => {
                actor.act_gaussian(&obs[..SKILL_OBS_DIM], rng, false, &mut action);
            }
            Acting::Policy { actor, with_value: false } => {
                actor.act_gaussian_no_value(&obs[..SKILL_OBS_DIM], rng, false, &mut action);
            }
            Acting::Random => action.iter_mut().for_each(|a| *a = rng.uniform(-1.0, 1.0) as f32),
        }
        let step = env.step(&action);
        if step.end.is_some() {
            env.reset(rng);
        }
        env.observe(obs);
    }
    start.elapsed().as_secs_f64()
}

/// The physics alone: `mj_step` with random controls, resetting as often as the env would.
fn run_raw(ant: &mut Ant, steps: u32, rng: &mut Rng, ctrl_range: f64) -> f64 {
    let mut since_reset = 0;
    let start = Instant::now();
    for _ in 0..steps {
        for c in ant.ctrl_mut() {
            *c = rng.uniform(-1.0, 1.0) * ctrl_range;
        }
        ant.raw_mj_step();
        since_reset += 1;
        if since_reset == 1000 {
            since_reset = 0;
            ant.reset(rng, &Default::default());
        }
    }
    start.elapsed().as_secs_f64()
}

fn measure<E: Env>(
    env: &mut E,
    ant_of: fn(&mut E) -> &mut Ant,
    with_value: bool,
    ctrl_range: f64,
    cfg: &EnvBenchConfig,
) -> TaskRates {
    let mut rng = Rng::new(1);
    let mut actor = policy_actor(SKILL_OBS_DIM, &mut rng);
    let mut obs = vec![0.0f32; env.obs_dim()];
    let (mut t_random, mut t_policy, mut t_raw) = (0.0, 0.0, 0.0);
    env.reset(&mut rng);
    env.observe(&mut obs);
    let mut policy = Acting::Policy { actor: &mut actor, with_value };
    // One untimed round warms caches and the branch predictors alike.
    run_env(env, cfg.steps_per_round / 4, &mut policy, &mut rng, &mut obs);
    for _ in 0..cfg.rounds {
        t_random += run_env(env, cfg.steps_per_round, &mut Acting::Random, &mut rng, &mut obs);
        t_policy += run_env(env, cfg.steps_per_round, &mut policy, &mut rng, &mut obs);
        t_raw += run_raw(ant_of(env), cfg.steps_per_round, &mut rng, ctrl_range);
        // The raw loop leaves the data mid-episode in a state the env did not produce.
        env.reset(&mut rng);
        env.observe(&mut obs);
    }
    let n = (cfg.steps_per_round as u64 * cfg.rounds as u64) as f64;
    let (random, policy, raw) = (n / t_random, n / t_policy, n / t_raw);
    TaskRates {
        env_steps_per_s: random,
        env_steps_per_s_with_policy: policy,
        raw_mj_steps_per_s: raw,
        ratio_with_policy: policy / raw,
        ratio_random: random / raw,
    }
}

/// Runs the benchmark on the default ant (skill +x) and Maze 1.
pub fn env_bench(cfg: &EnvBenchConfig) -> Result<EnvBench, EnvError> {
    let config = EnvConfig::default();
    let params = EnvParams::default();
    let mut skill = SkillEnv::new(&config, &params, SkillDirection::PlusX, SkillRewardOptions::default(), 1000)?;
    let s = measure(&mut skill, |e| &mut e.ant, true, config.ctrl_range, cfg);
    let mut maze = MazeEnv::new(&config, &params, &metahrl_core::maze::MazeSpec::default(), 10_000)?;
    debug_assert_eq!(maze.obs_dim(), MASTER_OBS_DIM);
    let m = measure(&mut maze, |e| &mut e.ant, false, config.ctrl_range, cfg);
    Ok(EnvBench {
        env_steps_per_s: s.env_steps_per_s,
        env_steps_per_s_with_policy: s.env_steps_per_s_with_policy,
        raw_mj_steps_per_s: s.raw_mj_steps_per_s,
        ratio_with_policy: s.ratio_with_policy,
        ratio_random: s.ratio_random,
        maze: m,
        steps_per_measurement: cfg.steps_per_round as u64 * cfg.rounds as u64,
        threads: 1,
    })
}
