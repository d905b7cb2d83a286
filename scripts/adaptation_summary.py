#!/usr/bin/env python3
"""The adaptation study's meta-test axis, from the files of docs/experiments/adaptation/metatest.sh.

    python3 scripts/adaptation_summary.py DIR [--json OUT]     tables (markdown) and summary.json
    python3 scripts/adaptation_summary.py --choose DIR INIT K  "LR KL_TARGET" for the presets stage

DIR holds `search-INIT-vanilla-kK.json` (bench adapt at several step sizes on the training
distribution), `search-INIT-klT-kK.json` (the KL-normalised rule at target T) and
`preset-PRESET-INIT-sSEED-ARM.json` (the four updates on a Table 1 preset). INIT is `maml`
(`reproduce`'s MAML), `pretrained`, `no_inner` or `metatrain-TRAIN` (MAML meta-trained by the
arm TRAIN of docs/experiments/adaptation/metatrain.sh, beside the same seeds' pre-trained
baseline and ablation). The choice of a step size is the one with the largest mean gain on the
training distribution; the test presets never enter it.

A gain is `after - before` of the mean return over a preset's 10 independent adaptations, each
evaluated before and after on the same episode seeds; its standard error is over those 10. Over
seeds: the mean of the seeds' gains and its standard error from their spread (std / sqrt(n)).
"""
import argparse
import glob
import json
import math
import os
import re
import sys

PRESETS = ["low_friction_big_torso", "asymmetric_ankles", "asymmetric_friction_big_torso"]
TEST_ARMS = ["paper", "vanilla-k2", "vanilla-k10", "vanilla-k20", "kl-k2", "kl-k10", "kl-k20"]
# The meta-training all these policies come from: `reproduce`'s MAML (the paper's vanilla inner
# step at alpha 0.1, K = 2 episodes per task).
TRAINING = "vanilla-k2"


def load(path):
    with open(path) as f:
        return json.loads(f.readline())


def choose(d, init, k):
    """The vanilla step size and the KL target with the largest training-distribution gain."""
    rows = load(os.path.join(d, f"search-{init}-vanilla-k{k}.json"))["rows"]
    lr = max(rows, key=lambda r: r["return_gain"])["lr"]
    best = None
    for path in glob.glob(os.path.join(d, f"search-{init}-kl*-k{k}.json")):
        m = re.search(r"-kl([0-9.]+)-k\d+\.json$", path)
        gain = load(path)["rows"][0]["return_gain"]
        if best is None or gain > best[1]:
            best = (m.group(1), gain)
    if best is None:
        sys.exit(f"no search-{init}-kl*-k{k}.json in {d}")
    return lr, best[0]


def mean_se(xs):
    n = len(xs)
    if n == 0:
        return float("nan"), float("nan")
    m = sum(xs) / n
    if n < 2:
        return m, float("nan")
    var = sum((x - m) ** 2 for x in xs) / (n - 1)
    return m, math.sqrt(var / n)


def preset_rows(d):
    """{(preset, init, seed, arm): the file's one row}."""
    out = {}
    for path in glob.glob(os.path.join(d, "preset-*.json")):
        name = os.path.basename(path)[len("preset-"):-len(".json")]
        m = re.match(r"(.+)-(maml|pretrained|no_inner|metatrain-[a-z0-9-]+)-s(\d+)-(.+)$", name)
        if not m:
            continue
        preset, init, seed, arm = m.group(1), m.group(2), int(m.group(3)), m.group(4)
        j = load(path)
        row = dict(j["rows"][0])
        row["inner_rule"] = j["inner_rule"]
        row["k"] = j["k"]
        out[(preset, init, seed, arm)] = row
    return out


def per_seed(cells):
    """{seed: [gain, its standard error]} of one initialisation's (seed, row) cells."""
    return {str(s): [r["return_gain"], r["return_gain_se"]] for s, r in cells}


def side(init, cells):
    """One initialisation's figures of a (test arm, preset) row, over its seeds."""
    g, g_se = mean_se([r["return_gain"] for _, r in cells])
    return {
        f"{init}_return_before": mean_se([r["return_before"] for _, r in cells])[0],
        f"{init}_gain": g,
        f"{init}_gain_se": g_se,
        f"{init}_gain_per_seed": per_seed(cells),
        f"{init}_step_kl": mean_se([r["step_kl"] for _, r in cells])[0],
        f"{init}_step_lr": mean_se([r["step_lr"] for _, r in cells])[0],
    }


def summary(d):
    rows = preset_rows(d)
    arms = {}
    # `reproduce`'s MAML first, then each meta-training arm's, each beside the same baselines.
    trained = ["maml"] + sorted({i for (_, i, _, _) in rows if i.startswith("metatrain-")})
    for maml, arm in ((m, a) for m in trained for a in TEST_ARMS):
        # A meta-training arm keeps its `metatrain-` prefix: `metatrain-vanilla-k2` is TRAINING's
        # rule by another trainer, and must not take `reproduce`'s rows' name.
        training = TRAINING if maml == "maml" else maml
        presets = {}
        for p in PRESETS:
            by = {init: sorted((s, r) for (pp, i, s, a), r in rows.items() if pp == p and i == init and a == arm)
                  for init in (maml, "pretrained", "no_inner")}
            by["maml"] = by.pop(maml)
            if not by["maml"]:
                continue
            pre = dict(by["pretrained"])

            def pays(s, r):
                # The target's per-seed test: 10% of the return, beyond two of its standard
                # errors, and more than the pre-trained baseline's gain under the same meta-test.
                beyond = r["return_gain"] > 2 * r["return_gain_se"]
                tenth = r["return_gain"] >= 0.1 * r["return_before"]
                ahead = s in pre and r["return_gain"] > pre[s]["return_gain"]
                return beyond and tenth and ahead

            presets[p] = {
                **side("maml", by["maml"]),
                **side("pretrained", by["pretrained"]),
                "no_inner_gain_per_seed": per_seed(by["no_inner"]),
                "seeds_maml_gain_beyond_2se": sum(r["return_gain"] > 2 * r["return_gain_se"] for _, r in by["maml"]),
                "seeds_maml_pays": sum(pays(s, r) for s, r in by["maml"]),
            }
            rule = by["maml"][0][1]
            presets[p]["inner_rule"] = rule["inner_rule"]
            presets[p]["k"] = rule["k"]
            presets[p]["lr"] = rule["lr"]
        if presets:
            seeds = max(len(v["maml_gain_per_seed"]) for v in presets.values())
            arms[f"train:{training}/test:{arm}"] = {"seeds": seeds, "presets": presets}
    return {"source": "docs/experiments/adaptation/metatest.sh", "arms": arms}


def fmt(x, se=None):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return ""
    return f"{x:+.0f} ± {se:.0f}" if se is not None and not math.isnan(se) else f"{x:+.0f}"


def tables(s):
    """One table per meta-training, `reproduce`'s (the paper's rule, TRAINING) first."""
    trainings = sorted({a.split("/test:")[0] for a in s["arms"]}, key=lambda t: (t != f"train:{TRAINING}", t))
    for t in trainings:
        if t != f"train:{TRAINING}":
            print(f"\nMAML meta-trained by the arm `{t[len('train:metatrain-'):]}` of docs/experiments/adaptation/metatrain.sh:\n")
        table({a: v for a, v in s["arms"].items() if a.startswith(t + "/")})


def table(arms):
    print("| meta-test arm | preset | MAML before | MAML gain (mean of seeds ± SE) | per seed (± SE) | "
          "seeds > 2 SE | seeds that pay | pre-trained gain | per seed | no inner step | MAML step KL | pre-trained step KL | "
          "MAML step size |")
    print("| --- | --- | ---: | ---: | --- | ---: | ---: | ---: | --- | --- | ---: | ---: | --- |")
    for arm, a in arms.items():
        for p, v in a["presets"].items():
            per = " / ".join(fmt(g, e) for g, e in v["maml_gain_per_seed"].values())
            pper = " / ".join(fmt(g, e) for g, e in v["pretrained_gain_per_seed"].values())
            ni = " / ".join(fmt(g, e) for g, e in v["no_inner_gain_per_seed"].values())
            rule = v["inner_rule"]
            size = f"KL {rule['kl_target']}" if rule.get("rule") == "kl_normalized" else f"lr {v['lr']}"
            print(f"| {arm.split('/test:')[1]} | {p} | {v['maml_return_before']:.0f} | "
                  f"{fmt(v['maml_gain'], v['maml_gain_se'])} | {per} | {v['seeds_maml_gain_beyond_2se']} | "
                  f"{v['seeds_maml_pays']} | {fmt(v['pretrained_gain'], v['pretrained_gain_se'])} | {pper} | {ni} | "
                  f"{v['maml_step_kl']:.4f} | {v['pretrained_step_kl']:.4f} | {size} |")


def search_table(d):
    print("| init | K | rule | step size | gain on the training distribution (± SE) | step KL |")
    print("| --- | ---: | --- | --- | ---: | ---: |")
    for init in ("maml", "pretrained"):
        for k in (2, 10, 20):
            path = os.path.join(d, f"search-{init}-vanilla-k{k}.json")
            if os.path.exists(path):
                for r in load(path)["rows"]:
                    print(f"| {init} | {k} | vanilla | lr {r['lr']} | {fmt(r['return_gain'], r['return_gain_se'])} | "
                          f"{r['step_kl']:.4f} |")
            for path in sorted(glob.glob(os.path.join(d, f"search-{init}-kl*-k{k}.json")),
                               key=lambda p: float(re.search(r"-kl([0-9.]+)-", p).group(1))):
                t = re.search(r"-kl([0-9.]+)-", path).group(1)
                r = load(path)["rows"][0]
                print(f"| {init} | {k} | kl_normalized | KL {t} | {fmt(r['return_gain'], r['return_gain_se'])} | "
                      f"{r['step_kl']:.4f} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--choose", nargs=3, metavar=("DIR", "INIT", "K"))
    ap.add_argument("dir", nargs="?")
    ap.add_argument("--json", help="write summary.json here")
    a = ap.parse_args()
    if a.choose:
        lr, t = choose(a.choose[0], a.choose[1], a.choose[2])
        print(lr, t)
        return
    if not a.dir:
        ap.error("DIR or --choose")
    search_table(a.dir)
    print()
    s = summary(a.dir)
    tables(s)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(s, f, indent=1, sort_keys=True)
            f.write("\n")


if __name__ == "__main__":
    main()
