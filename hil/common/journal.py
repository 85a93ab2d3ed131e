"""The run journal: one JSON object per line, appended and flushed to disk as it happens.

A run that is killed loses nothing already written: every record is written with one
``write`` of a complete line, then fsynced. A line cut off by a kill or a crash is skipped on
reading (it was never a complete record), with a warning on logger ``hil.common.journal`` naming
the file and the line; the next ``Journal`` on the file ends that line first, so the next
record starts on a line of its own. A write that fails (a full disk: ENOSPC) is undone (the
file is cut back to its last complete record) and raises ``hil.common.atomic.FileWriteError``
naming the journal file; every record written before stays.

Strict JSON: non-finite floats (NaN, inf) are written as ``null``, never as the
non-standard ``NaN`` / ``Infinity`` (a reader that wants NaN maps None back, e.g.
``np.asarray(r["direction"], dtype=float)``). Record types are listed in ``hil.execution.acquisition``.
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from hil.common.atomic import write_all, write_error

log = logging.getLogger("hil.common.journal")


def _plain(obj: Any) -> Any:
    """``obj`` as plain JSON types: arrays as lists, numpy scalars as Python numbers, and
    non-finite floats as None (``null``: JSON has no NaN)."""
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        obj = obj.item()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


class Journal:
    """Append-only journal at ``path`` (created if missing)."""

    def __init__(self, path: "str | Path"):
        self.path = Path(path)
        self._fd: "int | None" = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o666)
        except OSError as exc:
            raise write_error(exc, self.path) from exc
        try:
            # a line cut off by a kill would merge with the next record: end it first
            size = os.fstat(fd).st_size
            if size and os.pread(fd, 1, size - 1) != b"\n":
                write_all(fd, b"\n")
                os.fsync(fd)
        except OSError as exc:
            os.close(fd)
            raise write_error(exc, self.path) from exc
        self._fd = fd

    def write(self, record_type: str, **fields: Any) -> dict:
        """Append one record (strict JSON, one line) and fsync it; returns the record as written.
        A failed write (ENOSPC, EIO) is undone and raises FileWriteError naming the journal."""
        rec = {"type": record_type, **_plain(fields)}
        line = (json.dumps(rec, allow_nan=False) + "\n").encode("utf-8")
        if self._fd is None:
            raise ValueError(f"{self.path}: journal is closed")
        end = os.fstat(self._fd).st_size
        try:
            write_all(self._fd, line)
            os.fsync(self._fd)
        except OSError as exc:
            try:  # no torn record: cut the file back to its last complete line
                os.ftruncate(self._fd, end)
            except OSError:
                pass
            raise write_error(exc, self.path) from exc
        return rec

    def close(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)

    def __del__(self) -> None:
        try:
            self.close()
        except OSError:
            pass

    def __enter__(self) -> "Journal":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: (path, line number, line length) of the damaged lines already warned about (once each).
_NOTED: set = set()


def read_journal(path: "str | Path") -> list[dict]:
    """Every complete record of a journal. A line that is not a complete record (the last one
    cut off by a kill or a crash, or a damaged one) is skipped, with a warning on logger
    ``hil.common.journal`` (once per line and process) naming the file and the line."""
    out: list[dict] = []
    p = Path(path)
    if not p.exists():
        return out
    raw = p.read_bytes()
    lines = raw.split(b"\n")
    for no, bline in enumerate(lines, 1):
        line = bline.decode("utf-8", errors="replace").strip()
        if not line:
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            rec = None
        if isinstance(rec, dict) and "type" in rec:
            out.append(rec)
            continue
        key = (str(p.resolve()), no, len(bline))
        if key not in _NOTED:
            _NOTED.add(key)
            torn = no == len(lines) and not raw.endswith(b"\n")
            what = ("its last line is incomplete (a write cut off by a kill, a crash or a full disk)" if torn
                    else f"line {no} is not a complete record (a write cut off earlier, or damage)")
            log.warning("journal %s: %s; %d byte(s) skipped, the records before and after are kept",
                        p, what, len(bline))
    return out


def iter_type(records: list[dict], record_type: str) -> Iterator[dict]:
    return (r for r in records if r.get("type") == record_type)
