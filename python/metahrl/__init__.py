"""metahrl from Python: the project's MuJoCo Ant skill and maze environments as Gymnasium
envs (the Rust environments themselves, through PyO3), and a client for metahrl jobs.

    import gymnasium, metahrl
    env = metahrl.SkillEnv(skill="+x", config="low_friction")        # or gymnasium.make
    env = gymnasium.make("metahrl/AntSkill-v0", skill="+x", config=metahrl.sample_config(3))
    envs = metahrl.SkillVectorEnv(8, skill="+x")                       # Rust threads, no GIL

A config is what a job's JSON takes: a preset's name, "nominal", or an inline object
{"friction": [mu_x, mu_y], "torso_scale": s, "ankle_scale": [a1, a2, a3, a4], "ctrl_range": c}
(a dict or its JSON text; "name" optional). Seeding follows the Rust rollout: reset(seed=s)
starts episode 0 of seed s and every later reset() the next episode of that seed, so the same
seed and actions give the Rust rollout's values bit for bit.
"""

from ._native import ACT_DIM, MASTER_OBS_DIM, N_SKILLS, SKILL_OBS_DIM, presets
from .envs import AntMazeEnv, MazeEnv, SkillEnv, parse_config, sample_config
from .vector import SkillVectorEnv

__all__ = [
    "SkillEnv", "AntMazeEnv", "MazeEnv", "SkillVectorEnv", "sample_config", "parse_config", "presets",
    "register_envs", "Client", "SKILL_OBS_DIM", "MASTER_OBS_DIM", "ACT_DIM", "N_SKILLS",
]

SKILL_ID = "metahrl/AntSkill-v0"
ANT_MAZE_ID = "metahrl/AntMaze-v0"
MAZE_ID = "metahrl/Maze-v0"


def register_envs():
    """Registers the Gymnasium ids (idempotent; `import metahrl` calls it, and so does
    `gymnasium.make("metahrl:metahrl/AntSkill-v0")`, which imports the package).
    Each env keeps its own time limit (max_episode_steps, truncated with the Rust episode
    end), so no TimeLimit wrapper is added."""
    import gymnasium
    from gymnasium.envs.registration import registry

    for env_id, entry, kind in (
        (SKILL_ID, "metahrl.envs:SkillEnv", "SkillVectorEnv"),
        (ANT_MAZE_ID, "metahrl.envs:AntMazeEnv", None),
        (MAZE_ID, "metahrl.envs:MazeEnv", None),
    ):
        if env_id in registry:
            continue
        kwargs = {}
        if kind is not None:
            kwargs["vector_entry_point"] = "metahrl.vector:" + kind
        gymnasium.register(id=env_id, entry_point=entry, disable_env_checker=False, **kwargs)


def __getattr__(name):
    # The job client needs grpcio: imported on first use, so the envs work without it.
    if name == "Client":
        from .client import Client
        return Client
    raise AttributeError(f"module 'metahrl' has no attribute {name!r}")


register_envs()
