#!/usr/bin/env bash
# Candle vs LeRobot PyTorch on the same random weights (`small` unless
# PRESET says otherwise), CPU, same
# thread count, interleaved round by round so machine drift hits both.
# Prints one JSON object: per-round medians of both, their ratio per round,
# and the ratio of the mean round medians with a 95 % bootstrap interval
# over rounds (resampled in pairs; 2000 resamples, fixed seed).
#
#   [POLICY=pi0|pi05|smolvla] [PRESET=small|full] scripts/bench-vs-lerobot.sh [ROUNDS] [ITERS] [THREADS]
#   DIMS=FILE scripts/bench-vs-lerobot.sh …   # sizes from a dims.json (pi0, pi0.5),
#       e.g. docs/bench/dims-full-width-1.json: pi0's real widths and vision tower, 1 layer per stream
#   ISA=avx2 FIBVLA_BIN=… scripts/bench-vs-lerobot.sh …   # both sides on their AVX2 code on
#       an AVX-512 machine: FIBVLA_BIN built with `cargo build -p fibvla --no-default-features`
#       (gemm without its AVX-512 kernels), our loops capped by FIBVLA_MAX_ISA, and torch's
#       ATen, MKL and oneDNN capped by their own variables
#
# Needs the reference virtualenv (tests/reference/setup.sh) and a built
# `fibvla` (FIBVLA_BIN, default target/release/fibvla if present, else
# target/debug/fibvla).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
rounds="${1:-5}" iters="${2:-5}" threads="${3:-2}"
bin="${FIBVLA_BIN:-}"
if [ -z "$bin" ]; then
  bin=target/release/fibvla
  [ -x "$bin" ] || bin=target/debug/fibvla
fi
py=.venv-ref/bin/python
[ -x "$py" ] || { echo "bench-vs-lerobot: run tests/reference/setup.sh first" >&2; exit 1; }
# Plain pi0 or pi0.5 (POLICY=pi05; LeRobot has no FibVLA history), LeRobot
# layout + dims.json.
policy="${POLICY:-pi0}" preset="${PRESET:-small}" dims="${DIMS:-}"
ckpt=target/bench-checkpoints/vs-lerobot-$preset-$policy
extra=() stages=()
isa="${ISA:-native}" candle_env=() torch_env=()
case "$isa" in
  native) ;;
  avx2)
    candle_env=(FIBVLA_MAX_ISA=avx2)
    torch_env=(ATEN_CPU_CAPABILITY=avx2 MKL_ENABLE_INSTRUCTIONS=AVX2 ONEDNN_MAX_CPU_ISA=AVX2)
    gemm="$("$bin" bench kernels --iters 1 --json 2>/dev/null \
      | "$py" -c 'import json,sys; print(json.load(sys.stdin)["environment"]["gemm_kernels"])')"
    if [ "$gemm" = avx512 ]; then
      echo "bench-vs-lerobot: ISA=avx2 needs a fibvla built with --no-default-features ($bin runs gemm's AVX-512 kernels)" >&2
      exit 1
    fi ;;
  *) echo "bench-vs-lerobot: ISA=$isa: use native or avx2" >&2; exit 1 ;;
esac
if [ -n "$dims" ]; then
  ckpt=target/bench-checkpoints/vs-lerobot-$(basename "$dims" .json)-$policy
  extra=(--dims "$dims")
  stages=(--stages)
fi
[ -f "$ckpt/model.safetensors" ] || "$bin" make-checkpoint --preset "$preset" --policy "$policy" \
  --cameras image,wrist_image "${extra[@]}" --out "$ckpt" >/dev/null
out="$(mktemp)"
for r in $(seq "$rounds"); do
  env "${candle_env[@]}" RAYON_NUM_THREADS="$threads" "$bin" bench model --checkpoint "$ckpt" \
    --iters "$iters" --warmup 1 --json | sed "s/^/candle $r /" >>"$out"
  env "${torch_env[@]}" "$py" tests/reference/bench_lerobot.py "$ckpt" --threads "$threads" \
    --iters "$iters" --warmup 1 "${stages[@]}" 2>/dev/null | tail -1 | sed "s/^/lerobot $r /" >>"$out"
done
"$py" - "$out" "$bin" "$threads" "$isa" <<'PY'
import json, random, statistics, sys
rows = [l.split(" ", 2) for l in open(sys.argv[1]) if l.strip()]
candle = {int(r): json.loads(j) for k, r, j in rows if k == "candle"}
torch = {int(r): json.loads(j) for k, r, j in rows if k == "lerobot"}
per_round = []
for r in sorted(candle):
    c, t = candle[r]["total"]["median_ms"], torch[r]["median_ms"]
    row = {"round": r, "candle_ms": c, "lerobot_ms": t, "ratio": c / t,
           "candle_stages_ms": {s: candle[r][s]["median_ms"] for s in ("vision", "prefix", "denoise")}}
    if "stages_median_ms" in torch[r]:
        row["lerobot_stages_ms"] = torch[r]["stages_median_ms"]
        row["stage_ratios"] = {s: row["candle_stages_ms"][s] / torch[r]["stages_median_ms"][s]
                               for s in ("vision", "prefix", "denoise")}
    per_round.append(row)
def mean_ratio(idx):
    return (sum(per_round[i]["candle_ms"] for i in idx)
            / sum(per_round[i]["lerobot_ms"] for i in idx))
rng = random.Random(0)
n = len(per_round)
boot = sorted(mean_ratio([rng.randrange(n) for _ in range(n)]) for _ in range(2000))
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
flags = next((l.split(":", 1)[1].split() for l in open("/proc/cpuinfo") if l.startswith("flags")), [])
print(json.dumps({
    "cpu": cpu,
    "simd": [f for f in ("avx512f", "avx2", "fma") if f in flags],
    "threads": int(sys.argv[3]),
    "isa": sys.argv[4],
    "candle_kernels": {k: candle[1]["environment"].get(k) for k in ("kernels_isa", "gemm_kernels")},
    "fibvla_build": candle[1]["environment"]["build"],
    "torch": torch[1]["torch"], "lerobot": torch[1]["lerobot"],
    "torch_cpu_capability": torch[1].get("cpu_capability"),
    "checkpoint": candle[1]["checkpoint"],
    "policy": torch[1].get("policy", "pi0"),
    "lerobot_tokens": torch[1].get("tokens"),
    "candle_median_ms": statistics.median(p["candle_ms"] for p in per_round),
    "lerobot_median_ms": statistics.median(p["lerobot_ms"] for p in per_round),
    "ratio_candle_over_lerobot": statistics.median(p["ratio"] for p in per_round),
    "ratio_range": [min(p["ratio"] for p in per_round), max(p["ratio"] for p in per_round)],
    "ratio_of_means": mean_ratio(range(n)),
    "ratio_of_means_ci95": [boot[50], boot[1949]],
    **({"stage_ratio_of_means": {
        s: sum(p["candle_stages_ms"][s] for p in per_round)
           / sum(p["lerobot_stages_ms"][s] for p in per_round)
        for s in ("vision", "prefix", "denoise")}} if "lerobot_stages_ms" in per_round[0] else {}),
    "rounds": per_round,
}, indent=1))
PY
rm -f "$out"
