#!/usr/bin/env bash
# End-to-end smoke of the training path on a small budget: record shell-game
# demonstrations, train a FibVLA checkpoint for a few steps (stop, resume,
# extend), probe it open loop, serve it with
# `fibvla serve` and run episodes closed-loop over gRPC with `fibvla-sim
# eval`. Asserts that every stage produced what the next one reads.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
cargo build --locked -p fibvla --bin fibvla -p fibvla-sim --bin fibvla-sim
bin="$root/target/debug"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

"$bin/fibvla-sim" record --env shell-game --episodes 4 --seed 0 --out "$work/data"
test -f "$work/data/meta.json"

"$bin/fibvla" train --data "$work/data" --out "$work/ckpt" --history fibvla \
  --steps 4 --batch 4 --warmup 2 --relative-actions --checkpoint-every 2 --quiet | tee "$work/train.json"
for f in config.json model.safetensors tokenizer.json training.json train-state/state.json; do
  test -s "$work/ckpt/$f" || { echo "smoke: $f missing from the checkpoint" >&2; exit 1; }
done
# A finished run extended by two steps through --resume.
"$bin/fibvla" train --resume "$work/ckpt" --steps 6 --quiet | tee "$work/resume.json"
python3 -c "import json,sys; r=json.load(open(sys.argv[1])); assert r['steps'] == 6, r" "$work/resume.json"
# The next stage of a curriculum: recordings with pushes and holds.
"$bin/fibvla-sim" record --env shell-game --episodes 3 --seed 10 --push-prob 0.2 --hold-prob 0.2 \
  --out "$work/data2"
python3 -c "import json,sys; m=json.load(open(sys.argv[1])); assert m['perturbations']['hold_prob'] == 0.2, m['perturbations']" \
  "$work/data2/meta.json"
"$bin/fibvla" train --resume "$work/ckpt" --data "$work/data2" --steps 8 --quiet | tee "$work/stage2.json"
python3 -c "import json,sys; r=json.load(open(sys.argv[1])); assert r['steps'] == 8 and r['episodes'] == 3, r" \
  "$work/stage2.json"

"$bin/fibvla-sim" probe --checkpoint "$work/ckpt" --fibvla "$bin/fibvla" \
  --episodes 2 --seed 1000000 --json > "$work/probe.json"
python3 - "$work/probe.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
assert r["n"] == 2 and r["swaps"] == 4, r
assert all(0.0 <= r[k] <= 1.0 for k in ("decision_nearest_cued", "swap_follow_rate", "hold_within_cued")), r
print("smoke: probe report ok:", r["decision_nearest_cued"], r["swap_follow_rate"], r["hold_within_cued"])
PY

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
