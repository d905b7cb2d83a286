#!/usr/bin/env bash
# The skill options of docs/results.md ("Options for the skills"), measured apart from the master:
# each arm trains the four skills by PPO (bench learn --all-skills --run-out), then bench switch and
# bench maze read the arm's directory. One core per command; run arms side by side.
#   bash docs/experiments/maze/options.sh OUT_DIR
# Reports land in OUT_DIR as <arm>-{learn,switch,cell2,cell4,cell8}.json (docs/data/maze/options/).
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)
out=${1:?OUT_DIR}; mkdir -p "$out"; cd "$out"
B=$repo/target/release/metahrl

benches() { # ARM [CELL_SIZES...]: switch, then the maze under both oracles at each cell size
  local arm=$1; shift
  $B bench switch --json --run "$arm" --inits pretrained --episodes 20 --threads 1 > "$arm-switch.json"
  for c in "$@"; do
    $B bench maze --json --run "$arm" --inits pretrained --arms cell-oracle,waypoint-oracle --episodes 20 \
      --threads 1 --maze "{\"cell_size\": $c}" > "$arm-cell$c.json"
  done
}

# From scratch, reproduce's pre-trained budget (3M env steps per skill), seed 21: the control,
# the torque limit halved, the drift weight of the authors' code.
for arm in control:$repo/presets/reproduce.json torque25:$repo/docs/experiments/maze/reproduce-torque25.json \
           drift3:$repo/docs/experiments/maze/reproduce-drift3.json; do
  $B bench learn --json --job "${arm#*:}" --method ppo --all-skills --ppo-env-steps 3000000 --seed 21 \
    --threads 1 --run-out "${arm%%:*}" > "${arm%%:*}-learn.json" &
done
wait
# Drift weight 3 left +x and +y standing still (return about 0); as reproduce's skill gate does,
# they are trained again with new seeds until they walk (+x: 22; +y: 22 stood still again, 23).
for s in px:+x:22 py:+y:22 py:+y:23; do
  IFS=: read -r file skill seed <<< "$s"
  $B bench learn --json --job "$repo/docs/experiments/maze/reproduce-drift3.json" --method ppo --skill "$skill" \
    --ppo-env-steps 3000000 --seed "$seed" --threads 1 --policy-out "drift3-$file-s$seed" > "drift3-$file-s$seed-learn.json"
done
cp drift3-px-s22-ppo.safetensors drift3/policies/skills/px__pretrained.safetensors
cp drift3-py-s23-ppo.safetensors drift3/policies/skills/py__pretrained.safetensors
benches control 2 4 8 & benches torque25 2 4 8 & benches drift3 2 4 & wait

# Takeover starts: seed 2's pre-trained skills (docs/data/reproduce-s2) trained 1M more env steps per
# skill, from reset starts (the control) or with half the episodes starting where one of the
# other three frozen skills left the ant after 50-300 steps.
for arm in takeover-reset:0 takeover-half:0.5; do
  $B bench learn --json --job reproduce --method ppo --all-skills --from-run "$repo/docs/data/reproduce-s2" \
    --from-init pretrained --ppo-env-steps 1000000 --seed 21 --threads 1 --takeover-fraction "${arm#*:}" \
    --takeover-steps 50,300 --run-out "${arm%%:*}" > "${arm%%:*}-learn.json" &
done
wait
benches takeover-reset 2 4 & benches takeover-half 2 4 & wait

# Second seeds (31) of the two leads. Drift weight 3: all four skills, only to count the
# trainings that stand still. Torque limit: the four skills as separate runs (two at a time),
# gathered into a job directory, then the maze at 8 and 4 m.
$B bench learn --json --job "$repo/docs/experiments/maze/reproduce-drift3.json" --method ppo --all-skills \
  --ppo-env-steps 3000000 --seed 31 --threads 1 --run-out drift3-s31 > drift3-s31-learn.json
mkdir -p torque25-s31/policies/skills && cp torque25/results.json torque25-s31/
for s in px:+x mx:-x py:+y my:-y; do
  $B bench learn --json --job "$repo/docs/experiments/maze/reproduce-torque25.json" --method ppo --skill "${s#*:}" \
    --ppo-env-steps 3000000 --seed 31 --threads 1 --policy-out "torque25-s31-${s%%:*}" > "torque25-s31-${s%%:*}-learn.json"
  cp "torque25-s31-${s%%:*}-ppo.safetensors" "torque25-s31/policies/skills/${s%%:*}__pretrained.safetensors"
done
for c in 8 4; do
  $B bench maze --json --run torque25-s31 --inits pretrained --arms cell-oracle,waypoint-oracle --episodes 20 \
    --threads 1 --maze "{\"cell_size\": $c}" > "torque25-s31-cell$c.json"
done
# The torque limit's third seed (41): as seed 31 with 31 replaced by 41.
