#!/usr/bin/env bash
# A choice that ends on a stall (docs/results.md, "A choice that ends on a stall"): at h = 800
# chance explores Maze 1's 8 m cells far better than at h = 200, but a long choice that runs into
# a wall stays there for the rest of its 16 s. With the maze's `skill_stall` rule a choice ends
# as soon as its skill has advanced less than P m along its own direction over the last W env
# steps, and the chooser decides again. Seed 41 of the torque limit (seed41.sh trains it; a t41
# directory in OUT_DIR is reused), 10,000-step episodes, the seeds of horizon.sh's arms, so each
# number here pairs with the one without the rule (docs/data/maze/horizon/).
#   bash docs/experiments/maze/stall.sh OUT_DIR [STAGE]
# STAGE: floor (chance and both oracles at h = 800 under two rules: W = 100 steps (2 s) with
# P = 0.5 m, and W = 50 with P = 0.25 m, the same least mean speed, 0.25 m/s); master (masters
# on the three settings at h = 800 under the first rule, 200 updates of 4 episodes, evaluated on
# 50 episodes); kl (the masters again with the skills' stabiliser, target_kl 0.02, the one
# change); seeds (the torque limit's other two seeds, 21 as options.sh trains it and
# 31, and their chance and oracles at h = 800 with and without the first rule); seed-masters
# (their masters as kl's, on the three settings). Floor and
# master when absent. The kept data ran floor and master side by side, then kl's low friction
# beside the seeds' training, the seeds' floors, kl's other two settings, and seed-masters.
# One core per command.
# METAHRL_REPO names the checkout when this file is run from a copy (a running script must not
# be edited).
set -euo pipefail
repo=${METAHRL_REPO:-$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)}
out=${1:?OUT_DIR}; stage=${2:-all}; mkdir -p "$out"; cd "$out"
B=$repo/target/release/metahrl
J=$repo/docs/experiments/maze/reproduce-torque25.json
S=asymmetric_friction_torque25,difficult_torque25,low_friction_torque25
rule() { # W P
  echo "{\"cell_size\": 8, \"skill_stall\": {\"window\": $1, \"min_progress_m\": $2}}"
}

# shellcheck source=seed41.sh
source "$repo/docs/experiments/maze/seed41.sh"
train_t41 "$B" "$J"

floor() { # W P
  $B bench maze --json --run t41 --maze "$(rule "$1" "$2")" --settings "$S" --inits pretrained --skill-horizon 800 \
    --arms random,cell-oracle,waypoint-oracle --episodes 50 --threads 1 > "floor8-h800-stall$1.json"
}
if [ "$stage" = all ] || [ "$stage" = floor ]; then
  floor 100 0.5 & floor 50 0.25 & wait
fi

master() { # TAG SETTING [UPDATES, default 200]
  $B bench master --json --run t41 --out "masters-$1" --maze "$(rule 100 0.5)" --settings "$2" --inits pretrained \
    --skill-horizon 800 --updates "${3:-200}" --episodes-per-update 4 --threads 1 > "master-$1.json"
  $B bench maze --json --run "masters-$1" --settings "$2" --inits pretrained --skill-horizon 800 \
    --arms master --episodes 50 --threads 1 > "master-$1-maze.json"
}
if [ "$stage" = all ] || [ "$stage" = master ]; then
  master asym-h800-stall100 asymmetric_friction_torque25 & master diff-h800-stall100 difficult_torque25 &
  master low-h800-stall100 low_friction_torque25 & wait
fi
kl() { # TAG SETTING
  $B bench master --json --run t41 --out "masters-$1-h800-stall100-kl02" --maze "$(rule 100 0.5)" --settings "$2" \
    --inits pretrained --skill-horizon 800 --updates 200 --episodes-per-update 4 --ppo '{"target_kl": 0.02}' \
    --threads 1 > "master-$1-h800-stall100-kl02.json"
  $B bench maze --json --run "masters-$1-h800-stall100-kl02" --settings "$2" --inits pretrained --skill-horizon 800 \
    --arms master --episodes 50 --threads 1 > "master-$1-h800-stall100-kl02-maze.json"
}
if [ "$stage" = kl ]; then
  # Low friction ran first, alone; asymmetric friction and difficult after it, side by side.
  kl low low_friction_torque25
  kl asym asymmetric_friction_torque25 & kl diff difficult_torque25 & wait
fi
seed_floor() { # SEED TAG MAZE
  $B bench maze --json --run "t$1" --maze "$3" --settings "$S" --inits pretrained --skill-horizon 800 \
    --arms random,cell-oracle,waypoint-oracle --episodes 50 --threads 1 > "floor8-h800$2-s$1.json"
}
if [ "$stage" = seeds ]; then
  # Seed 21 as options.sh trains its torque arm: all four skills in one command.
  [ -f t21/policies/skills/my__pretrained.safetensors ] ||
    $B bench learn --json --job "$J" --method ppo --all-skills --ppo-env-steps 3000000 --seed 21 --threads 1 \
      --run-out t21 > t21-learn.json &
  train_seed "$B" "$J" 31 & wait
  for s in 21 31; do
    seed_floor "$s" "" '{"cell_size": 8}' & seed_floor "$s" -stall100 "$(rule 100 0.5)" & wait
  done
fi
if [ "$stage" = seed-masters ]; then
  for s in 31 21; do
    for k in asym:asymmetric_friction_torque25 diff:difficult_torque25 low:low_friction_torque25; do
      t=s$s-${k%%:*}
      ( $B bench master --json --run "t$s" --out "masters-$t-h800-stall100-kl02" --maze "$(rule 100 0.5)" \
          --settings "${k#*:}" --inits pretrained --skill-horizon 800 --updates 200 --episodes-per-update 4 \
          --ppo '{"target_kl": 0.02}' --threads 1 > "master-$t-h800-stall100-kl02.json"
        $B bench maze --json --run "masters-$t-h800-stall100-kl02" --settings "${k#*:}" --inits pretrained \
          --skill-horizon 800 --arms master --episodes 50 --threads 1 > "master-$t-h800-stall100-kl02-maze.json" ) &
    done
  done
  wait
fi
