#!/usr/bin/env bash
# What the operations tests (tests/test_operations.py) need from the system, installed if missing:
#   chromium        headless browser for the Prefect UI check (+ fonts-liberation: readable screenshots)
#   postgresql      initdb/pg_ctl for the PostgreSQL-backed Prefect server (the test starts its own
#                   server in a temporary folder, on 127.0.0.1 and a free port; nothing runs here)
#   docker compose  to validate docker/compose.yaml (`config` only, no engine): the docker CLI's
#                   plugin when present, else Debian's docker-compose
# Idempotent and quiet; Debian packages only. Called by .ci/run before the tests (CI=true makes
# those tests fail instead of skip when a tool is missing). Needs root (or sudo) to install.
set -euo pipefail

missing=()
command -v chromium >/dev/null 2>&1 || [ -x /usr/bin/chromium ] || missing+=(chromium fonts-liberation)
compgen -G "/usr/lib/postgresql/*/bin/initdb" >/dev/null || command -v initdb >/dev/null 2>&1 || missing+=(postgresql)
if ! docker compose version >/dev/null 2>&1 && ! command -v docker-compose >/dev/null 2>&1; then
  missing+=(docker-compose)
fi

if [ ${#missing[@]} -gt 0 ]; then
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then
    command -v sudo >/dev/null 2>&1 || { echo "ci-services: need root to install: ${missing[*]}" >&2; exit 1; }
    SUDO="sudo"
  fi
  echo "ci-services: installing ${missing[*]}" >&2
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq >/dev/null
  # The postgresql package creates and starts a default cluster on 5432; the tests do not use it.
  $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# The test runs initdb/pg_ctl as this user when it runs as root (PostgreSQL refuses root).
if [ "$(id -u)" -eq 0 ] && ! id postgres >/dev/null 2>&1; then
  echo "ci-services: no 'postgres' user after installing postgresql" >&2
  exit 1
fi
echo "ci-services: chromium, postgresql and docker compose ready" >&2
