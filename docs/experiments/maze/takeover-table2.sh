#!/usr/bin/env bash
# Low friction's first corner (docs/results.md, "Low friction's first corner"): do skills that
# have learned to take over from a walking start turn there more often? The takeover option of
# "Options for the skills", now at Table 2's geometry and measured by the three oracles.
# The kept Table 2 run of seed 1 (docs/data/maze/table2/s1, the motors at ±25, 8 m cells): its
# skills of one initialisation trained 1M env steps more each by PPO on the training
# distribution, from reset starts (the control) or with half of the episodes starting where one
# of the other three frozen skills left the ant after 50-300 env steps (`--takeover-fraction
# 0.5`); then `bench maze` fine-tunes them on each setting by the job's meta-test rule, as Table
# 2's pipeline does, and runs the cell, waypoint and braking oracles on 50 episodes per setting
# (bench seed 1: episode i has the same seed in every arm, and in the kept `braking-s1.json`).
#   [SEED=N] bash docs/experiments/maze/takeover-table2.sh OUT_DIR [INIT ...]
# INIT: pretrained (default) and/or maml_second_order; SEED: the extra training's seed (default
# 21; the skills it starts from are the kept run's either way). A run directory holds one
# initialisation's four skills under the pre-trained name, so every arm's maze report reads
# `pretrained`; the arm's name says where its skills started. Writes OUT_DIR/<arm>-learn.json and
# OUT_DIR/<arm>-maze.json, arm = <init>-<reset|half> at seed 21 and <init>-<reset|half>-s<SEED>
# otherwise; an arm whose maze report exists is skipped.
# JOBS arms at once (default 2), one core each.
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)
B=${METAHRL_BIN:-$repo/target/release/metahrl}
out=${1:?OUT_DIR}; shift
mkdir -p "$out"; out=$(cd "$out" && pwd)
inits=("$@"); [ ${#inits[@]} -gt 0 ] || inits=(pretrained)
run=$repo/docs/data/maze/table2/s1
job=$repo/docs/experiments/maze/reproduce-torque25-cell8-stall.json

arm() { # INIT START FRACTION
  local name=$1-$2
  [ "$SEED" = 21 ] || name=$name-s$SEED
  [ -s "$out/$name-maze.json" ] && return 0
  "$B" bench learn --json --job "$job" --method ppo --all-skills --from-run "$run" --from-init "$1" \
    --ppo-env-steps 1000000 --seed "$SEED" --threads 1 --takeover-fraction "$3" --takeover-steps 50,300 \
    --run-out "$out/$name" > "$out/$name-learn.json" 2> "$out/$name-learn.log"
  "$B" bench maze --json --run "$out/$name" --inits pretrained \
    --arms cell-oracle,waypoint-oracle,braking-oracle --episodes 50 --threads 1 \
    > "$out/$name-maze.json.tmp" 2> "$out/$name-maze.log"
  mv "$out/$name-maze.json.tmp" "$out/$name-maze.json"
}
SEED=${SEED:-21}
export -f arm; export B out run job SEED
for init in "${inits[@]}"; do
  printf '%s reset 0\n%s half 0.5\n' "$init" "$init"
done | xargs -P "${JOBS:-2}" -L 1 bash -c 'arm "$@"' _
