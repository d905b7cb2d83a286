#!/usr/bin/env python3
"""Chance in the maze at set action noise, from docs/experiments/maze/noise.sh's files.

    python3 scripts/noise_summary.py NOISE_DIR [TABLE2_DIR]     (default docs/data/maze/table2)

Prints, per run seed and setting, the goals of 50 episodes under chance (a random skill every h)
with each initialisation's skills as trained (TABLE2_DIR/maze-sN.json's random arm) and with
every skill's action std set to 0.53 and to 0.70 (NOISE_DIR/noise-sN-stdX.json), then the sums
over the seeds and settings that have run. All cells share the kept bench's episode seeds.
Also checks that NOISE_DIR/noise-s1-trained.json, where present, equals the kept random arm.
"""
import json
import os
import sys

INITS = ["maml_second_order", "pretrained"]
LEVELS = ["std0.53", "std0.70"]


def goals(path):
    with open(path) as f:
        arm = json.load(f)["arms"]["random"]
    return {(setting, init): cell["ends"]["goal"] for setting, per in arm.items() for init, cell in per.items()}


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    noise = sys.argv[1]
    table2 = sys.argv[2] if len(sys.argv) > 2 else "docs/data/maze/table2"
    control = os.path.join(noise, "noise-s1-trained.json")
    if os.path.exists(control):
        same = goals(control) == goals(os.path.join(table2, "maze-s1.json"))
        print(f"control (seed 1 as trained, run again): {'equal to' if same else 'DIFFERENT FROM'} the kept bench")
        print()
    print("| seed | setting | MAML: as trained (0.535) | std 0.53 | std 0.70 | pre-trained: as trained (0.705) | std 0.53 | std 0.70 |")
    print("| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    totals, rows = {}, 0
    for seed in (1, 2, 3):
        files = {lv: os.path.join(noise, f"noise-s{seed}-{lv}.json") for lv in LEVELS}
        if not all(os.path.exists(f) for f in files.values()):
            continue
        cells = {"trained": goals(os.path.join(table2, f"maze-s{seed}.json"))}
        cells.update({lv: goals(f) for lv, f in files.items()})
        for setting in sorted({s for s, _ in cells["trained"]}):
            row = []
            for init in INITS:
                for arm in ["trained"] + LEVELS:
                    g = cells[arm][(setting, init)]
                    totals[(init, arm)] = totals.get((init, arm), 0) + g
                    row.append(str(g))
            print(f"| {seed} | {setting} | " + " | ".join(row) + " |")
            rows += 1
    if totals:
        row = [str(totals[(i, a)]) for i in INITS for a in ["trained"] + LEVELS]
        print(f"| all | of {50 * rows} | " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
