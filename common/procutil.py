"""Stopping the processes this program started (by process group, never by name), and SIGTERM
as Ctrl-C."""
from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from contextlib import contextmanager
from typing import Iterable


def stop_groups(procs: Iterable[subprocess.Popen], sig=signal.SIGTERM, grace_s: float = 5.0) -> None:
    """Send ``sig`` to the process group of each child (started with
    ``start_new_session=True``, so its group id is its pid), wait up to ``grace_s`` in all,
    then SIGKILL the groups still alive."""
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, sig)
            except ProcessLookupError:
                pass
    end = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(max(0.0, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()


@contextmanager
def sigterm_as_interrupt():
    """Within the block, SIGTERM raises KeyboardInterrupt (so it cleans up like Ctrl-C);
    the former handler is put back after it.  Only in the main thread (elsewhere: no-op)."""
    old = None
    if threading.current_thread() is threading.main_thread():
        def _term(*_):
            raise KeyboardInterrupt
        old = signal.signal(signal.SIGTERM, _term)
    try:
        yield
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)
