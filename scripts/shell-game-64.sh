#!/usr/bin/env bash
# The 64 px line of models/shell-game/README.md, for any variant: the
# default model's recipe (`fibvla-64` → `fibvla-64-curriculum` →
# `fibvla-64-finetune` → `fibvla-64-refine`), the same for every variant so
# the controls can run it at equal budget.
#
#   1. from scratch at 64 px on DART 0.03 + pushes: 13 000 steps, the last
#      2 000 decaying                                     → <v>-64
#   2. continued to 16 000 on pushes without DART, the last 1 500
#      decaying                                           → <v>-64-curriculum
#   3. a fine-tune of that checkpoint (`fibvla train --init`: its weights
#      and normalisation, a new optimiser and schedule) on the same pushes
#      without DART at 2e-4: 4 000 steps, warm-up 200, the last 2 500
#      decaying, episode steps 4–26 (decision and approach) drawn 3×
#                                                         → <v>-64-finetune
#   4. the same fine-tune again, from step 3's result, on 4 000 new
#      episodes of pushes without DART (seeds 100 000 on: new layouts)
#                                                         → <v>-64-refine
#
# then gates each result with the probe and evaluates it closed loop on
# unseen seeds. Steps 1–2 save their state every 500 steps and running the
# script again continues them; steps 3–4 restart unless their output exists
# (step 4's replay of 4 000 episodes holds ~16 GB).
# Each result is served deterministically (SERVE_NOISE=0, the starting-noise
# scale). About 3 h of quiet 2-core CPU per variant.
#
#   scripts/shell-game-64.sh                      # fibvla
#   VARIANTS="pi0 wo-cte wo-sampling" OUT=target/sg64 scripts/shell-game-64.sh
#   FROM=models/shell-game/fibvla-64-curriculum scripts/shell-game-64.sh
#                                                 # only steps 3–4, from a committed checkpoint
#   RUNG=L3 OUT=target/sg64-L3 scripts/shell-game-64.sh
#                                                 # a rung of the ladder (L1–L4; L5 the task)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"

EPISODES="${EPISODES:-1000}"
SEED="${SEED:-0}"
SERVE_NOISE="${SERVE_NOISE:-0}"  # the served starting-noise scale (0: deterministic chunks)
EVAL="${EVAL:-200}"
PROBE="${PROBE:-120}"
EVAL_SEED="${EVAL_SEED:-1000000}"
# The ladder's rungs L1–L4 (L5: the task), each with data of its own.
RUNG="${RUNG:-L5}"
if [ "$RUNG" = L0 ]; then
  echo "L0 (a few episodes) is scripts/shell-game.sh's rung" >&2; exit 2
fi
# shellcheck source=scripts/rungs.sh
source "$root/scripts/rungs.sh"
ENV_CONFIG="$(rung_env_config "$RUNG")"
tag=""
[ "$RUNG" = L5 ] || tag="-$RUNG"
VARIANTS="${VARIANTS:-fibvla}"
OUT="${OUT:-$root/target/shell-game-64}"
DATA_ROOT="${DATA_ROOT:-$root/target}"
FROM="${FROM:-}"

cargo build --release --locked -p fibvla --bin fibvla -p fibvla-sim --bin fibvla-sim
bin="$root/target/release"

# record NAME NOISE PUSH HOLD: one stage's demonstrations (the same seeds
# for every stage, so only the perturbations differ).
record() {
  local data="$DATA_ROOT/shell-game-curriculum$tag-$1-e$EPISODES"
  if [ ! -f "$data/meta.json" ]; then
    "$bin/fibvla-sim" record --env shell-game --env-config "$ENV_CONFIG" --episodes "$EPISODES" --seed "$SEED" \
      --noise-std "$2" --push-prob "$3" --push-std 0.25 --push-steps 2 \
      --hold-prob "$4" --hold-steps 4 --out "$data" --overwrite >&2
  fi
  echo "$data"
}
push=$(record push 0.03 0.05 0)
pushclean=$(record pushclean 0 0.05 0)
# Step 4's episodes: 4× as many, from seeds no other stage, the validation
# (2 000 000 on) nor the evaluation (EVAL_SEED) uses.
wide="$DATA_ROOT/shell-game-curriculum$tag-pushclean-s100000-e4000"
if [ ! -f "$wide/meta.json" ]; then
  "$bin/fibvla-sim" record --env shell-game --env-config "$ENV_CONFIG" --episodes 4000 --seed 100000 --noise-std 0 \
    --push-prob 0.05 --push-std 0.25 --push-steps 2 --out "$wide" --overwrite >&2
fi

preset() {
  case "$1" in
    pi0) echo none ;;
    *) echo "$1" ;;
  esac
}

step_of() {
  python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['step'])" "$1/train-state/state.json"
}

judge() {
  "$bin/fibvla-sim" probe --checkpoint "$1" --fibvla "$bin/fibvla" --noise-scale "$SERVE_NOISE" \
    --env-config "$ENV_CONFIG" --episodes "$PROBE" --seed "$EVAL_SEED" --json > "$1/probe.json"
  "$bin/fibvla-sim" eval --checkpoint "$1" --fibvla "$bin/fibvla" --noise-scale "$SERVE_NOISE" --env shell-game \
    --env-config "$ENV_CONFIG" --episodes "$EVAL" --seed "$EVAL_SEED" --json > "$1/eval.json"
  python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(sys.argv[1], 'success', r['success_rate'], r['success_ci95'])" "$1/eval.json"
}

for v in $VARIANTS; do
  base="$FROM"
  if [ -z "$base" ]; then
    run="$OUT/$v-64-curriculum"
    if [ ! -f "$run/train-state/state.json" ]; then
      rm -rf "$run"
      "$bin/fibvla" train --data "$push" --out "$run" --history "$(preset "$v")" \
        --execute-steps 3 --chunk 10 --steps 13000 --decay-steps 2000 --warmup 1000 \
        --batch 32 --lr 5e-4 --ema 0.999 --seed "$SEED" --checkpoint-every 500 \
        --image-size 64 --relative-actions --oversample 4:15:3
    elif [ "$(step_of "$run")" -lt 13000 ]; then
      "$bin/fibvla" train --resume "$run" --steps 13000 --decay-steps 2000
    fi
    # The curriculum stage continues the same run (its AdamW state kept).
    if [ "$(step_of "$run")" -lt 16000 ]; then
      if [ ! -f "$OUT/$v-64/eval.json" ]; then
        rm -rf "$OUT/$v-64"
        cp -r "$run" "$OUT/$v-64"
        judge "$OUT/$v-64"
      fi
      "$bin/fibvla" train --resume "$run" --data "$pushclean" --steps 16000 --decay-steps 1500
      judge "$run"
    fi
    base="$run"
  fi
  tuned="$OUT/$v-64-finetune"
  if [ ! -f "$tuned/eval.json" ]; then
    rm -rf "$tuned"
    "$bin/fibvla" train --init "$base" --data "$pushclean" --out "$tuned" --steps 4000 \
      --decay-steps 2500 --warmup 200 --batch 32 --lr 2e-4 --ema 0.999 --seed $((SEED + 1)) \
      --checkpoint-every 500 --oversample 4:26:3
    judge "$tuned"
  fi
  refined="$OUT/$v-64-refine"
  if [ ! -f "$refined/eval.json" ]; then
    rm -rf "$refined"
    "$bin/fibvla" train --init "$tuned" --data "$wide" --out "$refined" --steps 4000 \
      --decay-steps 2500 --warmup 200 --batch 32 --lr 2e-4 --ema 0.999 --seed $((SEED + 2)) \
      --checkpoint-every 500 --oversample 4:26:3
    judge "$refined"
  fi
done
