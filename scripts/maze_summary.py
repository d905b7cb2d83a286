#!/usr/bin/env python3
"""Markdown tables from `metahrl bench maze --json` and `metahrl bench switch --json` reports.

    python3 scripts/maze_summary.py docs/data/maze/*.json

Each file is one report; maze reports give a row per (arm, setting, initialisation), switch
reports a matrix per (setting, initialisation): along-direction velocity of the skill in the
column after the skill in the row ran h steps, with the share of stalled episodes.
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
                  f"{len(turns)} switches (turns alone {turn_share(c, skills, True):.2f}, reversals alone "
                  f"{turn_share(c, skills, False):.2f})")


OPPOSITE = {"+x": "-x", "-x": "+x", "+y": "-y", "-y": "+y"}


def turn_share(c, skills, turns):
    """Mean stalled share over the 90-degree turns (turns=True) or the reversals."""
    v = [c["after"][a][b]["stalled_fraction"] for a in skills for b in skills
         if a != b and (OPPOSITE[a] != b) == turns]
    return sum(v) / len(v)


def main(paths):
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
