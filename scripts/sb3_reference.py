#!/usr/bin/env python3
"""Stable-Baselines3 PPO on exactly our Ant, our skill reward and our episode rules.

A reference for the Rust learner: if SB3 with its defaults learns to walk on this body and
reward, so should we. Prints ONE JSON line of results on stdout (progress goes to stderr).

The environment is a port of the Rust code, read from it (not from Gymnasium's Ant):
  - model: the MJCF printed by `metahrl mjcf` (never written here), timestep 0.02, RK4;
  - actor/src/env/ant.rs `Ant::reset`: mj_resetData, qpos = qpos0 with qpos[2] = 0.55, then
    qpos += 0.01 N(0,1) on all 15, qvel = 0.1 N(0,1) on all 14, ctrl = 0, then the position and
    velocity stages and mj_subtreeVel (`update_state_dependent`);
  - `Ant::step`: ctrl = clip(a, -1, 1) * ctrl_range; mj_forwardSkip(mjSTAGE_VEL, skipsensor);
    mj_rnePostConstraint and the contact cost sum(clip(cfrc_ext, -1, 1)^2) (forces of the state
    at the START of the step); qacc finite and < 1e10, else unstable; mj_RungeKutta(4); qpos/qvel
    finite and < 1e10, else unstable; mj_fwdPosition, mj_fwdVelocity, mj_subtreeVel of the new
    state; velocity = subtree_linvel[torso][:2];
  - observation (`Ant::observe`): qpos[2:] (13) then qvel (14) as float32, zeros if unstable;
  - actor/src/env/skill.rs: reward = SkillDirection::reward(vx, vy) (core/src/task.rs)
    - ctrl_w * sum(clip(a)^2) - contact_w * contact + survive, 0 for an unstable step;
    terminal when unstable, torso z outside [0.2, 1.0] or the torso upside down
    (xmat[torso][8] < 0); otherwise step >= 1000 truncates (the time limit: SB3 bootstraps);
  - core/src/config.rs: EnvConfig default (nominal), presets via `metahrl mjcf --preset`, and
    TrainingDistribution (mu_x, mu_y ~ U(0.1, 0.8), torso ~ U(0.75, 1.25), one ankle scale
    ~ U(0.75, 1.25) shared by the four legs, ctrl_range 50), drawn anew every episode.
The reward weights default to the rllab reading (ctrl 0.005, contact 0.0005, survive 0.05);
note that `SkillRewardOptions::default()` in core/src/task.rs has them all 0 (the jobs set them).

Setup: scripts/setup_sb3.sh (the .venv-sb3 venv). Run with .venv-sb3/bin/python.
"""

import argparse
import csv
import json
import math
import os
import shutil
import subprocess
import sys
import time

import numpy as np

SKILLS = ("+x", "-x", "+y", "-y")
MAX_STATE = 1e10  # ant.rs MAX_STATE (MuJoCo's mjMAXVAL)
NOMINAL = {"friction": [1.0, 1.0], "torso_scale": 1.0, "ankle_scale": [1.0] * 4, "ctrl_range": 50.0}
TRAINING_DIST = {"friction": (0.1, 0.8), "torso_scale": (0.75, 1.25), "ankle_scale": (0.75, 1.25),
                 "ctrl_range": 50.0}
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The checkout's own build (`make build`); a copy elsewhere keeps a rebuild from changing a run.
DEFAULT_BINARY = os.path.join(REPO, "target", "release", "metahrl")


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def skill_reward(skill, vx, vy):
    """core/src/task.rs SkillDirection::reward."""
    if skill == "+x":
        return vx - 2.0 * abs(vy)
    if skill == "-x":
        return -vx - 2.0 * abs(vy)
    if skill == "+y":
        return vy - 2.0 * abs(vx)
    return -vy - 2.0 * abs(vx)


def along_across(skill, vx, vy):
    """Velocity along the skill's direction, and |velocity across it|."""
    if skill == "+x":
        return vx, abs(vy)
    if skill == "-x":
        return -vx, abs(vy)
    if skill == "+y":
        return vy, abs(vx)
    return -vy, abs(vx)


def sample_training_config(rng):
    """core/src/config.rs TrainingDistribution::sample (same draw order: mu_x, mu_y, torso, ankle)."""
    lo, hi = TRAINING_DIST["friction"]
    friction = [float(rng.uniform(lo, hi)), float(rng.uniform(lo, hi))]
    torso = float(rng.uniform(*TRAINING_DIST["torso_scale"]))
    ankle = float(rng.uniform(*TRAINING_DIST["ankle_scale"]))
    return {"friction": friction, "torso_scale": torso, "ankle_scale": [ankle] * 4,
            "ctrl_range": TRAINING_DIST["ctrl_range"]}


def mjcf_text(binary, config=None, preset=None):
    cmd = [binary, "mjcf"]
    if preset is not None:
        cmd += ["--preset", preset]
    else:
        cmd += ["--config", json.dumps(config)]
    # The binary finds libmujoco through its RUNPATH ($ORIGIN, $ORIGIN/../../.mujoco/lib); a copy
    # elsewhere (/tmp/metahrl-ref) also gets the checkout's .mujoco/lib, or needs the library beside it.
    env = dict(os.environ)
    lib = os.path.join(REPO, ".mujoco", "lib")
    env["LD_LIBRARY_PATH"] = lib + (":" + env["LD_LIBRARY_PATH"] if env.get("LD_LIBRARY_PATH") else "")
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    return out.stdout


def preset_ctrl_range(binary, preset):
    """The control range of a preset, read back from the generated model."""
    import mujoco
    m = mujoco.MjModel.from_xml_string(mjcf_text(binary, preset=preset))
    return float(m.actuator_ctrlrange[0, 1])


class ReferenceCfg:
    def __init__(self, args):
        self.binary = args.binary
        self.skill = args.skill
        self.mode = "preset" if args.preset else args.config  # nominal | training | preset
        self.preset = args.preset
        self.ctrl_w = args.ctrl_cost
        self.contact_w = args.contact_cost
        self.survive = args.survive_bonus
        self.max_steps = args.max_steps
        self.reset_z, self.qpos_noise, self.qvel_noise = 0.55, 0.01, 0.1  # ResetParams default
        self.z_range = (0.2, 1.0)  # TerminationParams default
        self.flip = True

    @property
    def name(self):
        return self.preset if self.mode == "preset" else self.mode


def make_env_class():
    import gymnasium as gym
    import mujoco

    class OurAnt(gym.Env):
        """The Rust SkillEnv on one Ant (see the module docstring)."""

        metadata = {"render_modes": []}

        def __init__(self, cfg, config_seed):
            super().__init__()
            self.cfg = cfg
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (27,), np.float32)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (8,), np.float32)
            # A separate seeded stream for the per-episode configurations (training mode).
            self.config_rng = np.random.default_rng(config_seed)
            self._cache = {}
            self.m = self.d = None
            self.env_config = None
            if cfg.mode != "training":
                self._load(NOMINAL if cfg.mode == "nominal" else None)
            self.steps = 0
            self.healthy = True

        def _load(self, config):
            key = json.dumps(config, sort_keys=True) if config is not None else "preset"
            if key not in self._cache:
                if len(self._cache) > 64:
                    self._cache.clear()
                xml = mjcf_text(self.cfg.binary, config=config, preset=self.cfg.preset if config is None else None)
                m = mujoco.MjModel.from_xml_string(xml)
                assert (m.nq, m.nv, m.nu) == (15, 14, 8), (m.nq, m.nv, m.nu)
                self._cache[key] = (m, mujoco.MjData(m))
            self.m, self.d = self._cache[key]
            self.env_config = config
            self.ctrl_range = float(self.m.actuator_ctrlrange[0, 1])
            self.torso = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, "torso")

        def _state_dependent(self):
            mujoco.mj_fwdPosition(self.m, self.d)
            mujoco.mj_fwdVelocity(self.m, self.d)
            mujoco.mj_subtreeVel(self.m, self.d)

        def _obs(self):
            if not self.healthy:
                return np.zeros(27, np.float32)
            return np.concatenate([self.d.qpos[2:], self.d.qvel]).astype(np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            if self.cfg.mode == "training":
                self._load(sample_training_config(self.config_rng))
            m, d, c = self.m, self.d, self.cfg
            mujoco.mj_resetData(m, d)
            qpos = m.qpos0.copy()
            qpos[2] = c.reset_z
            qpos += c.qpos_noise * self.np_random.standard_normal(15)
            qvel = c.qvel_noise * self.np_random.standard_normal(14)
            d.qpos[:] = qpos
            d.qvel[:] = qvel
            d.ctrl[:] = 0.0
            self.healthy = True
            self._state_dependent()
            self.steps = 0
            return self._obs(), {}

        def physics_step(self, action):
            """ant.rs Ant::step; returns (healthy, clipped action, contact cost)."""
            m, d = self.m, self.d
            a = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
            if not self.healthy:
                return False, a, 0.0
            d.ctrl[:] = a.astype(np.float64) * self.ctrl_range
            mujoco.mj_forwardSkip(m, d, int(mujoco.mjtStage.mjSTAGE_VEL), 1)
            contact = 0.0
            if self.cfg.contact_w != 0.0:
                mujoco.mj_rnePostConstraint(m, d)
                contact = float(np.sum(np.clip(d.cfrc_ext, -1.0, 1.0) ** 2))
            acc_ok = bool(np.all(np.isfinite(d.qacc)) and np.all(np.abs(d.qacc) < MAX_STATE))
            if acc_ok:
                mujoco.mj_RungeKutta(m, d, 4)
            sane = all(np.all(np.isfinite(x)) and np.all(np.abs(x) < MAX_STATE) for x in (d.qpos, d.qvel))
            if not acc_ok or not sane:
                self.healthy = False
                return False, a, contact
            self._state_dependent()
            return True, a, contact

        def step(self, action):
            c = self.cfg
            healthy, a, contact = self.physics_step(action)
            self.steps += 1
            vx = vy = 0.0
            if healthy:
                vx, vy = (float(v) for v in self.d.subtree_linvel[self.torso][:2])
                reward = skill_reward(c.skill, vx, vy)
                if c.ctrl_w != 0.0:
                    reward -= c.ctrl_w * float(np.sum(a.astype(np.float64) ** 2))
                if c.contact_w != 0.0:
                    reward -= c.contact_w * contact
                reward += c.survive
            else:
                reward = 0.0
            end = None
            if not healthy:
                end = "unstable"
            else:
                # All three are the Rust "fell"; told apart here for the reports.
                z = float(self.d.qpos[2])
                if z < c.z_range[0]:
                    end = "fell_low"
                elif z > c.z_range[1]:
                    end = "fell_high"
                elif c.flip and self.d.xmat[self.torso][8] < 0.0:
                    end = "flipped"
            terminated = end is not None
            truncated = (not terminated) and self.steps >= c.max_steps
            if truncated:
                end = "time_limit"
            along, across = along_across(c.skill, vx, vy)
            info = {"vx": vx, "vy": vy, "along": along, "across": across, "end": end}
            return self._obs(), float(reward), terminated, truncated, info

    return OurAnt


# ----------------------------------------------------------------------------- check


def run_check(args, cfg):
    import mujoco
    OurAnt = make_env_class()
    out = {"check": True, "config": cfg.name, "skill": cfg.skill}
    env = OurAnt(cfg, config_seed=args.seed + 1)
    env.reset(seed=args.seed)
    m = env.m
    out["model"] = {"nq": m.nq, "nv": m.nv, "nu": m.nu, "timestep": m.opt.timestep,
                    "integrator_rk4": int(m.opt.integrator) == int(mujoco.mjtIntegrator.mjINT_RK4),
                    "ctrl_range": env.ctrl_range, "torso_body": env.torso, "nbody": m.nbody,
                    "mujoco_version": mujoco.__version__}
    # 1. Our split step == mujoco.mj_step (RK4) + mj_forward, from the same state and controls.
    env.reset(seed=args.seed)
    d2 = mujoco.MjData(env.m)
    rng = np.random.default_rng(args.seed)
    max_dq = max_dv = max_dvel = max_stale = 0.0
    for _ in range(200):
        d2.qpos[:] = env.d.qpos
        d2.qvel[:] = env.d.qvel
        d2.act[:] = env.d.act
        d2.time = env.d.time
        a = rng.uniform(-1, 1, 8).astype(np.float32)
        d2.ctrl[:] = a.astype(np.float64) * env.ctrl_range
        d2.qacc_warmstart[:] = env.d.qacc_warmstart
        mujoco.mj_step(env.m, d2)
        mujoco.mj_forward(env.m, d2)
        healthy, _, _ = env.physics_step(a)
        if not healthy:
            break
        stale = d2.subtree_linvel[env.torso].copy()
        mujoco.mj_subtreeVel(env.m, d2)
        max_stale = max(max_stale, float(np.max(np.abs(stale - d2.subtree_linvel[env.torso]))))
        max_dq = max(max_dq, float(np.max(np.abs(d2.qpos - env.d.qpos))))
        max_dv = max(max_dv, float(np.max(np.abs(d2.qvel - env.d.qvel))))
        max_dvel = max(max_dvel, float(np.max(np.abs(d2.subtree_linvel[env.torso] - env.d.subtree_linvel[env.torso]))))
        if float(env.d.qpos[2]) < 0.2 or env.d.xmat[env.torso][8] < 0:
            env.reset(seed=None)
    out["split_step_vs_mj_step_max_abs_diff"] = {"qpos": max_dq, "qvel": max_dv, "subtree_linvel": max_dvel}
    # mj_forward does not compute subtree_linvel (only mj_subtreeVel, or sensors needing it, do):
    # how wrong the velocity would be when read after mj_step + mj_forward alone.
    out["subtree_linvel_stale_after_mj_forward_max_abs"] = max_stale

    # 2. Random actions (uniform in [-1, 1]).
    def episodes(policy, n, seed):
        lengths, per_step, ends, along, across, contact, zs = [], [], {}, [], [], [], []
        for k in range(n):
            obs, _ = env.reset(seed=seed + k)
            assert obs.shape == (27,) and obs.dtype == np.float32
            total, steps = 0.0, 0
            while True:
                a = policy()
                obs, r, term, trunc, info = env.step(a)
                total += r
                steps += 1
                along.append(info["along"])
                across.append(info["across"])
                if term or trunc:
                    ends[info["end"]] = ends.get(info["end"], 0) + 1
                    zs.append(float(env.d.qpos[2]))
                    break
            lengths.append(steps)
            per_step.append(total / steps)
        return {"episodes": n, "mean_length": float(np.mean(lengths)), "min_length": int(np.min(lengths)),
                "mean_reward_per_step": float(np.mean(per_step)), "ends": ends,
                "mean_along_m_s": float(np.mean(along)), "mean_across_m_s": float(np.mean(across)),
                "final_z_mean": float(np.mean(zs))}

    arng = np.random.default_rng(args.seed + 99)
    out["random_actions"] = episodes(lambda: arng.uniform(-1, 1, 8).astype(np.float32), args.check_episodes,
                                     args.seed * 1000)
    # The contact cost on a random episode's steps (is it live and small?).
    env.reset(seed=args.seed)
    cc = []
    for _ in range(200):
        h, _, c = env.physics_step(arng.uniform(-1, 1, 8).astype(np.float32))
        cc.append(c)
        if not h:
            break
    out["random_contact_cost_sum_mean_max"] = [float(np.mean(cc)), float(np.max(cc))]
    # 3. Zero action: the ant should settle on its legs and last the 1000 steps.
    zero = np.zeros(8, np.float32)
    env.reset(seed=args.seed)
    z_trace, total, steps, end = [], 0.0, 0, None
    while True:
        _, r, term, trunc, info = env.step(zero)
        total += r
        steps += 1
        z_trace.append(float(env.d.qpos[2]))
        if term or trunc:
            end = info["end"]
            break
    out["zero_action"] = {"length": steps, "end": end, "return": total, "reward_per_step": total / steps,
                          "z_every_100_steps": [round(z_trace[k], 4) for k in range(0, steps, 100)] + [round(z_trace[-1], 4)],
                          "z_max": max(z_trace), "z_min": min(z_trace),
                          "joint_angles_last_deg": [round(float(x), 1) for x in np.degrees(env.d.qpos[7:])],
                          "up_z_last": float(env.d.xmat[env.torso][8]),
                          "final_xy": [float(env.d.qpos[0]), float(env.d.qpos[1])]}
    if cfg.mode == "training":
        out["training_configs_sample"] = [sample_training_config(np.random.default_rng(s)) for s in range(2)]
    print(json.dumps(out), flush=True)


# ----------------------------------------------------------------------------- training


ZOO_ANT = dict(
    # rl-baselines3-zoo hyperparams/ppo.yml, the tuned block under "# Ant-v4:" (also "# Ant-v3:"
    # in older versions). In the zoo that block is commented out: the live `Ant-v4` entry is
    # `&mujoco-defaults` = {normalize: true, n_timesteps: 1e6, policy: MlpPolicy}, i.e. exactly
    # our default+VecNormalize settings. The tuned block (n_envs 1, n_timesteps 1e7) reads:
    batch_size=32, n_steps=512, gamma=0.98, learning_rate=1.90609e-05, ent_coef=4.9646e-07,
    clip_range=0.1, n_epochs=10, gae_lambda=0.8, max_grad_norm=0.6, vf_coef=0.677239,
)


def tenth_means(pairs, total, agg=np.mean):
    """pairs: (env_step, value); the mean per tenth of `total` env steps (None where empty)."""
    buckets = [[] for _ in range(10)]
    for t, v in pairs:
        if v is None or not math.isfinite(v):
            continue
        buckets[min(9, max(0, int(10 * (t - 1) / total)))].append(v)
    return [float(agg(b)) if b else None for b in buckets]


def evaluate(model, train_venv, cfg, OurAnt, n_episodes, seed, deterministic):
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
    venv = DummyVecEnv([lambda: OurAnt(cfg, config_seed=seed + 1)])
    venv.seed(seed)
    ev = VecNormalize(venv, training=False, norm_obs=True, norm_reward=False)
    ev.obs_rms = train_venv.obs_rms.copy() if hasattr(train_venv.obs_rms, "copy") else train_venv.obs_rms
    ev.clip_obs = train_venv.clip_obs
    ev.epsilon = train_venv.epsilon
    obs = ev.reset()
    returns, lengths, along, across, ends = [], [], [], [], {}
    ret, length = 0.0, 0
    while len(returns) < n_episodes:
        action, _ = model.predict(obs, deterministic=deterministic)
        obs, r, done, infos = ev.step(action)
        info = infos[0]
        ret += float(ev.get_original_reward()[0])
        length += 1
        along.append(info["along"])
        across.append(info["across"])
        if done[0]:
            returns.append(ret)
            lengths.append(length)
            ends[info["end"]] = ends.get(info["end"], 0) + 1
            ret, length = 0.0, 0
    return {"forward_velocity_m_s": float(np.mean(along)), "perp_velocity_m_s": float(np.mean(across)),
            "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
            "episode_length_mean": float(np.mean(lengths)), "ends": ends, "steps": len(along)}


def run_training(args, cfg):
    import torch
    import stable_baselines3
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    torch.set_num_threads(1)
    OurAnt = make_env_class()
    venv = DummyVecEnv([lambda: Monitor(OurAnt(cfg, config_seed=args.seed + 1))])
    venv = VecNormalize(venv)  # SB3 defaults: norm_obs, norm_reward, clip 10, gamma 0.99
    kwargs = dict(ZOO_ANT) if args.zoo else {}
    model = PPO("MlpPolicy", venv, seed=args.seed, device="cpu", verbose=0, **kwargs)
    total = args.steps

    class Recorder(BaseCallback):
        def __init__(self):
            super().__init__()
            self.episodes = []  # (env_step, return, length)
            self.train = []  # (env_step, approx_kl, clip_fraction, entropy)
            self.rollout_eps = []
            self.rows = []

        def grab_train(self):
            v = self.logger.name_to_value
            if "train/approx_kl" in v:
                self.train.append((self.num_timesteps, float(v["train/approx_kl"]),
                                   float(v.get("train/clip_fraction", float("nan"))),
                                   -float(v.get("train/entropy_loss", float("nan")))))
                # Consumed: the logger clears its values only when it dumps.
                for k in ("train/approx_kl", "train/clip_fraction", "train/entropy_loss"):
                    v.pop(k, None)

        def _on_rollout_start(self):
            # The previous update's train/* values are still in the logger here.
            self.grab_train()
            if self.rows and self.train:
                self.rows[-1].update(approx_kl=self.train[-1][1], clip_fraction=self.train[-1][2],
                                     entropy=self.train[-1][3])

        def _on_step(self):
            for info in self.locals["infos"]:
                ep = info.get("episode")
                if ep is not None:
                    self.episodes.append((self.num_timesteps, float(ep["r"]), int(ep["l"])))
                    self.rollout_eps.append((float(ep["r"]), int(ep["l"])))
            return True

        def _on_rollout_end(self):
            e = self.rollout_eps
            self.rows.append({"env_steps": self.num_timesteps, "episodes": len(e),
                              "return_mean": float(np.mean([r for r, _ in e])) if e else "",
                              "length_mean": float(np.mean([l for _, l in e])) if e else "",
                              "approx_kl": "", "clip_fraction": "", "entropy": ""})
            self.rollout_eps = []
            if len(self.rows) % 25 == 0:
                recent = [r for _, r, _ in self.episodes[-20:]]
                log(f"[sb3] {self.num_timesteps} steps, {len(self.episodes)} episodes, "
                    f"recent return {np.mean(recent) if recent else float('nan'):.1f}, "
                    f"{self.num_timesteps / (time.time() - t0):.0f} steps/s")

    rec = Recorder()
    t0 = time.time()
    model.learn(total_timesteps=total, callback=rec)
    rec.grab_train()  # the last update is never dumped
    if rec.rows and rec.train:
        rec.rows[-1].update(approx_kl=rec.train[-1][1], clip_fraction=rec.train[-1][2], entropy=rec.train[-1][3])
    train_wall = time.time() - t0
    env_steps = int(model.num_timesteps)

    ev_s = evaluate(model, venv, cfg, OurAnt, args.eval_episodes, args.seed + 10_000, deterministic=False)
    ev_d = evaluate(model, venv, cfg, OurAnt, args.eval_episodes, args.seed + 20_000, deterministic=True)
    wall = time.time() - t0

    ret10 = tenth_means([(t, r) for t, r, _ in rec.episodes], env_steps)
    len10 = tenth_means([(t, l) for t, _, l in rec.episodes], env_steps)
    kl10 = tenth_means([(t, k) for t, k, _, _ in rec.train], env_steps)
    cf10 = tenth_means([(t, c) for t, _, c, _ in rec.train], env_steps)
    en10 = tenth_means([(t, e) for t, _, _, e in rec.train], env_steps)
    finite = [x for x in ret10 if x is not None]
    out = {
        "settings": "zoo" if args.zoo else "default+VecNormalize",
        "config": cfg.name, "skill": cfg.skill, "seed": args.seed,
        "eval_forward_velocity_m_s": ev_s["forward_velocity_m_s"],
        "eval_perp_velocity_m_s": ev_s["perp_velocity_m_s"],
        "eval_return_mean": ev_s["return_mean"], "eval_return_std": ev_s["return_std"],
        "eval_episode_length_mean": ev_s["episode_length_mean"], "eval_ends": ev_s["ends"],
        "eval_deterministic_forward_velocity_m_s": ev_d["forward_velocity_m_s"],
        "eval_deterministic_perp_velocity_m_s": ev_d["perp_velocity_m_s"],
        "eval_deterministic_return_mean": ev_d["return_mean"],
        "eval_deterministic_episode_length_mean": ev_d["episode_length_mean"],
        "eval_deterministic_ends": ev_d["ends"],
        "eval_episodes": args.eval_episodes,
        "peak_return": max(finite) if finite else None,
        "final_return": ret10[-1],
        "return_smoothing": "mean episodic return (raw reward, Monitor) of the training episodes ending in each "
                            "tenth of training; peak = best tenth, final = last tenth",
        "return_tenths": ret10, "episode_length_tenths": len10,
        "approx_kl_first_tenth": kl10[0], "approx_kl_last_tenth": kl10[-1],
        "approx_kl_max_tenth": max((x for x in kl10 if x is not None), default=None),
        "clip_fraction_first_tenth": cf10[0], "clip_fraction_last_tenth": cf10[-1],
        "entropy_first_tenth": en10[0], "entropy_last_tenth": en10[-1],
        "approx_kl_tenths": kl10,
        "training_episodes": len(rec.episodes), "ppo_updates": len(rec.train),
        "env_steps": env_steps, "train_wall_s": round(train_wall, 1), "wall_s": round(wall, 1),
        "env_steps_per_s": round(env_steps / train_wall, 1),
        "reward": {"ctrl_cost": cfg.ctrl_w, "contact_cost": cfg.contact_w, "survive_bonus": cfg.survive},
        "max_episode_steps": cfg.max_steps,
        "ppo": {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in {
            "n_steps": model.n_steps, "batch_size": model.batch_size, "n_epochs": model.n_epochs,
            "gamma": model.gamma, "gae_lambda": model.gae_lambda, "learning_rate": model.learning_rate,
            "ent_coef": model.ent_coef, "vf_coef": model.vf_coef, "max_grad_norm": model.max_grad_norm,
            "clip_range": float(model.clip_range(1.0))}.items()},
        "sb3_version": stable_baselines3.__version__, "torch_version": torch.__version__,
        "mujoco_version": __import__("mujoco").__version__,
    }
    if args.curve:
        with open(args.curve, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["env_steps", "episodes", "return_mean", "length_mean",
                                              "approx_kl", "clip_fraction", "entropy"])
            w.writeheader()
            for row in rec.rows:
                w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    print(json.dumps(out), flush=True)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", choices=["nominal", "training"], default="nominal",
                   help="nominal: EnvConfig::default(); training: a new TrainingDistribution draw each episode")
    p.add_argument("--preset", default=None, help="a named preset instead (metahrl mjcf --preset NAME)")
    p.add_argument("--skill", choices=SKILLS, default="+x")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--steps", type=int, default=1_000_000)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--zoo", action="store_true", help="rl-baselines3-zoo's tuned Ant PPO hyperparameters")
    p.add_argument("--curve", default=None, help="CSV file: one row per rollout")
    p.add_argument("--check", action="store_true", help="check the port (random and zero actions) and exit")
    p.add_argument("--check-episodes", type=int, default=20)
    p.add_argument("--binary", default=os.environ.get("METAHRL_BIN", DEFAULT_BINARY),
                   help="the metahrl binary that prints the MJCF (default target/release/metahrl, $METAHRL_BIN)")
    p.add_argument("--ctrl-cost", type=float, default=0.005)
    p.add_argument("--contact-cost", type=float, default=0.0005)
    p.add_argument("--survive-bonus", type=float, default=0.05)
    p.add_argument("--max-steps", type=int, default=1000)
    args = p.parse_args()
    if not os.path.exists(args.binary) and shutil.which(args.binary) is None:
        sys.exit(f"sb3_reference: no metahrl binary at {args.binary} (build it, copy it, or pass --binary)")
    cfg = ReferenceCfg(args)
    if args.check:
        run_check(args, cfg)
    else:
        run_training(args, cfg)


if __name__ == "__main__":
    main()
