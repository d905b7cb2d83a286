#!/usr/bin/env python3
"""The master-exploration study's table, from `docs/experiments/maze/explore-seeds.sh` output.

    python3 scripts/explore_summary.py docs/data/maze/explore-seeds

Reads `maze-sRUN-SETTING-ARM-tTRAIN.json` (`bench maze --arms master`, 50 episodes, evaluation
seed 1) and the `master-...json` beside it (`bench master`: the training curve in tenths), and
prints a row per (run seed, setting, training seed): each arm's successes of the evaluation
episodes, its training success rate over the last three tenths and the entropy of its skill
choice in the last tenth (ln 4 = 1.39 is uniform); then, per arm, the sums over
the rows where every arm has run, so that arms are compared on the same cells and seeds.
"""
import json
import re
import sys
from collections import defaultdict
from pathlib import Path

NAME = re.compile(r"maze-s(\d+)-(.+)-([a-z0-9]+)-t(\d+)\.json$")


def load(directory):
    # (run, setting, train) -> arm -> (goals, episodes, last three tenths' success, last entropy)
    rows = defaultdict(dict)
    for p in sorted(Path(directory).glob("maze-*.json")):
        m = NAME.match(p.name)
        if not m:
            continue
        run, setting, arm, train = m.groups()
        cell = json.loads(p.read_text())["arms"]["master"][setting]["maml_second_order"]
        master = json.loads(p.with_name(p.name.replace("maze-", "master-", 1)).read_text())
        trained = master["settings"][setting]["maml_second_order"]
        last = [t for t in trained["success_rate_tenths"][-3:] if t is not None]
        entropy = trained["entropy_tenths"][-1]
        rows[(int(run), setting, int(train))][arm] = (cell["ends"]["goal"], cell["episodes"], last, entropy)
    return rows


def main(directory):
    rows = load(directory)
    arms = sorted({a for r in rows.values() for a in r}, key=lambda a: (a != "base", a))
    print("| run seed | setting | training seed | " + " | ".join(f"{a}: goals (last tenths; entropy)" for a in arms) + " |")
    print("| ---: | --- | ---: | " + " | ".join("---" for _ in arms) + " |")
    sums = defaultdict(lambda: [0, 0])
    for key in sorted(rows):
        r = rows[key]
        cells = []
        for a in arms:
            if a not in r:
                cells.append("-")
                continue
            goals, n, last, entropy = r[a]
            cells.append(f"{goals}/{n} ({' '.join(f'{t:.2f}' for t in last)}; {entropy:.2f})")
        print(f"| {key[0]} | {key[1]} | {key[2]} | " + " | ".join(cells) + " |")
        if all(a in r for a in arms):
            for a in arms:
                sums[a][0] += r[a][0]
                sums[a][1] += r[a][1]
    complete = sum(all(a in r for a in arms) for r in rows.values())
    print(f"\nOver the {complete} rows every arm has run: " +
          ", ".join(f"{a} {g}/{n}" for a, (g, n) in sums.items()))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs/data/maze/explore-seeds")
