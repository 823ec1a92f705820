#!/usr/bin/env bash
# Reproduces the shell-game table of the README (issue 14): records expert
# demonstrations, trains the four variants with the same data, recipe,
# budget and seed, gates each with the open-loop probe, and evaluates each
# closed-loop through a real `fibvla serve` over gRPC on seeds unseen in
# training.
#
#   scripts/shell-game.sh                        # the real task (rung L5), 8000 steps
#   STEPS=16000 scripts/shell-game.sh            # continue every variant to 16000
#   RUNG=L1 scripts/shell-game.sh                # a rung of the ladder
#   STEPS=2000 EVAL=40 scripts/shell-game.sh     # a quick look
#   VARIANTS="fibvla pi0" scripts/shell-game.sh
#   NOISE=0 PUSH=0.05 HOLD=0.04 OUT=target/sg-ph scripts/shell-game.sh
#                                                # the next recipe: no DART, pushes and holds
#   MODEL_ARGS="--image-size 64" ...             # 64 px (~3x the cost per step)
#   PROFILE=dev ...                              # the (optimised) dev build in target/debug
#   BIN=/path/to/bin ...                         # prebuilt fibvla and fibvla-sim
#   RUNG=L3 INIT='models/shell-game/{v}-64-refine' STEPS=1500 DECAY=1000 WARMUP=100 \
#     LR=2e-4 SEED=3 RECIPE_ARGS="--oversample 4:26:3" OUT=target/ladder64-L3 scripts/shell-game.sh
#                                                # each variant's L5 winner fine-tuned on a rung
#                                                # ({v}: the variant; model and history from INIT)
#
# Long runs save their state every CKPT_EVERY steps; running the script
# again continues each unfinished run (`fibvla train --resume`), and a
# larger STEPS extends finished ones (the rate holds at its peak until the
# last DECAY steps, so extending changes no step already taken).
#
# Writes $OUT/<variant>/ (checkpoint, training.json, probe.json, eval.json).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"

RUNG="${RUNG:-L5}"
EPISODES="${EPISODES:-1000}"  # training demonstrations
NOISE="${NOISE:-0.03}"        # DART noise on executed actions while recording
PUSH="${PUSH:-0}"             # chance per step of a push while recording (docs/episodes.md)
HOLD="${HOLD:-0}"             # chance per step of a 4-step hold while recording
STEPS="${STEPS:-8000}"
DECAY="${DECAY:-1600}"
WARMUP="${WARMUP:-1000}"
BATCH="${BATCH:-32}"
LR="${LR:-5e-4}"
EMA="${EMA:-0.999}"
SEED="${SEED:-0}"
THREADS="${THREADS:-2}"
CKPT_EVERY="${CKPT_EVERY:-500}"
SERVE_NOISE="${SERVE_NOISE:-0}"  # the served starting-noise scale (0: deterministic chunks)
EVAL="${EVAL:-200}"           # evaluation episodes per variant
PROBE="${PROBE:-120}"         # probe episodes per variant
EVAL_SEED="${EVAL_SEED:-1000000}"
VARIANTS="${VARIANTS:-fibvla pi0 wo-cte wo-sampling}"
# The model and recipe every variant shares: the tiny preset (32 px;
# MODEL_ARGS="--image-size 64 --depth 3" is the larger input the diagnosis
# names, about 5x the cost per step), relative actions, the decision window
# drawn 3x as often.
MODEL_ARGS="${MODEL_ARGS:-}"
RECIPE_ARGS="${RECIPE_ARGS:---relative-actions --oversample 4:15:3}"
# A checkpoint per variant to start from (`fibvla train --init`: its
# weights, geometry, history and normalisation; a new optimiser and
# schedule), `{v}` standing for the variant. Empty: from scratch.
INIT="${INIT:-}"

# The ladder: how long the cue stays visible; L0 fits a few episodes and
# is judged on them.
# shellcheck source=scripts/rungs.sh
source "$root/scripts/rungs.sh"
ENV_CONFIG="$(rung_env_config "$RUNG")"
if [ "$RUNG" = L0 ]; then
  EPISODES="${L0_EPISODES:-16}"; EVAL_SEED=0; EVAL="$EPISODES"; PROBE="$EPISODES"
fi
DATA="${DATA:-$root/target/shell-game-data-$RUNG-n$NOISE-p$PUSH-h$HOLD-e$EPISODES}"
if [ "$RUNG" = L5 ]; then
  OUT="${OUT:-$root/models/shell-game}"
else
  OUT="${OUT:-$root/target/shell-game-$RUNG}"
fi

# PROFILE=dev uses the development build (optimised like release, see
# Cargo.toml) and so skips a cold release build where target/debug is warm.
# BIN=DIR runs prebuilt binaries instead (a long run that later builds
# of the tree must not swap under it).
PROFILE="${PROFILE:-release}"
if [ -n "${BIN:-}" ]; then
  bin="$BIN"
else
  cargo build --profile "$PROFILE" --locked -p fibvla --bin fibvla -p fibvla-sim --bin fibvla-sim
  if [ "$PROFILE" = dev ]; then bin="$root/target/debug"; else bin="$root/target/$PROFILE"; fi
fi

if [ ! -f "$DATA/meta.json" ]; then
  "$bin/fibvla-sim" record --env shell-game --env-config "$ENV_CONFIG" --episodes "$EPISODES" \
    --seed "$SEED" --noise-std "$NOISE" --push-prob "$PUSH" --push-std 0.25 --push-steps 2 \
    --hold-prob "$HOLD" --hold-steps 4 \
    --out "$DATA" --overwrite
fi

# The history preset of each variant (server/src/model/config.rs).
preset() {
  case "$1" in
    pi0) echo none ;;
    *) echo "$1" ;;
  esac
}

for v in $VARIANTS; do
  dir="$OUT/$v"
  if [ -f "$dir/train-state/state.json" ]; then
    "$bin/fibvla" train --resume "$dir" --steps "$STEPS" --decay-steps "$DECAY"
  else
    rm -rf "$dir"
    if [ -n "$INIT" ]; then
      model=(--init "${INIT//\{v\}/$v}")
    else
      # shellcheck disable=SC2086
      model=(--history "$(preset "$v")" --execute-steps 3 --chunk 10 $MODEL_ARGS)
    fi
    # shellcheck disable=SC2086
    "$bin/fibvla" train --data "$DATA" --out "$dir" "${model[@]}" \
      --steps "$STEPS" --decay-steps "$DECAY" --warmup "$WARMUP" \
      --batch "$BATCH" --lr "$LR" --ema "$EMA" --threads "$THREADS" --seed "$SEED" \
      --checkpoint-every "$CKPT_EVERY" $RECIPE_ARGS
  fi
  "$bin/fibvla-sim" probe --checkpoint "$dir" --fibvla "$bin/fibvla" --noise-scale "$SERVE_NOISE" --env-config "$ENV_CONFIG" \
    --episodes "$PROBE" --seed "$EVAL_SEED" --json > "$dir/probe.json"
  "$bin/fibvla-sim" eval --checkpoint "$dir" --fibvla "$bin/fibvla" --noise-scale "$SERVE_NOISE" --env shell-game \
    --env-config "$ENV_CONFIG" --episodes "$EVAL" --seed "$EVAL_SEED" --json > "$dir/eval.json"
  python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(sys.argv[2], 'success', r['success_rate'], r['success_ci95'])" "$dir/eval.json" "$v"
done
