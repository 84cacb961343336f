#!/usr/bin/env bash
# Bootstrap .venv, then run the whole test suite.  Extra arguments go to pytest.
#
# TEST_WORKERS=N runs the suite on N pytest-xdist workers, a test file per worker at a time
# (--dist loadfile: a file's fixtures are built once, and the tests of one file never run
# beside each other).  The default, 0, runs it in one
# process.  No test asserts a wall-clock figure, so the real-time tests hold beside a
# busy neighbour (docs/realtime.md: the verdicts they check are of faults they induce).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/bootstrap.sh"
cd "$root"
workers="${TEST_WORKERS:-0}"   # parallel (e.g. TEST_WORKERS=2) flaked 2 of 6 runs here: opt-in
if [ "$workers" -gt 0 ]; then
    exec "$root/.venv/bin/python" -m pytest -q -n "$workers" --dist loadfile "$@"
fi
exec "$root/.venv/bin/python" -m pytest -q "$@"
