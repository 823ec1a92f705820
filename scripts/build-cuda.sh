#!/usr/bin/env bash
# Builds `fibvla` with candle's CUDA backend (`--features cuda`) on a machine
# with no system CUDA and no GPU: nvcc, the headers and the libraries come
# from NVIDIA's PyPI wheels in a venv, a CUDA_ROOT of links is laid out the
# way candle-kernels (cudaforge) and cudarc look for one, and libcuda.so
# (the driver, absent without a GPU) is replaced at link time by a stub
# whose soname is libcuda.so.1, as the toolkit's own lib64/stubs does. The
# binary then loads the real driver where it runs. See docs/gpu.md.
#
#   scripts/build-cuda.sh                     # CUDA 13.0 wheels, sm_90a (H100/H200)
#   CUDA_COMPUTE_CAP=89 scripts/build-cuda.sh # another GPU (89: RTX 4090/L4/L40S)
#   FIBVLA_CUDA_ROOT=/usr/local/cuda scripts/build-cuda.sh   # a real toolkit, no wheels
#
# Knobs (environment):
#   CUDA_COMPUTE_CAP   compute capability of the kernels (default 90, which
#                      cudaforge turns into sm_90a: runs on sm_90 chips only)
#   FIBVLA_CUDA_VENV   the venv of wheels (default .venv-cuda, git-ignored)
#   FIBVLA_CUDA_ROOT   use this toolkit (bin/nvcc, include/, lib64/) instead
#                      of the wheels
#   FIBVLA_CUDA_WHEELS pip specs to install instead of the default CUDA 13.0 set
#   CARGO_TARGET_DIR   default target/cuda
#   CARGO_BUILD_JOBS   default: cargo's (nproc)
#   FIBVLA_CUDA_CLIENT 1 (default) also builds fibvla-client, which
#                      scripts/gpu-check.sh drives the server with
# Idempotent: the venv, the links and the stub are made once and reused;
# cargo rebuilds only what changed. Prints what it used; fails naming what
# is missing.
set -euo pipefail

cd "$(dirname "$0")/.."
ROOT=$PWD

die() { echo "build-cuda: error: $*" >&2; exit 1; }
say() { echo "build-cuda: $*"; }

# CUDA 13.0 matches the driver on the GPU machines this project is lent
# (580.x, CUDA 13.0): PTX from a newer nvcc is refused by an older driver
# (CUDA_ERROR_UNSUPPORTED_PTX_VERSION), and cudarc 0.19 knows 11.4 ... 13.4.
# The cu12 wheels (12.x) ship ptxas but no nvcc, so 13.x it is.
DEFAULT_WHEELS=(
  'nvidia-cuda-nvcc==13.0.*'
  'nvidia-nvvm==13.0.*'
  'nvidia-cuda-crt==13.0.*'
  'nvidia-cuda-runtime==13.0.*'
  'nvidia-cuda-cccl==13.0.*'
  'nvidia-cuda-nvrtc==13.0.*'
  'nvidia-cublas==13.0.*'
  'nvidia-curand==10.4.0.*'
)

export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$ROOT/target/cuda}"
VENV="${FIBVLA_CUDA_VENV:-$ROOT/.venv-cuda}"
SHIM="$CARGO_TARGET_DIR/cuda-root"   # the assembled CUDA_ROOT (links + stub)

command -v cargo >/dev/null || die "cargo not found (install Rust: see README.md)"
command -v cc >/dev/null || command -v gcc >/dev/null \
  || die "no C compiler (cc/gcc): nvcc needs one as its host compiler (apt-get install build-essential)"
CC_BIN=$(command -v cc || command -v gcc)

if [[ -n "${FIBVLA_CUDA_ROOT:-}" ]]; then
  CUDA_SRC="$FIBVLA_CUDA_ROOT"
  [[ -x "$CUDA_SRC/bin/nvcc" ]] || die "FIBVLA_CUDA_ROOT=$CUDA_SRC has no bin/nvcc"
  say "toolkit: $CUDA_SRC (FIBVLA_CUDA_ROOT, no wheels)"
else
  command -v python3 >/dev/null || die "python3 not found (needed for the venv of NVIDIA wheels)"
  if [[ -n "${FIBVLA_CUDA_WHEELS:-}" ]]; then
    read -r -a WHEELS <<<"$FIBVLA_CUDA_WHEELS"
  else
    WHEELS=("${DEFAULT_WHEELS[@]}")
  fi
  STAMP="$VENV/.fibvla-wheels"
  if [[ ! -f "$STAMP" || "$(cat "$STAMP")" != "${WHEELS[*]}" ]]; then
    say "installing into $VENV: ${WHEELS[*]}"
    [[ -x "$VENV/bin/python" ]] || python3 -m venv "$VENV" \
      || die "python3 -m venv failed (Debian: apt-get install python3-venv)"
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check "${WHEELS[@]}" \
      || die "pip could not install the NVIDIA wheels (is PyPI reachable?)"
    echo "${WHEELS[*]}" >"$STAMP"
  else
    say "wheels already in $VENV"
  fi
  SITE=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
  CUDA_SRC="$SITE/nvidia/cu13"
  [[ -x "$CUDA_SRC/bin/nvcc" ]] || die "no nvcc in $CUDA_SRC/bin (wheel nvidia-cuda-nvcc missing or not a 13.x one?)"
fi

# The CUDA_ROOT candle's build scripts see: bin/ include/ nvvm/ from the
# toolkit, lib64/ with unversioned .so links (the wheels ship only
# libfoo.so.N) and lib64/stubs/libcuda.so.
mkdir -p "$SHIM/lib64/stubs"
for d in bin include nvvm; do
  [[ -e "$CUDA_SRC/$d" ]] || die "$CUDA_SRC/$d missing (wheel nvidia-nvvm / nvidia-cuda-crt / nvidia-cuda-runtime?)"
  ln -sfn "$CUDA_SRC/$d" "$SHIM/$d"
done
LIBSRC="$CUDA_SRC/lib"; [[ -d "$CUDA_SRC/lib64" ]] && LIBSRC="$CUDA_SRC/lib64"
for lib in cudart nvrtc cublas cublasLt curand; do
  real=$(find -L "$LIBSRC" -maxdepth 1 -name "lib$lib.so*" ! -name "*alt*" | sort | head -n1)
  [[ -n "$real" ]] || die "lib$lib.so* not found in $LIBSRC (wheel for $lib missing?)"
  ln -sfn "$real" "$SHIM/lib64/lib$lib.so"
done
for f in "$LIBSRC"/*; do   # everything else (libnvrtc-builtins, static libs) as it is
  b=$(basename "$f"); [[ -e "$SHIM/lib64/$b" ]] || ln -sfn "$f" "$SHIM/lib64/$b"
done

# libcuda.so: the driver's library. Use the toolkit's stub where there is
# one, else build a stub defining every driver function cudarc binds (each
# returns CUDA_ERROR_UNKNOWN, 999); it is only linked against, never shipped
# or put on LD_LIBRARY_PATH, so at run time the real libcuda.so.1 is loaded.
STUB="$SHIM/lib64/stubs/libcuda.so"
if [[ -e "$CUDA_SRC/lib64/stubs/libcuda.so" ]]; then
  ln -sfn "$CUDA_SRC/lib64/stubs/libcuda.so" "$STUB"
elif [[ ! -e "$STUB" ]]; then
  cargo fetch --locked -q || die "cargo fetch failed (crates.io unreachable?)"
  CUDARC_VER=$(awk '/^name = "cudarc"$/ {getline; gsub(/[^0-9.]/, ""); print; exit}' Cargo.lock)
  [[ -n "$CUDARC_VER" ]] || die "cudarc is not in Cargo.lock"
  SYS=$(find "${CARGO_HOME:-$HOME/.cargo}/registry/src" -path "*/cudarc-$CUDARC_VER/src/driver/sys/mod.rs" 2>/dev/null | head -n1)
  [[ -f "$SYS" ]] || die "cudarc $CUDARC_VER sources not found under ${CARGO_HOME:-$HOME/.cargo}/registry/src"
  grep -oE '^pub unsafe fn cu[A-Za-z0-9_]+' "$SYS" | awk '{print $4}' | sort -u \
    | awk '{print "int " $1 "(void) { return 999; }"}' >"$SHIM/libcuda-stub.c"
  "$CC_BIN" -shared -fPIC -O0 -Wl,-soname,libcuda.so.1 -o "$STUB" "$SHIM/libcuda-stub.c" \
    || die "could not build the libcuda stub"
  say "libcuda stub: $(wc -l <"$SHIM/libcuda-stub.c") functions from cudarc $CUDARC_VER"
fi

export CUDA_ROOT="$SHIM" CUDA_PATH="$SHIM" CUDA_HOME="$SHIM"
export NVCC="$SHIM/bin/nvcc"
export PATH="$SHIM/bin:$PATH"
export LD_LIBRARY_PATH="$SHIM/lib64${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
# cudaforge compiles kernels on this many threads (default: every core).
export CUDAFORGE_THREADS="${CUDAFORGE_THREADS:-${CARGO_BUILD_JOBS:-$(nproc)}}"

NVCC_VER=$("$NVCC" --version | sed -n 's/.*release \([0-9.]*\),.*/\1/p')
[[ -n "$NVCC_VER" ]] || die "$NVCC --version printed no release (a broken nvcc?)"
say "nvcc $NVCC_VER ($NVCC), host compiler $CC_BIN ($("$CC_BIN" -dumpversion))"
say "CUDA_ROOT=$CUDA_ROOT CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP CARGO_TARGET_DIR=$CARGO_TARGET_DIR"

# `-p fibvla --features cuda` as docker/Dockerfile.cuda builds it, into
# its own target dir (it never evicts the CPU build's artifacts). The
# client (no CUDA in it), which scripts/gpu-check.sh drives the server
# with, goes in the same cargo call: one feature resolution, so the crates
# the two share are built once (`-p fibvla-client` alone would resolve
# them without candle's CUDA features and build them all a second time).
PKGS=(-p fibvla --bin fibvla)
if [[ "${FIBVLA_CUDA_CLIENT:-1}" == 1 ]]; then PKGS+=(-p fibvla-client --bin fibvla-client --features fibvla-client/synthetic); fi
say "cargo build --release --locked ${PKGS[*]} --features fibvla/cuda"
start=$(date +%s)
cargo build --release --locked "${PKGS[@]}" --features fibvla/cuda
say "built in $(( $(date +%s) - start )) s: $CARGO_TARGET_DIR/release/{fibvla,fibvla-client}"
say "run it with the CUDA libraries on the loader path, e.g."
say "  LD_LIBRARY_PATH=$SHIM/lib64 $CARGO_TARGET_DIR/release/fibvla ... --device cuda"
say "(libcuda.so.1 comes from the GPU driver; this machine needs one to run it)"
