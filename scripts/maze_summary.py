#!/usr/bin/env python3
"""Markdown tables from `metahrl bench maze --json` and `metahrl bench switch --json` reports.

    python3 scripts/maze_summary.py docs/data/maze/*.json
    python3 scripts/maze_summary.py --takeover LABEL=SWITCH_REPORT...
    python3 scripts/maze_summary.py --compare LABEL=MAZE_REPORT[+MAZE_REPORT...][@INIT]...

Each file is one report; maze reports give a row per (arm, setting, initialisation), switch
reports a matrix per (setting, initialisation): along-direction velocity of the skill in the
column after the skill in the row ran h steps, with the share of stalled episodes.
`--takeover` sets switch reports side by side, one row per (label, setting, initialisation)
and the mean of each (label, initialisation) over its settings: the new skill's velocity along
its direction after a 90-degree turn (the mean over the 8 turns) and the share of stalled
episodes after a turn and after a reversal.
`--compare` sets maze reports of the same episodes side by side, one row per label: each
setting's successes under every oracle the reports hold (several reports of one run join
their arms), the episodes that got no further than the first corner (path cell 2), and the
sums over settings. `@INIT` picks one initialisation of a report that holds several.
"""
import json
import sys


def maze_table(r):
    print(f"\n`{r['run']}`: {r['maze']}, h = {r['skill_horizon']}, {r['max_steps']}-step episodes, seed {r['seed']}\n")
    print("| arm | setting | init | success | steps to goal (median) | goal / time limit / fell | furthest path cell (0 = start) | skills |")
    print("| --- | --- | --- | ---: | ---: | --- | --- | --- |")
    for arm, settings in r["arms"].items():
        for setting, inits in settings.items():
            for init, c in inits.items():
                e = c["ends"]
                med = c["median_steps_to_goal"]
                med = "-" if med is None else f"{med:,.0f}"
                hist = " ".join(str(n) for n in c["furthest_cell"]["histogram"])
                print(f"| {arm} | {setting} | {init} | {e['goal']}/{c['episodes']} | {med} | "
                      f"{e['goal']} / {e['time_limit']} / {e['fell'] + e['unstable']} | {hist} | {c['skills']} |")
    for s in r.get("skipped", []):
        print(f"\n(skipped: {s})", end="")
    print()


def switch_table(r):
    print(f"\n`{r['run']}`: {r['before']} steps of the row's skill, then {r['after']} of the column's; "
          f"{r['episodes']} episodes per cell, seed {r['seed']}")
    for setting, inits in r["settings"].items():
        for init, c in inits.items():
            skills = list(c["from_reset"].keys())
            print(f"\n{setting}, {init} ({c['skills']}): m/s along the column's direction (share stalled below 0.2 m/s)\n")
            print("| before \\ after | " + " | ".join(skills) + " |")
            print("| --- |" + " ---: |" * len(skills))
            print("| reset pose | " + " | ".join(f"{c['from_reset'][s]['along_m_s']:.2f} ({c['from_reset'][s]['stalled_fraction']:.1f})" for s in skills) + " |")
            for a in skills:
                row = c["after"][a]
                print(f"| {a} | " + " | ".join(f"{row[s]['along_m_s']:.2f} ({row[s]['stalled_fraction']:.1f})" for s in skills) + " |")
            turns = [c["after"][a][b]["stalled_fraction"] for a in skills for b in skills if a != b]
            print(f"\nstalled after a switch: {sum(turns) / len(turns):.2f} of episodes, mean over the "
                  f"{len(turns)} switches (turns alone {takeover(c, skills, True)[1]:.2f}, reversals alone "
                  f"{takeover(c, skills, False)[1]:.2f})")


OPPOSITE = {"+x": "-x", "-x": "+x", "+y": "-y", "-y": "+y"}


def takeover(c, skills, turns):
    """(mean along-direction m/s, mean stalled share) over the 90-degree turns (turns=True) or
    the reversals."""
    cells = [c["after"][a][b] for a in skills for b in skills if a != b and (OPPOSITE[a] != b) == turns]
    return (sum(x["along_m_s"] for x in cells) / len(cells),
            sum(x["stalled_fraction"] for x in cells) / len(cells))


def takeover_table(labelled):
    print("| run | setting | init | after a turn: m/s along | stalled | after a reversal: stalled |")
    print("| --- | --- | --- | ---: | ---: | ---: |")
    means = {}
    for label, path in labelled:
        with open(path) as f:
            r = json.load(f)
        for setting, inits in r["settings"].items():
            for init, c in inits.items():
                skills = list(c["from_reset"].keys())
                (along, stalled), (_, rev) = takeover(c, skills, True), takeover(c, skills, False)
                means.setdefault((label, init), []).append((along, stalled, rev))
                print(f"| {label} | {setting} | {init} ({c['skills']}) | {along:.2f} | {stalled:.2f} | {rev:.2f} |")
    print("\n| run | init | settings | after a turn: m/s along | stalled | after a reversal: stalled |")
    print("| --- | --- | ---: | ---: | ---: | ---: |")
    for (label, init), rows in means.items():
        m = [sum(x[i] for x in rows) / len(rows) for i in range(3)]
        print(f"| {label} | {init} | {len(rows)} | {m[0]:.2f} | {m[1]:.2f} | {m[2]:.2f} |")


ORACLES = ("cell-oracle", "waypoint-oracle", "braking-oracle")
FIRST_CORNER = 2  # path cell index: 0 the start, 2 the first corner of Maze 1


def corner(c):
    """Episodes of a report's cell that got no further than the first corner."""
    return c["furthest_cell"]["histogram"][FIRST_CORNER]


def compare_table(specs):
    """specs: LABEL=FILE[+FILE...][@INIT] strings."""
    rows = []
    for spec in specs:
        label, rest = spec.split("=", 1)
        files, _, init = rest.partition("@")
        cells = {}  # (oracle, setting) -> the report's cell
        for path in files.split("+"):
            with open(path) as f:
                r = json.load(f)
            for arm, settings in r["arms"].items():
                if arm not in ORACLES:
                    continue
                for setting, inits in settings.items():
                    if not init and len(inits) != 1:
                        sys.exit(f"{path}: {setting} holds {sorted(inits)}: name one as @INIT")
                    cells[(arm, setting)] = inits[init] if init else next(iter(inits.values()))
        rows.append((label, cells))
    oracles = [o for o in ORACLES if all(any(k[0] == o for k in c) for _, c in rows)]
    settings = sorted({k[1] for _, c in rows for k in c})
    head = " | ".join(f"{s}: goals ({' / '.join(o.split('-')[0] for o in oracles)}), stopped at the first corner"
                      for s in settings)
    print(f"| run | {head} | all settings: goals, stopped at the first corner |")
    print("| --- |" + " --- |" * (len(settings) + 1))
    for label, cells in rows:
        out, total, stopped = [], [0] * len(oracles), [0] * len(oracles)
        for s in settings:
            cs = [cells[(o, s)] for o in oracles]
            goals = [c["ends"]["goal"] for c in cs]
            first = [corner(c) for c in cs]
            total = [a + b for a, b in zip(total, goals)]
            stopped = [a + b for a, b in zip(stopped, first)]
            n = cs[0]["episodes"]
            out.append(f"{' / '.join(map(str, goals))} of {n}; {' / '.join(map(str, first))}")
        out.append(f"{' / '.join(map(str, total))}; {' / '.join(map(str, stopped))}")
        print(f"| {label} | " + " | ".join(out) + " |")


def main(paths):
    if paths[:1] == ["--takeover"]:
        takeover_table([tuple(a.split("=", 1)) for a in paths[1:]])
        return
    if paths[:1] == ["--compare"]:
        compare_table(paths[1:])
        return
    for p in paths:
        with open(p) as f:
            r = json.load(f)
        if "arms" in r:
            maze_table(r)
        elif "settings" in r:
            switch_table(r)
        else:
            sys.exit(f"{p}: neither a bench maze nor a bench switch report")


if __name__ == "__main__":
    main(sys.argv[1:])
