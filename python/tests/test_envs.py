"""The envs as Gymnasium sees them: check_env, registered ids, seeding, spaces, and bad input
raising ValueError that names the field."""

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import metahrl


def checked(env):
    with warnings.catch_warnings():
        # Unbounded Box observations are what the physics gives; Gymnasium only warns about it.
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(env, skip_render_check=True)


def test_check_env_skill():
    checked(metahrl.SkillEnv(skill="-x", config="asymmetric_ankles"))


def test_check_env_ant_maze():
    checked(metahrl.AntMazeEnv(maze="maze2"))


def test_check_env_maze(skill_files):
    checked(metahrl.MazeEnv(skill_files, skill_horizon=10, max_episode_steps=200))


def test_registered_ids_make_the_envs(skill_files):
    env = gymnasium.make("metahrl/AntSkill-v0", skill="+y", config=metahrl.sample_config(1))
    assert isinstance(env.unwrapped, metahrl.SkillEnv)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (27,)
    env.step(env.action_space.sample())
    assert isinstance(gymnasium.make("metahrl/AntMaze-v0").unwrapped, metahrl.AntMazeEnv)
    assert isinstance(gymnasium.make("metahrl/Maze-v0", skills=skill_files).unwrapped, metahrl.MazeEnv)
    vec = gymnasium.make_vec("metahrl/AntSkill-v0", num_envs=2, vectorization_mode="vector_entry_point", skill="-x")
    assert isinstance(vec, metahrl.SkillVectorEnv)
    obs, _ = vec.reset(seed=1)
    assert obs.shape == (2, 27)
    # The step's arrays are the caller's own: writable, as Gymnasium wrappers that normalise in
    # place expect, and not changed by the next step.
    obs, rew, term, trunc, infos = vec.step(np.zeros((2, 8), np.float32))
    assert obs.dtype == np.float32 and rew.dtype == np.float64 and term.dtype == bool and trunc.dtype == bool
    arrays = [obs, rew, term, trunc, infos["velocity_along"], infos["velocity_across"], infos["episode_end"]]
    assert all(x.flags.writeable and x.shape[0] == 2 for x in arrays)
    kept = obs.copy()
    vec.step(np.ones((2, 8), np.float32))
    np.testing.assert_array_equal(obs, kept)


def test_seeding_repeats_and_episodes_differ():
    env = metahrl.SkillEnv()
    a, _ = env.reset(seed=5)
    b, _ = env.reset()
    c, _ = env.reset(seed=5)
    assert a.tobytes() == c.tobytes() and a.tobytes() != b.tobytes()


def test_time_limit_truncates_and_info_names_the_end():
    env = metahrl.SkillEnv(max_episode_steps=5)
    env.reset(seed=0)
    for _ in range(5):
        _, _, terminated, truncated, info = env.step(np.zeros(8, np.float32))
    assert truncated and not terminated and info["episode_end"] == "time_limit"
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(8, np.float32))


def test_sample_config_is_the_training_distribution():
    c = metahrl.sample_config(3)
    assert c == metahrl.sample_config(3) and c != metahrl.sample_config(4)
    assert all(0.1 <= f <= 0.8 for f in c["friction"]) and 0.75 <= c["torso_scale"] <= 1.25
    assert len(set(c["ankle_scale"])) == 1 and c["ctrl_range"] == 50.0
    wide = metahrl.sample_config(3, {"friction": [2.0, 3.0]})
    assert all(2.0 <= f <= 3.0 for f in wide["friction"])


@pytest.mark.parametrize("make,field", [
    (lambda: metahrl.SkillEnv(config={"friction": [1, 1], "torso_scale": 1, "ankle_scale": [1, 1, 1, -1]}),
     r"config\.ankle_scale\[3\]"),
    (lambda: metahrl.SkillEnv(config={"friction": [1, float("nan")], "torso_scale": 1, "ankle_scale": [1] * 4}),
     r"config\.friction\[1\]"),
    (lambda: metahrl.SkillEnv(config={"friction": [1, 1], "torso_scale": 1, "ankle_scale": [1, 1, 1]}),
     r"config\.ankle_scale"),
    (lambda: metahrl.SkillEnv(config={"friction": [1, 1], "torso_scale": 1, "ankle_scale": [1] * 4, "mass": 2}),
     r"config.*mass"),
    (lambda: metahrl.SkillEnv(config="no_such_preset"), r"config.*unknown preset"),
    (lambda: metahrl.SkillEnv(config="{not json"), r"config.*not JSON"),
    (lambda: metahrl.SkillEnv(skill="+z"), r"skill"),
    (lambda: metahrl.SkillEnv(max_episode_steps=0), r"max_episode_steps"),
    (lambda: metahrl.SkillEnv(reward={"ctrl_cost_weight": "x"}), r"reward\.ctrl_cost_weight"),
    (lambda: metahrl.SkillEnv(reward="generous"), r"reward"),
    (lambda: metahrl.AntMazeEnv(maze="1 1\n1 r"), r"maze.*goal"),
    (lambda: metahrl.MazeEnv(["/nonexistent"] * 4), r"skills\[0\]"),
    (lambda: metahrl.MazeEnv(["a", "b"]), r"skills: expected 4"),
    (lambda: metahrl.SkillVectorEnv(2, configs=[None, {"friction": [1, 1], "torso_scale": 9, "ankle_scale": [1] * 4}]),
     r"configs\[1\]\.torso_scale"),
    (lambda: metahrl.sample_config(-1), r"seed"),
    (lambda: metahrl.sample_config(1, {"torso_scale": [1.5, 0.5]}), r"distribution\.torso_scale"),
])
def test_bad_input_raises_value_error_naming_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def test_bad_steps_raise_not_crash(skill_files):
    env = metahrl.SkillEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(8))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(7))
    with pytest.raises(ValueError, match=r"action\[2\]"):
        env.step(np.array([0, 0, np.nan, 0, 0, 0, 0, 0]))
    maze = metahrl.MazeEnv(skill_files, skill_horizon=5)
    maze.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        maze.step(4)
    with pytest.raises(ValueError, match="action"):
        maze.step(0.5)
    vec = metahrl.SkillVectorEnv(2)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="actions"):
        vec.step(np.zeros((3, 8)))
    with pytest.raises(ValueError, match=r"actions\[1\]\[0\]"):
        vec.step(np.array([[0] * 8, [np.inf] + [0] * 7]))
    # The env still works after every refused call.
    env.step(np.zeros(8))


def test_maze_goal_reward_and_info(skill_files):
    env = metahrl.AntMazeEnv(maze="maze1", max_episode_steps=30)
    env.reset(seed=1)
    for _ in range(30):
        _, r, terminated, truncated, info = env.step(env.action_space.sample())
        assert r == 0.0
        if terminated or truncated:
            break
    assert info["episode_end"] in ("time_limit", "fell", "unstable")
    assert {"x", "y", "x_velocity", "y_velocity"} <= set(info)


@pytest.mark.parametrize("make", [
    lambda: metahrl.SkillEnv(config="difficult", render_mode="rgb_array", width=96, height=64),
    lambda: metahrl.AntMazeEnv(maze="maze1", render_mode="rgb_array", width=96, height=64),
])
def test_rgb_array_render(make):
    """MuJoCo's offscreen renderer through EGL (Debian's libegl1/libegl-mesa0, as `metahrl
    render` needs): a picture of the ant that changes as it moves."""
    env = make()
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (64, 96, 3) and first.dtype == np.uint8
    assert first.std() > 1.0, "a blank picture"
    for _ in range(30):
        env.step(np.ones(8, np.float32))
    assert not np.array_equal(env.render(), first)


def test_render_mode_is_checked():
    with pytest.raises(ValueError, match="render_mode"):
        metahrl.SkillEnv(render_mode="human")
    with pytest.warns(UserWarning, match="render_mode"):
        assert metahrl.SkillEnv().render() is None
