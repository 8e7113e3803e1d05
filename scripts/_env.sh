# Sourced by scripts/demo and scripts/test: make .venv and install the project into it.
# Idempotent: reinstalls only when pyproject.toml changed since the last install.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PY="${PYTHON:-python3.11}"
command -v "$PY" >/dev/null 2>&1 || PY=python3
# Compiled bytecode is cached (in __pycache__, ignored by git) even where the environment says
# PYTHONDONTWRITEBYTECODE: every agent, simulator, router and test worker otherwise recompiles
# every module of ours it imports at each start (pytest's collection: 4.4 s of CPU per worker
# uncached, 1.9 s cached). pip compiles the installed packages itself.
unset PYTHONDONTWRITEBYTECODE

ensure_venv() {
    # $1: the extras to install, e.g. "" or "[test]"
    local extras="$1"
    if [ ! -x "$VENV/bin/python" ]; then
        "$PY" - <<'PYCHECK' || { echo "cpf needs Python 3.11 or newer (found $($PY --version 2>&1))" >&2; exit 1; }
import sys
sys.exit(0 if sys.version_info >= (3, 11) else 1)
PYCHECK
        "$PY" -m venv "$VENV"
    fi
    local stamp="$VENV/.cpf-installed$extras"
    local want
    want="$("$VENV/bin/python" -c 'import hashlib, sys; print(hashlib.sha256(open(sys.argv[1], "rb").read()).hexdigest())' "$ROOT/pyproject.toml")"
    if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
        echo "Installing cpf$extras into $VENV (log: $VENV/pip.log) ..." >&2
        if ! { "$VENV/bin/python" -m pip install --disable-pip-version-check --upgrade pip &&
               "$VENV/bin/python" -m pip install --disable-pip-version-check -e "$ROOT$extras"; } \
               >"$VENV/pip.log" 2>&1; then
            tail -n 30 "$VENV/pip.log" >&2
            echo "Installing cpf failed; the whole pip output is in $VENV/pip.log" >&2
            exit 1
        fi
        echo "$want" > "$stamp"
    fi
}
