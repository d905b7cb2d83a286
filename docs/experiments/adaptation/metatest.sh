#!/usr/bin/env bash
# The adaptation study's meta-test axis on kept meta-trainings (docs/adaptation.md): the +x
# skills of `reproduce` seeds 1-3 (MAML second order, the paper's vanilla inner step at K = 2,
# and the pre-trained baseline) and of the no-inner-step ablation (seed 1), adapted by four
# updates on each Table 1 preset with
#   rule    vanilla (the paper's policy-gradient step at a step size) or kl_normalized (each
#           update scaled to a KL from the policy before it),
#   K       2, 10 or 20 episodes per update,
# the step size (or KL target) chosen per (initialisation, rule, K) on the training
# distribution only (seed 1's policies, 10 drawn configurations), never on a test preset; and
# the paper's rule (vanilla, 0.01, K = 2: Table 1's meta-test) beside them.
#   bash docs/experiments/adaptation/metatest.sh OUT_DIR [search|presets|metatrain|figure2|all]
# `metatrain` (not part of `all`) adapts the +x policies of the meta-training arms
# (metatrain.sh; kept in docs/data/adaptation/metatrain/, or METAHRL_METATRAIN) the same way,
# with MAML's step sizes from the search: the rule and K are the meta-test's axes, the
# meta-training is the initialisation's. `figure2` (not part of `all` either) adds the points
# after 1-3 updates for the closest pair's Figure 2.
# Each measurement is `metahrl bench adapt`: per preset 10 independent adaptations (--configs),
# each evaluated before and after on the same 4 episode seeds, so the gain is paired and its
# standard error covers the adaptation's own sampling. Writes OUT_DIR/search-*.json and
# OUT_DIR/preset-*.json, one JSON line each; a file that exists is skipped, so a stopped study
# resumes. JOBS processes at once (default 2), one rollout thread each. METAHRL_BIN names the
# binary when a long run must not see a rebuild, METAHRL_REPO the checkout when this file is
# run from a copy (a running script must not be edited).
set -euo pipefail
repo=${METAHRL_REPO:-$(cd "$(dirname "${BASH_SOURCE[0]}")/../../.." && pwd)}
B=${METAHRL_BIN:-$repo/target/release/metahrl}
out=${1:?OUT_DIR}; stage=${2:-all}
mkdir -p "$out"; out=$(cd "$out" && pwd)
d=$repo/docs/data
mt=${METAHRL_METATRAIN:-$d/adaptation/metatrain}
policy() { # INIT SEED
  local run
  case $1:$2 in
    no_inner:1) echo "$d/reproduce-no-inner-s1/jobs/job-000001/policies/skills/px__maml_second_order.safetensors"; return ;;
    *:1) run=reproduce-s1-gated ;;
    *) run=reproduce-s$2 ;;
  esac
  local init=$1; [ "$init" = maml ] && init=maml_second_order
  echo "$d/$run/jobs/job-000001/policies/skills/px__$init.safetensors"
}
LRS=0.003,0.01,0.03,0.1
KLS="0.001 0.003 0.01 0.03"
kl() { echo "{\"inner_rule\": {\"rule\": \"kl_normalized\", \"kl_target\": $1}}"; }
# The study's six meta-test arms of one policy on one preset, one command line each: the
# vanilla and the KL rule at K = 2, 20 and 10, at the step sizes the search chose for CHOSEN.
arms() { # NAME POLICY PRESET CHOSEN
  local k choice lr t
  for k in 2 20 10; do
    choice=$(python3 "$repo/scripts/adaptation_summary.py" --choose "$out" "$4" "$k")
    lr=${choice% *} t=${choice#* }
    echo "$1-vanilla-k$k.json --policy $2 --config $3 --k $k --lrs $lr"
    echo "$1-kl-k$k.json --policy $2 --config $3 --k $k --meta-test '$(kl "$t")'"
  done
}
# One command per line: OUTPUT_FILE then bench adapt's arguments.
commands() {
  case $1 in
    search)
      for init in maml pretrained; do
        for k in 2 10 20; do
          echo "search-$init-vanilla-k$k.json --policy $(policy $init 1) --config training --k $k --lrs $LRS"
          for t in $KLS; do
            echo "search-$init-kl$t-k$k.json --policy $(policy $init 1) --config training --k $k --meta-test '$(kl "$t")'"
          done
        done
      done ;;
    presets)
      # Seed by seed, and within a seed the paper's rule and K = 2 and 20 before K = 10, so a
      # study stopped part-way has whole seeds of the main arms.
      for seed in 1 2 3; do
        for p in low_friction_big_torso asymmetric_ankles asymmetric_friction_big_torso; do
          for init in maml pretrained no_inner; do
            [ "$init" = no_inner ] && [ "$seed" != 1 ] && continue
            # The no-inner-step ablation takes MAML's choices: it is MAML trained another way.
            chosen=$init; [ "$init" = no_inner ] && chosen=maml
            pol=$(policy "$init" "$seed") name=preset-$p-$init-s$seed
            echo "$name-paper.json --policy $pol --config $p --k 2 --lrs 0.01"
            arms "$name" "$pol" "$p" "$chosen"
          done
        done
      done ;;
    metatrain)
      # Seed by seed, as the presets: the arms' policies that exist (a study part-way adapts
      # what it has). Named by arm, as the presets' inits: `preset-P-metatrain-ARM-sS-...`.
      for seed in 1 2 3; do
        for f in "$mt"/*-s"$seed"-maml.safetensors; do
          [ -e "$f" ] || continue
          local arm; arm=$(basename "$f" "-s$seed-maml.safetensors")
          for p in low_friction_big_torso asymmetric_ankles asymmetric_friction_big_torso; do
            name=preset-$p-metatrain-$arm-s$seed
            echo "$name-paper.json --policy $f --config $p --k 2 --lrs 0.01"
            arms "$name" "$f" "$p" maml
          done
        done
      done ;;
    figure2)
      # Figure 2 for the study's closest pair (docs/adaptation.md, "The study's reading"): the
      # kl-k2 meta-training's MAML and the same seed's pre-trained baseline, adapted by the KL
      # rule at K = 10 (each initialisation's chosen target) and by the paper's rule, evaluated
      # after 1, 2 and 3 updates. The points after 0 and 4 updates are the preset files': the
      # seeds of update u's episodes do not depend on how many updates follow, so each point is
      # a prefix of the same four-update adaptation.
      for seed in 1 2 3; do
        for p in low_friction_big_torso asymmetric_ankles asymmetric_friction_big_torso; do
          for init in maml pretrained; do
            if [ "$init" = maml ]; then
              pol=$mt/kl-k2-s$seed-maml.safetensors name=figure2-$p-metatrain-kl-k2-s$seed
            else
              pol=$(policy pretrained "$seed") name=figure2-$p-pretrained-s$seed
            fi
            choice=$(python3 "$repo/scripts/adaptation_summary.py" --choose "$out" "$init" 10)
            for u in 1 2 3; do
              echo "$name-paper-u$u.json --policy $pol --config $p --k 2 --lrs 0.01 --updates $u"
              echo "$name-kl-k10-u$u.json --policy $pol --config $p --k 10 --meta-test '$(kl "${choice#* }")' --updates $u"
            done
          done
        done
      done ;;
  esac
}
run() { # "OUTPUT_FILE ARGS..." (one line of `commands`)
  local f=${1%% *} args=${1#* }
  [ -s "$out/$f" ] && return 0
  # eval: the line's single quotes keep a --meta-test object one argument.
  # xargs runs this in a shell without `set -e`: a failure must say so and stop the study
  # (xargs stops at status 255), not leave an empty file behind.
  # Four updates unless the line says otherwise (Figure 2's points).
  local updates="--updates 4"; case " $args " in *" --updates "*) updates= ;; esac
  eval "$B bench adapt --json --job reproduce --skill +x $updates --configs 10 --eval-episodes 40 --seed 1 \
    --threads 1 $args" > "$out/$f.tmp" 2> "$out/$f.log" || { echo "$f failed: $out/$f.log" >&2; return 255; }
  mv "$out/$f.tmp" "$out/$f"; rm -f "$out/$f.log"
}
export -f run; export B out
for s in search presets metatrain figure2; do
  { [ "$stage" = all ] && [ "$s" != metatrain ] && [ "$s" != figure2 ]; } || [ "$stage" = "$s" ] || continue
  # The list first, so that a failed choice stops the study before it runs anything.
  commands "$s" > "$out/$s.commands"
  # shellcheck disable=SC2016 # $1 is the inner shell's
  xargs -d '\n' -P "${JOBS:-2}" -n 1 bash -c 'run "$1"' _ < "$out/$s.commands"
done
