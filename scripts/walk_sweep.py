#!/usr/bin/env python3
"""How the skills of a finished run walk on its Table 1 presets after meta-test (a return
alone can hide a skill that stands still).

Usage: python3 scripts/walk_sweep.py [--episodes N] [--jobs J] [--metahrl PATH] RUN_DIR

For every skill policy the run trained (`jobs/<id>/policies/skills/<skill>__<init>.safetensors`)
and every Table 1 preset of its job, runs `metahrl meta-test` with the job's own budget (its
updates, step size and evaluation) and `--walk-episodes N` (default 50), and writes one JSON line
per (skill, init, preset) to `jobs/<id>/walk.jsonl`: the meta-test's outcome, and `walk`, the
fine-tuned policy's mean velocity along its direction and across it over N more episodes.

The meta-test here is seeded with the job's seed, not with the pipeline's per-unit seeds, so its
returns are a second draw of Table 1's, not a copy. J (default 2) meta-tests run at once, one
rollout thread each. `scripts/results_summary.py` prints the velocity table from walk.jsonl.
Only the standard library.
"""

import argparse
import concurrent.futures
import glob
import json
import os
import subprocess
import sys
import tempfile

SKILLS = {"px": "+x", "mx": "-x", "py": "+y", "my": "-y"}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--jobs", type=int, default=2)
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--metahrl", default=os.path.join(here, "..", "target", "release", "metahrl"))
    a = ap.parse_args()

    results = sorted(glob.glob(os.path.join(a.run_dir, "jobs", "*", "results.json")))
    if not results:
        sys.exit(f"{a.run_dir}: no jobs/*/results.json")
    job_dir = os.path.dirname(results[-1])
    with open(results[-1]) as f:
        res = json.load(f)
    spec = res.get("spec")
    if spec is None:
        sys.exit(f"{results[-1]}: no `spec` (written before results.json held the job's spec)")
    policies = sorted(glob.glob(os.path.join(job_dir, "policies", "skills", "*.safetensors")))
    if not policies:
        sys.exit(f"{job_dir}/policies/skills: no skill policies")
    presets = [p if isinstance(p, str) else p["name"] for p in spec["table1_presets"]]
    if any(not isinstance(p, str) for p in spec["table1_presets"]):
        sys.exit("custom Table 1 configurations are not swept here: presets only")

    # Only the fine-tuned policy matters here, and evaluating every Figure 2 point does not
    # change it (the updates train on the same batches): skip those evaluations.
    spec.setdefault("hyperparameters", {}).setdefault("meta_test", {})["eval_every_update"] = False
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(spec, f)
        job_file = f.name

    def one(policy, preset):
        name = os.path.basename(policy)[: -len(".safetensors")]
        code, init = name.split("__", 1)
        cmd = [a.metahrl, "meta-test", "--job", job_file, "--policy", policy, f"--skill={SKILLS[code]}"]
        cmd += ["--preset", preset, "--seed", str(res["seed"]), "--threads", "1"]
        cmd += ["--walk-episodes", str(a.episodes)]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)}: {out.stderr.strip()}")
        line = json.loads(out.stdout)
        line["init"] = init
        line["policy"] = os.path.relpath(policy, job_dir)
        return line

    tasks = [(p, s) for p in policies for s in presets]
    try:
        with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, a.jobs)) as pool:
            lines = list(pool.map(lambda t: one(*t), tasks))
    finally:
        os.unlink(job_file)
    path = os.path.join(job_dir, "walk.jsonl")
    with open(path, "w") as f:
        for line in lines:
            f.write(json.dumps(line, sort_keys=True) + "\n")
    print(f"{path}: {len(lines)} meta-tests of {len(policies)} skills on {len(presets)} presets")


if __name__ == "__main__":
    main()
