#!/usr/bin/env bash
# Installs what the integration tests need besides the Rust toolchain:
# Debian's Chromium (the dashboard's browser test), HAProxy (the fleet
# test's balancer) and a Python virtualenv
# (.venv-test) with the independent peers: grpcio, eclipse-zenoh,
# openpi-client, prometheus_client, Playwright. Idempotent.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"

say() { printf 'setup-test-env: %s\n' "$*"; }

# Debian packages: Chromium (the dashboard's browser test) and HAProxy (the
# gRPC fleet test's load balancer).
need=()
command -v chromium >/dev/null 2>&1 || need+=(chromium chromium-driver)
command -v haproxy >/dev/null 2>&1 || [ -x /usr/sbin/haproxy ] || need+=(haproxy)
if [ "${#need[@]}" -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    say "installing ${need[*]} (apt)"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
  else
    say "WARNING: ${need[*]} missing and cannot be installed here (need root + apt); the browser and fleet tests will fail"
  fi
fi
say "chromium: $(chromium --version 2>/dev/null | head -1); haproxy: $( (haproxy -v 2>/dev/null || /usr/sbin/haproxy -v 2>/dev/null) | head -1)"

py="${FIBVLA_PYTHON:-python3}"
venv="$root/.venv-test"
stamp="$venv/.requirements.sha256"
want="$(sha256sum tests/python/requirements.txt | cut -d' ' -f1)"
if [ -x "$venv/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  say ".venv-test up to date"
else
  say "creating .venv-test with $($py --version)"
  "$py" -m venv "$venv"
  "$venv/bin/pip" install -q --upgrade pip
  "$venv/bin/pip" install -q --retries 10 --timeout 60 -r tests/python/requirements.txt \
    || "$venv/bin/pip" install -q --retries 10 --timeout 60 -r tests/python/requirements.txt
  echo "$want" > "$stamp"
  say "installed: $("$venv/bin/pip" freeze | grep -ciE '^(grpcio|eclipse-zenoh|openpi-client|prometheus.client|playwright)') peer packages"
fi
