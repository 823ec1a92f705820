#!/usr/bin/env bash
# The latency sweep of docs/rtc.md: a checkpoint served with an injected
# model latency (0 / 100 / 200 / 300 ms), run closed loop on the virtual
# clock at 30 Hz for each execution: synchronous, asynchronous with the
# index join, with LeRobot's weighted_average blend, and with server-side
# real-time chunking. One `fibvla-sim eval` per cell (its own server), a few
# at a time; a cell whose JSON exists is skipped, so the script resumes.
#
#   scripts/rtc-sweep.sh
#   EPISODES=50 LATENCIES="0 200" JOBS=2 scripts/rtc-sweep.sh
#   CHECKPOINT=models/reach/pi0 ENV=reach OUT=docs/rtc-sweep-reach scripts/rtc-sweep.sh
#   PROFILE=dev ...        # the (optimised) dev build in target/debug
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"

CHECKPOINT="${CHECKPOINT:-models/shell-game/fibvla-64-refine}"
ENV="${ENV:-shell-game}"
HZ="${HZ:-30}"
EPISODES="${EPISODES:-200}"
SEED="${SEED:-1000000}"
LATENCIES="${LATENCIES:-0 100 200 300}"
MODES="${MODES:-sync index weighted_average rtc}"
JOBS="${JOBS:-3}"
OUT="${OUT:-docs/rtc-sweep-refine}"

PROFILE="${PROFILE:-release}"
cargo build --profile "$PROFILE" --locked -p fibvla --bin fibvla -p fibvla-sim --bin fibvla-sim
if [ "$PROFILE" = dev ]; then bin="$root/target/debug"; else bin="$root/target/$PROFILE"; fi
mkdir -p "$OUT"

cells=()
for ms in $LATENCIES; do
  for mode in $MODES; do
    cells+=("$mode $ms")
  done
done

run_cell() {
  local mode=$1 ms=$2
  local out="$OUT/$ENV-$mode-${ms}ms.json" execution
  [ -s "$out" ] && return 0
  if [ "$mode" = sync ]; then
    execution=(--execution sync)
  else
    execution=(--execution async --merge "$mode")
  fi
  "$bin/fibvla-sim" eval --checkpoint "$CHECKPOINT" --fibvla "$bin/fibvla" \
    --inject-latency-ms "$ms" --env "$ENV" --episodes "$EPISODES" --seed "$SEED" \
    --hz "$HZ" "${execution[@]}" --json > "$out.tmp"
  mv "$out.tmp" "$out"
  echo "$mode ${ms} ms: $(python3 -c 'import json,sys; r=json.load(open(sys.argv[1])); print(r["successes"], "/", r["episodes"])' "$out")" >&2
}
export -f run_cell
export OUT ENV CHECKPOINT EPISODES SEED HZ bin
printf '%s\n' "${cells[@]}" | xargs -P "$JOBS" -L 1 bash -c 'run_cell $0 $1'
python3 scripts/plot-rtc-sweep.py "$OUT"
