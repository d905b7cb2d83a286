#!/usr/bin/env python3
"""PyTorch reference for `metahrl bench learner --json`: the same shapes, measured on this machine.

Usage:
    .venv-torch/bin/python scripts/torch_learner_baseline.py [--repeats 5] [--threads 1]
        [--dtype float32|float64] [--seed 0]
    .venv-torch/bin/python scripts/torch_learner_baseline.py --check

Prints ONE JSON line to stdout (progress goes nowhere; errors go to stderr).

What is measured (synthetic data: the bench measures arithmetic, not learning):

1. PPO update, as CleanRL's ppo_continuous_action.py does it. Obs dim 27, action dim 8.
   Actor 27->64->64->64->8 (tanh hidden layers) with a state-independent `actor_logstd`;
   critic a separate 27->64->64->64->1 (tanh); CleanRL's orthogonal initialisation; one Adam
   over all parameters (lr 3e-4, eps 1e-5). Batch of 2048 samples: random normal obs, actions,
   advantages and returns; old log-probs and old values from the initial networks. One update =
   10 epochs x 32 minibatches of 64 (a seeded permutation per epoch), per-minibatch normalised
   advantages, clipped surrogate (clip 0.2), clipped value loss (vf_coef 0.5), entropy
   coefficient 0, `clip_grad_norm_(params, 0.5)`, `optimizer.step()`: 320 optimiser steps.
   CleanRL's logging-only statistics (approx_kl, clipfracs) are left out.
   `ppo_update_samples_per_s` = 2048 / ppo_update_s; `ppo_update_sample_epochs_per_s` =
   2048 x 10 / ppo_update_s.

2. MAML meta-step (second and first order). Policy = the same actor (no critic). 20 tasks, each
   with an inner split and an outer split of 4000 samples (random normal obs and actions;
   advantages random normal, then normalised). Outer old log-probs are the outer actions'
   log-probs under each task's adapted policy, computed once at setup and detached, so the
   ratios start at 1. One meta-step = for each task: inner loss -mean(logp_inner * adv_inner);
   grads = autograd.grad(inner, params, create_graph=second_order); adapted = params - 0.1 *
   grads; outer loss = PPO clipped surrogate (clip 0.2) of the outer split at the adapted
   params (the MLP is written functionally over a list of tensors); (outer / 20).backward()
   accumulates the mean meta-gradient. Then one Adam step (lr 5e-4) on the meta-parameters.

Timing: each figure is the median over `--repeats` timed runs after one untimed warm-up; min and
max are reported beside it (`..._min`, `..._max`). The headline figures (`ppo_update_s`,
`maml_meta_step_s_*`) are wall-clock seconds (time.perf_counter). The `..._cpu_s` companions are
the process's CPU time (time.process_time) over the same runs: with one thread that is the
single thread's CPU time, which is what the Rust bench's unsuffixed figures report and what is
least disturbed on a shared machine; with several threads it is their sum, not a duration.
The Rust bench's MAML headline is f32, as this script's default; its `_f64` keys compare with
`--dtype float64`. `metahrl bench learner --torch PY` runs both and prints the ratios.

`--check`: for a tiny policy (2->4->2, 1 task, 8 samples, float64) compares the second-order
meta-gradient with central finite differences of the whole meta-objective (the outer loss after
adaptation, as a function of the initial parameters), prints the relative error, and exits 1 if
it exceeds 1e-5. It also prints how far the first-order gradient is from the second-order one
(it must differ, else the check would not tell them apart).
"""

import argparse
import json
import math
import statistics
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.distributions.normal import Normal

OBS_DIM, ACT_DIM, HIDDEN = 27, 8, (64, 64, 64)
CLIP = 0.2


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=5, help="timed runs per figure (median reported)")
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    p.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--check", action="store_true", help="verify the second-order meta-gradient and exit")
    return p.parse_args(argv)


# ---------------------------------------------------------------------------------------------
# Networks (CleanRL's layer_init and layout)


def layer_init(layer, std=math.sqrt(2), bias_const=0.0):
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias_const)
    return layer


def mlp(n_in, hidden, n_out, out_std):
    """tanh MLP n_in -> hidden... -> n_out (linear output), CleanRL initialisation."""
    layers, prev = [], n_in
    for h in hidden:
        layers += [layer_init(nn.Linear(prev, h)), nn.Tanh()]
        prev = h
    layers.append(layer_init(nn.Linear(prev, n_out), std=out_std))
    return nn.Sequential(*layers)


class Agent(nn.Module):
    """CleanRL's continuous-action agent: separate actor and critic, state-independent log-std."""

    def __init__(self, obs_dim, act_dim, hidden):
        super().__init__()
        self.critic = mlp(obs_dim, hidden, 1, out_std=1.0)
        self.actor_mean = mlp(obs_dim, hidden, act_dim, out_std=0.01)
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def get_value(self, x):
        return self.critic(x)

    def get_action_and_value(self, x, action):
        action_mean = self.actor_mean(x)
        action_std = torch.exp(self.actor_logstd.expand_as(action_mean))
        probs = Normal(action_mean, action_std)
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(x)


def actor_params(obs_dim, hidden, act_dim, dtype, seed):
    """The actor's parameters as a flat list [W1, b1, ..., Wn, bn, logstd] (leaf tensors)."""
    torch.manual_seed(seed)
    net = mlp(obs_dim, hidden, act_dim, out_std=0.01).to(dtype)
    params = [p.detach().clone() for p in net.parameters()]
    params.append(torch.zeros(act_dim, dtype=dtype))
    return [p.requires_grad_() for p in params]


def actor_log_prob(params, obs, act):
    """Gaussian log pi(act | obs) of the functional actor `params` (see actor_params)."""
    *layers, logstd = params
    x = obs
    for i in range(0, len(layers), 2):
        x = F.linear(x, layers[i], layers[i + 1])
        if i + 2 < len(layers):
            x = torch.tanh(x)
    return Normal(x, logstd.exp().expand_as(x)).log_prob(act).sum(1)


# ---------------------------------------------------------------------------------------------
# Losses


def normalise(x):
    return (x - x.mean()) / (x.std() + 1e-8)


def clipped_surrogate(newlogprob, oldlogprob, adv):
    ratio = (newlogprob - oldlogprob).exp()
    pg_loss1 = -adv * ratio
    pg_loss2 = -adv * torch.clamp(ratio, 1 - CLIP, 1 + CLIP)
    return torch.max(pg_loss1, pg_loss2).mean()


def clipped_value_loss(newvalue, oldvalue, returns):
    v_loss_unclipped = (newvalue - returns) ** 2
    v_clipped = oldvalue + torch.clamp(newvalue - oldvalue, -CLIP, CLIP)
    v_loss_clipped = (v_clipped - returns) ** 2
    return 0.5 * torch.max(v_loss_unclipped, v_loss_clipped).mean()


# ---------------------------------------------------------------------------------------------
# PPO


def ppo_setup(dtype, seed, batch=2048):
    torch.manual_seed(seed)
    agent = Agent(OBS_DIM, ACT_DIM, HIDDEN).to(dtype)
    optimizer = torch.optim.Adam(agent.parameters(), lr=3e-4, eps=1e-5)
    rng = np.random.default_rng(seed)

    def normal(*shape):
        return torch.as_tensor(rng.standard_normal(shape), dtype=dtype)

    data = {"obs": normal(batch, OBS_DIM), "actions": normal(batch, ACT_DIM)}
    data["advantages"], data["returns"] = normal(batch), normal(batch)
    with torch.no_grad():
        _, logprob, _, value = agent.get_action_and_value(data["obs"], data["actions"])
    data["logprobs"], data["values"] = logprob, value.view(-1)
    shuffle_rng = np.random.default_rng(seed + 1)
    return agent, optimizer, data, shuffle_rng


def ppo_update(agent, optimizer, b, shuffle_rng, epochs=10, minibatch=64, vf_coef=0.5, ent_coef=0.0):
    """One CleanRL PPO update over the whole batch `b`."""
    batch_size = b["obs"].shape[0]
    for _ in range(epochs):
        b_inds = shuffle_rng.permutation(batch_size)
        for start in range(0, batch_size, minibatch):
            mb = torch.as_tensor(b_inds[start : start + minibatch])
            _, newlogprob, entropy, newvalue = agent.get_action_and_value(b["obs"][mb], b["actions"][mb])
            pg_loss = clipped_surrogate(newlogprob, b["logprobs"][mb], normalise(b["advantages"][mb]))
            v_loss = clipped_value_loss(newvalue.view(-1), b["values"][mb], b["returns"][mb])
            loss = pg_loss - ent_coef * entropy.mean() + v_loss * vf_coef
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
            optimizer.step()


# ---------------------------------------------------------------------------------------------
# MAML


def adapt(params, task, second_order, alpha=0.1):
    """theta = psi - alpha * grad of the inner policy-gradient loss (differentiable if 2nd order)."""
    inner = -(actor_log_prob(params, task["obs_in"], task["act_in"]) * task["adv_in"]).mean()
    grads = torch.autograd.grad(inner, params, create_graph=second_order)
    return [p - alpha * g for p, g in zip(params, grads)]


def outer_loss(adapted, task):
    newlogprob = actor_log_prob(adapted, task["obs_out"], task["act_out"])
    return clipped_surrogate(newlogprob, task["logp_out"], task["adv_out"])


def meta_objective(params, tasks, second_order):
    """Mean over tasks of the outer loss after adaptation."""
    return sum(outer_loss(adapt(params, t, second_order), t) for t in tasks) / len(tasks)


def maml_tasks(params, n_tasks, samples, dtype, seed):
    """Synthetic tasks; outer old log-probs at each task's adapted policy, so ratios start at 1."""
    rng = np.random.default_rng(seed)
    obs_dim, act_dim = params[0].shape[1], params[-1].shape[0]

    def normal(*shape):
        return torch.as_tensor(rng.standard_normal(shape), dtype=dtype)

    tasks = []
    for _ in range(n_tasks):
        t = {"obs_in": normal(samples, obs_dim), "act_in": normal(samples, act_dim), "adv_in": normalise(normal(samples))}
        t.update(obs_out=normal(samples, obs_dim), act_out=normal(samples, act_dim), adv_out=normalise(normal(samples)))
        adapted = adapt(params, t, second_order=False)
        with torch.no_grad():
            t["logp_out"] = actor_log_prob(adapted, t["obs_out"], t["act_out"])
        tasks.append(t)
    return tasks


def meta_gradient(params, tasks, second_order):
    """Accumulate d(mean outer loss)/d params into params' .grad, one task at a time."""
    for p in params:
        p.grad = None
    for t in tasks:
        (outer_loss(adapt(params, t, second_order), t) / len(tasks)).backward()


def maml_meta_step(params, optimizer, tasks, second_order):
    meta_gradient(params, tasks, second_order)
    optimizer.step()


# ---------------------------------------------------------------------------------------------
# Timing


def timed(repeats, fn):
    """{"s": wall seconds, "cpu_s": process CPU seconds}, each (median, min, max) over `repeats`
    runs after one untimed warm-up."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return {unit: (statistics.median(v), min(v), max(v)) for unit, v in (("s", wall), ("cpu_s", cpu))}


def report_keys(prefix, timing, suffix=""):
    """prefix_s{suffix}, prefix_s{suffix}_min, ..._max, and the same for cpu_s."""
    out = {}
    for unit, (med, lo, hi) in timing.items():
        key = f"{prefix}_{unit}{suffix}"
        out.update({key: med, f"{key}_min": lo, f"{key}_max": hi})
    return out


def bench_ppo(dtype, seed, repeats):
    agent, optimizer, data, shuffle_rng = ppo_setup(dtype, seed)
    t = timed(repeats, lambda: ppo_update(agent, optimizer, data, shuffle_rng))
    out = report_keys("ppo_update", t)
    out["ppo_update_samples_per_s"] = 2048 / out["ppo_update_s"]
    out["ppo_update_sample_epochs_per_s"] = 2048 * 10 / out["ppo_update_s"]
    return out


def bench_maml(dtype, seed, repeats, second_order):
    params = actor_params(OBS_DIM, HIDDEN, ACT_DIM, dtype, seed)
    optimizer = torch.optim.Adam(params, lr=5e-4)
    tasks = maml_tasks(params, 20, 4000, dtype, seed + 1)
    t = timed(repeats, lambda: maml_meta_step(params, optimizer, tasks, second_order))
    order = "second_order" if second_order else "first_order"
    return report_keys("maml_meta_step", t, suffix=f"_{order}")


# ---------------------------------------------------------------------------------------------
# Gradient check


def check_second_order(seed, tol=1e-5, h=1e-5):
    """Second-order meta-gradient vs central differences of the meta-objective (tiny, float64)."""
    dtype = torch.float64
    params = actor_params(2, (4,), 2, dtype, seed)
    tasks = maml_tasks(params, 1, 8, dtype, seed + 1)

    def grad_of(second_order):
        meta_gradient(params, tasks, second_order)
        return torch.cat([p.grad.reshape(-1) for p in params])

    so, fo = grad_of(True), grad_of(False)

    def objective_at(p, i, delta):
        """The meta-objective with element i of p moved by delta (then restored)."""
        flat = p.view(-1)
        saved = flat[i].item()
        with torch.no_grad():
            flat[i] = saved + delta
        out = meta_objective(params, tasks, second_order=False).item()  # value only
        with torch.no_grad():
            flat[i] = saved
        return out

    fd = [(objective_at(p, i, h) - objective_at(p, i, -h)) / (2 * h) for p in params for i in range(p.numel())]
    fd = torch.tensor(fd, dtype=dtype)
    rel = ((so - fd).norm() / fd.norm().clamp_min(1e-300)).item()
    fo_vs_so = ((fo - so).norm() / so.norm()).item()
    fo_vs_fd = ((fo - fd).norm() / fd.norm()).item()
    ok = rel <= tol and fo_vs_so > 100 * tol
    print(
        json.dumps(
            {
                "check": "pass" if ok else "FAIL",
                "n_params": int(fd.numel()),
                "second_order_vs_finite_differences_rel_err": rel,
                "tolerance": tol,
                "first_order_vs_second_order_rel_diff": fo_vs_so,
                "first_order_vs_finite_differences_rel_err": fo_vs_fd,
            }
        )
    )
    return ok


def main():
    args = parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    if args.check:
        sys.exit(0 if check_second_order(args.seed) else 1)
    dtype = getattr(torch, args.dtype)
    repeats = max(1, args.repeats)
    report = {
        "torch_version": torch.__version__,
        "threads": torch.get_num_threads(),
        "dtype": args.dtype,
        "repeats": repeats,
        "seed": args.seed,
    }
    report.update(bench_ppo(dtype, args.seed, repeats))
    report.update(bench_maml(dtype, args.seed, repeats, second_order=True))
    report.update(bench_maml(dtype, args.seed, repeats, second_order=False))
    print(json.dumps(report))


if __name__ == "__main__":
    main()
