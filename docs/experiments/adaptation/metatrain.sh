#!/usr/bin/env bash
# The adaptation study's meta-training arms (docs/adaptation.md, Part 2): MAML's +x skill
# meta-trained with `reproduce`'s rule (the paper's vanilla inner step at K = 2) and with other
# rules and K, three seeds per arm, each by `metahrl bench learn` on the training distribution:
#   vanilla-k2    `reproduce`'s own rule and sizes (the control: the same trainer as the others)
#   vanilla-k20   the vanilla step on K = K' = 20 episodes per task, meta-batch 5, 25M env steps
#   kl-k2         the KL-normalised step (0.01 nats) on K = K' = 2, meta-batch 20, 10M env steps
#   kl-k20        the KL-normalised step (0.01 nats) on K = K' = 20, meta-batch 5, 25M env steps
# (each job file, metatrain-ARM.json, says why its sizes). The budget is env steps, the
# number of outer updates `reproduce` makes (125 meta-iterations) at the arm's sizes; episodes
# that end early leave room for a few more iterations, as in every `bench learn` run.
#   bash docs/experiments/adaptation/metatrain.sh OUT_DIR [ARM:SEED ...]
# Default: the four arms' seeds 1 first, then 2, then 3, so a study stopped part-way has whole
# seeds. Writes OUT_DIR/ARM-sSEED.json (the bench's report: training by tenths, inner KL, wall
# time, env steps, the final policy's walk), ARM-sSEED-maml.csv (the curve) and
# ARM-sSEED-maml.safetensors (the policy `metatest.sh metatrain` adapts). A pair whose report
# exists is skipped, so a stopped study resumes; the others run again from the start. JOBS
# processes at once (default 2), one rollout thread each. METAHRL_BIN names the binary when a
# long run must not see a rebuild, METAHRL_REPO the checkout when this file is run from a copy
# (a running script must not be edited).
set -euo pipefail
repo=${METAHRL_REPO:-$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)}
B=${METAHRL_BIN:-$repo/target/release/metahrl}
out=${1:?OUT_DIR}; shift
mkdir -p "$out"; out=$(cd "$out" && pwd)
pairs=("$@")
if [ ${#pairs[@]} -eq 0 ]; then
  for seed in 1 2 3; do
    for arm in vanilla-k2 kl-k2 kl-k20 vanilla-k20; do pairs+=("$arm:$seed"); done
  done
fi
one() { # ARM:SEED
  local arm=${1%:*} seed=${1#*:} steps
  case $arm in
    vanilla-k2 | kl-k2) steps=10000000 ;;
    kl-k20 | vanilla-k20) steps=25000000 ;;
    *) echo "unknown arm $arm (vanilla-k2, kl-k2, kl-k20, vanilla-k20)" >&2; return 255 ;;
  esac
  local p=$out/$arm-s$seed
  [ -s "$p.json" ] && return 0
  $B bench learn --json --method maml --job "$repo/docs/experiments/adaptation/metatrain-$arm.json" --skill +x \
    --maml-env-steps "$steps" --seed "$seed" --eval-episodes 50 --adapt-configs 10 --threads 1 \
    --curve "$p" --policy-out "$p" > "$p.json.tmp" 2> "$p.log" || { echo "$arm:$seed failed: $p.log" >&2; return 255; }
  mv "$p.json.tmp" "$p.json"; rm -f "$p.log"
}
export -f one; export B out repo
# xargs runs `one` in a shell without `set -e`: a failure returns 255, which stops xargs and
# this script with it.
# shellcheck disable=SC2016 # $1 is the inner shell's
printf '%s\n' "${pairs[@]}" | xargs -d '\n' -P "${JOBS:-2}" -n 1 bash -c 'one "$1"' _
