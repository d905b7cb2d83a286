#!/usr/bin/env bash
# The master's entropy bonus over training seeds, on the four cells of the Table 2 job where
# chance finds the goal at most once in 50 (docs/results.md, "Table 2"): seed 2's MAML skills
# on low and asymmetric friction, seed 3's on low friction and difficult. Each master is
# trained by `bench master` from the kept fine-tuned skills of docs/data/maze/table2/sN, once as
# the job trains it (base) and once with ent_coef 0.01 (ent01), with training seed T, then
# evaluated by `bench maze --arms master` on the kept bench's 50 episodes (evaluation seed 1,
# the same for every arm, so arms are paired by episode). One core per master, the arms one
# after the other; run cells side by side as separate processes. About 9 to 15 minutes of a
# core per 120 updates of 4 episodes. Training seed 1 of seed 2's asymmetric friction is
# explore.sh's arm a under the same flags (its files, copied under these names).
#   bash docs/experiments/maze/explore-seeds.sh OUT_DIR RUN_SEED SETTING TRAIN_SEED...
# e.g. RUN_SEED 2, SETTING low_friction_torque25, TRAIN_SEED 1 2 3. Writes
# OUT_DIR/{master,maze}-sRUN_SEED-SETTING-ARM-tTRAIN_SEED.json; an arm whose maze file exists is
# skipped, so a stopped study resumes where it was.
# ARMS picks the arms, in order (default "base ent01"): base240 is base with twice the job's
# master updates (240), whose first 120 updates are base's own (the master's learning rate is
# constant and its seeds do not depend on the number of updates), so its curve says whether
# base's budget ended before the curve flattened.
# METAHRL_BIN names the binary when a long run must not see a rebuild (a copy in target/release).
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)
B=${METAHRL_BIN:-$repo/target/release/metahrl}
out=${1:?OUT_DIR}; s=${2:?RUN_SEED}; setting=${3:?SETTING}; shift 3
[ $# -gt 0 ] || { echo "expected at least one TRAIN_SEED" >&2; exit 2; }
run=$repo/docs/data/maze/table2/s$s
mkdir -p "$out"; cd "$out"
arm() { # NAME TRAIN_SEED BENCH-MASTER-FLAGS...
  local name=s$s-$setting-$1-t$2 t=$2; shift 2
  [ -s "maze-$name.json" ] && return 0
  $B bench master --json --run "$run" --settings "$setting" --inits maml_second_order --threads 1 \
    --seed "$t" --out "m-$name" "$@" > "master-$name.json.tmp"
  mv "master-$name.json.tmp" "master-$name.json"
  $B bench maze --json --run "m-$name" --settings "$setting" --inits maml_second_order --arms master \
    --episodes 50 --seed 1 --threads 1 > "maze-$name.json.tmp"
  mv "maze-$name.json.tmp" "maze-$name.json"
}
for t in "$@"; do
  for a in ${ARMS:-base ent01}; do
    case $a in
      base) arm base "$t" ;;
      ent01) arm ent01 "$t" --ppo '{"ent_coef": 0.01}' ;;
      base240) arm base240 "$t" --updates 240 ;;
      *) echo "unknown arm $a (base, ent01, base240)" >&2; exit 2 ;;
    esac
  done
done
