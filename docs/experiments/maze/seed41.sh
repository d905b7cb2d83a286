# shellcheck shell=bash
# Sourced by walls.sh and master.sh, not run: train_t41 B J writes seed 41 of the torque limit
# (job file J, binary B), as in options.sh and bit-identical to its kept learn reports, as a job
# directory t41/ in the current directory, unless t41/ already holds all four skills. Its
# results.json comes from a run-out of a few steps (the job as resolved). Two cores, two skills
# at a time.
train_t41() {
  local B=$1 J=$2
  [ -f t41/policies/skills/my__pretrained.safetensors ] && return 0
  mkdir -p t41/policies/skills
  "$B" bench learn --json --job "$J" --method ppo --all-skills --ppo-env-steps 100 --eval-episodes 1 --threads 1 \
    --run-out spec-only > /dev/null
  cp spec-only/results.json t41/
  one() { # FILE SKILL
    "$B" bench learn --json --job "$J" --method ppo --skill "$2" --ppo-env-steps 3000000 --seed 41 --threads 1 \
      --policy-out "s41-$1" > "s41-$1-learn.json"
    cp "s41-$1-ppo.safetensors" "t41/policies/skills/$1__pretrained.safetensors"
  }
  (one px +x; one py +y) & (one mx -x; one my -y) & wait
}
