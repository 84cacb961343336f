"""Where the SocketCAN tests run: on this machine's vcan0 when it is usable; otherwise inside
the vcan guest (scripts/vcan_guest.sh: a QEMU guest, software emulation, with vcan0 up and this
machine's root filesystem shared read-only); otherwise they are skipped with the reason.

A test decorated with :func:`socketcan` runs its own body where vcan0 is usable (on a Linux box
with vcan, or inside the guest: ``VCAN_GUEST=1``).  Elsewhere it reports the outcome of the same
test run inside the guest: the guest boots once, on the first such test, and runs all of them
(``pytest -rA`` with their node ids); each host test then passes or fails as its guest twin did.

``VCAN_GUEST=0`` in the environment: never use the guest (the tests are skipped).
``VCAN_GUEST_FULL=0``: the guest leaves out the heavy tests (:func:`socketcan_heavy`: the
three-process run, ~2 min of the guest's emulated CPU since the runs can skip the rerun
export; 13 min before).
``VCAN_GUEST_RUN_TIMEOUT``: seconds for the whole guest run, setup included (default 900;
1200 with the heavy tests: the whole guest run took 178 s here, 2026-12-17).
"""
from __future__ import annotations

import functools
import inspect
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common import canio

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "vcan_guest.sh"
INSIDE = os.environ.get("VCAN_GUEST") == "1"
FULL = os.environ.get("VCAN_GUEST_FULL", "1") != "0"
CHANNEL = "vcan0"
TESTS: list[str] = []            # node ids of the decorated tests, in definition order
_OUTCOME = re.compile(r"^(PASSED|FAILED|ERROR|XFAIL|XPASS) (\S+::\S+)")
_state: dict = {}


def local_vcan() -> tuple[bool, str]:
    return canio.socketcan_available(CHANNEL)


class GuestRun:
    def __init__(self, skip: str = "", rc: int | None = None, output: str = "",
                 outcomes: dict | None = None, seconds: float = 0.0):
        self.skip, self.rc, self.output = skip, rc, output
        self.outcomes = outcomes or {}
        self.seconds = seconds

    def times(self) -> str:
        m = [re.search(p, self.output) for p in (r"vcan_guest: setup ([\d.]+ s)", r"vcan_guest: guest run ([\d.]+ s)")]
        return (f"vcan guest: setup {m[0].group(1) if m[0] else '?'}, guest run "
                f"{m[1].group(1) if m[1] else '?'}, {self.seconds:.1f} s in all")


def _report(line: str) -> None:
    """A line on the terminal even while pytest captures the output.  In a pytest-xdist
    worker (scripts/test.sh runs the suite on several) the worker has no terminal: the line
    goes to the file the controller prints at the end (tests/conftest.py, ``REPORT_ENV``)."""
    cfg = _state.get("config")
    shared = os.environ.get("TELEOP_TEST_REPORT")
    if cfg is not None and hasattr(cfg, "workerinput") and shared:
        with open(shared, "a") as f:
            f.write(line.strip("\n") + "\n")
        return
    tr = cfg.pluginmanager.get_plugin("terminalreporter") if cfg is not None else None
    cap = cfg.pluginmanager.get_plugin("capturemanager") if cfg is not None else None
    if tr is not None and cap is not None:
        with cap.global_and_fixture_disabled():
            tr.write_line(line)
    else:
        print(line, file=sys.stderr)


def guest_run() -> GuestRun:
    """Run every decorated test inside the vcan guest, once per pytest process."""
    if "run" in _state:
        return _state["run"]
    _, why = local_vcan()
    if os.environ.get("VCAN_GUEST") == "0":
        r = GuestRun(skip=f"{CHANNEL} unusable here ({why}) and VCAN_GUEST=0 (no guest)")
    elif not sys.platform.startswith("linux"):
        r = GuestRun(skip=f"{CHANNEL} unusable here ({why}); the vcan guest needs Linux")
    else:
        r = _boot_and_run(why)
    _state["run"] = r
    if r.skip:
        _report(f"\nSocketCAN tests skipped: {r.skip}")
    else:
        _report(f"\n{r.times()}; {len([v for v in r.outcomes.values() if v == 'PASSED'])}"
                f"/{len(TESTS)} SocketCAN tests passed in the guest")
    return r


def _boot_and_run(why: str) -> GuestRun:
    limit = float(os.environ.get("VCAN_GUEST_RUN_TIMEOUT", "1200" if FULL else "900"))
    # no plugin autoload inside: importing them costs tens of seconds on the emulated CPU
    cmd = ["bash", str(SCRIPT), "--timeout", str(int(limit) - 30), "--",
           "env", "PYTEST_DISABLE_PLUGIN_AUTOLOAD=1", sys.executable, "-m", "pytest", "-q", "-rA", "-p", "no:cacheprovider", *TESTS]
    _report(f"\n{CHANNEL} unusable here ({why}): running the SocketCAN tests in the vcan guest "
            f"(first use sets it up)")
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=str(ROOT), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, text=True, errors="replace",
                            start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=limit)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGTERM)          # the script's group: QEMU is in it
        try:
            out, _ = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, _ = proc.communicate()
        out += f"\n(the guest run was stopped after {limit:.0f} s)"
    dt = time.monotonic() - t0
    if proc.returncode == 3:
        msg = [ln for ln in out.splitlines() if ln.startswith("vcan_guest: cannot")]
        return GuestRun(skip=f"{CHANNEL} unusable here ({why}) and "
                             f"{(msg[-1] if msg else out.strip()[-300:])[len('vcan_guest: '):]}",
                        seconds=dt)
    outcomes = {}
    for ln in out.splitlines():
        m = _OUTCOME.match(ln.strip())
        if m:
            outcomes[m.group(2)] = m.group(1)
    return GuestRun(rc=proc.returncode, output=out, outcomes=outcomes, seconds=dt)


@pytest.fixture
def _vcan_config(request):
    _state.setdefault("config", request.config)


def socketcan(func, heavy: bool = False):
    """Decorate a SocketCAN test (see the module's doc).  Not for parametrised tests."""
    rel = Path(inspect.getfile(func)).resolve().relative_to(ROOT).as_posix()
    nodeid = f"{rel}::{func.__name__}"
    in_guest = not heavy or FULL
    if in_guest:
        TESTS.append(nodeid)

    @functools.wraps(func)
    def run(*args, **kwargs):
        ok, why = local_vcan()
        if ok:
            return func(*args, **kwargs)
        if INSIDE:
            pytest.fail(f"inside the vcan guest, but {CHANNEL} is unusable: {why}")
        if not in_guest:
            pytest.skip(f"SocketCAN: {CHANNEL} unusable here ({why}); this test takes minutes on the "
                        f"vcan guest's emulated CPU and VCAN_GUEST_FULL=0 leaves it out")
        g = guest_run()
        if g.skip:
            pytest.skip(f"SocketCAN: {g.skip}")
        got = g.outcomes.get(nodeid)
        if got != "PASSED":
            pytest.fail(f"in the vcan guest: {got or 'no outcome'} (guest exit {g.rc}; {g.times()})\n"
                        f"--- guest output (end) ---\n{g.output[-6000:]}", pytrace=False)

    return pytest.mark.usefixtures("_vcan_config")(run)


def socketcan_heavy(func):
    """A SocketCAN test too slow for the guest's emulated CPU in the ordinary suite: it runs
    where vcan0 is usable, and in the guest unless ``VCAN_GUEST_FULL=0``."""
    return socketcan(func, heavy=True)
