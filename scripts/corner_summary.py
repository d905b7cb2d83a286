#!/usr/bin/env python3
"""The two oracles at Maze 1's first corner, from `metahrl bench maze --json` reports.

    python3 scripts/corner_summary.py docs/data/maze/table2 docs/data/maze/table2-full

For every `maze-sN.json` in the given directories, one row per (setting, initialisation):
the goals of the cell oracle (the skill toward the next cell's centre, chosen again every h
steps or on a stall) and of the waypoint oracle (chosen again as soon as the ant reaches the
next waypoint on the corridors' centre lines), each with the episodes whose furthest path
cell is the first corner (path cell 2: the ant never got into the second corridor). Then the
sums per setting. The two oracles run on the same episode seeds, so the columns are paired.
"""
import json
import pathlib
import sys

FIRST_CORNER = 2  # path cell index: 0 the start, 2 the first corner of Maze 1


def rows(directory):
    for path in sorted(pathlib.Path(directory).glob("maze-s*.json")):
        report = json.loads(path.read_text())
        arms = report["arms"]
        if "cell-oracle" not in arms or "waypoint-oracle" not in arms:
            continue
        seed = path.stem.removeprefix("maze-s")
        for setting, inits in arms["waypoint-oracle"].items():
            for init, waypoint in inits.items():
                cell = arms["cell-oracle"][setting][init]
                yield directory, seed, setting, init, cell, waypoint


def corner(c):
    return c["furthest_cell"]["histogram"][FIRST_CORNER]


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


if __name__ == "__main__":
    main(sys.argv[1:] or ["docs/data/maze/table2", "docs/data/maze/table2-full"])
