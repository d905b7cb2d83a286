#!/usr/bin/env python3
"""Meta-test a run's trained skills again at several step sizes, as a diagnosis of Table 1.

Usage: python3 scripts/meta_test_sweep.py ARTIFACTS JOB_FILE LR [LR ...]

For every skill policy under ARTIFACTS/jobs/<id>/policies/skills/ and every Table 1 preset of
JOB_FILE, runs `metahrl meta-test` (the pipeline's own meta-test, with JOB_FILE's budget) at each
step size LR, and prints Markdown: per initialisation and LR, the reward after 0..4 updates and
after the last one on 50 episodes, averaged over skills and presets. The updates are the same
policy-gradient step as MAML's inner step, so LR = the job's inner_lr asks whether the step MAML
was trained for helps at test time. The binary is target/release/metahrl (built by `make`).
"""

import glob
import json
import os
import statistics
import subprocess
import sys
from collections import defaultdict

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
SKILLS = {"px": "+x", "mx": "-x", "py": "+y", "my": "-y"}


def main(artifacts, job_file, lrs):
    exe = os.path.join(ROOT, "target", "release", "metahrl")
    with open(job_file) as f:
        spec = json.load(f)
    spec = spec.get("spec", spec)
    policies = sorted(glob.glob(os.path.join(artifacts, "jobs", "*", "policies", "skills", "*.safetensors")))
    if not policies:
        sys.exit(f"{artifacts}: no jobs/*/policies/skills/*.safetensors")
    rows = defaultdict(list)
    for path in policies:
        skill, init = os.path.basename(path)[: -len(".safetensors")].split("__")
        for preset in spec["table1_presets"]:
            for lr in lrs:
                cmd = [exe, "meta-test", "--job", job_file, "--policy", path, f"--skill={SKILLS[skill]}",
                       "--preset", preset, "--lr", str(lr), "--seed", str(spec["seed"])]
                out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
                outcome = json.loads(out.strip().splitlines()[-1])["outcome"]
                rows[(init, lr)].append(outcome)
    print(f"Meta-test of `{artifacts}` again, with the budget of `{job_file}`: mean over "
          f"{len(spec['table1_presets'])} presets and the skills")
    print()
    print("| Initialisation | lr | reward after 0, 1, 2, ... updates | after the last, 50 episodes |")
    print("| --- | ---: | --- | ---: |")
    for (init, lr), outcomes in sorted(rows.items()):
        curves = list(zip(*(o["reward_after_update"] for o in outcomes)))
        curve = ", ".join(f"{statistics.mean(c):.1f}" for c in curves)
        final = statistics.mean(o["eval_mean"] for o in outcomes)
        print(f"| {init} | {lr:g} | {curve} | {final:.1f} |")
    print()


if __name__ == "__main__":
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], [float(x) for x in sys.argv[3:]])
