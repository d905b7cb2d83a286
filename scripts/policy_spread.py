#!/usr/bin/env python3
"""How wide a trained skill acts and what spread of states it trained on, from its policy file.

    python3 scripts/policy_spread.py RUN_DIR...     (job data directories, e.g. docs/data/maze/table2/s1)

For each skill file under RUN_DIR/jobs/*/policies/skills/ (both initialisations):
- action std: the mean over the 8 action dimensions of exp(policy.log_std), the Gaussian
  policy's noise when it acts stochastically (as the master's skills do);
- observation std of the joint angles (obs 5..13) and of the velocities (obs 13..27): the
  geometric mean of 1 / obs_norm.inv_std over those dimensions, the running spread of the
  states its training visited (the normaliser is updated through the whole training).

Pure Python (safetensors is an 8-byte header length, a JSON header and raw little-endian data).
"""
import array
import glob
import json
import math
import os
import struct
import sys

JOINT_POS, QVEL = range(5, 13), range(13, 27)


def tensors(path):
    with open(path, "rb") as f:
        b = f.read()
    n = struct.unpack("<Q", b[:8])[0]
    header = json.loads(b[8:8 + n])
    data = b[8 + n:]
    out = {}
    for name, v in header.items():
        if name == "__metadata__" or v["dtype"] != "F32":
            continue
        start, end = v["data_offsets"]
        a = array.array("f")
        a.frombytes(data[start:end])
        if sys.byteorder != "little":
            a.byteswap()
        out[name] = list(a)
    return out


def geomean(xs):
    return math.exp(sum(math.log(x) for x in xs) / len(xs))


def spread(path):
    t = tensors(path)
    inv = t["obs_norm.inv_std"]
    return {
        "action_std": sum(math.exp(x) for x in t["policy.log_std"]) / len(t["policy.log_std"]),
        "joint_pos_std": geomean([1.0 / inv[i] for i in JOINT_POS]),
        "qvel_std": geomean([1.0 / inv[i] for i in QVEL]),
    }


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    by_init = {}
    print("| run | skill | init | action std | joint-angle std (rad) | velocity std |")
    print("| --- | --- | --- | ---: | ---: | ---: |")
    for run in sys.argv[1:]:
        for path in sorted(glob.glob(os.path.join(run, "jobs", "*", "policies", "skills", "*.safetensors"))):
            skill, init = os.path.basename(path)[:-len(".safetensors")].split("__", 1)
            s = spread(path)
            by_init.setdefault(init, []).append(s)
            print(f"| {os.path.basename(os.path.normpath(run))} | {skill} | {init} | {s['action_std']:.3f} | "
                  f"{s['joint_pos_std']:.3f} | {s['qvel_std']:.3f} |")
    print()
    print("| init | skills | action std | joint-angle std | velocity std |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for init, rows in sorted(by_init.items()):
        m = {k: sum(r[k] for r in rows) / len(rows) for k in rows[0]}
        lo = {k: min(r[k] for r in rows) for k in rows[0]}
        hi = {k: max(r[k] for r in rows) for k in rows[0]}
        cell = lambda k: f"{m[k]:.3f} ({lo[k]:.3f}-{hi[k]:.3f})"
        print(f"| {init} | {len(rows)} | {cell('action_std')} | {cell('joint_pos_std')} | {cell('qvel_std')} |")


if __name__ == "__main__":
    main()
