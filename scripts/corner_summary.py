#!/usr/bin/env python3
"""The oracles at Maze 1's first corner, from `metahrl bench maze --json` reports.

    python3 scripts/corner_summary.py docs/data/maze/table2 docs/data/maze/table2-full

For every `maze-sN.json` in the given directories, one row per (setting, initialisation):
the goals of the cell oracle (the skill toward the next cell's centre, chosen again every h
steps or on a stall) and of the waypoint oracle (chosen again as soon as the ant reaches the
next waypoint on the corridors' centre lines), each with the episodes whose furthest path
cell is the first corner (path cell 2: the ant never got into the second corridor). Then the
sums per setting. The two oracles run on the same episode seeds, so the columns are paired.

Then, for every `braking-sN.json` (`bench maze --arms braking-oracle` on the same episode seeds:
the waypoint oracle ordering a turn only once the ant has slowed under 0.25 m/s, braking with
the opposite skill until then), its goals and first-corner stops beside the waypoint oracle's,
summed over seeds per setting and initialisation.

Then, for every `first-turn-sN-*.json` (the same bench on the same episode seeds, run again
with the report's `first_turn` field: the ant's state when the second corridor's skill was
first ordered) and every `braking-sN.json`, the oracles' turns summed per setting and
initialisation: how many passed the corner, the mean speed along the first corridor at the
order for the episodes that passed and for those that stopped, and the share that passed by
that speed. The goals and furthest cells of each arm the kept `maze-sN.json` of the same seed
also has are checked against it: the episodes are the same ones.
"""
import functools
import json
import pathlib
import sys

# The first corner's cell and the count of episodes stopped there: maze_summary's (this directory).
from maze_summary import corner


def rows(directory):
    for path in sorted(pathlib.Path(directory).glob("maze-s*.json")):
        seed = seed_of(path)
        arms = kept_arms(directory, seed)
        if "cell-oracle" not in arms or "waypoint-oracle" not in arms:
            continue
        for setting, inits in arms["waypoint-oracle"].items():
            for init, waypoint in inits.items():
                cell = arms["cell-oracle"][setting][init]
                yield directory, seed, setting, init, cell, waypoint


def seed_of(path):
    """The seed N of a report named `maze-sN.json`, `first-turn-sN-SETTINGS.json` or `braking-sN.json`."""
    return path.stem.split("-s", 1)[1].split("-")[0]


@functools.cache
def kept_arms(directory, seed):
    """The arms of the kept bench `maze-sN.json` in `directory`, read once per seed."""
    return json.loads((pathlib.Path(directory) / f"maze-s{seed}.json").read_text())["arms"]


def turn_reports(directory):
    """(seed, arm, setting, init, cell) of every first-turn and braking report; the arms the kept
    bench also has are checked against it."""
    d = pathlib.Path(directory)
    for path in sorted(d.glob("first-turn-s*-*.json")) + sorted(d.glob("braking-s*.json")):
        seed = seed_of(path)
        kept = kept_arms(directory, seed)
        for arm, settings in json.loads(path.read_text())["arms"].items():
            for setting, inits in settings.items():
                for init, cell in inits.items():
                    old = kept.get(arm, {}).get(setting, {}).get(init)
                    if old and (cell["ends"], cell["furthest_cell"]) != (old["ends"], old["furthest_cell"]):
                        sys.exit(f"{path}: {arm} {setting} {init} differs from maze-s{seed}.json's episodes")
                    yield seed, arm, setting.removesuffix("_torque25"), init, cell


def braking(directories):
    """The braking oracle beside the waypoint oracle it brakes for, on the same episode seeds."""
    sums = {}
    for directory in directories:
        for path in sorted(pathlib.Path(directory).glob("braking-s*.json")):
            seed = seed_of(path)
            kept = kept_arms(directory, seed)["waypoint-oracle"]
            for setting, inits in json.loads(path.read_text())["arms"]["braking-oracle"].items():
                for init, cell in inits.items():
                    waypoint = kept[setting][init]
                    if waypoint["episodes"] != cell["episodes"]:
                        sys.exit(f"{path}: {setting} {init} has {cell['episodes']} episodes, the kept bench {waypoint['episodes']}")
                    row = (1, cell["episodes"], waypoint["ends"]["goal"], corner(waypoint), cell["ends"]["goal"], corner(cell))
                    key = (setting.removesuffix("_torque25"), directory, init)
                    sums[key] = [a + b for a, b in zip(sums.get(key, [0] * len(row)), row)]
    if not sums:
        return
    print("\n| setting | run | init | seeds | episodes per oracle | waypoint oracle: goals | stopped at the first corner |"
          " braking oracle: goals | stopped at the first corner |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for (setting, directory, init), (seeds, n, wg, wc, bg, bc) in sorted(sums.items()):
        print(f"| {setting} | `{directory}` | {init} | {seeds} | {n} | {wg} | {wc} | {bg} | {bc} |")


def mean(total, n):
    return f"{total / n:.2f}" if n else "-"


def turns(directories):
    sums = {}
    edges = []
    for directory in directories:
        for seed, arm, setting, init, cell in turn_reports(directory):
            t = cell["first_turn"]
            s = sums.setdefault((setting, directory, arm, init), {"seeds": set(), "episodes": 0, "ordered": 0,
                                                             "passed": 0, "speed_passed": 0.0, "speed_stopped": 0.0,
                                                             "bins": [[0, 0] for _ in t["by_speed"]]})
            s["seeds"].add(seed)
            s["episodes"] += cell["episodes"]
            s["ordered"] += t["ordered"]
            s["passed"] += t["passed"]
            # Means weighted back into sums by their group's episodes.
            s["speed_passed"] += (t["speed_along_first_leg_m_s"]["passed"] or 0.0) * t["passed"]
            s["speed_stopped"] += (t["speed_along_first_leg_m_s"]["stopped"] or 0.0) * (t["ordered"] - t["passed"])
            for acc, b in zip(s["bins"], t["by_speed"]):
                acc[0] += b["ordered"]
                acc[1] += b["passed"]
            edges = edges or [b["below_m_s"] for b in t["by_speed"]]
    if not sums:
        return
    labels = [f"< {e} m/s" if e is not None else f">= {edges[-2]} m/s" for e in edges]
    print("\n| setting | run | oracle | init | seeds | episodes | turn ordered | passed the corner |"
          " speed at the order: passed | stopped | " + " | ".join(f"passed/ordered {l}" for l in labels) + " |")
    print("| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | " + " | ".join("---:" for _ in labels) + " |")
    for (setting, directory, arm, init), s in sorted(sums.items()):
        stopped = s["ordered"] - s["passed"]
        bins = " | ".join(f"{p}/{o}" for o, p in s["bins"])
        print(f"| {setting} | `{directory}` | {arm} | {init} | {len(s['seeds'])} | {s['episodes']} | {s['ordered']} | {s['passed']} | "
              f"{mean(s['speed_passed'], s['passed'])} | {mean(s['speed_stopped'], stopped)} | {bins} |")


def main(directories):
    print("| run | seed | setting | init | cell oracle: goals | stopped at the first corner | waypoint oracle: goals | stopped at the first corner |")
    print("| --- | ---: | --- | --- | ---: | ---: | ---: | ---: |")
    sums = {}
    for directory, seed, setting, init, cell, waypoint in (r for d in directories for r in rows(d)):
        print(f"| `{directory}` | {seed} | {setting} | {init} | {cell['ends']['goal']}/{cell['episodes']} | "
              f"{corner(cell)} | {waypoint['ends']['goal']}/{waypoint['episodes']} | {corner(waypoint)} |")
        row = (cell["ends"]["goal"], corner(cell), waypoint["ends"]["goal"], corner(waypoint), cell["episodes"])
        sums[setting] = [a + b for a, b in zip(sums.get(setting, [0] * len(row)), row)]
    print("\n| setting | episodes per oracle | cell oracle: goals | stopped at the first corner | waypoint oracle: goals | stopped at the first corner |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for setting, (cg, cc, wg, wc, n) in sums.items():
        print(f"| {setting} | {n} | {cg} | {cc} | {wg} | {wc} |")
    braking(directories)
    turns(directories)


if __name__ == "__main__":
    main(sys.argv[1:] or ["docs/data/maze/table2", "docs/data/maze/table2-full"])
