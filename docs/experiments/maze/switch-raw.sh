#!/usr/bin/env bash
# Is the worse takeover of MAML's skills MAML's, or the halved torque's? Each skill as trained
# (--raw: no meta-test fine-tuning) runs h = 800 steps, then another skill takes over for 200
# (`bench switch`, the open floor, 20 episodes per pair of skills, each Table 2 setting), for
#   full-sN     `reproduce` seeds 1-3 at the full motor range (MAML and the pre-trained baseline),
#   noinner-s1  the no-inner-step ablation's seed 1 (MAML's meta-training without the inner
#               step), read on reproduce-s1-gated's job, whose Table 2 settings it lacks,
#   t25-sN      the Table 2 job's seeds 1-3 at the halved range (ctrl_range 25).
#   bash docs/experiments/maze/switch-raw.sh OUT_DIR [NAME...]
# Writes OUT_DIR/NAME.json, one bench report each (all eight by default; a report that exists
# is skipped); then `python3 scripts/maze_summary.py --takeover full-s1=OUT_DIR/full-s1.json ...`.
# METAHRL_BIN names the binary when a long run must not see a rebuild.
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)
B=${METAHRL_BIN:-$repo/target/release/metahrl}
out=${1:?OUT_DIR}; shift
mkdir -p "$out"
d=$repo/docs/data
names=("$@")
[ ${#names[@]} -gt 0 ] || names=(full-s1 full-s2 full-s3 noinner-s1 t25-s1 t25-s2 t25-s3)
for name in "${names[@]}"; do
  [ -s "$out/$name.json" ] && continue
  inits=()
  case $name in
    full-s1) run=$d/reproduce-s1-gated/jobs/job-000001 ;;
    full-s2 | full-s3) run=$d/reproduce-${name#full-}/jobs/job-000001 ;;
    noinner-s1)
      # The ablation's job has no Table 2 settings: its skills under reproduce's job (the same
      # settings, reward and motor range), as the MAML initialisation they stand in for.
      run=$out/noinner-run
      mkdir -p "$run/policies/skills"
      cp "$d/reproduce-s1-gated/jobs/job-000001/results.json" "$run/"
      cp "$d"/reproduce-no-inner-s1/jobs/job-000001/policies/skills/*__maml_second_order.safetensors "$run/policies/skills/"
      inits=(--inits maml_second_order) ;;
    t25-s1 | t25-s2 | t25-s3) run=$d/maze/table2/${name#t25-} ;;
    *) echo "unknown report $name" >&2; exit 2 ;;
  esac
  $B bench switch --json --run "$run" "${inits[@]}" --raw --before 800 --after 200 --episodes 20 --threads 1 \
    > "$out/$name.json.tmp"
  mv "$out/$name.json.tmp" "$out/$name.json"
done
