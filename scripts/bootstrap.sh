#!/usr/bin/env bash
# Create or refresh .venv from pyproject.toml.  Idempotent: when the venv exists and
# pyproject.toml has not changed since the last install, it returns at once.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
py="${PYTHON:-python3}"
venv="$root/.venv"
stamp="$venv/.installed-$(sha256sum pyproject.toml | cut -c1-16)"
if [ -f "$stamp" ] && "$venv/bin/python" -c "import common, zenoh" 2>/dev/null; then
    exit 0
fi
if [ ! -x "$venv/bin/python" ]; then
    echo "bootstrap: creating $venv" >&2
    "$py" -m venv "$venv"
fi
echo "bootstrap: installing the project and its pinned dependencies into .venv" >&2
"$venv/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip
"$venv/bin/python" -m pip install -q --disable-pip-version-check -e ".[test]"
rm -f "$venv"/.installed-*
touch "$stamp"
echo "bootstrap: done" >&2
