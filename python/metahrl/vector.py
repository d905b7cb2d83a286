"""N skill envs stepped together in Rust worker threads, the GIL released while they run
(`gymnasium.vector.VectorEnv`; `gymnasium.make_vec("metahrl/AntSkill-v0", num_envs=8,
vectorization_mode="vector_entry_point")` builds it too).

Autoreset is Gymnasium's next-step mode: the step after env i's episode ended resets env i
(its action ignored; reward 0, neither terminated nor truncated). `reset(seed=s)` seeds env i
with s + i (Gymnasium's convention for an int seed); env i's later episodes are the next
episodes of its seed, so env i gives exactly what `SkillEnv` gives with the same seed.
"""

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _native
from .envs import _F32, _config_text, _reward_text

_F64 = np.dtype("<f8")
_U8 = np.dtype(np.uint8)

# By end code (255: the episode goes on): terminated, truncated and the end's name, so a step
# turns its codes into the three arrays by indexing rather than a Python loop over the envs.
_TERMINATED = np.zeros(256, dtype=bool)
_TRUNCATED = np.zeros(256, dtype=bool)
_END_NAME = np.full(256, None, dtype=object)
for _code, _name, _terminal in _native.episode_end_names():
    _TERMINATED[_code] = _terminal
    _TRUNCATED[_code] = not _terminal
    _END_NAME[_code] = _name
del _code, _name, _terminal


class SkillVectorEnv(VectorEnv):
    """`num_envs` copies of `SkillEnv(skill, config, reward, max_episode_steps)`; `configs`
    (a list, one per env) overrides `config`; `threads` worker threads (0: one per core).
    infos: velocity_along, velocity_across (arrays) and episode_end (names, None meanwhile)."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs=1, skill="+x", config=None, reward=None, max_episode_steps=1000, configs=None,
                 threads=0, render_mode=None):
        if render_mode is not None:
            raise ValueError(f"render_mode: {render_mode!r} is not available (no renderer in this build)")
        num_envs = int(num_envs)
        if configs is None:
            configs = [config] * num_envs
        elif len(configs) != num_envs:
            raise ValueError(f"configs: expected {num_envs} configs, got {len(configs)}")
        self._core = _native.SkillVecCore(skill, [_config_text(c, f"configs[{i}]") for i, c in enumerate(configs)], _reward_text(reward),
                                          int(max_episode_steps), int(threads))
        self.num_envs = num_envs
        self.skill = skill
        self.render_mode = None
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (_native.SKILL_OBS_DIM,), np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, (_native.ACT_DIM,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._seeded = False
        self._np_random = None

    def reset(self, *, seed=None, options=None):
        if seed is None:
            seeds = [None] * self.num_envs
            if not self._seeded:
                base = int(np.random.default_rng().integers(0, 2**62))
                seeds = [base + i for i in range(self.num_envs)]
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = [None if s is None else int(s) for s in seed]
        if seed is not None:
            self._np_random, _ = gymnasium.utils.seeding.np_random(seeds[0] if isinstance(seeds[0], int) else None)
        obs = np.frombuffer(self._core.reset(seeds), dtype=_F32).reshape(self.num_envs, -1).copy()
        self._seeded = True
        return obs, {}

    def step(self, actions):
        a = np.asarray(actions, dtype=_F32)
        if a.shape != (self.num_envs, _native.ACT_DIM):
            raise ValueError(f"actions: expected shape {(self.num_envs, _native.ACT_DIM)}, got {a.shape}")
        # The core's buffers are fresh bytearrays: the arrays over them are writable and the
        # caller's own, with no copy.
        obs, rew, ends, along, across = self._core.step(a.tobytes())
        codes = np.frombuffer(ends, dtype=_U8)
        infos = {"velocity_along": np.frombuffer(along, dtype=_F64),
                 "velocity_across": np.frombuffer(across, dtype=_F64),
                 "episode_end": _END_NAME[codes]}
        return (np.frombuffer(obs, dtype=_F32).reshape(self.num_envs, -1), np.frombuffer(rew, dtype=_F64),
                _TERMINATED[codes], _TRUNCATED[codes], infos)
