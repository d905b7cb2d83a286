#!/usr/bin/env python3
"""Figure 2 over seeds: reward against meta-test updates, one SVG per Table 1 preset.

Usage: python3 scripts/figure2_svg.py --out docs/img/reproduce RUN_DIR [RUN_DIR ...]

Reads each run's jobs/<id>/results.json (one run per seed) and writes
`<out>-figure2_<preset>.svg`. Each initialisation is drawn as the mean over seeds of the
4-skill mean after 0, 1, ... updates (thick line, markers, a bar of ± one standard deviation
across seeds), with every seed's own curve thin beside it, so the spread the table states is
visible in the picture. The run's own `figure2_<preset>.png` is one seed's curve; this is the
figure of the reproduction. SVG, because it is text: small in the repository, sharp at any
size, and drawn with the standard library alone like the other scripts.
"""

import argparse
import glob
import json
import os
import statistics
import sys
from collections import defaultdict

# The paper's Table 1 and the initialisations' names are results_summary's (this directory).
from results_summary import PAPER_T1, init_name

COLOURS = {"maml_second_order": "#1f77b4", "maml_first_order": "#2ca02c", "pretrained": "#d62728"}
LABELS = {"maml_second_order": "MAML (2nd order)", "maml_first_order": "MAML (1st order)", "pretrained": "pre-trained"}
TITLES = {
    "low_friction_big_torso": "low friction, big torso",
    "asymmetric_ankles": "asymmetric ankles",
    "asymmetric_friction_big_torso": "asymmetric friction, big torso",
}
W, H = 640, 420
LEFT, RIGHT, TOP, BOTTOM = 70, 20, 40, 80  # plot margins, px


def load_curves(dirs):
    """(preset, init) -> [per-seed curve], each the mean over skills after 0..k updates."""
    curves = defaultdict(list)
    seeds = []
    for d in dirs:
        paths = sorted(glob.glob(os.path.join(d, "jobs", "*", "results.json")))
        if not paths:
            sys.exit(f"{d}: no jobs/*/results.json")
        with open(paths[-1]) as f:
            res = json.load(f)
        seeds.append(res["seed"])
        per = defaultdict(list)
        for row in res["results"]["table1"]:
            per[(row["preset"], init_name(row["init"]))].append(row["reward_after_update"])
        for key, skill_curves in per.items():
            curves[key].append([statistics.mean(c[u] for c in skill_curves) for u in range(len(skill_curves[0]))])
    return curves, seeds


def nice_range(lo, hi):
    """Axis limits and tick step: round numbers around [lo, hi]."""
    span = max(hi - lo, 1.0)
    step = next(s for s in (10, 20, 25, 50, 100, 200, 250, 500, 1000) if span / s <= 8)
    return step * (lo // step), step * (hi // step + 1), step


def svg(preset, curves, seeds):
    """The reproduction's Figure 2 for one preset: each initialisation of the runs."""
    inits = [i for i in COLOURS if (preset, i) in curves]
    # The paper's Table 1 (its reward after the same 4 updates): hollow diamonds at the last update.
    pp = PAPER_T1.get(preset)
    paper = {i: v for i, v in (("maml_second_order", pp[2]), ("pretrained", pp[0])) if i in inits} if pp else {}
    series = [{"curves": curves[(preset, i)], "colour": COLOURS[i], "label": LABELS[i], "paper": paper.get(i)}
              for i in inits]
    return draw(f"Figure 2: {TITLES.get(preset, preset)} (seeds {', '.join(map(str, seeds))})", series,
                "reward (mean over the 4 skills, 50 episodes each)",
                "thick: mean over seeds ± std; thin: each seed; hollow diamond: the paper’s Table 1")


def draw(title, series, ylabel, footnote, legend_columns=2, legend_width=200):
    """Reward against updates: each series (a dict of `curves`, one per seed, `colour`, `label`,
    optional `dash` and `paper`, a value drawn as a hollow diamond at the last update) as its
    mean over seeds (thick, ± one standard deviation across seeds) with every seed thin beside
    it; the legend in rows of `legend_columns` entries `legend_width` px apart."""
    stats = []
    for sr in series:
        cs = sr["curves"]
        mean = [statistics.mean(c[u] for c in cs) for u in range(len(cs[0]))]
        std = [statistics.stdev(c[u] for c in cs) if len(cs) > 1 else 0.0 for u in range(len(cs[0]))]
        stats.append((cs, mean, std))
    values = [v for cs, m, s in stats for c in cs for v in c]
    values += [m[u] + k * s[u] for _, m, s in stats for u in range(len(m)) for k in (-1, 1)]
    values += [sr["paper"] for sr in series if sr.get("paper") is not None]
    y0, y1, ystep = nice_range(min(values), max(values))
    n = max(len(m) for _, m, _ in stats)
    rows = -(-len(series) // legend_columns)
    height = H + 20 * (rows - 1)
    pw, ph = W - LEFT - RIGHT, H - TOP - BOTTOM

    def x(u):
        return LEFT + pw * u / (n - 1)

    def y(v):
        return TOP + ph * (1 - (v - y0) / (y1 - y0))

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{height}" viewBox="0 0 {W} {height}" '
           'font-family="sans-serif" font-size="13">',
           f'<rect width="{W}" height="{height}" fill="white"/>',
           f'<text x="{W / 2}" y="22" text-anchor="middle" font-size="15">{title}</text>']
    tick = y0
    while tick <= y1 + 1e-9:
        out.append(f'<line x1="{LEFT}" x2="{W - RIGHT}" y1="{y(tick):.1f}" y2="{y(tick):.1f}" stroke="#ddd"/>')
        out.append(f'<text x="{LEFT - 6}" y="{y(tick) + 4:.1f}" text-anchor="end">{tick:.0f}</text>')
        tick += ystep
    for u in range(n):
        out.append(f'<text x="{x(u):.1f}" y="{TOP + ph + 18}" text-anchor="middle">{u}</text>')
    out.append(f'<rect x="{LEFT}" y="{TOP}" width="{pw}" height="{ph}" fill="none" stroke="#444"/>')
    out.append(f'<text x="{LEFT + pw / 2}" y="{TOP + ph + 38}" text-anchor="middle">gradient updates</text>')
    out.append(f'<text transform="translate(16 {TOP + ph / 2}) rotate(-90)" text-anchor="middle">{ylabel}</text>')
    for k, (sr, (cs, mean, std)) in enumerate(zip(series, stats)):
        c = sr["colour"]
        dash = f' stroke-dasharray="{sr["dash"]}"' if sr.get("dash") else ""
        for curve in cs:  # each seed, thin
            pts = " ".join(f"{x(u):.1f},{y(v):.1f}" for u, v in enumerate(curve))
            out.append(f'<polyline points="{pts}" fill="none" stroke="{c}" stroke-opacity="0.35" stroke-width="1"{dash}/>')
        dx = 4 * (k - (len(series) - 1) / 2)  # the series' bars side by side
        for u, (m, s) in enumerate(zip(mean, std)):
            if s > 0:
                out.append(f'<line x1="{x(u) + dx:.1f}" x2="{x(u) + dx:.1f}" y1="{y(m - s):.1f}" y2="{y(m + s):.1f}" '
                           f'stroke="{c}" stroke-width="1.5"/>')
        pts = " ".join(f"{x(u):.1f},{y(v):.1f}" for u, v in enumerate(mean))
        out.append(f'<polyline points="{pts}" fill="none" stroke="{c}" stroke-width="2.5"{dash}/>')
        out += [f'<circle cx="{x(u):.1f}" cy="{y(v):.1f}" r="3.5" fill="{c}"/>' for u, v in enumerate(mean)]
        if sr.get("paper") is not None:
            px, py = x(n - 1) - 10, y(sr["paper"])
            out.append(f'<path d="M{px - 6:.1f},{py:.1f} L{px:.1f},{py - 6:.1f} L{px + 6:.1f},{py:.1f} '
                       f'L{px:.1f},{py + 6:.1f} Z" fill="white" stroke="{c}" stroke-width="2"/>')
        row, col = divmod(k, legend_columns)
        lx, ly = LEFT + 10 + legend_width * col, H - 28 + 20 * row
        out.append(f'<line x1="{lx}" x2="{lx + 24}" y1="{ly}" y2="{ly}" stroke="{c}" stroke-width="2.5"{dash}/>')
        out.append(f'<text x="{lx + 30}" y="{ly + 4}">{sr["label"]}</text>')
    out.append(f'<text x="{LEFT + 10}" y="{height - 6}" fill="#666">{footnote}</text>')
    out.append("</svg>")
    return "\n".join(out) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="path prefix of the SVG files")
    ap.add_argument("dirs", nargs="+")
    a = ap.parse_args()
    curves, seeds = load_curves(a.dirs)
    for preset in sorted({p for p, _ in curves}, key=lambda p: list(TITLES).index(p) if p in TITLES else 99):
        path = f"{a.out}-figure2_{preset}.svg"
        with open(path, "w") as f:
            f.write(svg(preset, curves, seeds))
        print(path)


if __name__ == "__main__":
    main()
