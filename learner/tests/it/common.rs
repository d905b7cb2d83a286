//! Tiny pure-Rust environments and a sampler over them, acting with core's `Actor` exactly as
//! the real actors do (so the learner is tested on the contract it will get).
#![allow(dead_code)]

use metahrl_core::policy::{Actor, Head};
use metahrl_core::rng::Rng;
use metahrl_core::task::RolloutLength;
use metahrl_core::trajectory::{EpisodeEnd, EpisodeSummary, Trajectory};
use metahrl_learner::{RolloutRequest, SampleError, Sampler};

/// The toy tasks.
#[derive(Debug, Clone, PartialEq)]
pub enum ToyEnv {
    /// A point starting uniformly in [-1, 1]^2 must reach `target` (observed): obs
    /// `[x, y, tx, ty]`, `pos += 0.1 clip(a)`, reward `-|pos - target|`, episode `horizon` steps.
    Point { target: [f32; 2], horizon: u32 },
    /// The MAML paper's 2-D navigation: start at the origin, goal unobserved, obs `[x, y]`,
    /// `pos += step * clip(a, -1, 1)`, reward `-|pos - goal|`.
    Nav { goal: [f32; 2], horizon: u32, step: f32 },
    /// Categorical: obs of `dim` noise values, reward 1 when the choice is the arg-max of the
    /// first `n` entries. `horizon` steps.
    Choice { dim: usize, n: usize, horizon: u32 },
    /// Categorical with no reward at all: obs of `dim` noise values, reward 0 whatever the
    /// choice (a sparse-reward task before its first success). `horizon` steps.
    Silent { dim: usize, horizon: u32 },
}

struct State {
    pos: [f32; 2],
    obs: Vec<f32>,
}

impl ToyEnv {
    fn reset(&self, rng: &mut Rng) -> State {
        match self {
            ToyEnv::Point { target, .. } => {
                let pos = [rng.uniform(-1.0, 1.0) as f32, rng.uniform(-1.0, 1.0) as f32];
                State { pos, obs: vec![pos[0], pos[1], target[0], target[1]] }
            }
            ToyEnv::Nav { .. } => State { pos: [0.0, 0.0], obs: vec![0.0, 0.0] },
            ToyEnv::Choice { dim, .. } | ToyEnv::Silent { dim, .. } => {
                let mut obs = vec![0.0; *dim];
                rng.fill_normal(&mut obs);
                State { pos: [0.0; 2], obs }
            }
        }
    }

    fn horizon(&self) -> u32 {
        match self {
            ToyEnv::Point { horizon, .. }
            | ToyEnv::Nav { horizon, .. }
            | ToyEnv::Choice { horizon, .. }
            | ToyEnv::Silent { horizon, .. } => *horizon,
        }
    }

    /// Applies `action` (unclipped sample); returns the reward.
    fn step(&self, s: &mut State, action: &[f32], rng: &mut Rng) -> f32 {
        match self {
            ToyEnv::Point { target, .. } => {
                for (p, a) in s.pos.iter_mut().zip(action) {
                    *p += 0.1 * a.clamp(-1.0, 1.0);
                }
                s.obs[0] = s.pos[0];
                s.obs[1] = s.pos[1];
                -((s.pos[0] - target[0]).powi(2) + (s.pos[1] - target[1]).powi(2)).sqrt()
            }
            ToyEnv::Nav { goal, step, .. } => {
                for (p, a) in s.pos.iter_mut().zip(action) {
                    *p += step * a.clamp(-1.0, 1.0);
                }
                s.obs[0] = s.pos[0];
                s.obs[1] = s.pos[1];
                -((s.pos[0] - goal[0]).powi(2) + (s.pos[1] - goal[1]).powi(2)).sqrt()
            }
            ToyEnv::Choice { n, .. } => {
                let best = (0..*n).fold(0, |b, i| if s.obs[i] > s.obs[b] { i } else { b });
                let r = if action[0] as usize == best { 1.0 } else { 0.0 };
                rng.fill_normal(&mut s.obs);
                r
            }
            ToyEnv::Silent { .. } => {
                rng.fill_normal(&mut s.obs);
                0.0
            }
        }
    }
}

/// Runs one request: a pure function of it.
pub fn rollout(env: &ToyEnv, req: &RolloutRequest<ToyEnv>) -> Trajectory {
    let b = &req.policy;
    let mut actor = Actor::new(b.policy.clone(), b.critic.clone(), b.normalizer.clone()).expect("consistent bundle");
    let mut rng = Rng::new(req.seed);
    let od = b.policy.shape.input();
    let categorical = matches!(b.policy.head, Head::Categorical { .. });
    let aw = if categorical { 1 } else { b.policy.out_dim() };
    let mut t = Trajectory::new(od, aw);
    let mut act = vec![0.0f32; b.policy.out_dim()];
    let (max_eps, max_steps) = match req.length {
        RolloutLength::Episodes(n) => (n as usize, usize::MAX),
        RolloutLength::Steps(n) => (usize::MAX, n as usize),
    };
    let mut episodes = 0;
    while episodes < max_eps && t.len() < max_steps {
        let mut s = env.reset(&mut rng);
        let start = t.len() as u32;
        let mut ret = 0.0f64;
        let mut k = 0;
        let end = loop {
            t.obs.extend_from_slice(&s.obs);
            let d = if categorical {
                let (c, d) = actor.act_categorical(&s.obs, &mut rng, req.deterministic);
                act[0] = c as f32;
                t.actions.push(c as f32);
                d
            } else {
                let d = actor.act_gaussian(&s.obs, &mut rng, req.deterministic, &mut act);
                t.actions.extend_from_slice(&act);
                d
            };
            let r = env.step(&mut s, &act, &mut rng);
            ret += r as f64;
            t.rewards.push(r);
            t.log_probs.push(d.log_prob);
            t.values.push(d.value);
            k += 1;
            if k == env.horizon() {
                break EpisodeEnd::TimeLimit;
            }
            if t.len() >= max_steps {
                break EpisodeEnd::RolloutEnd;
            }
        };
        let bootstrap_value = actor.value(&s.obs);
        t.episodes.push(EpisodeSummary { start, len: k, env_steps: k, ret, end, bootstrap_value });
        episodes += 1;
    }
    t
}

/// Samples every request in order, counting steps.
#[derive(Default)]
pub struct ToySampler {
    pub steps: u64,
}

impl Sampler for ToySampler {
    type Env = ToyEnv;
    fn sample(&mut self, requests: &[RolloutRequest<ToyEnv>]) -> Result<Vec<Trajectory>, SampleError> {
        let out: Vec<Trajectory> = requests.iter().map(|r| rollout(&r.env, r)).collect();
        self.steps += out.iter().map(|t| t.len() as u64).sum::<u64>();
        Ok(out)
    }
}

/// Goals for 2-D navigation: uniform in [-0.5, 0.5]^2 (the MAML paper).
pub fn nav_goal(seed: u64) -> [f32; 2] {
    let mut r = Rng::new(seed);
    [r.uniform(-0.5, 0.5) as f32, r.uniform(-0.5, 0.5) as f32]
}

/// Max relative error `|a - b| / max(|b|, floor)` over the vector norm.
pub fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    let diff: f64 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|y| y * y).sum::<f64>().sqrt();
    diff / nb.max(1e-12)
}
