#!/usr/bin/env bash
# Run the emulator across two network namespaces joined by a veth pair (root only):
# master in tl-<run-id>-m, plant + slave in tl-<run-id>-s, Zenoh over tcp/10.200.0.x.
#   scripts/netns_run.sh [--mode lockstep|realtime] [--ticks N] [--run-id ID] [--out DIR]
#                        [--rate 10mbit [--burst 32kbit] [--tbf-latency 50ms]]
#                        [--netem 'delay 10ms 2ms loss 1%'] [--subnet 10.200.0.0/30]
#                        [--timeout S] [--no-report] [--no-figures] [--no-rerun]
#   scripts/netns_run.sh --probe            # does netns / tbf / netem work here?
#   scripts/netns_run.sh --cleanup RUN_ID   # remove what a killed run left behind
# Everything the run creates (namespaces, veth pair, processes) is removed at the end, also
# on failure and Ctrl-C.  See docs/netns.md.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/bootstrap.sh"
exec "$root/.venv/bin/python" -m harness.netns "$@"
