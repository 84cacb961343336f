#!/usr/bin/env bash
# Create the virtual SocketCAN interface vcan0 for `--joint-io socketcan` (or `can`).
#   scripts/setup_vcan.sh            modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0
#   scripts/setup_vcan.sh --check    only report whether vcan0 is usable (changes nothing)
#   scripts/setup_vcan.sh --remove   ip link delete vcan0
# Needs root (or CAP_NET_ADMIN, and CAP_SYS_MODULE for modprobe).  Exit status: 0 when vcan0
# is up at the end, 1 when SocketCAN/vcan is not available here (message says why).
set -u
IF="${VCAN_IF:-vcan0}"
PY="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)/.venv/bin/python"
[ -x "$PY" ] || PY=python3

usable() {  # can a CAN_RAW socket bind to $IF?
    "$PY" - "$IF" <<'PY'
import socket, sys
try:
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
except (AttributeError, OSError) as e:
    print(f"no SocketCAN on this machine: socket(AF_CAN) failed ({e})"); sys.exit(2)
try:
    s.bind((sys.argv[1],))
except OSError as e:
    print(f"{sys.argv[1]}: cannot bind a CAN socket ({e})"); sys.exit(1)
print(f"{sys.argv[1]} is up and usable"); sys.exit(0)
PY
}

fallback() {
    echo "setup_vcan: $IF is not available on this machine: $1" >&2
    echo "setup_vcan: use the cross-process stand-in instead: --joint-io can (it falls back to python-can-remote" >&2
    echo "            on 127.0.0.1 when $IF is missing), or --joint-io remote; see docs/can.md" >&2
    exit 1
}

case "${1:-}" in
    --check)
        if msg="$(usable)"; then echo "setup_vcan: $msg"; exit 0; fi
        fallback "$msg" ;;
    --remove)
        ip link delete "$IF" 2>/dev/null && echo "setup_vcan: removed $IF" || echo "setup_vcan: no $IF to remove"
        exit 0 ;;
    "") ;;
    *) echo "usage: $0 [--check|--remove]" >&2; exit 2 ;;
esac

if msg="$(usable)"; then echo "setup_vcan: $msg (nothing to do)"; exit 0; fi
if [ "$(id -u)" -ne 0 ]; then
    fallback "creating $IF needs root (try: sudo $0)"
fi
if ! command -v modprobe >/dev/null 2>&1; then
    echo "setup_vcan: no modprobe here (continuing: vcan may be built in or already loaded)" >&2
elif ! out="$(modprobe vcan 2>&1)"; then
    echo "setup_vcan: modprobe vcan failed: ${out:-no message} (continuing: vcan may be built in)" >&2
fi
if ! ip link show "$IF" >/dev/null 2>&1; then
    if ! out="$(ip link add dev "$IF" type vcan 2>&1)"; then
        fallback "ip link add dev $IF type vcan: $out (this kernel has no vcan module)"
    fi
fi
if ! out="$(ip link set up "$IF" 2>&1)"; then
    fallback "ip link set up $IF: $out"
fi
if msg="$(usable)"; then echo "setup_vcan: $msg"; exit 0; fi
fallback "$msg"
