#!/usr/bin/env bash
# Continues every shell-game variant through the curriculum of
# models/shell-game/README.md (the `fibvla-curriculum` row and its controls):
# from each variant's 16 000-step run (`STEPS=16000 scripts/shell-game.sh`),
#
#   to 18 500 on the DART 0.03 recording, at the peak rate;
#   to 24 500 on DART 0.03 + pushes, the last 2 000 decaying;
#   to 27 500 on pushes without DART, the last 1 500 decaying;
#   to 30 500 on pushes and holds without DART, the last 1 500 decaying;
#
# then gates each with the probe and evaluates it closed loop, as
# scripts/shell-game.sh does. Each stage is one `fibvla train --resume
# --data`, so running the script again continues where it stopped.
#
#   scripts/shell-game-curriculum.sh
#   VARIANTS="pi0" OUT=target/sg scripts/shell-game-curriculum.sh
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"

EPISODES="${EPISODES:-1000}"
SEED="${SEED:-0}"
SERVE_NOISE="${SERVE_NOISE:-0}"  # the served starting-noise scale (0: deterministic chunks)
EVAL="${EVAL:-200}"
PROBE="${PROBE:-120}"
EVAL_SEED="${EVAL_SEED:-1000000}"
VARIANTS="${VARIANTS:-fibvla pi0 wo-cte wo-sampling}"
OUT="${OUT:-$root/models/shell-game}"
DATA_ROOT="${DATA_ROOT:-$root/target}"

cargo build --release --locked -p fibvla --bin fibvla -p fibvla-sim --bin fibvla-sim
bin="$root/target/release"

# record NAME NOISE PUSH HOLD: one stage's demonstrations (same seeds as
# the first recording, so only the perturbations differ).
record() {
  local data="$DATA_ROOT/shell-game-curriculum-$1-e$EPISODES"
  if [ ! -f "$data/meta.json" ]; then
    "$bin/fibvla-sim" record --env shell-game --episodes "$EPISODES" --seed "$SEED" \
      --noise-std "$2" --push-prob "$3" --push-std 0.25 --push-steps 2 \
      --hold-prob "$4" --hold-steps 4 --out "$data" --overwrite >&2
  fi
  echo "$data"
}
dart=$(record dart 0.03 0 0)
push=$(record push 0.03 0.05 0)
pushclean=$(record pushclean 0 0.05 0)
pushhold=$(record pushhold 0 0.05 0.04)

# stage DIR STEP DATA DECAY: continue DIR to STEP on DATA (a no-op once there).
stage() {
  local at
  at=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['step'])" \
    "$1/train-state/state.json")
  if [ "$at" -lt "$2" ]; then
    "$bin/fibvla" train --resume "$1" --data "$3" --steps "$2" --decay-steps "$4"
  fi
}

for v in $VARIANTS; do
  dir="$OUT/$v"
  if [ ! -f "$dir/train-state/state.json" ]; then
    echo "$dir has no run to continue: run STEPS=16000 scripts/shell-game.sh first" >&2
    exit 2
  fi
  stage "$dir" 18500 "$dart" 0
  stage "$dir" 24500 "$push" 2000
  stage "$dir" 27500 "$pushclean" 1500
  stage "$dir" 30500 "$pushhold" 1500
  "$bin/fibvla-sim" probe --checkpoint "$dir" --fibvla "$bin/fibvla" --noise-scale "$SERVE_NOISE" \
    --episodes "$PROBE" --seed "$EVAL_SEED" --json > "$dir/probe.json"
  "$bin/fibvla-sim" eval --checkpoint "$dir" --fibvla "$bin/fibvla" --noise-scale "$SERVE_NOISE" --env shell-game \
    --episodes "$EVAL" --seed "$EVAL_SEED" --json > "$dir/eval.json"
  python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(sys.argv[2], 'success', r['success_rate'], r['success_ci95'])" "$dir/eval.json" "$v"
done
