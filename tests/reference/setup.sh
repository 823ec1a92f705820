#!/usr/bin/env bash
# Creates the reference virtualenv (.venv-ref at the repo root, git-ignored) with Python 3.12
# and installs LeRobot 0.6.1 (pi0) + pinned torch / transformers. Idempotent: re-running only
# installs what is missing.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/../.." && pwd)"
VENV="${VENV_REF:-$ROOT/.venv-ref}"
PY="${PYTHON312:-/root/.pyenv/versions/3.12.1/bin/python3.12}"
if ! command -v "$PY" >/dev/null 2>&1; then
  PY="$(command -v python3.12 || true)"
fi
if [ -z "$PY" ]; then
  echo "setup.sh: need a Python >= 3.12 (set PYTHON312=/path/to/python3.12)" >&2
  exit 1
fi
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install --quiet --upgrade pip
# torch is ~3 GB of wheels; PyPI resets connections now and then.
"$VENV/bin/python" -m pip install --retries 10 --timeout 60 -r "$HERE/requirements.txt" \
  || "$VENV/bin/python" -m pip install --retries 10 --timeout 60 -r "$HERE/requirements.txt"
"$VENV/bin/python" - <<'PY'
import importlib.metadata as md, sys
print("python", sys.version.split()[0])
for p in ("lerobot", "torch", "transformers", "safetensors", "numpy"):
    print(p, md.version(p))
PY
