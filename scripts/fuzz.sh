#!/usr/bin/env bash
# Bounded fuzzing of the server's input decoders (docs/fuzzing.md).
#
#   scripts/fuzz.sh [SECONDS_PER_TARGET] [TARGET...]
#
# Builds the cargo-fuzz targets in server/fuzz (libFuzzer + AddressSanitizer),
# runs each for SECONDS_PER_TARGET (default 30) from the committed seeds plus
# the corpus grown by earlier runs, prints executions and crashes per target
# and exits non-zero if any target crashed (or failed to build or run).
#
# Environment: FUZZ_TOOLCHAIN=nightly|stable forces a toolchain (default:
# nightly when rustup has one, else stable with RUSTC_BOOTSTRAP=1);
# FUZZ_ARGS adds libFuzzer flags (e.g. "-jobs=4 -workers=4").
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

SECS="${1:-30}"
shift || true
ALL_TARGETS=(image_decode proto_observation openpi_msgpack)
if [ "$#" -gt 0 ]; then TARGETS=("$@"); else TARGETS=("${ALL_TARGETS[@]}"); fi
case "$SECS" in '' | *[!0-9]*) echo "fuzz.sh: SECONDS_PER_TARGET must be a whole number, got '$SECS'" >&2; exit 2 ;; esac

FUZZ_DIR="server/fuzz"
TARGET_DIR="$ROOT/target/fuzz"
WORK="$TARGET_DIR/work"
TOOLS="$ROOT/.tools"
export PATH="$TOOLS/bin:$PATH"

# cargo-fuzz, project-local (git-ignored), installed once.
if ! command -v cargo-fuzz >/dev/null 2>&1; then
    echo "== installing cargo-fuzz into $TOOLS"
    nice -n 10 cargo install --locked cargo-fuzz --root "$TOOLS"
fi

# libFuzzer's sanitizer flags are unstable: nightly if available, else
# stable told to accept them.
toolchain="${FUZZ_TOOLCHAIN:-}"
if [ -z "$toolchain" ]; then
    if command -v rustup >/dev/null 2>&1 && rustup toolchain list | grep -q '^nightly'; then
        toolchain=nightly
    else
        toolchain=stable
    fi
fi
CARGO=(cargo)
if [ "$toolchain" = nightly ]; then
    CARGO=(cargo +nightly)
else
    command -v rustup >/dev/null 2>&1 && CARGO=(cargo +stable)
    export RUSTC_BOOTSTRAP=1
fi
echo "== toolchain: $toolchain ($("${CARGO[@]}" --version))"

# Many codegen units: a much shorter build for slightly slower runs.
COMMON=(--fuzz-dir "$FUZZ_DIR" --target-dir "$TARGET_DIR" --codegen-units 16)

start=$(date +%s)
echo "== building ${TARGETS[*]}"
for t in "${TARGETS[@]}"; do
    nice -n 10 "${CARGO[@]}" fuzz build "${COMMON[@]}" "$t"
done
echo "== build took $(($(date +%s) - start)) s"

status=0
declare -A EXECS CRASHES
for t in "${TARGETS[@]}"; do
    corpus="$WORK/corpus/$t"
    artifacts="$WORK/artifacts/$t"
    log="$WORK/logs/$t.log"
    mkdir -p "$corpus" "$artifacts" "$(dirname "$log")"
    before=$(find "$artifacts" -type f | wc -l)
    echo "== fuzzing $t for ${SECS}s (log: $log)"
    # New inputs go to the first corpus directory; the seeds are read only.
    set +e
    # shellcheck disable=SC2086 # FUZZ_ARGS is a list of flags
    "${CARGO[@]}" fuzz run "${COMMON[@]}" "$t" "$corpus" "$FUZZ_DIR/seeds/$t" -- \
        -max_total_time="$SECS" -timeout=30 -print_final_stats=1 \
        -artifact_prefix="$artifacts/" ${FUZZ_ARGS:-} >"$log" 2>&1
    rc=$?
    set -e
    execs=$(sed -n 's/^stat::number_of_executed_units: *\([0-9]*\).*/\1/p' "$log" | tail -n 1)
    if [ -z "$execs" ]; then
        execs=$(sed -n 's/^#\([0-9]*\)[[:space:]]*DONE.*/\1/p' "$log" | tail -n 1)
    fi
    crashes=$(($(find "$artifacts" -type f | wc -l) - before))
    if [ "$rc" -ne 0 ] && [ "$crashes" -eq 0 ]; then
        # Died without an artifact (build, setup or sanitizer failure).
        crashes=1
    fi
    EXECS[$t]="${execs:-0}"
    CRASHES[$t]="$crashes"
    if [ "$crashes" -ne 0 ]; then
        status=1
        echo "!! $t: exit $rc; the panic (if any) and the last lines of $log:"
        grep -m 1 -A 4 "panicked at" "$log" || true
        tail -n 25 "$log"
        find "$artifacts" -type f | sort | sed 's/^/!! artifact: /'
    fi
done

echo "== fuzz summary (${SECS}s per target, toolchain $toolchain)"
printf '%-20s %12s %8s\n' target executions crashes
for t in "${TARGETS[@]}"; do
    printf '%-20s %12s %8s\n' "$t" "${EXECS[$t]}" "${CRASHES[$t]}"
done
if [ "$status" -ne 0 ]; then
    echo "fuzz: crashes found; reproduce with: cargo +nightly fuzz run --fuzz-dir $FUZZ_DIR --target-dir target/fuzz TARGET ARTIFACT" >&2
fi
exit "$status"
