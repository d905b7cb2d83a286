#!/usr/bin/env python3
"""Table 2 under the measured changes, from docs/experiments/maze/table2.sh's kept data.

Usage: python3 scripts/table2_summary.py docs/data/maze/table2

Reads each seed's s<N>/jobs/*/results.json (the pipeline's own evaluation of its masters) and
maze-s<N>.json (`metahrl bench maze` on the same run: chance, both oracles and the masters again,
50 paired episodes per arm) and prints Markdown: the success of each setting and initialisation
per seed and over the seeds, with the steps of the successful episodes, the arms of the bench
beside it, and the masters' training curves by tenths (metrics.csv.gz). Standard library only.
"""

import csv
import glob
import gzip
import json
import os
import re
import statistics
import sys
from collections import defaultdict

SETTINGS = ["low_friction", "asymmetric_friction", "difficult"]
INITS = ["maml_second_order", "pretrained"]
PAPER = {  # success, steps mean ± std: (MAML, pre-trained), the paper's Table 2
    "low_friction": ((0.81, 1412, 562), (0.65, 1931, 892)),
    "asymmetric_friction": ((0.73, 2049, 847), (0.59, 3215, 1460)),
    "difficult": ((0.61, 2611, 1567), (0.32, 5201, 2872)),
}
ARMS = ["random", "cell-oracle", "waypoint-oracle", "master"]


def paper_setting(name):
    return max((s for s in SETTINGS if name == s or name.startswith(s + "_")), key=len)


def init_name(init):
    return "pretrained" if init == "pretrained" else "maml_" + init["maml"]


def load(root):
    seeds = {}
    for d in sorted(glob.glob(os.path.join(root, "s*"))):
        m = re.fullmatch(r"s(\d+)", os.path.basename(d))
        results = glob.glob(os.path.join(d, "jobs", "*", "results.json"))
        if not m or not results:
            continue
        seed = int(m.group(1))
        with open(results[0]) as f:
            res = json.load(f)
        t2 = {}
        for row in res["results"]["table2"]:
            # A built-in preset is its name; an inline configuration carries its own.
            name = row["setting"] if isinstance(row["setting"], str) else row["setting"]["name"]
            t2[(paper_setting(name), init_name(row["init"]))] = row
        bench = {}
        path = os.path.join(root, f"maze-s{seed}.json")
        if os.path.exists(path):
            with open(path) as f:
                arms = json.load(f)["arms"]
            for arm, per_setting in arms.items():
                for setting, per_init in per_setting.items():
                    for init, cell in per_init.items():
                        bench[(arm, paper_setting(setting), init)] = cell
        metrics = os.path.join(os.path.dirname(results[0]), "metrics.csv.gz")
        curves = defaultdict(lambda: defaultdict(dict))
        if os.path.exists(metrics):
            with gzip.open(metrics, "rt") as f:
                for r in csv.DictReader(f):
                    if r["stage"] == "master":
                        curves[r["unit"]][r["metric"]][int(r["iteration"])] = float(r["value"])
        seeds[seed] = (res, t2, bench, curves)
    return seeds


def count(row):
    return f"{row['successes']}/{row['episodes']}"


def steps(row):
    if not row["successes"]:
        return "-"
    if row["successes"] == 1:
        return f"{row['steps_mean']:,.0f}"
    return f"{row['steps_mean']:,.0f} ± {row['steps_std']:,.0f}"


def main(root):
    seeds = load(root)
    if not seeds:
        sys.exit(f"{root}: no s<N>/jobs/*/results.json")
    print(f"Seeds: {sorted(seeds)}; results digests: "
          + ", ".join(f"`{r['results_digest'][:12]}`" for r, *_ in seeds.values()))
    print()
    print("### The pipeline's evaluation (successes of 50 episodes; steps of the successful ones, mean ± std)")
    print()
    print("| Setting | seed | MAML 2nd order | steps | Pre-trained | steps |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for s in SETTINGS:
        tot = {i: [0, 0] for i in INITS}
        for seed, (_, t2, _, _) in sorted(seeds.items()):
            cells = []
            for i in INITS:
                row = t2[(s, i)]
                tot[i][0] += row["successes"]
                tot[i][1] += row["episodes"]
                cells += [count(row), steps(row)]
            print(f"| {s} | {seed} | {' | '.join(cells)} |")
        (pm, pms, pmd), (pp, pps, ppd) = PAPER[s]
        allc = [f"**{tot[i][0]}/{tot[i][1]} ({tot[i][0] / tot[i][1]:.2f})**" for i in INITS]
        print(f"| {s} | all | {allc[0]} | | {allc[1]} | |")
        print(f"| {s} | paper | {pm:.2f} | {pms:,} ± {pmd:,} | {pp:.2f} | {pps:,} ± {ppd:,} |")
    print()
    print("### The maze apart from the master (`bench maze --run`, 50 paired episodes per cell: successes, "
          "MAML / pre-trained)")
    print()
    print("| Setting | seed | " + " | ".join(ARMS) + " |")
    print("| --- | ---: | " + " | ".join("---" for _ in ARMS) + " |")
    for s in SETTINGS:
        for seed, (_, _, bench, _) in sorted(seeds.items()):
            if not bench:
                continue
            cells = []
            for a in ARMS:
                got = [bench.get((a, s, i)) for i in INITS]
                cells.append(" / ".join(f"{round(c['success_fraction'] * c['episodes'])}" if c else "-" for c in got))
            print(f"| {s} | {seed} | {' | '.join(cells)} |")
    print()
    print("### The masters' training (success rate of each tenth's episodes; approx_kl, clip fraction and "
          "entropy of the last tenth)")
    print()
    print("| Setting | init | seed | tenths 1..10 | approx_kl | clip | entropy |")
    print("| --- | --- | ---: | --- | ---: | ---: | ---: |")
    for s in SETTINGS:
        for i in INITS:
            for seed, (_, _, _, curves) in sorted(seeds.items()):
                unit = next((u for u in curves if u.startswith(f"master/{s}") and u.endswith("/" + i)), None)
                if unit is None:
                    continue
                m = curves[unit]
                n = max(m["charts/success_rate"])
                w = max(1, n // 10)

                def tenth(metric, a):
                    vals = [m[metric][k] for k in range(a, min(a + w, n + 1)) if k in m[metric]]
                    return statistics.mean(vals)

                tenths = " ".join(f"{tenth('charts/success_rate', a):.2f}" for a in range(1, n + 1, w))
                last = n - w + 1
                print(f"| {s} | {i} | {seed} | {tenths} | {tenth('losses/approx_kl', last):.3f} | "
                      f"{tenth('losses/clip_frac', last):.2f} | {tenth('losses/entropy', last):.2f} |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs/data/maze/table2")
