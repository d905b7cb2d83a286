#!/usr/bin/env bash
# The master's exploration where chance rarely finds the goal (docs/results.md, "Table 2"):
# seed 2's MAML skills of the Table 2 job (docs/data/maze/table2/s2, fine-tuned for asymmetric
# friction; chance finds the goal with them once in 50, the waypoint oracle in 48), masters
# trained by `bench master` under one change each against the job's own master, then evaluated
# by `bench maze` on the same 50 episodes as the kept bench (seed 1). One core per master, two
# side by side; about 11 minutes of a core per 120 updates of 4 episodes.
#   bash docs/experiments/maze/explore.sh OUT_DIR [a|b]
# a: the job's master (base) and an entropy bonus of 0.01 (ent_coef, CleanRL's default for a
#    discrete choice); b: 8 episodes per update for the same 120 updates (twice the env steps)
#    and the job's master for 240 updates (the same env steps as 8 x 120).
# METAHRL_BIN names the binary when a long run must not see a rebuild (a copy in target/release).
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)
B=${METAHRL_BIN:-$repo/target/release/metahrl}
run=$repo/docs/data/maze/table2/s2
out=${1:?OUT_DIR}; mkdir -p "$out"; cd "$out"
arm() { # NAME SETTING BENCH-MASTER-FLAGS...
  local name=$1 setting=$2; shift 2
  $B bench master --json --run "$run" --settings "$setting" --inits maml_second_order --threads 1 \
    --out "m-$name" "$@" > "master-$name.json"
  $B bench maze --json --run "m-$name" --settings "$setting" --inits maml_second_order --arms master \
    --episodes 50 --threads 1 > "maze-$name.json"
}
A=asymmetric_friction_torque25
case ${2:-a} in
  a) arm asym-base $A & arm asym-ent01 $A --ppo '{"ent_coef": 0.01}' & wait ;;
  b) arm asym-eps8 $A --episodes-per-update 8 & arm asym-base240 $A --updates 240 & wait ;;
  *) echo "expected a or b, got $2" >&2; exit 2 ;;
esac
