#!/usr/bin/env bash
# The master's exploration and the skill horizon h (docs/results.md, "Exploration and the skill
# horizon"): seed 41 of the torque limit (seed41.sh trains it; a t41 directory in OUT_DIR is
# reused), Maze 1 at 8 m cells, 10,000-step episodes. At h = 200 chance finds the goal in 3, 0
# and 2 of 50 episodes (master.sh, floor8.json), too rarely on difficult and low friction for a
# master to learn from. A longer decision moves the ant further per choice: a random walk over
# the path needs about (path / step)^2 choices, so doubling h halves the choices it has but
# quarters the choices it needs.
#   bash docs/experiments/maze/horizon.sh OUT_DIR [STAGE]
# STAGE: floor (chance and both oracles at each h); master (masters on difficult and low
# friction at MASTER_H, the h the floor chose); more (asymmetric friction at MASTER_H, and
# difficult for 200 updates, whose first 100 are the master stage's bit for bit); budget
# (asymmetric and low friction for 200 updates); transfer and long (below). Floor and master
# when absent. The kept data ran floor, master (MASTER_H=800), more, budget, transfer and long,
# in that order. One core per command; pairs run side by side. Reports land in OUT_DIR
# (docs/data/maze/horizon/). METAHRL_REPO names the checkout when this file is run from a copy
# (a running script must not be edited).
set -euo pipefail
repo=${METAHRL_REPO:-$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)}
out=${1:?OUT_DIR}; stage=${2:-all}; mkdir -p "$out"; cd "$out"
B=$repo/target/release/metahrl
J=$repo/docs/experiments/maze/reproduce-torque25.json
M='{"cell_size": 8}'
S=asymmetric_friction_torque25,difficult_torque25,low_friction_torque25

# shellcheck source=seed41.sh
source "$repo/docs/experiments/maze/seed41.sh"
train_t41 "$B" "$J"

# Chance beside both oracles, 50 paired episodes per setting, at each h (h = 200 is
# master.sh's floor8.json, the same seeds).
floor() { # H
  $B bench maze --json --run t41 --maze "$M" --settings "$S" --inits pretrained --skill-horizon "$1" \
    --arms random,cell-oracle,waypoint-oracle --episodes 50 --threads 1 > "floor8-h$1.json"
}
if [ "$stage" = all ] || [ "$stage" = floor ]; then
  floor 400 & floor 800 & wait
fi

# Masters under the job's master_ppo (no policy step on a batch without reward), 100 updates of
# 4 episodes, at the h given, evaluated on 50 episodes (the seeds of the floor's arms at that h).
master() { # TAG SETTING H [UPDATES, default 100]
  $B bench master --json --run t41 --out "masters-$1" --maze "$M" --settings "$2" --inits pretrained \
    --skill-horizon "$3" --updates "${4:-100}" --episodes-per-update 4 --threads 1 > "master-$1.json"
  $B bench maze --json --run "masters-$1" --settings "$2" --inits pretrained --skill-horizon "$3" \
    --arms master --episodes 50 --threads 1 > "master-$1-maze.json"
}
if [ "$stage" = all ] || [ "$stage" = master ]; then
  H=${MASTER_H:?MASTER_H: the h the floor chose}
  master "diff-h$H" difficult_torque25 "$H" & master "low-h$H" low_friction_torque25 "$H" & wait
fi
if [ "$stage" = more ]; then
  H=${MASTER_H:?MASTER_H: the h the floor chose}
  master "asym-h$H" asymmetric_friction_torque25 "$H" & master "diff-h$H-200" difficult_torque25 "$H" 200 & wait
fi
if [ "$stage" = budget ]; then
  H=${MASTER_H:?MASTER_H: the h the floor chose}
  master "asym-h$H-200" asymmetric_friction_torque25 "$H" 200 & master "low-h$H-200" low_friction_torque25 "$H" 200 & wait
fi
# The 200-update masters of h = 800, evaluated choosing every 200 and every 400 steps on the
# same 50 episodes: does a master trained at one h choose well at another?
if [ "$stage" = transfer ]; then
  for k in asym:asymmetric_friction_torque25 diff:difficult_torque25 low:low_friction_torque25; do
    for h in 200 400; do
      $B bench maze --json --run "masters-${k%%:*}-h800-200" --settings "${k#*:}" --inits pretrained \
        --skill-horizon "$h" --arms master --episodes 50 --threads 1 > "eval-h$h-master-${k%%:*}-h800-200.json"
    done
  done
fi
# Low friction's master at h = 800 for 400 updates (the first 200 are budget's bit for bit):
# does its half success hold at an entropy of 0.08, or decay?
if [ "$stage" = long ]; then
  master low-h800-400 low_friction_torque25 800 400
fi
