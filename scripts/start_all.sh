#!/usr/bin/env bash
# Start plant, slave and master on the paper scenario (or --scenario FILE), in real time by
# default, and leave a run directory with logs, records, metrics.json and figures.
#   scripts/start_all.sh [--scenario FILE] [--mode realtime|lockstep] [--out DIR]
#                        [--viewer] [--except NAME] [--ticks N] [--transport unixsock|tcp]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/bootstrap.sh"
exec "$root/.venv/bin/teleop" start "$@"
