"""The Python envs give the Rust rollout's values bit for bit: same config, seed and actions,
same observations, rewards and episode ends (the rollout's rewards are stored as float32,
its returns as float64 sums)."""

import numpy as np
import pytest

import metahrl
from metahrl import _native

F32 = np.dtype("<f4")


def rust_skill(skill, config, reward, max_steps, seed, steps, policy_seed=7):
    obs, acts, rews, eps = _native._rollout_skill(skill, config, reward, max_steps, seed, steps, policy_seed)
    obs = np.frombuffer(obs, F32).reshape(-1, metahrl.SKILL_OBS_DIM)
    acts = np.frombuffer(acts, F32).reshape(-1, metahrl.ACT_DIM)
    return obs, acts, np.frombuffer(rews, F32), eps


@pytest.mark.parametrize("skill,config,reward", [
    ("+x", None, None),
    ("-y", "difficult", "velocity_only"),
    ("+y", '{"friction": [0.3, 0.6], "torso_scale": 0.8, "ankle_scale": [1.2, 0.9, 1, 1.1]}',
     '{"ctrl_cost_weight": 0.01, "contact_cost_weight": 0.001, "survive_bonus": 0.1}'),
])
def test_skill_env_matches_rust_rollout(skill, config, reward):
    # A short time limit so several episodes (and their resets) are compared.
    max_steps, seed, steps = 60, 12345, 200
    obs, acts, rews, eps = rust_skill(skill, config, reward, max_steps, seed, steps)
    assert len(eps) >= 3
    env = metahrl.SkillEnv(skill=skill, config=config, reward=reward, max_episode_steps=max_steps)
    t = 0
    for k, (start, length, end, ret) in enumerate(eps):
        assert start == t
        o, _ = env.reset(seed=seed if k == 0 else None)
        total = 0.0
        for i in range(length):
            np.testing.assert_array_equal(o, obs[t], err_msg=f"obs at step {t}")
            assert o.tobytes() == obs[t].tobytes()
            o, r, terminated, truncated, info = env.step(acts[t])
            assert np.float32(r) == rews[t], f"reward at step {t}"
            total += r
            t += 1
            last = i == length - 1
            if end == "rollout_end":
                assert not (terminated or truncated)
            else:
                assert (terminated or truncated) == last, f"episode end at step {t}"
                if last:
                    assert info["episode_end"] == end
                    assert terminated == (end in ("fell", "unstable", "goal"))
                    assert truncated == (end == "time_limit")
        assert total == ret, "episode return (float64 sum)"
    assert t == steps


def test_vector_env_matches_single_envs():
    n, seed = 3, 77
    configs = [None, "low_friction", metahrl.sample_config(5)]
    vec = metahrl.SkillVectorEnv(n, skill="+x", configs=configs, max_episode_steps=25, threads=2)
    singles = [metahrl.SkillEnv(skill="+x", config=c, max_episode_steps=25) for c in configs]
    obs, _ = vec.reset(seed=seed)
    sobs = [e.reset(seed=seed + i)[0] for i, e in enumerate(singles)]
    rng = np.random.default_rng(0)
    ended = [False] * n
    resets = 0
    for t in range(80):
        np.testing.assert_array_equal(obs, np.stack(sobs))
        a = rng.uniform(-1, 1, (n, metahrl.ACT_DIM)).astype(np.float32)
        obs, rew, term, trunc, infos = vec.step(a)
        for i, e in enumerate(singles):
            if ended[i]:
                sobs[i], _ = e.reset()
                assert rew[i] == 0.0 and not term[i] and not trunc[i]
                ended[i] = False
                resets += 1
                continue
            sobs[i], r, te, tr, info = e.step(a[i])
            assert rew[i] == r and term[i] == te and trunc[i] == tr
            assert infos["velocity_along"][i] == info["velocity_along"]
            assert infos["episode_end"][i] == info["episode_end"]
            ended[i] = te or tr
    # Every env ran past its 25-step time limit at least twice, so autoresets were compared.
    assert resets >= 2 * n


# Maze 1 as it is, and with a stall rule that ends some choices before their h steps.
STALL = '{"layout": "maze1", "skill_stall": {"window": 10, "min_progress_m": 0.02}}'


@pytest.mark.parametrize("maze", ["maze1", STALL])
def test_maze_env_matches_rust_hierarchical_loop(skill_files, maze):
    seed, max_steps, horizon = 9, 700, 50
    choices = [0, 2, 2, 1, 3, 0, 0, 2, 1, 3, 3, 2, 0, 1]
    obs, rews, eps = _native._maze_episode(skill_files, "asymmetric_friction", maze, choices, seed, max_steps,
                                           horizon)
    obs = np.frombuffer(obs, F32).reshape(-1, metahrl.MASTER_OBS_DIM)
    rews = np.frombuffer(rews, F32)
    (start, length, env_steps, end, ret), = eps
    env = metahrl.MazeEnv(skill_files, config="asymmetric_friction", maze=maze, skill_horizon=horizon,
                          max_episode_steps=max_steps)
    o, _ = env.reset(seed=seed)
    total_steps, total = 0, 0.0
    for t in range(length):
        assert o.tobytes() == obs[t].tobytes(), f"obs at decision {t}"
        o, r, terminated, truncated, info = env.step(np.int64(choices[min(t, len(choices) - 1)]))
        assert np.float32(r) == rews[t]
        total += r
        total_steps += info["env_steps"]
        assert (terminated or truncated) == (t == length - 1)
    assert info["episode_end"] == end
    assert total_steps == env_steps
    assert total == ret
    if maze == STALL:
        assert length > -(-env_steps // horizon), "some choices ended early"


def test_ant_maze_env_steps_the_maze_the_master_view_steps(skill_files):
    """The flat view with the actions the skills took gives the master view's observations:
    both are the Rust MazeEnv, one decision being `skill_horizon` flat steps."""
    horizon = 20
    master = metahrl.MazeEnv(skill_files, maze="maze2", skill_horizon=horizon, max_episode_steps=200)
    flat = metahrl.AntMazeEnv(maze="maze2", max_episode_steps=200)
    mo, _ = master.reset(seed=3)
    fo, _ = flat.reset(seed=3)
    assert mo.tobytes() == fo.tobytes()
    assert mo.shape == (metahrl.MASTER_OBS_DIM,)


def test_vector_env_does_not_depend_on_thread_count():
    # The threads claim envs one at a time, so which thread steps which env changes from step to
    # step; the results must not.
    n, seed, steps = 5, 123, 70
    configs = [None, "low_friction", metahrl.sample_config(2), None, metahrl.sample_config(9)]
    acts = np.random.default_rng(4).uniform(-1, 1, (steps, n, metahrl.ACT_DIM)).astype(np.float32)
    runs = []
    for threads in (1, 2, 3, 5):
        vec = metahrl.SkillVectorEnv(n, skill="-y", configs=configs, max_episode_steps=20, threads=threads)
        obs, _ = vec.reset(seed=seed)
        run = [obs.tobytes()]
        for a in acts:
            obs, rew, term, trunc, infos = vec.step(a)
            run += [obs.tobytes(), rew.tobytes(), term.tobytes(), trunc.tobytes(),
                    infos["velocity_along"].tobytes(), infos["velocity_across"].tobytes(),
                    repr(infos["episode_end"].tolist())]
        runs.append(run)
        vec.close()
    assert all(r == runs[0] for r in runs[1:])
