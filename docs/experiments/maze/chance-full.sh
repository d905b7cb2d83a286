#!/usr/bin/env bash
# Chance in Table 2's maze with the skills of the full motor range: `reproduce` seeds 1-3 (the
# motors at ±50; seed 1 is reproduce-s1-gated), their skills as trained (`--raw`), a skill
# drawn at random every h = 800 steps with the stall rule, Maze 1 at 8 m cells, 10,000-step
# episodes: Table 2's job's maze and h, without its halved motor range. The same 50 episodes
# (evaluation seed 1) as docs/data/maze/raw-skills/maze-raw-sN.json, the halved range's skills
# as trained under the same chance. Does chance's gap between MAML's and the pre-trained skills
# come with the halved range? A few minutes of one core per seed.
#   bash docs/experiments/maze/chance-full.sh OUT_DIR [RUN_SEED...]    (default 1 2 3, side by side)
# Writes OUT_DIR/chance-full-sN.json; a seed whose file exists is skipped. METAHRL_BIN names the
# binary when a long run must not see a rebuild.
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)
B=${METAHRL_BIN:-$repo/target/release/metahrl}
out=${1:?OUT_DIR}; shift
mkdir -p "$out"
seeds=("$@"); [ ${#seeds[@]} -gt 0 ] || seeds=(1 2 3)
maze='{"cell_size": 8, "skill_stall": {"window": 100, "min_progress_m": 0.5}}'
one() { # RUN_SEED
  local run=reproduce-s$1; [ "$1" = 1 ] && run=reproduce-s1-gated
  [ -s "$out/chance-full-s$1.json" ] && return 0
  $B bench maze --json --run "$repo/docs/data/$run/jobs/job-000001" --raw --arms random --maze "$maze" \
    --skill-horizon 800 --max-steps 10000 --episodes 50 --seed 1 --threads 1 > "$out/chance-full-s$1.json.tmp"
  mv "$out/chance-full-s$1.json.tmp" "$out/chance-full-s$1.json"
}
pids=()
for s in "${seeds[@]}"; do one "$s" & pids+=($!); done
for p in "${pids[@]}"; do wait "$p"; done
