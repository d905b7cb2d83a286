# shellcheck shell=bash
# Sourced by walls.sh, master.sh, horizon.sh and stall.sh, not run: train_t41 B J writes seed 41
# of the torque limit (job file J, binary B), as in options.sh and bit-identical to its kept
# learn reports, as a job directory t41/ in the current directory, unless t41/ already holds all
# four skills; train_seed B J SEED does the same for another seed, in tSEED/ (seeds 21 and 31 are
# options.sh's other two). Its results.json comes from a run-out of a few steps (the job as
# resolved). Two cores, two skills at a time.
train_seed() {
  local B=$1 J=$2 S=$3
  [ -f "t$S/policies/skills/my__pretrained.safetensors" ] && return 0
  mkdir -p "t$S/policies/skills"
  "$B" bench learn --json --job "$J" --method ppo --all-skills --ppo-env-steps 100 --eval-episodes 1 --threads 1 \
    --run-out spec-only > /dev/null
  cp spec-only/results.json "t$S/"
  one() { # FILE SKILL
    "$B" bench learn --json --job "$J" --method ppo --skill "$2" --ppo-env-steps 3000000 --seed "$S" --threads 1 \
      --policy-out "s$S-$1" > "s$S-$1-learn.json"
    cp "s$S-$1-ppo.safetensors" "t$S/policies/skills/$1__pretrained.safetensors"
  }
  (one px +x; one py +y) & (one mx -x; one my -y) & wait
}
train_t41() {
  train_seed "$1" "$2" 41
}
