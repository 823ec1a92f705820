#!/usr/bin/env bash
# The GPU check: run on a machine with an NVIDIA GPU and its driver (not in
# CI). Writes everything into $OUT (default ./gpu-check-out):
#   gpu-check.log      the whole log
#   env.txt            nvidia-smi, the binaries' build, ldd of fibvla
#   parity.json        CPU server vs CUDA server on the same random `tiny`
#                      checkpoint, same inputs and noise: max |Δ first action|
#   latency.json       `fibvla serve --device cuda` per geometry (small,
#                      full) and view count (1, 2, 3): server and round-trip
#                      milliseconds per inference, p50/p90, and /metrics
#   bench-model-*.json `fibvla bench model --device cuda`, only where the
#                      binary has that flag (it has not yet: CPU only)
#   summary.json       one object with the headline numbers
# Exit 0 when every step that ran passed; 1 when one failed (the others
# still ran); 2 when nothing could run (no GPU, no binary).
#
#   scripts/gpu-check.sh                   # everything (~5-8 min on an H100)
#   GPU_CHECK_FULL=0 scripts/gpu-check.sh  # skip the 3.3 B `full` geometry
#
# Binaries: FIBVLA_BIN (default target/cuda/release/fibvla, built by
# scripts/build-cuda.sh when missing and cargo is there) and
# FIBVLA_CLIENT_BIN (default target/cuda/release/fibvla-client). The CUDA
# libraries (cudart, cublas, cublasLt, curand, nvrtc 13) are looked for in
# FIBVLA_CUDA_LIBS, the wheels build-cuda.sh installed, python3's nvidia
# wheels (PyTorch's) and /usr/local/cuda. See docs/gpu.md.
set -euo pipefail
cd "$(dirname "$0")/.."

OUT="${OUT:-$PWD/gpu-check-out}"
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
exec > >(tee -a "$OUT/gpu-check.log") 2>&1

ITERS="${GPU_CHECK_ITERS:-30}"          # inferences timed per geometry
WARMUP="${GPU_CHECK_WARMUP:-3}"
FULL="${GPU_CHECK_FULL:-1}"
VIEWS="${GPU_CHECK_VIEWS:-1 2 3}"
WORK="${GPU_CHECK_DIR:-target/gpu-check}"  # generated checkpoints (reused)
PRESETS=small
if [[ "$FULL" == 1 ]]; then PRESETS="small full"; fi
GRPC=127.0.0.1:50951 HTTP=127.0.0.1:50981
L=5                                      # execute steps: one inference per L steps
FAILED=0

log() { echo "gpu-check: $*"; }
fail() { log "FAILED: $*"; FAILED=1; }
die() { log "error: $*"; exit 2; }

command -v python3 >/dev/null || die "python3 is needed (JSON, the comparisons)"
# GPU_CHECK_DEVICE=cpu runs every step on the CPU instead (a dry run of
# this script where there is no GPU; its numbers mean nothing).
DEVICE="${GPU_CHECK_DEVICE:-cuda}"
if [[ "$DEVICE" == cpu ]]; then
  GPU="none (GPU_CHECK_DEVICE=cpu: dry run)"
  echo "$GPU" >"$OUT/env.txt"
else
  command -v nvidia-smi >/dev/null || die "nvidia-smi not found: no NVIDIA driver on this machine"
  nvidia-smi >"$OUT/env.txt" 2>&1 || die "nvidia-smi failed (no GPU visible?): $(tail -1 "$OUT/env.txt")"
  GPU=$(nvidia-smi --query-gpu=name,compute_cap,driver_version --format=csv,noheader | head -n1)
fi
log "GPU: $GPU"

# --- the CUDA libraries ------------------------------------------------------
cuda_libs() {
  local d
  for d in ${FIBVLA_CUDA_LIBS:-} target/cuda/cuda-root/lib64 \
      $(python3 - <<'PY' 2>/dev/null
import glob, site, sys
for p in site.getsitepackages() + [site.getusersitepackages()]:
    for d in sorted(glob.glob(p + "/nvidia/cu13/lib")) + sorted(glob.glob(p + "/nvidia/*/lib")):
        print(d)
PY
      ) /usr/local/cuda/lib64 /usr/local/cuda/targets/x86_64-linux/lib; do
    if [[ -d "$d" ]]; then printf '%s:' "$d"; fi
  done
  return 0
}
LIBS=$(cuda_libs)
export LD_LIBRARY_PATH="$LIBS${LD_LIBRARY_PATH:-}"

# --- the binaries --------------------------------------------------------------
BIN="${FIBVLA_BIN:-target/cuda/release/fibvla}"
CLIENT="${FIBVLA_CLIENT_BIN:-target/cuda/release/fibvla-client}"
# Carried compressed (the binary is ~88 MB, a device's carry is 64 MiB):
# `xz -k -T2 target/cuda/release/{fibvla,fibvla-client}` there, unpacked here.
for b in "$BIN" "$CLIENT"; do
  if [[ ! -x "$b" && -f "$b.xz" ]]; then
    log "unpacking $b.xz"
    if command -v xz >/dev/null; then xz -dc "$b.xz" >"$b.tmp"
    else python3 -c 'import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2], "wb"))' "$b.xz" "$b.tmp"
    fi
    chmod +x "$b.tmp" && mv "$b.tmp" "$b"
  fi
done
if [[ ! -x "$BIN" || ! -x "$CLIENT" ]]; then
  if command -v cargo >/dev/null; then
    log "no CUDA build at $BIN / $CLIENT: running scripts/build-cuda.sh"
    scripts/build-cuda.sh || die "scripts/build-cuda.sh failed"
  else
    die "no $BIN / $CLIENT and no cargo here: build with scripts/build-cuda.sh on another machine and bring target/cuda/release/{fibvla,fibvla-client}"
  fi
fi
{
  echo "== $BIN --version"; "$BIN" --version
  echo "== ldd $BIN"; ldd "$BIN"
  echo "LD_LIBRARY_PATH=$LD_LIBRARY_PATH"
} >>"$OUT/env.txt" 2>&1
if ldd "$BIN" | grep -q 'not found'; then
  ldd "$BIN" | grep 'not found'
  die "libraries missing for $BIN (set FIBVLA_CUDA_LIBS to a folder with libcudart.so.13, libcublas.so.13, libcublasLt.so.13, libcurand.so.10, libnvrtc.so.13)"
fi
log "fibvla: $("$BIN" --version), libraries resolve"

# --- helpers ------------------------------------------------------------------
SERVER_PID=""
stop_server() {
  if [[ -n "$SERVER_PID" ]]; then
    kill "$SERVER_PID" 2>/dev/null || true
    wait "$SERVER_PID" 2>/dev/null || true
    SERVER_PID=""
  fi
}
trap stop_server EXIT

http_get() {  # URL FILE: 0 when the answer was 200
  python3 - "$1" "$2" <<'PY'
import sys, urllib.request
try:
    with urllib.request.urlopen(sys.argv[1], timeout=5) as r:
        open(sys.argv[2], "wb").write(r.read())
        sys.exit(0 if r.status == 200 else 1)
except Exception:
    sys.exit(1)
PY
}

# start_server DEVICE CHECKPOINT NAME: serves until ready (warm-up inference
# done on DEVICE) or fails; the log is $OUT/serve-NAME.log.
start_server() {
  local device=$1 ckpt=$2 name=$3 waited=0 limit=${4:-300}
  "$BIN" serve --device "$device" --checkpoint "$ckpt" --grpc-addr "$GRPC" \
    --http-addr "$HTTP" --openpi-addr "" --no-zenoh --execute-steps "$L" \
    --max-batch 1 --log-level warn >"$OUT/serve-$name.log" 2>&1 &
  SERVER_PID=$!
  until http_get "http://$HTTP/readyz" /dev/null; do
    if ! kill -0 "$SERVER_PID" 2>/dev/null; then
      SERVER_PID=""
      log "server ($device, $name) exited: $(tail -3 "$OUT/serve-$name.log")"
      return 1
    fi
    (( waited++ >= limit )) && { log "server ($device, $name) not ready after ${limit} s"; stop_server; return 1; }
    sleep 1
  done
  log "server ready on $device ($name) after ~${waited} s (load + warm-up inference)"
}

# run_client N FILE: N inferences (unary, 224x224 JPEG frames), JSON lines.
run_client() {
  timeout 600 "$CLIENT" --server "http://$GRPC" --unary --json --steps $(( $1 * L )) \
    --width 224 --height 224 >"$2"
}

# make_ckpt PRESET VIEWS DIR: a random pi0 checkpoint (seed 0) with VIEWS
# cameras. The weights do not depend on the cameras (only config.json does),
# so the views>1 folders link the 1-view weights and extend its config.
make_ckpt() {
  local preset=$1 views=$2 dir=$3 base="$WORK/$1-1view"
  if [[ ! -f "$base/model.safetensors" ]]; then
    log "make-checkpoint --preset $preset (1 view) -> $base"
    timeout 900 "$BIN" make-checkpoint --preset "$preset" --cameras image --out "$base" >/dev/null \
      || { log "make-checkpoint --preset $preset failed"; rm -rf "$base"; return 1; }
  fi
  [[ "$views" == 1 ]] && return 0
  mkdir -p "$dir" || return 1
  local f
  for f in "$base"/*; do [[ "$(basename "$f")" == config.json ]] || ln -sfn "$(cd "$base" && pwd)/$(basename "$f")" "$dir/"; done
  python3 - "$base/config.json" "$dir/config.json" "$views" <<'PY' || return 1
import json, sys
c = json.load(open(sys.argv[1]))
feats = c["input_features"]
img = feats["observation.images.image"]
out = {}
for k, v in feats.items():
    out[k] = v
    if k == "observation.images.image":
        for i in range(1, int(sys.argv[3])):
            out[f"observation.images.view{i}"] = dict(img)
c["input_features"] = out
json.dump(c, open(sys.argv[2], "w"), indent=2)
PY
  [[ -f "$dir/config.json" ]]
}

# Python helpers: `stats FILE WARMUP` (p50/p90 of one client run),
# `append LATENCY.json GEOMETRY VIEWS FILE WARMUP`.
HELPER="$WORK/gpu_check_helper.py"
mkdir -p "$WORK"
cat >"$HELPER" <<'PY'
import json, math, sys

def pct(xs, q):
    xs = sorted(xs)
    return xs[max(0, math.ceil(len(xs) * q) - 1)] if xs else None

def stats(rows_path, warmup):
    rows = [json.loads(l) for l in open(rows_path) if l.strip()]
    chunks = [r for r in rows if "server_ms" in r][int(warmup):]
    s = [r["server_ms"] for r in chunks]
    t = [r["round_trip_ms"] for r in chunks]
    return {"n": len(chunks),
            "server_ms": {"p50": pct(s, .5), "p90": pct(s, .9), "min": min(s, default=None)},
            "round_trip_ms": {"p50": pct(t, .5), "p90": pct(t, .9), "min": min(t, default=None)}}

cmd, args = sys.argv[1], sys.argv[2:]
if cmd == "append":
    path, geometry, views, rows, warmup = args
    s = stats(rows, warmup)
    allr = json.load(open(path))
    allr.append({"geometry": geometry, "views": int(views), **s})
    json.dump(allr, open(path, "w"), indent=1)
    if not s["n"]:
        sys.exit(f"gpu-check: {geometry} {views} view(s): no chunks came back")
    print(f"gpu-check: {geometry} {views} view(s): server p50 {s['server_ms']['p50']:.2f} ms, "
          f"round trip p50 {s['round_trip_ms']['p50']:.2f} ms (n={s['n']})")
else:
    sys.exit(f"unknown helper command {cmd}")
PY

mkdir -p "$WORK"
echo '{}' >"$OUT/parity.json"; echo '[]' >"$OUT/latency.json"

# --- 1. parity: the same tiny checkpoint on CPU and on CUDA --------------------
# LeRobot's own fixture (tests/fixtures/pi0_tiny) is checked on CPU by the
# parity tests; `fibvla infer` reads it on CPU only. Here the CUDA kernels are
# checked against the CPU path, which that fixture pins to LeRobot: same
# weights (seed 0), same frames, same noise (session seed 0), f32 on both.
PARITY_TOL="${GPU_CHECK_PARITY_TOL:-1e-4}"
log "1. parity: tiny checkpoint, CPU vs $DEVICE (tolerance $PARITY_TOL)"
TINY="$WORK/tiny-1view"
if make_ckpt tiny 1 "$TINY" \
    && start_server cpu "$TINY" tiny-cpu && run_client 8 "$OUT/parity-cpu.jsonl" && stop_server \
    && start_server "$DEVICE" "$TINY" tiny-"$DEVICE" && run_client 8 "$OUT/parity-cuda.jsonl" && stop_server; then
  python3 - "$OUT/parity-cpu.jsonl" "$OUT/parity-cuda.jsonl" "$PARITY_TOL" >"$OUT/parity.json" <<'PY' || fail "parity over tolerance (see parity.json)"
import json, sys
load = lambda p: [json.loads(l) for l in open(p) if l.strip() and "first_action" in l]
cpu, gpu = load(sys.argv[1]), load(sys.argv[2])
assert cpu and len(cpu) == len(gpu), f"{len(cpu)} CPU chunks, {len(gpu)} CUDA chunks"
d = max(abs(a - b) for c, g in zip(cpu, gpu) for a, b in zip(c["first_action"], g["first_action"]))
scale = max(abs(a) for c in cpu for a in c["first_action"])
tol = float(sys.argv[3])
print(json.dumps({"chunks": len(cpu), "max_abs_diff_first_action": d, "max_abs_action": scale,
                  "tolerance": tol, "pass": d <= tol}))
sys.exit(0 if d <= tol else 1)
PY
  log "parity: $(cat "$OUT/parity.json")"
else
  stop_server; fail "parity run did not complete (see serve-tiny-*.log)"
fi

# --- 2. `fibvla bench model --device cuda`, where the binary has the flag -------
if "$BIN" bench model --help | grep -q -- '--device'; then
  for preset in $PRESETS; do
    log "2. bench model --device cuda --preset $preset"
    timeout 900 "$BIN" bench model --device "$DEVICE" --preset "$preset" --dir "$WORK" \
      --iters "$ITERS" --warmup "$WARMUP" --json >"$OUT/bench-model-$preset.json" \
      || fail "bench model --preset $preset"
  done
else
  log "2. skipped: 'fibvla bench model' has no --device (it runs on CPU only); timing through the server instead"
fi

# --- 3. latency through `fibvla serve --device cuda` ---------------------------
for preset in $PRESETS; do
  for v in $VIEWS; do
    dir="$WORK/$preset-${v}view"; name="$preset-${v}view"
    log "3. latency: $preset geometry, $v view(s)"
    if make_ckpt "$preset" "$v" "$dir" && start_server "$DEVICE" "$dir" "$name" 900 \
        && run_client $(( ITERS + WARMUP )) "$OUT/latency-$name.jsonl"; then
      http_get "http://$HTTP/metrics" "$OUT/metrics-$name.txt" || true
      stop_server
      python3 "$HELPER" append "$OUT/latency.json" "$preset" "$v" "$OUT/latency-$name.jsonl" "$WARMUP" \
        || fail "latency $name: no result"
    else
      stop_server; fail "latency $name"
    fi
  done
done

# --- summary -------------------------------------------------------------------
python3 - "$OUT" "$GPU" "$FAILED" <<'PY'
import json, sys, os
out, gpu, failed = sys.argv[1], sys.argv[2], sys.argv[3] == "1"
# realtime-vla's pi0 on an RTX 4090, 1/2/3 views (ms); the goal: within 2x on an H100.
target = {1: 23.6, 2: 32.9, 3: 39.2}
lat = json.load(open(os.path.join(out, "latency.json")))
full = {r["views"]: r["server_ms"]["p50"] for r in lat if r["geometry"] == "full"}
print(json.dumps({
    "gpu": gpu,
    "parity": json.load(open(os.path.join(out, "parity.json"))),
    "latency": lat,
    "full_vs_realtime_vla_4090": {v: {"ours_ms": full[v], "target_ms": t, "ratio": full[v] / t, "within_2x": full[v] <= 2 * t}
                                  for v, t in target.items() if v in full},
    "failed": failed,
}, indent=1), file=open(os.path.join(out, "summary.json"), "w"))
PY
log "summary: $OUT/summary.json"
cat "$OUT/summary.json"
exit "$FAILED"
