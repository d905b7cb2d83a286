#!/usr/bin/env python3
"""Figure 2 for the adaptation study's closest pair, beside the paper's rule.

Usage: python3 scripts/adaptation_figure2_svg.py [--out docs/img/adaptation] [DIR]

DIR (default docs/data/adaptation/metatest) holds `bench adapt` reports: the presets' files
(`preset-P-INIT-sS-ARM.json`, four updates: the points after 0 and 4) and the figure's
(`figure2-P-INIT-sS-ARM-uU.json`, the point after U = 1, 2, 3 updates of the same adaptation:
the seeds of update u's episodes do not depend on how many follow). The closest pair is the
kl-k2 meta-training's MAML adapted by the KL rule at K = 10; beside it the same initialisation
under the paper's rule (vanilla, 0.01, K = 2), and the same seed's pre-trained baseline under
both. Writes `<out>-figure2_<preset>.svg` and prints each curve's mean over seeds.
"""

import argparse
import json
import os
import statistics
import sys

# The drawing and the presets' titles are the reproduction's Figure 2's (this directory).
from figure2_svg import TITLES, draw

SEEDS = (1, 2, 3)
# (init as the files name it, meta-test arm, label, colour, dash)
SERIES = (
    ("metatrain-kl-k2", "kl-k10", "MAML (kl-k2), KL rule, K = 10", "#1f77b4", None),
    ("metatrain-kl-k2", "paper", "MAML (kl-k2), the paper's rule", "#1f77b4", "6 4"),
    ("pretrained", "kl-k10", "pre-trained, KL rule, K = 10", "#d62728", None),
    ("pretrained", "paper", "pre-trained, the paper's rule", "#d62728", "6 4"),
)


def row(path):
    with open(path) as f:
        rows = json.load(f)["rows"]
    if len(rows) != 1:
        sys.exit(f"{path}: expected one row, got {len(rows)}")
    return rows[0]


def curve(d, preset, init, arm, seed):
    """Mean return over the 10 adaptations after 0..4 updates."""
    four = row(os.path.join(d, f"preset-{preset}-{init}-s{seed}-{arm}.json"))
    points = [four["return_before"]]
    for u in (1, 2, 3):
        r = row(os.path.join(d, f"figure2-{preset}-{init}-s{seed}-{arm}-u{u}.json"))
        # The same evaluation episodes before any update: a prefix of the same adaptation.
        if abs(r["return_before"] - four["return_before"]) > 1e-9 * max(1.0, abs(four["return_before"])):
            sys.exit(f"{preset} {init} s{seed} {arm} u{u}: its return before the updates differs from the preset file's")
        points.append(r["return_after"])
    points.append(four["return_after"])
    return points


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="docs/img/adaptation", help="path prefix of the SVG files")
    ap.add_argument("dir", nargs="?", default="docs/data/adaptation/metatest")
    a = ap.parse_args()
    print("| preset | curve | after 0 | 1 | 2 | 3 | 4 updates | gain (mean of seeds) |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for preset in TITLES:
        series = []
        for init, arm, label, colour, dash in SERIES:
            cs = [curve(a.dir, preset, init, arm, s) for s in SEEDS]
            series.append({"curves": cs, "colour": colour, "label": label, "dash": dash})
            mean = [statistics.mean(c[u] for c in cs) for u in range(5)]
            print(f"| {preset} | {label} | " + " | ".join(f"{v:.0f}" for v in mean) + f" | {mean[-1] - mean[0]:+.0f} |")
        path = f"{a.out}-figure2_{preset}.svg"
        with open(path, "w") as f:
            f.write(draw(f"Figure 2, the study's closest arm: {TITLES[preset]} (+x, seeds 1-3)", series,
                         "return (+x, 10 adaptations x 4 episodes)",
                         "thick: mean over seeds ± std; thin: each seed; dashed: the paper's rule",
                         legend_columns=2, legend_width=270))
        print(path, file=sys.stderr)


if __name__ == "__main__":
    main()
