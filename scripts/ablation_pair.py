#!/usr/bin/env python3
"""A paired ablation against its base run, preset by preset.

Usage: python3 scripts/ablation_pair.py BASE_DIR ABLATION_DIR

Both runs must share their job seed, so that their units share seeds: `reproduce-s1-gated` and
`reproduce-no-inner-s1`, for example. For each Table 1 preset prints the 4-skill mean of MAML
(second order) before any update -> after the last, in the base run and in the ablation, the
base run's pre-trained baseline, and the ablation minus the base after the updates with its
standard error over the evaluation episodes (skills matched, so only the spread within each
skill counts). It also says whether the two runs' pre-trained cells are bit-identical, as
shared unit seeds make them. Only the standard library.
"""

import math
import sys

# Loading and names are results_summary's (this directory).
from results_summary import init_name, load

MAML = "maml_second_order"


def cells(run_dir):
    results, _ = load(run_dir)
    return {(c["preset"], c["skill"], init_name(c["init"])): c for c in results["results"]["table1"]}


def main(base_dir, ablation_dir):
    base, abl = cells(base_dir), cells(ablation_dir)
    presets = sorted({p for p, _, _ in abl}, key=[p for p, _, _ in abl].index)
    skills = sorted({s for _, s, _ in abl}, key=[s for _, s, _ in abl].index)
    same = all(base[(p, s, "pretrained")] == abl[(p, s, "pretrained")] for p in presets for s in skills)
    print(f"pre-trained cells bit-identical in both runs: {same}\n")
    print("| Preset | MAML (base) | MAML (ablation) | Pre-trained (base) | ablation minus base |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for p in presets:
        def mean(run, init, point):
            return sum(run[(p, s, init)]["reward_after_update"][point] for s in skills) / len(skills)

        def curve(run, init):
            return f"{mean(run, init, 0):.0f} -> **{mean(run, init, -1):.0f}**"

        se = math.sqrt(sum((run[(p, s, MAML)]["std"] ** 2) / run[(p, s, MAML)]["episodes"]
                           for run in (base, abl) for s in skills)) / len(skills)
        diff = mean(abl, MAML, -1) - mean(base, MAML, -1)
        print(f"| {p} | {curve(base, MAML)} | {curve(abl, MAML)} | {curve(base, 'pretrained')} | {diff:+.0f} ± {se:.0f} |")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
