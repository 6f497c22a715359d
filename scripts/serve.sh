#!/usr/bin/env bash
# The main command of the README: install, migrate the embedded SQLite database and
# start the planning server on http://127.0.0.1:8000 (arguments go to `exotwin serve`).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh ""
exec .venv/bin/exotwin serve "$@"
