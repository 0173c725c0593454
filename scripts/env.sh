# Sourced by the README's commands and .ci/run: create or reuse .venv, install pinned, set env.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
# Re-install only when the pins or the install part of pyproject.toml (before the tool settings) changed;
# a lock keeps concurrent shells from installing into the same .venv at once.
STAMP=.venv/.skelgen4d-installed
WANT="$( (cat constraints.txt; sed '/^\[tool\.pytest/,$d' pyproject.toml) | sha256sum | cut -d' ' -f1)"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$WANT" ]; then
  exec 9>.venv/.install-lock
  flock 9
  if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$WANT" ]; then
    .venv/bin/python -m pip install -q --disable-pip-version-check -c constraints.txt --config-settings editable_mode=compat -e ".[test]" 2>&1 \
      | grep -v "^WARNING: Location" >&2 || true
    .venv/bin/python -c "import skelgen4d.flows.cli, torch, prefect" || { echo "install failed" >&2; exit 1; }
    echo "$WANT" > "$STAMP"
  fi
  exec 9>&-
fi
export PATH="$ROOT/.venv/bin:$PATH"
export PREFECT_HOME="${PREFECT_HOME:-$ROOT/.prefect}"
export PREFECT_SERVER_ANALYTICS_ENABLED=false DO_NOT_TRACK=1
export PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS="${PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS:-120}"
export PREFECT_SERVER_API_HOST=127.0.0.1
