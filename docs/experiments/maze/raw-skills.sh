#!/usr/bin/env bash
# The maze with each Table 2 run's skills as trained, not fine-tuned on the setting (`bench maze
# --raw`), under chance and the waypoint oracle: the same 50 episodes (evaluation seed 1) as the
# run's kept bench (docs/data/maze/table2/maze-sN.json, fine-tuned skills), so each episode is
# paired across the two. It says whether the meta-test's fine-tuning makes or mends the gap
# between MAML's and the pre-trained skills under chance. About 10 to 20 minutes of one core per
# run seed.
#   bash docs/experiments/maze/raw-skills.sh OUT_DIR [RUN_SEED...]    (default 1 2 3)
# Writes OUT_DIR/maze-raw-sN.json; a seed whose file exists is skipped.
# METAHRL_BIN names the binary when a long run must not see a rebuild (a copy in target/release).
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)
B=${METAHRL_BIN:-$repo/target/release/metahrl}
out=${1:?OUT_DIR}; shift
mkdir -p "$out"
seeds=("$@"); [ ${#seeds[@]} -gt 0 ] || seeds=(1 2 3)
for s in "${seeds[@]}"; do
  [ -s "$out/maze-raw-s$s.json" ] && continue
  $B bench maze --json --run "$repo/docs/data/maze/table2/s$s" --raw --arms random,waypoint-oracle \
    --episodes 50 --seed 1 --threads 1 > "$out/maze-raw-s$s.json.tmp"
  mv "$out/maze-raw-s$s.json.tmp" "$out/maze-raw-s$s.json"
done
