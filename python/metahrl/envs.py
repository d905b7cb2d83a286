"""The Gymnasium envs: thin wrappers over the Rust cores in `metahrl._native`.

Spaces: observations Box(-inf, inf, float32) of 27 values (skill: qpos without x, y, then
qvel) or 67 (maze: those 27 and the 20-ray wall and goal sensor); actions Box(-1, 1, (8,),
float32) (the env clips as the Rust env does), or Discrete(4) skills (+x, -x, +y, -y) in the
master's view. `terminated` is a true end (fell, unstable, goal), `truncated` the time limit;
`info["episode_end"]` names which ("fell", "unstable", "goal", "time_limit"), None meanwhile.
"""

import json

import gymnasium
import numpy as np
from gymnasium import spaces

from . import _native

_F32 = np.dtype("<f4")


def _check_finite(value, path):
    """JSON has no NaN or infinity: name the field here rather than fail to parse there."""
    if isinstance(value, dict):
        for k, v in value.items():
            _check_finite(v, f"{path}.{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_finite(v, f"{path}[{i}]")
    elif isinstance(value, (float, np.floating)) and not np.isfinite(value):
        raise ValueError(f"{path} = {value}: must be finite")


def _json_of(value, field):
    _check_finite(value, field)
    return json.dumps(value, default=lambda o: o.item() if isinstance(o, np.generic) else o.tolist())


def _config_text(config, field="config"):
    """None, a preset name, "nominal", JSON text or a dict -> the text the Rust side parses."""
    if config is None or isinstance(config, str):
        return config
    if isinstance(config, dict):
        return _json_of(config, field)
    raise ValueError(f"{field}: expected a preset name, JSON text or a dict, got {type(config).__name__}")


def _reward_text(reward):
    if reward is None or isinstance(reward, str):
        return reward
    if isinstance(reward, dict):
        return _json_of(reward, "reward")
    raise ValueError(f"reward: expected \"rllab\", \"velocity_only\" or a dict, got {type(reward).__name__}")


def parse_config(config=None):
    """The config a job's JSON names, checked (ValueError naming the field), as a dict."""
    return json.loads(_native.parse_config(_config_text(config)))


def sample_config(seed, distribution=None):
    """One draw of the training distribution p(E) from seed `seed` (the skill trainer's draw),
    as a config dict any env takes. `distribution`: a job's `distribution` object (dict)."""
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or not 0 <= int(seed) < 2**64:
        raise ValueError(f"seed: expected an integer in [0, 2^64), got {seed!r}")
    text = None if distribution is None else _json_of(distribution, "distribution")
    return json.loads(_native.sample_config(int(seed), text))


def _action_bytes(action, shape):
    a = np.asarray(action, dtype=_F32)
    if a.shape != shape:
        raise ValueError(f"action: expected shape {shape}, got {a.shape}")
    return a.tobytes()


def _obs(buf):
    return np.frombuffer(buf, dtype=_F32).copy()


class _Base(gymnasium.Env):
    # One env step is 0.02 s of simulated time.
    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def _init_render(self, render_mode, config, maze, width, height):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: {render_mode!r} (only None or \"rgb_array\")")
        self.render_mode = render_mode
        self._render_args = (config, maze, int(width), int(height))
        self._renderer = None

    def render(self):
        """An RGB picture (height, width, 3) of the ant, the camera following it, when made with
        render_mode="rgb_array" (MuJoCo's offscreen renderer: needs EGL, RuntimeError without)."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() without a render_mode: make the env with render_mode=\"rgb_array\"")
            return None
        if self._renderer is None:
            self._renderer = _native.RenderCore(*self._render_args)
        _, _, w, h = self._render_args
        return np.frombuffer(self._renderer.render(self._core.qpos()), np.uint8).reshape(h, w, 3).copy()

    def _seed_for_reset(self, seed):
        """Gymnasium's seeding (np_random) and the Rust episode numbering: a given seed starts
        episode 0 of it; an unseeded first reset draws one from np_random."""
        super().reset(seed=seed)
        if seed is not None:
            if not 0 <= int(seed) < 2**64:
                raise ValueError(f"seed: expected an integer in [0, 2^64), got {seed!r}")
            return int(seed)
        if not self._seeded:
            return int(self.np_random.integers(0, 2**63))
        return None

    def _reset_core(self, seed):
        s = self._seed_for_reset(seed)
        obs = _obs(self._core.reset(s))
        self._seeded = True
        return obs


class SkillEnv(_Base):
    """One locomotion skill task on the open floor (the paper's reward, optionally rllab's
    extra terms: `reward="rllab"` (default), "velocity_only" or a dict of the weights).
    info: velocity_along / velocity_across the skill's direction, x_velocity, y_velocity (m/s,
    the centre of mass after the step) and episode_end."""

    def __init__(self, skill="+x", config=None, reward=None, max_episode_steps=1000, render_mode=None, width=480,
                 height=480):
        self._core = _native.SkillCore(skill, _config_text(config), _reward_text(reward), int(max_episode_steps))
        self.skill = skill
        self.max_episode_steps = int(max_episode_steps)
        self.observation_space = spaces.Box(-np.inf, np.inf, (_native.SKILL_OBS_DIM,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (_native.ACT_DIM,), np.float32)
        self._init_render(render_mode, _config_text(config), None, width, height)
        self._seeded = False

    def reset(self, *, seed=None, options=None):
        return self._reset_core(seed), {}

    def step(self, action):
        buf, reward, terminated, truncated, end, along, across, vx, vy = self._core.step(
            _action_bytes(action, (_native.ACT_DIM,)))
        info = {"velocity_along": along, "velocity_across": across, "x_velocity": vx, "y_velocity": vy,
                "episode_end": end}
        return _obs(buf), reward, terminated, truncated, info


class AntMazeEnv(_Base):
    """The maze at the ant level (the flat view): 8-value actions every env step, 67-value
    observations, reward 1 on entering the goal cell (terminated, episode_end "goal").
    `maze`: "maze1", "maze2" or a grid of `1 0 r g` rows. info: x, y (centre of mass),
    x_velocity, y_velocity, episode_end."""

    def __init__(self, config=None, maze="maze1", max_episode_steps=10000, render_mode=None, width=480, height=480):
        self._core = _native.AntMazeCore(_config_text(config), maze, int(max_episode_steps))
        self.max_episode_steps = int(max_episode_steps)
        self.observation_space = spaces.Box(-np.inf, np.inf, (_native.MASTER_OBS_DIM,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (_native.ACT_DIM,), np.float32)
        self._init_render(render_mode, _config_text(config), maze, width, height)
        self._seeded = False

    def reset(self, *, seed=None, options=None):
        return self._reset_core(seed), {}

    def step(self, action):
        buf, reward, terminated, truncated, end, x, y, vx, vy = self._core.step(
            _action_bytes(action, (_native.ACT_DIM,)))
        info = {"x": x, "y": y, "x_velocity": vx, "y_velocity": vy, "episode_end": end}
        return _obs(buf), reward, terminated, truncated, info


class MazeEnv(_Base):
    """The master's view of the maze (Algorithm 2): each step picks one of four frozen skills
    (`skills`: their policy files, +x, -x, +y, -y, as `metahrl` exports them), which then acts
    for `skill_horizon` env steps (fewer if the episode ends), its actions drawn from the
    episode's seed as the Rust rollout draws them. Reward: the sum over those env steps.
    info: env_steps (taken by this decision), x, y, episode_end."""

    def __init__(self, skills, config=None, maze="maze1", skill_horizon=200, max_episode_steps=10000,
                 deterministic_skills=False, render_mode=None, width=480, height=480):
        if isinstance(skills, (str, bytes)):
            raise ValueError("skills: expected a list of 4 policy files, got one string")
        self._core = _native.MazeCore([str(s) for s in skills], _config_text(config), maze, int(skill_horizon),
                                      int(max_episode_steps), bool(deterministic_skills))
        self.skill_horizon = int(skill_horizon)
        self.max_episode_steps = int(max_episode_steps)
        self.observation_space = spaces.Box(-np.inf, np.inf, (_native.MASTER_OBS_DIM,), np.float32)
        self.action_space = spaces.Discrete(_native.N_SKILLS)
        self._init_render(render_mode, _config_text(config), maze, width, height)
        self._seeded = False

    def reset(self, *, seed=None, options=None):
        return self._reset_core(seed), {}

    def step(self, action):
        a = np.asarray(action)
        if a.shape != () or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"action: expected a skill index 0..3, got {action!r}")
        buf, reward, terminated, truncated, end, env_steps, x, y = self._core.step(int(a))
        info = {"env_steps": env_steps, "x": x, "y": y, "episode_end": end}
        return _obs(buf), reward, terminated, truncated, info
