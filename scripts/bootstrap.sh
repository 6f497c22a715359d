#!/usr/bin/env bash
# Create .venv (once) and install exotwin into it, editable, with the extras given as $1
# (e.g. "test,ros"). Re-installs only when pyproject.toml or the extras changed. Then builds
# the compiled θ-terms stage of the twin (about a minute, once per source/Pinocchio version;
# without a compiler the twin runs its Python path and this says why).
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-}"
python="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    echo "exotwin: creating .venv with $($python --version)" >&2
    "$python" -m venv .venv
    .venv/bin/python -m pip install --quiet --upgrade pip
fi
stamp=".venv/.exotwin-installed"
want="$(sha256sum pyproject.toml | cut -d' ' -f1) [$extras]"
if [ ! -f "$stamp" ] || ! grep -qxF "$want" "$stamp"; then
    echo "exotwin: installing dependencies into .venv (extras: ${extras:-none})" >&2
    spec="."
    [ -n "$extras" ] && spec=".[${extras}]"
    .venv/bin/python -m pip install --quiet --disable-pip-version-check -e "$spec"
    echo "$want" >> "$stamp"
fi
.venv/bin/exotwin native build || echo "exotwin: continuing without the compiled stage" >&2
