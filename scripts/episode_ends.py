#!/usr/bin/env python3
"""How the trained skills' episodes end, for each skill policy of a run.

Usage: python3 scripts/episode_ends.py ARTIFACTS [EPISODE_STEPS [JOB_FILE]]

Runs `metahrl episodes` (50 episodes, each in a new configuration from the training
distribution, time limit EPISODE_STEPS, default 200) on every file under
ARTIFACTS/jobs/<id>/policies/skills/ and prints Markdown: mean episode length, mean return, and
how many episodes hit the time limit or ended with the torso above or below the allowed height
band (or upside down). With JOB_FILE, the return includes that job's `skill_reward` terms.
The binary is target/release/metahrl.
"""

import glob
import json
import os
import subprocess
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
SKILLS = {"px": "+x", "mx": "-x", "py": "+y", "my": "-y"}


def main(artifacts, steps, job):
    exe = os.path.join(ROOT, "target", "release", "metahrl")
    policies = sorted(glob.glob(os.path.join(artifacts, "jobs", "*", "policies", "skills", "*.safetensors")))
    if not policies:
        sys.exit(f"{artifacts}: no jobs/*/policies/skills/*.safetensors")
    print(f"Episodes of the skills of `{artifacts}` (50 each, time limit {steps})")
    print()
    print("| Skill | Initialisation | mean length | mean return | time limit | torso above band | below | upside down |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for path in policies:
        skill, init = os.path.basename(path)[: -len(".safetensors")].split("__")
        cmd = [exe, "episodes", "--policy", path, f"--skill={SKILLS[skill]}", "--steps", str(steps)]
        if job:
            cmd += ["--job", job]
        line = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
        e = line["ends"]
        print(f"| {SKILLS[skill]} | {init} | {line['mean_episode_steps']:.0f} | {line['mean_return']:.1f} | "
              f"{e['time_limit']} | {e['torso_above_band']} | {e['torso_below_band']} | {e['upside_down']} |")
    print()


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 200, sys.argv[3] if len(sys.argv) > 3 else None)
