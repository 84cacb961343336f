#!/usr/bin/env bash
# Bootstrap .venv, then run the whole test suite.  Extra arguments go to pytest.
#
# The suite runs on min(CPUs, 4) pytest-xdist workers, a test file per worker at a time
# (--dist loadfile: a file's fixtures are built once, and the tests of one file never run
# beside each other).  TEST_WORKERS=N sets the count; TEST_WORKERS=0 runs it in one
# process.  No test asserts a wall-clock figure, so the real-time tests hold beside a
# busy neighbour (docs/realtime.md: the verdicts they check are of faults they induce).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/bootstrap.sh"
cd "$root"
cpus="$(nproc 2>/dev/null || echo 1)"
workers="${TEST_WORKERS:-$(( cpus < 4 ? cpus : 4 ))}"
if [ "$workers" -gt 0 ]; then
    exec "$root/.venv/bin/python" -m pytest -q -n "$workers" --dist loadfile "$@"
fi
exec "$root/.venv/bin/python" -m pytest -q "$@"
