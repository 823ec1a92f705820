#!/usr/bin/env bash
# The loopback fleet check on its own: three `fibvla serve` replicas behind
# HAProxy (docker/haproxy.cfg), 24 gRPC sessions per phase: placement,
# bit-exactness against one server, a replica killed mid-run, a drain, a
# replica added later, then chunks/s with 1, 2 and 3 replicas.
#
#   scripts/fleet.sh [--json]
#
# Prints the test's figures as one JSON object (with --json, nothing else
# on stdout). Needs haproxy (scripts/setup-test-env.sh installs it).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
json=0
[ "${1:-}" = "--json" ] && json=1
report="$(mktemp)"
trap 'rm -f "$report"' EXIT
log=/dev/stderr
[ "$json" = 1 ] || log=/dev/stdout
FIBVLA_FLEET_REPORT="$report" cargo test --workspace --locked --test integration -- \
  fleet::a_fleet_behind_haproxy --nocapture >"$log" 2>&1
if [ "$json" = 1 ]; then
  cat "$report"; echo
else
  python3 -m json.tool "$report"
fi
