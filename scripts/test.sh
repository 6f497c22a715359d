#!/usr/bin/env bash
# The test command of the README (and of CI): installs what the tests need, then runs
# lint, the documentation build and the whole suite (SQLite and the local PostgreSQL, real chromium, real rclpy).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh "test,ros"
if ! command -v chromium >/dev/null 2>&1; then
    echo "exotwin: installing Debian's chromium for the browser tests" >&2
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >/dev/null
fi
if ! command -v pdftoppm >/dev/null 2>&1; then
    echo "exotwin: installing Debian's poppler-utils for the PDF report test" >&2
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq poppler-utils) >/dev/null
fi
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
.venv/bin/ruff check .
.venv/bin/ruff format --check .
# the documentation site, strict: broken links and missing references fail (built offline)
NO_MKDOCS_2_WARNING=1 .venv/bin/mkdocs build --strict --quiet --site-dir "$(mktemp -d)"
exec .venv/bin/python -m pytest "$@"
