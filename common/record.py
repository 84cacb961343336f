"""Per-tick records: Arrow IPC stream files, written in batches.

A record is one table with a ``tick`` column (int64), ``t_s`` (nominal time) and one
float64 column per scalar signal, units in the names (see docs/record.md).  Rows are
buffered in memory and written as one record batch every ``flush_ticks`` ticks, so a
killed writer loses at most that many ticks and a reader can open a run that is still
being written.  Read it with one line:

    pyarrow.ipc.open_stream("run/record.arrows").read_all().to_pandas()

``read_table`` also accepts truncated files (it keeps the complete batches).
"""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc


_warm = False


def arrow_columns(mt: np.ndarray) -> list:
    """The Arrow columns of one record batch from the transposed rows ``mt`` (a C-contiguous
    float64 array, one record column per row, ``tick`` first): ``tick`` as int64, the rest
    as zero-copy float64 views.  Built with ``Array.from_buffers``, not ``pa.array``: the
    latter imports pandas on its first call to check for a Series (measured 0.49 s of CPU
    and ~400 modules per process), which every record writer paid during the run."""
    n = mt.shape[1]
    tick = mt[0].astype(np.int64)
    cols = [pa.Array.from_buffers(pa.int64(), n, [None, pa.py_buffer(tick)])]
    for i in range(1, mt.shape[0]):
        cols.append(pa.Array.from_buffers(pa.float64(), n, [None, pa.py_buffer(mt[i])]))
    return cols


def _warm_up():
    """pyarrow initialises parts of itself lazily: write one batch once, off-line, at
    construction, so that the first batch of a run does not pay for it."""
    global _warm
    if _warm:
        return
    sch = pa.schema([pa.field("tick", pa.int64()), pa.field("v", pa.float64())])
    sink = pa.BufferOutputStream()
    with ipc.new_stream(sink, sch) as w:
        w.write_batch(pa.record_batch(arrow_columns(np.zeros((2, 2))), schema=sch))
    _warm = True


def check_columns(columns: list[str]) -> None:
    """A record's signal columns: no reserved name (``tick``, ``t_s``), no duplicate."""
    reserved = {"tick", "t_s"} & set(columns)
    if reserved:
        raise ValueError(f"record columns {sorted(reserved)} are reserved (written by the recorder)")
    if len(set(columns)) != len(columns):
        dup = sorted({c for c in columns if columns.count(c) > 1})
        raise ValueError(f"duplicate record columns: {dup}")


class Recorder:
    def __init__(self, path: str | Path, columns: list[str], flush_ticks: int = 100,
                 metadata: dict[str, str] | None = None, on_flush=None):
        check_columns(columns)
        self.columns = ["tick", "t_s"] + list(columns)
        fields = [pa.field("tick", pa.int64())] + [pa.field(c, pa.float64()) for c in self.columns[1:]]
        self.schema = pa.schema(fields, metadata=metadata or {})
        self.path = Path(path)
        _warm_up()
        self._sink = pa.OSFile(str(self.path), "wb")
        self._w = ipc.new_stream(self._sink, self.schema)
        # rows are packed into a preallocated buffer (1 us a row; np.array of tuples: 2 us)
        self._row = struct.Struct(f"<{len(self.columns)}d")
        self._buf = bytearray(self._row.size * flush_ticks)
        self._n = 0
        self.flush_ticks = flush_ticks
        self.rows_written = 0
        self.on_flush = on_flush      # called with {column: array} of each written batch

    def append(self, row: tuple):
        """``row`` = (tick, t_s, *values) in column order."""
        try:
            self._row.pack_into(self._buf, self._n * self._row.size, *row)
        except struct.error:
            raise ValueError(f"record row has {len(row)} values, expected {len(self.columns)} "
                             f"numbers") from None
        self._n += 1
        if self._n >= self.flush_ticks:
            self.flush()

    def flush(self):
        if not self._n:
            return
        m = np.frombuffer(self._buf, dtype="<f8", count=self._n * len(self.columns)).reshape(
            self._n, len(self.columns))
        mt = np.ascontiguousarray(m.T)          # one column per row: zero-copy into Arrow
        self._w.write_batch(pa.record_batch(arrow_columns(mt), schema=self.schema))
        self._sink.flush()
        if self.on_flush is not None:
            self.on_flush({c: mt[i] for i, c in enumerate(self.columns)})
        self.rows_written += self._n
        self._n = 0

    def close(self):
        if self._w is None:
            return
        self.flush()
        self._w.close()
        self._sink.close()
        self._w = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_table(path: str | Path) -> tuple[pa.Table, bool]:
    """Read a record; returns (table, complete).  A file cut short (a killed writer) gives
    the complete batches and ``complete = False``."""
    batches, complete = [], True
    with pa.OSFile(str(path), "rb") as f:
        try:
            reader = ipc.open_stream(f)
        except pa.ArrowInvalid:
            raise ValueError(f"{path}: not an Arrow IPC stream record") from None
        schema = reader.schema
        while True:
            try:
                batches.append(reader.read_next_batch())
            except StopIteration:
                break
            except (pa.ArrowInvalid, OSError):
                complete = False
                break
    if complete:
        # a closed stream ends with the end-of-stream marker; a writer killed between two
        # flushes leaves a file that ends on a batch boundary without it
        with open(path, "rb") as f:
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - 8))
            complete = f.read(8) == b"\xff\xff\xff\xff\x00\x00\x00\x00"
    return pa.Table.from_batches(batches, schema=schema), complete


def to_arrays(table: pa.Table) -> dict[str, np.ndarray]:
    return {name: table.column(name).to_numpy() for name in table.column_names}


def merge_on_tick(tables: list[pa.Table]) -> pa.Table:
    """Join per-process records on ``tick`` (inner join: ticks every process recorded)."""
    base = tables[0]
    for t in tables[1:]:
        t = t.drop_columns([c for c in ("t_s",) if c in t.column_names])
        base = base.join(t, keys="tick", join_type="inner")
    return base.sort_by("tick")


def write_merged(path: str | Path, tables: list[pa.Table], chunk_rows: int, metadata: dict | None = None):
    """:func:`merge_on_tick` of ``tables`` written as one Arrow IPC stream (``record.arrows``),
    in batches of ``chunk_rows``; ``metadata`` replaces the schema's when given."""
    merged = merge_on_tick(tables)
    if metadata is not None:
        merged = merged.replace_schema_metadata(metadata)
    with pa.OSFile(str(path), "wb") as f, ipc.new_stream(f, merged.schema) as w:
        w.write_table(merged, max_chunksize=chunk_rows)
    return merged
