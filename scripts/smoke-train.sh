#!/usr/bin/env bash
# End-to-end smoke of issue 8's path on a small budget: record shell-game
# demonstrations, train a FibVLA checkpoint for a few steps, serve it with
# `fibvla serve` and run episodes closed-loop over gRPC with `fibvla-sim
# eval`. Asserts that every stage produced what the next one reads.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
cargo build --locked -p fibvla --bin fibvla -p fibvla-client --bin fibvla-sim
bin="$root/target/debug"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

"$bin/fibvla-sim" record --env shell-game --episodes 4 --seed 0 --out "$work/data"
test -f "$work/data/meta.json"

"$bin/fibvla" train --data "$work/data" --out "$work/ckpt" --history fibvla \
  --steps 4 --batch 4 --warmup 2 --quiet | tee "$work/train.json"
for f in config.json model.safetensors tokenizer.json training.json; do
  test -s "$work/ckpt/$f" || { echo "smoke: $f missing from the checkpoint" >&2; exit 1; }
done

"$bin/fibvla-sim" eval --checkpoint "$work/ckpt" --fibvla "$bin/fibvla" \
  --episodes 2 --seed 1000000 --json | tee "$work/eval.json"
python3 - "$work/eval.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
assert r["episodes"] == 2, r
assert r["chunks"] > 0 and r["steps"] > 0, r
lo, hi = r["success_ci95"]
assert 0.0 <= lo <= r["success_rate"] <= hi <= 1.0, r
print("smoke: eval report ok:", r["successes"], "/", r["episodes"], "successes,", r["chunks"], "chunks")
PY
