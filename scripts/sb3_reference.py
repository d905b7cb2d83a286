#!/usr/bin/env python3
"""Stable-Baselines3 PPO on exactly our Ant, our skill reward and our episode rules.

A reference for the Rust learner: if SB3 with its defaults learns to walk on this body and
reward, so should we. Prints ONE JSON line of results on stdout (progress goes to stderr).

The environment is the project's own, through the `metahrl` Python package (`make python`):
`metahrl.SkillEnv` steps the Rust SkillEnv of actor/src/env (reset noise, step, contact cost,
termination, skill reward, time limit), so nothing is ported here and nothing can drift; the
package's tests hold it to the Rust rollout bit for bit. `--config training` draws a new
configuration every episode with `metahrl.sample_config` (the training distribution p(E)).
Episode ends are the env's (`fell`, `unstable`, `time_limit`); a `fell` is told apart here
as `fell_low` / `fell_high` / `flipped` from the last observation (its first value is the
torso height), for the reports.
The reward weights default to the rllab reading (ctrl 0.005, contact 0.0005, survive 0.05),
which is also `SkillRewardOptions::default()` (the authors' terms).

Setup: `make python`, then scripts/setup_sb3.sh (the .venv-sb3 venv, with the metahrl wheel).
Run with .venv-sb3/bin/python.
"""

import argparse
import csv
import json
import math
import sys
import time

import numpy as np

SKILLS = ("+x", "-x", "+y", "-y")
Z_RANGE = (0.2, 1.0)  # TerminationParams default: the torso heights of a healthy ant


def log(*a):
    print(*a, file=sys.stderr, flush=True)


class ReferenceCfg:
    def __init__(self, args):
        self.skill = args.skill
        self.mode = "preset" if args.preset else args.config  # nominal | training | preset
        self.preset = args.preset
        self.ctrl_w = args.ctrl_cost
        self.contact_w = args.contact_cost
        self.survive = args.survive_bonus
        self.max_steps = args.max_steps

    @property
    def name(self):
        return self.preset if self.mode == "preset" else self.mode

    @property
    def reward(self):
        return {"ctrl_cost_weight": self.ctrl_w, "contact_cost_weight": self.contact_w,
                "survive_bonus": self.survive}


def make_env_class():
    import gymnasium as gym
    import metahrl

    class OurAnt(gym.Env):
        """metahrl.SkillEnv on the run's configuration; in training mode a new draw of p(E)
        every episode (seeds from a stream of their own, so the draws repeat with the run)."""

        metadata = {"render_modes": []}

        def __init__(self, cfg, config_seed):
            super().__init__()
            self.cfg = cfg
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (metahrl.SKILL_OBS_DIM,), np.float32)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (metahrl.ACT_DIM,), np.float32)
            self.config_rng = np.random.default_rng(config_seed)
            self.env_config = None
            self.env = None
            if cfg.mode != "training":
                self._make("nominal" if cfg.mode == "nominal" else cfg.preset)

        def _make(self, config):
            self.env_config = config
            self.env = metahrl.SkillEnv(skill=self.cfg.skill, config=config, reward=self.cfg.reward,
                                        max_episode_steps=self.cfg.max_steps)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            if self.cfg.mode == "training":
                self._make(metahrl.sample_config(int(self.config_rng.integers(0, 2**63))))
                # A fresh env: its episode seed comes from this env's np_random.
                seed = int(self.np_random.integers(0, 2**63)) if seed is None else seed
            return self.env.reset(seed=seed)

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            end = info["episode_end"]
            if end == "fell":
                z = float(obs[0])
                end = "fell_low" if z < Z_RANGE[0] else "fell_high" if z > Z_RANGE[1] else "flipped"
            info = {"vx": info["x_velocity"], "vy": info["y_velocity"], "along": info["velocity_along"],
                    "across": abs(info["velocity_across"]), "end": end}
            return obs, reward, terminated, truncated, info

        def torso_position(self):
            return self.env.unwrapped._core.torso_position()

    return OurAnt


# ----------------------------------------------------------------------------- check


def run_check(args, cfg):
    """Random and zero actions on the env, as a sanity look before a long run (the env's
    agreement with the Rust rollout is the package's parity test, not this)."""
    import metahrl
    OurAnt = make_env_class()
    out = {"check": True, "config": cfg.name, "skill": cfg.skill, "metahrl": metahrl.__file__}
    env = OurAnt(cfg, config_seed=args.seed + 1)
    env.reset(seed=args.seed)

    # 1. Random actions (uniform in [-1, 1]).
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
                    zs.append(float(obs[0]))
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
    # 2. Zero action: the ant should settle on its legs and last the 1000 steps. The
    # observation is qpos[2:] (torso z, its quaternion w x y z, the 8 hinges), then qvel.
    zero = np.zeros(8, np.float32)
    env.reset(seed=args.seed)
    z_trace, total, steps, end = [], 0.0, 0, None
    while True:
        obs, r, term, trunc, info = env.step(zero)
        total += r
        steps += 1
        z_trace.append(float(obs[0]))
        if term or trunc:
            end = info["end"]
            break
    out["zero_action"] = {"length": steps, "end": end, "return": total, "reward_per_step": total / steps,
                          "z_every_100_steps": [round(z_trace[k], 4) for k in range(0, steps, 100)] + [round(z_trace[-1], 4)],
                          "z_max": max(z_trace), "z_min": min(z_trace),
                          "joint_angles_last_deg": [round(float(x), 1) for x in np.degrees(obs[5:13])],
                          # The torso's up axis, world z: 1 - 2 (qx^2 + qy^2).
                          "up_z_last": float(1.0 - 2.0 * (obs[2] ** 2 + obs[3] ** 2)),
                          "final_xy": list(env.torso_position()[:2])}
    if cfg.mode == "training":
        out["training_configs_sample"] = [metahrl.sample_config(s) for s in range(2)]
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
        "env": "metahrl.SkillEnv (the Rust env through the metahrl package)",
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
    p.add_argument("--preset", default=None, help="a named preset instead (low_friction, difficult, ...)")
    p.add_argument("--skill", choices=SKILLS, default="+x")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--steps", type=int, default=1_000_000)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--zoo", action="store_true", help="rl-baselines3-zoo's tuned Ant PPO hyperparameters")
    p.add_argument("--curve", default=None, help="CSV file: one row per rollout")
    p.add_argument("--check", action="store_true", help="check the port (random and zero actions) and exit")
    p.add_argument("--check-episodes", type=int, default=20)
    p.add_argument("--ctrl-cost", type=float, default=0.005)
    p.add_argument("--contact-cost", type=float, default=0.0005)
    p.add_argument("--survive-bonus", type=float, default=0.05)
    p.add_argument("--max-steps", type=int, default=1000)
    args = p.parse_args()
    cfg = ReferenceCfg(args)
    if args.check:
        run_check(args, cfg)
    else:
        run_training(args, cfg)


if __name__ == "__main__":
    main()
