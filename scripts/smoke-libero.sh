#!/usr/bin/env bash
# Smoke closed loop in LIBERO through `fibvla serve` (issue 10), for CI.
#
# Installs/updates .venv-sims (scripts/setup-sims.sh), builds `fibvla`, makes a
# tiny LIBERO-shaped random checkpoint (8-d state, 7-d action, cameras image +
# wrist_image, FibVLA history), serves it on free loopback ports and runs one
# LIBERO-10 episode (task 0, capped at 60 control steps) with
# client/python/libero_eval.py, first over the openpi websocket protocol, then
# over Zenoh. For each mode it checks that
#   - the eval exited 0 and its JSON has no error;
#   - every control step got an action (observations/actions counted by the
#     client; a step without an action makes the eval fail);
#   - the episode ran to its cap, or ended early with success;
#   - the server saw the frames it should have: over Zenoh every control step
#     (session steps_seen == steps: full history), over openpi one frame per
#     request (steps_seen == requests == ceil(steps / replan): sparse). Sessions
#     close when the episode ends, so this is checked twice: with the deltas of
#     the /metrics counters fibvla_observations_total and fibvla_chunks_total
#     around each run (exact), and by polling /api/sessions/{id} while the run
#     is live (the session must show up with the eval's session id; its last
#     steps_seen/requests must match).
# Exits non-zero with "smoke-libero: FAIL: <what>" on any failure; the server
# is killed on exit.
#
# Environment: SMOKE_LIBERO_STEPS (default 60), SMOKE_LIBERO_TASK (default 0),
# SMOKE_LIBERO_KEEP=1 keeps the work directory (server log, JSON) for a look,
# SMOKE_LIBERO_SETUP_ARGS (e.g. --no-apt) is passed to scripts/setup-sims.sh.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

STEPS="${SMOKE_LIBERO_STEPS:-60}"
TASK="${SMOKE_LIBERO_TASK:-0}"
say() { printf '[smoke-libero] %s\n' "$*"; }
fail() { printf '[smoke-libero] FAIL: %s\n' "$*" >&2; exit 1; }
t0=$(date +%s)

work="$(mktemp -d "${TMPDIR:-/tmp}/smoke-libero.XXXXXX")"
server_pid=""
child_pid=""
cleanup() {
  local rc=$?
  if [ -n "$child_pid" ] && kill -0 "$child_pid" 2>/dev/null; then
    kill "$child_pid" 2>/dev/null || true
    wait "$child_pid" 2>/dev/null || true
  fi
  if [ -n "$server_pid" ] && kill -0 "$server_pid" 2>/dev/null; then
    kill "$server_pid" 2>/dev/null || true
    for _ in $(seq 50); do kill -0 "$server_pid" 2>/dev/null || break; sleep 0.1; done
    kill -9 "$server_pid" 2>/dev/null || true
    wait "$server_pid" 2>/dev/null || true
  fi
  if [ "$rc" -ne 0 ] && [ -f "$work/server.log" ]; then
    echo "[smoke-libero] last lines of the server log ($work/server.log):" >&2
    tail -n 25 "$work/server.log" >&2 || true
  fi
  if [ "${SMOKE_LIBERO_KEEP:-0}" = "1" ] || [ "$rc" -ne 0 ]; then
    echo "[smoke-libero] work directory kept: $work" >&2
  else
    rm -rf "$work"
  fi
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM
# Long steps run in the background and are waited for, so that a signal is handled
# at once (bash defers traps while a foreground child runs) and cleanup can stop them.
run() { "$@" & child_pid=$!; local rc=0; wait "$child_pid" || rc=$?; child_pid=""; return "$rc"; }

say "simulators: scripts/setup-sims.sh ${SMOKE_LIBERO_SETUP_ARGS:-}"
# shellcheck disable=SC2086
run scripts/setup-sims.sh ${SMOKE_LIBERO_SETUP_ARGS:-} > "$work/setup-sims.log" 2>&1 \
  || { tail -n 30 "$work/setup-sims.log" >&2; fail "scripts/setup-sims.sh (log above)"; }
tail -n 2 "$work/setup-sims.log"
PY="$root/.venv-sims/bin/python"
[ -x "$PY" ] || fail ".venv-sims/bin/python missing after scripts/setup-sims.sh"

# The same package set as scripts/smoke-train.sh: another set unifies other
# dependency features and rebuilds candle & co. (12 min on 2 cores).
say "build: cargo build --locked -p fibvla --bin fibvla -p fibvla-sim --bin fibvla-sim"
run cargo build --locked -p fibvla --bin fibvla -p fibvla-sim --bin fibvla-sim \
  || fail "cargo build -p fibvla --bin fibvla"
bin="$root/target/debug/fibvla"

say "checkpoint: tiny, LIBERO-shaped (state 8, action 7, cameras image,wrist_image, history fibvla)"
"$bin" make-checkpoint --preset tiny --state-dim 8 --action-dim 7 --cameras image,wrist_image \
  --history fibvla --out "$work/ckpt" > "$work/make-checkpoint.log" 2>&1 \
  || { cat "$work/make-checkpoint.log" >&2; fail "fibvla make-checkpoint"; }

# Four distinct free loopback ports (bind to port 0, read it back, release).
read -r P_GRPC P_HTTP P_OPENPI P_ZENOH < <("$PY" - <<'PY'
import socket
socks = [socket.socket() for _ in range(4)]
for s in socks:
    s.bind(("127.0.0.1", 0))
print(*[s.getsockname()[1] for s in socks])
for s in socks:
    s.close()
PY
)
HTTP="http://127.0.0.1:$P_HTTP"
OPENPI="ws://127.0.0.1:$P_OPENPI"
ZENOH="tcp/127.0.0.1:$P_ZENOH"

say "serve: grpc :$P_GRPC, http :$P_HTTP, openpi :$P_OPENPI, zenoh $ZENOH (configs/libero.toml)"
NO_COLOR=1 "$bin" serve --config configs/libero.toml --checkpoint "$work/ckpt" \
  --grpc-addr "127.0.0.1:$P_GRPC" --http-addr "127.0.0.1:$P_HTTP" \
  --openpi-addr "127.0.0.1:$P_OPENPI" --zenoh-listen "$ZENOH" > "$work/server.log" 2>&1 &
server_pid=$!
ready=0
for _ in $(seq 240); do
  kill -0 "$server_pid" 2>/dev/null || fail "fibvla serve exited during start-up"
  if "$PY" -c "import urllib.request,sys; urllib.request.urlopen('$HTTP/readyz', timeout=2)" 2>/dev/null; then
    ready=1; break
  fi
  sleep 0.5
done
[ "$ready" -eq 1 ] || fail "fibvla serve not ready at $HTTP/readyz within 120 s"
say "server ready ($(( $(date +%s) - t0 )) s since the smoke started)"

cat > "$work/check.py" <<'PY'
"""Runs libero_eval.py in one mode against the server and checks what the client and the server saw."""
import json
import math
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

mode, server, http, task, steps_cap, out_json = sys.argv[1:7]
steps_cap = int(steps_cap)
errors = []


def get_json(path):
    with urllib.request.urlopen(http + path, timeout=5) as r:
        return json.loads(r.read())


def metrics():
    """OpenMetrics text -> {'name{labels}': value} (samples only)."""
    with urllib.request.urlopen(http + "/metrics", timeout=5) as r:
        text = r.read().decode()
    out = {}
    for line in text.splitlines():
        if line.startswith("#") or not line.strip():
            continue
        m = re.match(r"^(\S+?(?:\{[^}]*\})?)\s+(\S+)", line)
        if m:
            out[m.group(1)] = float(m.group(2))
    return out


def total(m, name):
    return sum(v for k, v in m.items() if k == name or k.startswith(name + "{"))


seen = {}  # session id -> last summary polled while it was open
stop = threading.Event()


def poll():
    while not stop.is_set():
        try:
            for s in get_json("/api/sessions")["sessions"]:
                seen[s["session_id"]] = s
            for sid in list(seen):
                try:
                    seen[sid] = get_json("/api/sessions/" + urllib.request.quote(sid, safe=""))
                except urllib.error.HTTPError:
                    pass  # closed
        except (urllib.error.URLError, OSError, ValueError):
            pass
        stop.wait(0.05)


before = metrics()
poller = threading.Thread(target=poll, daemon=True)
poller.start()
cmd = [sys.executable, "client/python/libero_eval.py", "--mode", mode, "--server", server, "--suite", "libero_10",
       "--tasks", task, "--episodes", "1", "--max-steps", str(steps_cap), "--json", "--progress"]
print("[smoke-libero] $", " ".join(cmd), flush=True)
t = time.time()
p = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)


def on_term(signum, frame):  # the smoke is being stopped: stop the eval too
    p.terminate()
    sys.exit(128 + signum)


signal.signal(signal.SIGTERM, on_term)
stdout, _ = p.communicate()
wall = time.time() - t
time.sleep(0.3)
stop.set()
poller.join()
after = metrics()
open(out_json, "w").write(stdout)

try:
    r = json.loads(stdout.strip().splitlines()[-1])
except (IndexError, ValueError):
    sys.exit(f"[smoke-libero] FAIL: {mode}: libero_eval.py exited {p.returncode} without a JSON line")
if p.returncode != 0 or "error" in r:
    sys.exit(f"[smoke-libero] FAIL: {mode}: libero_eval.py exited {p.returncode}: {r.get('error')}")

ep = r["per_episode"][0] if r.get("per_episode") else {}
steps, requests = r.get("steps", 0), r.get("requests", 0)


def check(ok, what):
    if not ok:
        errors.append(what)


check(r.get("episodes") == 1 and len(r.get("per_episode", [])) == 1, f"episodes = {r.get('episodes')}, expected 1")
check(steps == steps_cap or (ep.get("success") and 0 < steps < steps_cap),
      f"the episode stopped after {steps} steps without success (cap {steps_cap})")
check(r["actions_received"] >= steps, f"{r['actions_received']} actions received for {steps} steps")
check(requests >= 1, "no request was answered")
sid = ep.get("session_id")
check(bool(sid), "the eval reports no server session id")

d_obs = total(after, "fibvla_observations_total") - total(before, "fibvla_observations_total")
d_chunks = total(after, "fibvla_chunks_total") - total(before, "fibvla_chunks_total")
s = seen.get(sid) or {}
if mode == "zenoh":
    # full history: every control step streamed and ingested
    check(r["observations_sent"] == steps, f"client sent {r['observations_sent']} observations for {steps} steps")
    want_frames = steps
    check(d_chunks == requests, f"server produced {d_chunks:.0f} chunks, client received {requests}")
    L = int(s.get("execute_steps") or 0)
    if L:  # a chunk at the aligned steps 0, L, 2L, ... of the session's schedule
        check(requests == math.ceil(steps / L),
              f"zenoh: {requests} chunks for {steps} steps at execute_steps {L}, expected {math.ceil(steps / L)}")
else:
    # sparse: one observation per infer, an infer every replan steps
    replan = int(s.get("execute_steps") or 0)
    if replan:
        check(requests == math.ceil(steps / replan),
              f"openpi: {requests} infer calls for {steps} steps at replan {replan}, expected {math.ceil(steps / replan)}")
    check(r["observations_sent"] == requests, f"client sent {r['observations_sent']} observations for {requests} requests")
    want_frames = requests
    check(d_chunks == requests, f"server produced {d_chunks:.0f} chunks for {requests} openpi requests")
check(d_obs == want_frames, f"server ingested {d_obs:.0f} observations (fibvla_observations_total delta), "
                           f"expected {want_frames}")
if not s:
    errors.append(f"session {sid!r} never showed in /api/sessions while the episode ran "
                  f"(saw {sorted(seen) or 'none'})")
else:
    check(s.get("steps_seen") == want_frames,
          f"session {sid}: steps_seen {s.get('steps_seen')} (last poll while open), expected {want_frames}")
    check(s.get("requests") == requests, f"session {sid}: requests {s.get('requests')}, client got {requests}")

print(f"[smoke-libero] {mode}: {steps} steps ({'success' if ep.get('success') else 'cap'}), {requests} requests, "
      f"{r['actions_received']} actions, server frames {d_obs:.0f} (session {sid}: steps_seen {s.get('steps_seen')}, "
      f"requests {s.get('requests')}), {r.get('control_loop_hz')} steps/s, server latency p50 "
      f"{r['server_latency_ms']['p50']} ms, eval wall {wall:.1f} s", flush=True)
if errors:
    sys.exit("\n".join(f"[smoke-libero] FAIL: {mode}: {e}" for e in errors))
PY

for mode in openpi zenoh; do
  if [ "$mode" = openpi ]; then server="$OPENPI"; else server="$ZENOH"; fi
  run "$PY" "$work/check.py" "$mode" "$server" "$HTTP" "$TASK" "$STEPS" "$work/$mode.json" \
    2> >(grep -v -e 'robosuite WARNING' -e '^\[info\] Applying task order' >&2) \
    || fail "mode $mode (messages above)"
  kill -0 "$server_pid" 2>/dev/null || fail "fibvla serve died during mode $mode"
done

say "ok: LIBERO-10 task $TASK, $STEPS-step episode over openpi and zenoh, in $(( $(date +%s) - t0 )) s"
