#!/usr/bin/env bash
# Reproduces the shell-game table of the README (issue 8): records expert
# demonstrations, trains the four variants with the same data, budget and
# seed, and evaluates each closed-loop through a real `fibvla serve` over
# gRPC on episodes with seeds unseen in training.
#
#   scripts/shell-game.sh                 # everything (release build)
#   STEPS=200 EVAL=20 scripts/shell-game.sh   # a quick look
#   VARIANTS="fibvla pi0" scripts/shell-game.sh
#
# Writes models/shell-game/<variant>/ (checkpoint + training.json) and
# models/shell-game/<variant>/eval.json.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"

EPISODES="${EPISODES:-400}"   # training demonstrations
NOISE="${NOISE:-0.08}"        # DART noise on executed actions while recording
STEPS="${STEPS:-3500}"
BATCH="${BATCH:-32}"
LR="${LR:-1e-3}"
SEED="${SEED:-0}"
EVAL="${EVAL:-200}"           # evaluation episodes per variant
EVAL_SEED="${EVAL_SEED:-1000000}"
VARIANTS="${VARIANTS:-fibvla pi0 wo-cte wo-sampling}"
DATA="${DATA:-$root/target/shell-game-data}"
OUT="${OUT:-$root/models/shell-game}"

cargo build --release --locked -p fibvla --bin fibvla -p fibvla-client --bin fibvla-sim
bin="$root/target/release"

if [ ! -f "$DATA/meta.json" ]; then
  "$bin/fibvla-sim" record --env shell-game --episodes "$EPISODES" --seed "$SEED" \
    --noise-std "$NOISE" --out "$DATA" --overwrite
fi

# The history preset of each variant (server/src/model/config.rs).
preset() {
  case "$1" in
    pi0) echo none ;;
    *) echo "$1" ;;
  esac
}

for v in $VARIANTS; do
  "$bin/fibvla" train --data "$DATA" --out "$OUT/$v" --history "$(preset "$v")" \
    --execute-steps 3 --chunk 10 --steps "$STEPS" --batch "$BATCH" --lr "$LR" --seed "$SEED"
  "$bin/fibvla-sim" eval --checkpoint "$OUT/$v" --fibvla "$bin/fibvla" --env shell-game \
    --episodes "$EVAL" --seed "$EVAL_SEED" --json > "$OUT/$v/eval.json"
  python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(sys.argv[2], 'success', r['success_rate'], r['success_ci95'], 'p50', r['latency_ms']['p50'], 'ms')" "$OUT/$v/eval.json" "$v"
done
