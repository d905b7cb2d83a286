#!/usr/bin/env python3
"""The Ant skill env from Python: a random policy on one env, then 4 envs stepped together in
Rust threads, on configurations drawn from the training distribution.

    make python && .venv-py/bin/python examples/python_env.py
"""

import gymnasium
import numpy as np

import metahrl

env = gymnasium.make("metahrl/AntSkill-v0", skill="+x", config="low_friction")
obs, info = env.reset(seed=1)
ret, steps = 0.0, 0
while True:
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    ret, steps = ret + reward, steps + 1
    if terminated or truncated:
        break
print(f"one episode on low_friction: {steps} steps, return {ret:.2f}, ended by {info['episode_end']}, "
      f"last velocity along +x {info['velocity_along']:.3f} m/s")

configs = [metahrl.sample_config(seed) for seed in range(4)]
envs = metahrl.SkillVectorEnv(4, skill="-y", configs=configs)
obs, _ = envs.reset(seed=10)
rng = np.random.default_rng(0)
returns = np.zeros(4)
for _ in range(300):
    obs, rewards, terminated, truncated, infos = envs.step(rng.uniform(-1, 1, (4, 8)).astype(np.float32))
    returns += rewards
print("4 sampled configs, 300 steps each, random -y policy: returns", np.round(returns, 2))
