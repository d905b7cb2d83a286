#!/usr/bin/env bash
# Walls and the skills (docs/results.md, "Walls stop the skills on a straight corridor"): the
# torque-limit arm's seed 41 (the best oracle of the options) is trained again, measured in a
# straight corridor and trained among walls. One core per command; run the pairs side by side.
#   bash docs/experiments/maze/walls.sh OUT_DIR
# Reports land in OUT_DIR (docs/data/maze/walls/).
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)
out=${1:?OUT_DIR}; mkdir -p "$out"; cd "$out"
B=$repo/target/release/metahrl
J=$repo/docs/experiments/maze/reproduce-torque25.json

# Seed 41 of the torque limit as a job directory, t41/.
# shellcheck source=seed41.sh
source "$repo/docs/experiments/maze/seed41.sh"
train_t41 "$B" "$J"

# A straight corridor of 12 free cells along +x, closed behind the start: the cell oracle
# chooses +x at every decision, so how far the ant gets in one skill episode (1000 steps) is
# what the walls leave of its walk. At 2, 4 and 8 m cells, and seed 2's reproduce skills at 2 m.
G='["1 1 1 1 1 1 1 1 1 1 1 1 1 1", "1 r 0 0 0 0 0 0 0 0 0 0 0 g", "1 1 1 1 1 1 1 1 1 1 1 1 1 1"]'
straight() { # RUN CELL_SIZE
  $B bench maze --json --run "$1" --inits pretrained --arms cell-oracle --episodes 20 --max-steps 1000 --threads 1 \
    --maze "{\"layout\": {\"grid\": $G}, \"cell_size\": $2}"
}
for c in 2 4 8; do straight t41 "$c" > "torque25-s41-straight$c.json"; done
straight "$repo/docs/data/reproduce-s2" 2 > reproduce-s2-straight2.json

# Among walls: 1M more env steps per skill from seed 41's, half the episodes after another
# frozen skill's 50-300-step prefix, every episode (and prefix) in a 6-cell corridor of 2 m
# cells along the skill; the control the same on the open floor.
# shellcheck disable=SC2054 # 50,300 is one argument, the prefix's range
common=(bench learn --json --job "$J" --method ppo --all-skills --from-run t41 --from-init pretrained
  --ppo-env-steps 1000000 --seed 21 --threads 1 --takeover-fraction 0.5 --takeover-steps 50,300)
$B "${common[@]}" --corridor-cells 6 --corridor-cell-size 2 --run-out corridor > corridor-learn.json &
$B "${common[@]}" --run-out open > open-learn.json &
wait
for arm in corridor open; do
  (
    straight "$arm" 2 > "$arm-straight2.json"
    for c in 2 4; do
      $B bench maze --json --run "$arm" --inits pretrained --arms cell-oracle,waypoint-oracle --episodes 20 \
        --threads 1 --maze "{\"cell_size\": $c}" > "$arm-cell$c.json"
    done
  ) &
done
wait

# The master where an oracle passes: seed 41's skills, Maze 1 at 8 m cells, asymmetric
# friction and difficult, 100 updates of 4 episodes, then evaluated beside both oracles on 50
# paired episodes. The master's PPO as it was then: every batch stepped the policy (master.sh
# measures the default that replaced it).
for s in asym:asymmetric_friction_torque25 diff:difficult_torque25; do
  tag=${s%%:*}; setting=${s#*:}; dir=masters8; [ "$tag" = asym ] || dir=masters8-$tag
  $B bench master --json --run t41 --out "$dir" --maze '{"cell_size": 8}' --settings "$setting" \
    --inits pretrained --updates 100 --episodes-per-update 4 --threads 1 \
    --ppo '{"policy_step_without_reward": true}' > "master8-$tag.json"
  $B bench maze --json --run "$dir" --settings "$setting" --inits pretrained --episodes 50 \
    --threads 1 > "master8-$tag-maze.json"
done
