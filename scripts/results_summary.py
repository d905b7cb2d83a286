#!/usr/bin/env python3
"""Summarise several `metahrl run` artifact directories (one per seed) for docs/results.md.

Usage: python3 scripts/results_summary.py artifacts/quick-s1 artifacts/quick-s2 ...

Reads each directory's jobs/<id>/results.json and metrics.csv or metrics.csv.gz (written by the run, or by
`metahrl report --artifacts DIR` for runs made before those files existed) and prints Markdown:
Table 1 across seeds (pooled per seed with MAML's lead and its standard error, per skill with the
count of cells MAML leads), the skills' velocities on the training distribution and after
meta-test (walk-training.jsonl, walk.jsonl), Figure 2 data and gains, first- vs second-order MAML
(reward and meta-training wall time), Table 2 across seeds (and all seeds' episodes together), the
adaptation check (return before vs after MAML's inner step) and the episode length while the
skills train (do they stay up?). scripts/figure2_svg.py draws Figure 2 from the same files.
Only the standard library: the numbers must regenerate on a bare machine.
"""

import csv
import glob
import gzip
import json
import os
import statistics
import sys
from collections import defaultdict

PAPER_T1 = {  # (pre-trained mean, std, MAML mean, std), the paper's Table 1
    "low_friction_big_torso": (654.45, 489.51, 1562.55, 55.35),
    "asymmetric_ankles": (285.43, 459.85, 1205.53, 165.51),
    "asymmetric_friction_big_torso": (568.51, 462.51, 1644.79, 151.35),
}
PAPER_T2 = {  # (success MAML, pre-trained), the paper's Table 2
    "low_friction": (0.81, 0.65),
    "asymmetric_friction": (0.73, 0.59),
    "difficult": (0.61, 0.32),
}
INITS = ["maml_second_order", "maml_first_order", "pretrained"]
HEADS = {"maml_second_order": "MAML 2nd order", "maml_first_order": "MAML 1st order", "pretrained": "Pre-trained"}


def init_name(init):
    if init == "pretrained":
        return "pretrained"
    return "maml_" + init["maml"]


def load(artifacts):
    paths = sorted(glob.glob(os.path.join(artifacts, "jobs", "*", "results.json")))
    if not paths:
        sys.exit(f"{artifacts}: no jobs/*/results.json (run `metahrl report --artifacts {artifacts}`)")
    job_dir = os.path.dirname(paths[-1])
    with open(paths[-1]) as f:
        results = json.load(f)
    # Kept runs store their metrics gzipped; a fresh run writes them plain.
    plain = os.path.join(job_dir, "metrics.csv")
    opener = (lambda: open(plain)) if os.path.exists(plain) else (lambda: gzip.open(plain + ".gz", "rt"))
    with opener() as f:
        metrics = list(csv.DictReader(f))
    # Jobs with inline configurations (the torque limit's `*_torque25`) name each row's preset by
    # its configuration; the tables pair it with the paper's preset it varies.
    for table, key, paper in (("table1", "preset", PAPER_T1), ("table2", "setting", PAPER_T2)):
        for row in results["results"][table]:
            row[key] = paper_preset(row[key], paper)
    return results, metrics


def paper_preset(preset, paper):
    """The paper's preset a row's preset is or varies: `low_friction_torque25` is `low_friction`."""
    name = preset["name"] if isinstance(preset, dict) else preset
    matches = [p for p in paper if name == p or name.startswith(p + "_")]
    return max(matches, key=len) if matches else name


def preset_spec(name):
    """The spec of a built-in preset, for results.json files written before they held theirs."""
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "presets", f"{name}.json")
    if not os.path.exists(path):
        sys.exit(f"results.json of job {name!r} has no spec and there is no {path}")
    with open(path) as f:
        return json.load(f)


def spread(values, digits=1):
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{statistics.mean(values):.{digits}f} ± {statistics.stdev(values):.{digits}f}"


def main(dirs):
    runs = [load(d) for d in dirs]
    seeds = [r["seed"] for r, _ in runs]
    print(f"Seeds: {seeds}; results digests: " + ", ".join(f"`{r['results_digest'][:12]}`" for r, _ in runs))
    print()

    # Table 1: per seed, the mean over skills of each skill's 50-episode mean; then across seeds.
    t1 = defaultdict(list)  # (preset, init) -> [per-seed value]
    curves = defaultdict(list)  # (preset, init) -> [per-seed, per-skill curves]
    for res, _ in runs:
        per = defaultdict(list)
        for row in res["results"]["table1"]:
            key = (row["preset"], init_name(row["init"]))
            per[key].append(row["mean"])
            curves[key].append(row["reward_after_update"])
        for key, v in per.items():
            t1[key].append(statistics.mean(v))
    presets = sorted({p for p, _ in t1}, key=list(PAPER_T1).index)
    # Only the initialisations these runs trained (a job may leave out a MAML variant).
    inits = [i for i in INITS if any(k[1] == i for k in t1)]
    head = " | ".join(HEADS[i] for i in inits)
    rule = " | ".join("---:" for _ in inits)
    print("### Table 1 (reward after the meta-test updates; mean over the 4 skills, then mean ± std over seeds)")
    print()
    print(f"| Preset | {head} | Paper MAML | Paper pre-trained |")
    print(f"| --- | {rule} | ---: | ---: |")
    for p in presets:
        pp = PAPER_T1[p]
        cells = [spread(t1.get((p, i), [])) for i in inits]
        print(f"| {p} | {' | '.join(cells)} | {pp[2]:.0f} ± {pp[3]:.0f} | {pp[0]:.0f} ± {pp[1]:.0f} |")
    print()
    # Table 1 as the paper gives it: mean ± std over every evaluation episode of the preset
    # (the 4 skills' episodes pooled), per seed; then MAML's lead over the pre-trained baseline
    # per seed, so the ordering can be read with its spread.
    pooled = {}  # (seed, preset, init) -> (mean, std, episodes)
    for res, _ in runs:
        per = defaultdict(list)
        for row in res["results"]["table1"]:
            per[(row["preset"], init_name(row["init"]))].append(row)
        for (p, i), rows in per.items():
            n = sum(r["episodes"] for r in rows)
            m = sum(r["mean"] * r["episodes"] for r in rows) / n
            var = sum(r["episodes"] * (r["std"] ** 2 + (r["mean"] - m) ** 2) for r in rows) / n
            pooled[(res["seed"], p, i)] = (m, var ** 0.5, n)
    print("### Table 1, pooled (mean ± std over all evaluation episodes of the preset, each seed)")
    print()
    print(f"| Preset | seed | {head} | MAML minus pre-trained (± standard error) |")
    print(f"| --- | ---: | {rule} | ---: |")
    leads = defaultdict(list)
    for p in presets:
        for sd in seeds:
            cells = []
            for i in inits:
                v = pooled.get((sd, p, i))
                cells.append(f"{v[0]:.0f} ± {v[1]:.0f} ({v[2]})" if v else "-")
            a, b = pooled.get((sd, p, "maml_second_order")), pooled.get((sd, p, "pretrained"))
            lead = a[0] - b[0] if a and b else None
            cell = "-"
            if lead is not None:
                leads[p].append(lead)
                # The standard error of a difference of two independent means.
                cell = f"{lead:+.0f} ± {(a[1] ** 2 / a[2] + b[1] ** 2 / b[2]) ** 0.5:.0f}"
            print(f"| {p} | {sd} | {' | '.join(cells)} | {cell} |")
    print()
    if leads:
        print("MAML (second order) minus pre-trained, per preset: " + "; ".join(
            f"{p}: {spread(v)} over {len(v)} seed(s), MAML ahead in {sum(x > 0 for x in v)}" for p, v in leads.items()))
        print()

    print("### Table 1 per skill (50-episode mean after the updates; mean ± std over seeds)")
    print()
    per_skill = defaultdict(list)
    for res, _ in runs:
        for row in res["results"]["table1"]:
            per_skill[(row["preset"], row["skill"], init_name(row["init"]))].append(row["mean"])
    skills = sorted({k[1] for k in per_skill}, key=["+x", "-x", "+y", "-y"].index)
    print(f"| Preset | Skill | {head} |")
    print(f"| --- | --- | {rule} |")
    for p in presets:
        for sk in skills:
            print(f"| {p} | {sk} | {' | '.join(spread(per_skill.get((p, sk, i), [])) for i in inits)} |")
    print()
    # Skill by skill and seed by seed (the seeds' lists are in run order for every key).
    cells = [(a, b) for (p, sk, i), a_list in per_skill.items() if i == "maml_second_order"
             for a, b in zip(a_list, per_skill.get((p, sk, "pretrained"), []))]
    if cells:
        print(f"MAML (second order) ahead of pre-trained in {sum(a > b for a, b in cells)} of {len(cells)} "
              "(preset, skill, seed) cells")
        print()

    # How the skills walk on the training distribution (the skill gate's condition): the 20 episodes of
    # `metahrl episodes --walk` (walk-training.jsonl) and, for runs with the skill gate, each
    # training's check (results.json's skill_gate).
    print("### Skills on the training distribution (m/s along the skill's direction / across it, per seed)")
    print()
    print(f"| Skill | seed | {' | '.join(f'{HEADS[i]}: walk; gate checks' for i in inits)} |")
    print(f"| --- | ---: | {' | '.join('---' for _ in inits)} |")
    short = {"+x": "px", "-x": "mx", "+y": "py", "-y": "my"}
    for sk in skills:
        for d, (res, _) in zip(dirs, runs):
            walked = {}
            for path in glob.glob(os.path.join(d, "jobs", "*", "walk-training.jsonl")):
                with open(path) as f:
                    for line in f:
                        w = json.loads(line)
                        name = os.path.basename(w["policy"]).removesuffix(".safetensors")
                        walked[name] = w["walk"]
            cells = []
            for i in inits:
                w = walked.get(f"{short[sk]}__{i}")
                cell = f"{w['forward_velocity_m_s']:.2f} / {w['perp_velocity_m_s']:.2f}" if w else "-"
                checks = [g for g in res.get("skill_gate", []) if g["unit"] == f"skills/{sk}/{i}"]
                if checks:
                    cell += "; " + ", ".join(
                        f"{g['forward_velocity_m_s']:.2f}{'' if g['passed'] else ' (retrained)'}" for g in checks)
                else:
                    cell += "; no gate"
                cells.append(cell)
            print(f"| {sk} | {res['seed']} | {' | '.join(cells)} |")
    print()

    # How the skills walk after meta-test (scripts/walk_sweep.py writes walk.jsonl).
    walks = defaultdict(list)  # (preset, skill, init) -> [(along, across)]
    for d in dirs:
        for path in glob.glob(os.path.join(d, "jobs", "*", "walk.jsonl")):
            with open(path) as f:
                for line in f:
                    w = json.loads(line)
                    walks[(w["preset"], w["skill"], w["init"])].append(
                        (w["walk"]["forward_velocity_m_s"], w["walk"]["perp_velocity_m_s"]))
    if walks:
        n_walk = len({d for d in dirs if glob.glob(os.path.join(d, "jobs", "*", "walk.jsonl"))})
        print(f"### Velocity after meta-test (m/s along the skill's direction / across it, mean over {n_walk} seed(s); "
              "the slowest seed's along in brackets; scripts/walk_sweep.py)")
        print()
        print(f"| Preset | Skill | {head} |")
        print(f"| --- | --- | {rule} |")
        for p in presets:
            for sk in skills:
                cells = []
                for i in inits:
                    v = walks.get((p, sk, i))
                    # The slowest seed shows whether the skill walks in every seed, not only on average.
                    cells.append(f"{statistics.mean(x[0] for x in v):.2f} / {statistics.mean(x[1] for x in v):.2f}"
                                 f" ({min(x[0] for x in v):.2f})" if v else "-")
                print(f"| {p} | {sk} | {' | '.join(cells)} |")
        print()
        pairs = [(a[0], b[0]) for (p, sk, i), v in walks.items() if i == "maml_second_order"
                 for a, b in zip(v, walks.get((p, sk, "pretrained"), []))]
        if pairs:
            print(f"MAML (second order) faster than pre-trained in {sum(a > b for a, b in pairs)} of {len(pairs)} "
                  f"(preset, skill, seed) cells; slowest along: MAML {min(a for a, _ in pairs):.2f}, "
                  f"pre-trained {min(b for _, b in pairs):.2f} m/s")
            print()

    print("### Figure 2 data (mean reward after 0..k updates; mean over skills and seeds)")
    print()
    print("| Preset | Initialisation | after 0, 1, 2, ... updates |")
    print("| --- | --- | --- |")
    for p in presets:
        for i in inits:
            cs = curves.get((p, i))
            if not cs:
                continue
            mean_curve = [statistics.mean(c[u] for c in cs) for u in range(len(cs[0]))]
            print(f"| {p} | {i} | {', '.join(f'{v:.1f}' for v in mean_curve)} |")
    print()

    # What the updates add, seed by seed: the 4-skill mean after the last update minus before
    # any, with its standard error. The same skills sit at both points, so only the episodes'
    # spread within a skill counts (each point has its own 50 episodes per skill; the rows
    # keep the final point's std, used for both).
    print("### Figure 2: after the last update minus before any (4-skill mean ± standard error, per seed)")
    print()
    print(f"| Preset | seed | {head} |")
    print(f"| --- | ---: | {rule} |")
    gains = defaultdict(list)  # (preset, init) -> [per-seed gain]
    for p in presets:
        for res, _ in runs:
            cells = []
            for i in inits:
                rows = [r for r in res["results"]["table1"] if r["preset"] == p and init_name(r["init"]) == i]
                if not rows:
                    cells.append("-")
                    continue
                delta = statistics.mean(r["reward_after_update"][-1] - r["reward_after_update"][0] for r in rows)
                se = (sum(2 * r["std"] ** 2 / r["episodes"] for r in rows)) ** 0.5 / len(rows)
                gains[(p, i)].append(delta)
                cells.append(f"{delta:+.0f} ± {se:.0f}")
            print(f"| {p} | {res['seed']} | {' | '.join(cells)} |")
    print()
    # The paper's Figure 2 claim is that MAML gains more from the updates than the baseline:
    # the difference of the two gains, seed by seed, with its spread across seeds.
    both = [p for p in presets if gains.get((p, "maml_second_order")) and gains.get((p, "pretrained"))]
    if both:
        parts = []
        for p in both:
            maml, pre = gains[(p, "maml_second_order")], gains[(p, "pretrained")]
            diff = [a - b for a, b in zip(maml, pre)]
            parts.append(f"{p}: MAML {spread(maml, 0)}, pre-trained {spread(pre, 0)}, difference {spread(diff, 0)}, "
                         f"MAML gains more in {sum(d > 0 for d in diff)} of {len(diff)} seed(s)")
        print("Gain over seeds (mean ± std), and MAML's gain minus the pre-trained one: " + "; ".join(parts))
        print()

    # Meta-training wall time per variant: skills units, summed over the four skills.
    print("### Skill-training wall time (s, sum over the 4 skills; mean ± std over seeds)")
    print()
    print("| Initialisation | wall time (s) | seeds with unit timings |")
    print("| --- | ---: | ---: |")
    for i in inits:
        per_seed = []
        for res, _ in runs:
            s = [u["wall_s"] for u in res["unit_wall_s"] if u["unit"].startswith("skills/") and u["unit"].endswith(i)]
            if s:
                per_seed.append(sum(s))
        print(f"| {i} | {spread(per_seed)} | {len(per_seed)} |")
    print()

    print("### Table 2 (success fraction; mean ± std over seeds; episodes per seed in brackets)")
    print()
    t2 = defaultdict(list)
    episodes = {}
    for res, _ in runs:
        for row in res["results"]["table2"]:
            key = (row["setting"], init_name(row["init"]))
            t2[key].append(row["success_fraction"])
            episodes[key] = row["episodes"]
    if not t2:
        print("(no master stage in these runs)")
        print()
    else:
        print(f"| Setting | {head} | Paper MAML | Paper pre-trained |")
        print(f"| --- | {rule} | ---: | ---: |")
    for s in PAPER_T2 if t2 else []:
        cells = []
        for i in inits:
            v = t2.get((s, i))
            cells.append(f"{spread(v, 2)} ({episodes[(s, i)]})" if v else "-")
        print(f"| {s} | {' | '.join(cells)} | {PAPER_T2[s][0]:.2f} | {PAPER_T2[s][1]:.2f} |")
    print()
    t2_leads = {s: [a - b for a, b in zip(t2[(s, "maml_second_order")], t2[(s, "pretrained")])]
                for s in PAPER_T2 if t2.get((s, "maml_second_order")) and t2.get((s, "pretrained"))}
    if t2_leads:
        print("MAML (second order) minus pre-trained success fraction, per setting: " + "; ".join(
            f"{s}: {spread(v, 2)} over {len(v)} seed(s), MAML ahead in {sum(x > 0 for x in v)}, level in "
            f"{sum(x == 0 for x in v)}" for s, v in t2_leads.items()))
        print()
    if t2:
        print("### Table 2 per seed (successes / episodes; env steps of the successful episodes, mean ± std)")
        print()
        print(f"| Setting | seed | {head} |")
        print(f"| --- | ---: | {rule} |")
        for s in PAPER_T2:
            for res, _ in runs:
                rows = {init_name(r["init"]): r for r in res["results"]["table2"] if r["setting"] == s}
                cells = []
                for i in inits:
                    r = rows.get(i)
                    if not r:
                        cells.append("-")
                        continue
                    steps = f"; {r['steps_mean']:.0f} ± {r['steps_std']:.0f} steps" if r["successes"] else ""
                    cells.append(f"{r['successes']}/{r['episodes']}{steps}")
                print(f"| {s} | {res['seed']} | {' | '.join(cells)} |")
            # All seeds' evaluation episodes together: the success count a reader can weigh.
            tot = {i: [0, 0] for i in inits}
            for res, _ in runs:
                for r in res["results"]["table2"]:
                    if r["setting"] == s and init_name(r["init"]) in tot:
                        tot[init_name(r["init"])][0] += r["successes"]
                        tot[init_name(r["init"])][1] += r["episodes"]
            print(f"| {s} | all | {' | '.join(f'{k}/{n}' if n else '-' for k, n in tot.values())} |")
        print()

    # Does MAML's inner step help? Pre- vs post-adaptation return, first and last 5 iterations.
    print("### Adaptation check: mean episode return before and after MAML's inner step (mean over skills and seeds)")
    print()
    print("| Variant | iterations | before adaptation | after adaptation |")
    print("| --- | --- | ---: | ---: |")
    for variant in [i for i in inits if i != "pretrained"]:
        for label, pick in (("first 5", lambda its: its[:5]), ("last 5", lambda its: its[-5:])):
            pre, post = [], []
            for _, metrics in runs:
                by_unit = defaultdict(dict)
                for m in metrics:
                    if m["stage"] == "skills" and m["unit"].endswith(variant):
                        by_unit[m["unit"]].setdefault(int(m["iteration"]), {})[m["metric"]] = float(m["value"])
                for its in by_unit.values():
                    for it in pick(sorted(its)):
                        row = its[it]
                        if "charts/pre_adaptation_return" in row and "charts/episodic_return" in row:
                            pre.append(row["charts/pre_adaptation_return"])
                            post.append(row["charts/episodic_return"])
            if pre:
                print(f"| {variant} | {label} | {statistics.mean(pre):.1f} | {statistics.mean(post):.1f} |")
    print()

    # Do the skills stay up? Mean episode length (transitions per episode) and return while
    # they train, first and last tenth of each unit's iterations.
    print("### Episode length while the skills train (env steps per episode; mean over skills and seeds)")
    print()
    print("| Initialisation | first tenth: length | return | last tenth: length | return |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for init in inits:
        cols = defaultdict(list)
        for results, metrics in runs:
            spec = results.get("spec") or preset_spec(results["name"])
            b = spec["budget"]
            if init == "pretrained":
                episodes = b["pretrain_episodes_per_update"]
            else:
                episodes = b["meta_batch"] * (b["k"] * b["inner_steps"] + b["k_prime"])
            by_unit = defaultdict(dict)
            for m in metrics:
                if m["stage"] == "skills" and m["unit"].endswith(init):
                    by_unit[m["unit"]].setdefault(int(m["iteration"]), {})[m["metric"]] = float(m["value"])
            for its in by_unit.values():
                order = sorted(its)
                tenth = max(1, len(order) // 10)
                for label, part in (("first", order[:tenth]), ("last", order[-tenth:])):
                    rows = [its[i] for i in part if "charts/samples" in its[i]]
                    cols[label + "_len"].append(statistics.mean(r["charts/samples"] for r in rows) / episodes)
                    cols[label + "_ret"].append(statistics.mean(r["charts/episodic_return"] for r in rows))
        if cols:
            cells = [f"{statistics.mean(cols[k]):.1f}" for k in ("first_len", "first_ret", "last_len", "last_ret")]
            print(f"| {init} | {' | '.join(cells)} |")
    print()


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
