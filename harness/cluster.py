"""``teleop sweep --cluster ADDRESS``: the sweep's cells as tasks on an existing Dask
distributed cluster (``pip install -e '.[cluster]'``; the scheduler and the workers are
started by hand, e.g. ``dask scheduler`` and ``dask worker ADDRESS``, on machines that have
the project installed).

Each cell is one task, ``run_cell``: the in-process reference run (``cellrun.run_one``) in a
temporary directory of the worker's, returning the result and the files of its run directory;
the client writes them where the local path writes them, so the sweep directory is the same
whichever ran it.  A task that raised, or whose workers died (Dask's ``KilledWorker``), is
reported by its cell and leaves no ``result.json``: the next resume runs it again.
"""
from __future__ import annotations

import shutil
import tempfile
import traceback
import uuid
from pathlib import Path
from typing import Any, Callable

CONNECT_TIMEOUT_S = 5.0


class ClusterError(RuntimeError):
    """No Dask installed, a bad or silent scheduler address, or cells that failed on the
    cluster; the message says which."""


def run_cell(sc_dict: dict, keep_records: bool = False,
             mode: str = "reference") -> tuple[dict, dict[str, bytes]]:
    """On a worker: ``run_one`` of the scenario; (its result, {path in the run dir: bytes})."""
    from .cellrun import run_one
    tmp = Path(tempfile.mkdtemp(prefix="teleop-cell-"))
    try:
        run = tmp / "run"
        res = run_one(sc_dict, str(run), keep_records, mode)
        files = {p.relative_to(run).as_posix(): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}
        return res, files
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def connect(address: str, timeout: float = CONNECT_TIMEOUT_S) -> Any:
    """A ``distributed.Client`` of the scheduler at ``address``, or a ClusterError within
    about ``timeout`` seconds."""
    try:
        from distributed import Client
        from distributed.comm import get_address_host_port
    except ImportError:
        raise ClusterError("--cluster needs Dask distributed: install the project's `cluster` "
                           "extra (pip install -e '.[cluster]')") from None
    try:
        get_address_host_port(address)        # a malformed address fails here, not in Client
        return Client(address, timeout=timeout, set_as_default=False)
    except (OSError, ValueError) as e:        # a time-out is an OSError
        raise ClusterError(f"--cluster {address}: no Dask scheduler answered within "
                           f"{timeout:g} s ({e})") from None


def run_many(client: Any, cells: list[tuple[str, dict, str]], done: Callable[[int, dict], None],
             failed: Callable[[int, str, str], None], keep_records: bool = False,
             mode: str = "reference") -> None:
    """Each (name, scenario dict, run dir) as one task on the client's cluster; as each ends
    (in completion order), its run dir written here and ``done(i, result)``, or
    ``failed(i, one-line message, traceback)``."""
    from distributed import as_completed
    if not cells:
        return
    tag = uuid.uuid4().hex[:8]
    futs = {client.submit(run_cell, sc, keep_records, mode, key=f"teleop-sweep-{name}-{tag}"): i
            for i, (name, sc, _) in enumerate(cells)}
    for fu in as_completed(futs, loop=client.loop):
        i = futs.pop(fu)
        try:
            res, files = fu.result()
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as e:            # the cell's own error, KilledWorker, cancelled
            failed(i, f"{type(e).__name__}: {e}", "".join(traceback.format_exception(e)))
            continue
        finally:
            fu.release()
        run = Path(cells[i][2])
        if run.exists():
            shutil.rmtree(run)
        for rel, data in files.items():
            (run / rel).parent.mkdir(parents=True, exist_ok=True)
            (run / rel).write_bytes(data)
        done(i, res)
