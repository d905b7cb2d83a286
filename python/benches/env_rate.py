#!/usr/bin/env python3
"""Env steps/s from Python beside `metahrl bench env`'s single-thread rate, in the same command.

Rounds alternate: the Rust bench (its random-action skill rate, `env_steps_per_s`), then two
Rust benches at once (`rust_two_processes`, the sum of their rates: what the machine's two
cores give when nothing is shared), then `SkillEnv` from Python with a random policy, then
`SkillVectorEnv` (`--num-envs` envs on 1 and on 2 threads). The vector env is measured twice:
its actions drawn with numpy on every call (`vector_*`, as a random agent steps it), and its
actions made before the clock starts (`vector_*_fixed_actions`: the env alone, the draw's
serial Python time left out). The random policy draws its uniform actions with numpy in blocks of 1000
steps (`python_skill_env`, the target's figure: what the env costs from Python) and, shown
beside it, one numpy draw per step (`python_skill_env_draw_per_step`: numpy's per-call cost
included, as a naive random agent pays it). Medians over the rounds and the ratios the
targets are stated in (Python / Rust >= 0.8; vector on 2 threads / one SkillEnv >= 1.6) are
printed as one JSON line, with the load average before and after. A benchmark, not a test: nothing asserts.

    .venv-py/bin/python python/benches/env_rate.py --rounds 5
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np

import metahrl

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def rust_rate(binary):
    out = subprocess.run([binary, "bench", "env", "--json"], check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])["env_steps_per_s"]


def rust_two_processes(binary):
    procs = [subprocess.Popen([binary, "bench", "env", "--json"], stdout=subprocess.PIPE, text=True) for _ in range(2)]
    rates = []
    for p in procs:
        out, _ = p.communicate()
        if p.returncode != 0:
            raise RuntimeError(f"{binary} bench env exited with {p.returncode}")
        rates.append(json.loads(out.strip().splitlines()[-1])["env_steps_per_s"])
    return sum(rates)


def python_rate(steps, seed, block=1000):
    env = metahrl.SkillEnv(skill="+x")
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    start = time.perf_counter()
    for t in range(steps):
        if t % block == 0:
            actions = rng.uniform(-1.0, 1.0, (block, 8)).astype(np.float32)
        _, _, terminated, truncated, _ = env.step(actions[t % block])
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def vector_rate(steps, num_envs, threads, seed, fixed_actions=False):
    env = metahrl.SkillVectorEnv(num_envs, skill="+x", threads=threads)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    calls = max(1, steps // num_envs)
    made = rng.uniform(-1.0, 1.0, (calls, num_envs, 8)).astype(np.float32) if fixed_actions else None
    start = time.perf_counter()
    for t in range(calls):
        env.step(made[t] if fixed_actions else rng.uniform(-1.0, 1.0, (num_envs, 8)).astype(np.float32))
    rate = calls * num_envs / (time.perf_counter() - start)
    env.close()
    return rate


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=10_000, help="env steps per measurement (the Rust bench's)")
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--binary", default=os.path.join(ROOT, "target", "release", "metahrl"))
    args = ap.parse_args()
    rows = {"rust_bench_env": [], "rust_two_processes": [], "python_skill_env": [], "python_skill_env_draw_per_step": [],
            "vector_1_thread": [], "vector_2_threads": [], "vector_1_thread_fixed_actions": [],
            "vector_2_threads_fixed_actions": []}
    load_before = os.getloadavg()
    python_rate(args.steps // 4, 0)  # warm-up: the model compiled, caches warm
    for r in range(args.rounds):
        rows["rust_bench_env"].append(rust_rate(args.binary))
        rows["rust_two_processes"].append(rust_two_processes(args.binary))
        rows["python_skill_env"].append(python_rate(args.steps, r))
        rows["python_skill_env_draw_per_step"].append(python_rate(args.steps, r, block=1))
        rows["vector_1_thread"].append(vector_rate(args.steps, args.num_envs, 1, r))
        rows["vector_2_threads"].append(vector_rate(args.steps, args.num_envs, 2, r))
        rows["vector_1_thread_fixed_actions"].append(vector_rate(args.steps, args.num_envs, 1, r, fixed_actions=True))
        rows["vector_2_threads_fixed_actions"].append(vector_rate(args.steps, args.num_envs, 2, r, fixed_actions=True))
        print(f"round {r}: " + ", ".join(f"{k} {v[-1]:.0f}" for k, v in rows.items()), file=sys.stderr, flush=True)
    med = {k: statistics.median(v) for k, v in rows.items()}
    print(json.dumps({
        "rounds": args.rounds, "steps_per_measurement": args.steps, "num_envs": args.num_envs,
        "median_env_steps_per_s": med, "runs": rows,
        "python_over_rust": med["python_skill_env"] / med["rust_bench_env"],
        "python_draw_per_step_over_rust": med["python_skill_env_draw_per_step"] / med["rust_bench_env"],
        "vector_2_threads_over_one_env": med["vector_2_threads"] / med["python_skill_env"],
        "vector_2_threads_over_1_thread": med["vector_2_threads"] / med["vector_1_thread"],
        "vector_2_threads_fixed_actions_over_one_env": med["vector_2_threads_fixed_actions"] / med["python_skill_env"],
        "rust_two_processes_over_one": med["rust_two_processes"] / med["rust_bench_env"],
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
    }))


if __name__ == "__main__":
    main()
