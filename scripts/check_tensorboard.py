"""Reads a metahrl job's TensorBoard event files with TensorBoard's own library.

    python scripts/check_tensorboard.py <job dir>/tensorboard

Prints one JSON line per run (unit): its scalar tags and the number of points of
charts/episodic_return; exits non-zero if a run has no scalars. Needs PyPI's `tensorboard`
(`bash scripts/setup_tensorboard.sh` installs it into .venv-tb).
"""
import json
import os
import sys

from tensorboard.backend.event_processing import event_accumulator


def main(root):
    runs = sorted({os.path.dirname(os.path.join(d, f)) for d, _, fs in os.walk(root) for f in fs if "tfevents" in f})
    if not runs:
        sys.exit(f"no event files under {root}")
    for run in runs:
        acc = event_accumulator.EventAccumulator(run)
        acc.Reload()
        tags = acc.Tags()["scalars"]
        if not tags:
            sys.exit(f"{run}: no scalars")
        points = len(acc.Scalars("charts/episodic_return")) if "charts/episodic_return" in tags else 0
        print(json.dumps({"run": os.path.relpath(run, root), "tags": tags, "episodic_return_points": points}))


if __name__ == "__main__":
    main(sys.argv[1])
