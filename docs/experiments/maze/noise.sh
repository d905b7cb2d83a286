#!/usr/bin/env bash
# Is MAML's poorer exploration of the maze its skills' smaller action noise? The kept Table 2
# runs' skills act with a Gaussian std of 0.535 (MAML, 12 skills of 3 seeds, 0.524-0.559) and
# 0.705 (pre-trained, 0.647-0.753), fine-tuned or not (scripts/policy_spread.py). Chance (a
# random skill every h, `bench maze --arms random`) on each seed's own fine-tuned skills of
# docs/data/maze/table2/sN, both initialisations, with every skill's std set to 0.53 and to
# 0.70 (`--skill-action-std`), 50 episodes per cell with the kept bench's episode seeds
# (evaluation seed 1), so each cell is paired with the kept maze-sN.json's as-trained cell.
# Seed 1 also runs as trained, which must equal the kept file's random arm (the control).
#   bash docs/experiments/maze/noise.sh OUT_DIR [SEED...]     (default seeds 1 2 3)
# Writes OUT_DIR/noise-sN-stdX.json (and OUT_DIR/noise-s1-trained.json); a file that exists is
# skipped. About 1.5 to 3 minutes per file on 2 cores. METAHRL_BIN names the binary when a
# long run must not see a rebuild.
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)
B=${METAHRL_BIN:-$repo/target/release/metahrl}
out=${1:?OUT_DIR}; shift
mkdir -p "$out"
one() { # SEED NAME FLAGS...
  local s=$1 name=$2; shift 2
  local f=$out/noise-s$s-$name.json
  [ -s "$f" ] && return 0
  $B bench maze --json --run "$repo/docs/data/maze/table2/s$s" --arms random --episodes 50 --seed 1 "$@" > "$f.tmp"
  mv "$f.tmp" "$f"
}
seeds=("$@"); [ ${#seeds[@]} -gt 0 ] || seeds=(1 2 3)
for s in "${seeds[@]}"; do
  [ "$s" = 1 ] && one 1 trained
  one "$s" std0.53 --skill-action-std 0.53
  one "$s" std0.70 --skill-action-std 0.70
done
