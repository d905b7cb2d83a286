#!/usr/bin/env bash
# Table 2 under the measured changes (docs/results.md, "Table 2"): the whole pipeline,
# reproduce-torque25-cell8-stall.json (both initialisations, Maze 1 at 8 m cells, h = 800 with
# the stall rule, the master's KL stop, 120 master updates), one seed per call, then the maze
# apart from the master on that run's own fine-tuned skills: chance (a random skill every h),
# both oracles and the run's masters, 50 paired episodes per setting and initialisation.
#   bash docs/experiments/maze/table2.sh OUT_DIR SEED [long]
# Writes OUT_DIR/s$SEED/ (the run's data directory, run.log, wall.txt) and
# OUT_DIR/maze-s$SEED.json (the bench). `long` (after the run): low friction's masters again on
# the run's fine-tuned skills for twice the job's updates (240), one core each side by side,
# evaluated on 50 episodes: does a curve still rising at 120 updates pay in evaluation? (`long`
# names the halved range's setting, low_friction_torque25: it is for the default job only.) Each kept
# seed's wall.txt says what shared its 2 cores.
# METAHRL_TABLE2_JOB names another job file for the run (e.g. reproduce-torque25-cell8-stall-m240.json,
# the same job with 240 master updates), METAHRL_TABLE2_ARMS the bench's arms (default all four;
# `master` where the run's skills are a kept run's, whose other arms are already measured). METAHRL_REPO names the checkout when this file is run
# from a copy (a running script must not be edited).
set -euo pipefail
repo=${METAHRL_REPO:-$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)}
# The job file as an absolute path: it is read after the cd below.
J=$(realpath "${METAHRL_TABLE2_JOB:-$repo/docs/experiments/maze/reproduce-torque25-cell8-stall.json}")
out=${1:?OUT_DIR}; seed=${2:?SEED}; mkdir -p "$out/s$seed"; cd "$out"
B=$repo/target/release/metahrl

long() { # INIT
  $B bench master --json --run "s$seed/data" --settings low_friction_torque25 --inits "$1" --updates 240 --threads 1 \
    --out "long-s$seed-$1" > "master-s$seed-low_friction-$1-240.json"
  $B bench maze --json --run "long-s$seed-$1" --settings low_friction_torque25 --inits "$1" --arms master \
    --episodes 50 --threads 1 > "master-s$seed-low_friction-$1-240-maze.json"
}
if [ "${3:-}" = long ]; then
  long maml_second_order & long pretrained & wait
  exit
fi

start=$(date +%s)
$B run --job "$J" --seed "$seed" --data-dir "s$seed/data" > "s$seed/run.log" 2>&1
echo "$(( $(date +%s) - start )) s wall, $(nproc) cores" > "s$seed/wall.txt"
$B bench maze --json --run "s$seed/data" --arms "${METAHRL_TABLE2_ARMS:-random,cell-oracle,waypoint-oracle,master}" \
  --episodes 50 > "maze-s$seed.json"
