#!/usr/bin/env bash
# The master on sparse reward (docs/results.md, "The master on batches without reward"): seed 41
# of the torque limit (seed41.sh trains it; a t41 directory in OUT_DIR is reused), Maze 1 at
# 8 m cells, where both oracles pass on asymmetric friction and difficult.
#   bash docs/experiments/maze/master.sh OUT_DIR
# One core per command; the pairs run side by side. Reports land in OUT_DIR
# (docs/data/maze/master/).
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)
out=${1:?OUT_DIR}; mkdir -p "$out"; cd "$out"
B=$repo/target/release/metahrl
J=$repo/docs/experiments/maze/reproduce-torque25.json
M='{"cell_size": 8}'

# Seed 41's skills, as walls.sh trains them, unless t41/ has them already.
# shellcheck source=seed41.sh
source "$repo/docs/experiments/maze/seed41.sh"
train_t41 "$B" "$J"

# What chance finds: a skill drawn uniformly every h steps, beside both oracles, on 50 paired
# episodes per setting: the success an untrained master starts from.
S=asymmetric_friction_torque25,difficult_torque25,low_friction_torque25
$B bench maze --json --run t41 --maze "$M" --settings "$S" --inits pretrained \
  --arms random,cell-oracle,waypoint-oracle --episodes 50 --threads 1 > floor8.json

# The master's PPO on no reward (learner/tests/it/sparse.rs, a 4-way choice that never pays):
# stepping the policy on batch-normalised advantages, the entropy of the choice falls from 1.39
# to 0.32 in 100 updates, as it fell on difficult at 8 m (1.32 to 0.46, no goal found);
# advantages left in the reward's units (norm_adv none) 0.72, an entropy bonus of 0.01 0.40
# (Adam steps at full rate whatever the gradient's size), both 1.38; not stepping the policy
# on a batch without reward (policy_step_without_reward false) leaves it where it was.
master() { # TAG SETTING PPO_JSON [UPDATES, default 100]
  $B bench master --json --run t41 --out "masters-$1" --maze "$M" --settings "$2" --inits pretrained \
    --updates "${4:-100}" --episodes-per-update 4 --ppo "$3" --threads 1 > "master-$1.json"
  $B bench maze --json --run "masters-$1" --settings "$2" --inits pretrained --arms master --episodes 50 \
    --threads 1 > "master-$1-maze.json"
}
# (a) Both stabilisers of the toy (norm_adv none and ent_coef 0.01), stepping on every batch as
# the job's master_ppo did then, on the three settings.
P='{"norm_adv": "none", "ent_coef": 0.01, "policy_step_without_reward": true}'
master diff-none-ent difficult_torque25 "$P" &
master asym-none-ent asymmetric_friction_torque25 "$P" &
wait
master low-none-ent low_friction_torque25 "$P"
# (b) The new default, one change against the job's master_ppo of walls.sh: no policy step on a
# batch without reward.
P='{"policy_step_without_reward": false}'
master diff-skip difficult_torque25 "$P" &
master asym-skip asymmetric_friction_torque25 "$P" &
wait
master low-skip low_friction_torque25 "$P" &
# The job's master_ppo as walls.sh ran it on the other two settings (every batch steps the
# policy), on low friction.
master low-job low_friction_torque25 '{"policy_step_without_reward": true}' &
wait
# The budget from the curve: asymmetric friction under the new rule for 200 updates (its first
# 100 are those of asym-skip, bit for bit).
master asym-skip-200 asymmetric_friction_torque25 "$P" 200
