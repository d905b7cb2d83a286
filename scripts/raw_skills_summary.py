#!/usr/bin/env python3
"""Skills as trained against skills fine-tuned, in the maze, from `docs/experiments/maze/raw-skills.sh`.

    python3 scripts/raw_skills_summary.py docs/data/maze/raw-skills docs/data/maze/table2

Reads `maze-raw-sN.json` (skills as trained) from the first folder and `maze-sN.json` (the same
50 episodes with the skills fine-tuned on the setting) from the second, and prints per arm
(chance, waypoint oracle), run seed, setting and initialisation the successes as trained |
fine-tuned, then the sums per arm and initialisation over every run seed found.
"""
import json
import sys
from collections import defaultdict
from pathlib import Path

ARMS = ["random", "waypoint-oracle"]


def main(raw_dir, tuned_dir):
    sums = defaultdict(lambda: [0, 0, 0])
    print("| arm | run seed | setting | MAML 2nd order: as trained \\| fine-tuned | pre-trained: as trained \\| fine-tuned |")
    print("| --- | ---: | --- | --- | --- |")
    for p in sorted(Path(raw_dir).glob("maze-raw-s*.json")):
        seed = p.stem.removeprefix("maze-raw-s")
        raw = json.loads(p.read_text())["arms"]
        tuned = json.loads((Path(tuned_dir) / f"maze-s{seed}.json").read_text())["arms"]
        for arm in ARMS:
            for setting in sorted(raw[arm]):
                cells = []
                for init in ["maml_second_order", "pretrained"]:
                    r, t = raw[arm][setting][init], tuned[arm][setting][init]
                    a, b = r["ends"]["goal"], t["ends"]["goal"]
                    cells.append(f"{a} \\| {b} of {r['episodes']}")
                    s = sums[(arm, init)]
                    s[0] += a
                    s[1] += b
                    s[2] += r["episodes"]
                print(f"| {arm} | {seed} | {setting} | " + " | ".join(cells) + " |")
    print()
    for (arm, init), (a, b, n) in sorted(sums.items()):
        print(f"{arm}, {init}: as trained {a}, fine-tuned {b}, of {n}")


if __name__ == "__main__":
    main(*(sys.argv[1:3] if len(sys.argv) > 2 else ["docs/data/maze/raw-skills", "docs/data/maze/table2"]))
