"""The run journal: one JSON object per line, appended and flushed to disk as it happens.

A run that is killed loses nothing already written: every record is written with one
``write`` of a complete line, then flushed and fsynced. A last line cut off by a kill is
ignored on reading (it was never a complete record). Record types are listed in
``hil.acquisition``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterator

import numpy as np


def _plain(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


class Journal:
    """Append-only journal at ``path`` (created if missing)."""

    def __init__(self, path: "str | Path"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # a line cut off by a kill would merge with the next record: end it first
        if self.path.exists() and self.path.stat().st_size:
            with open(self.path, "rb") as f:
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b"\n":
                    with open(self.path, "ab") as g:
                        g.write(b"\n")
        self._f = open(self.path, "a", encoding="utf-8")

    def write(self, record_type: str, **fields: Any) -> dict:
        rec = {"type": record_type, **_plain(fields)}
        self._f.write(json.dumps(rec, allow_nan=True) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())
        return rec

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> "Journal":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_journal(path: "str | Path") -> list[dict]:
    """Every complete record of a journal; an incomplete or unreadable line is skipped."""
    out = []
    p = Path(path)
    if not p.exists():
        return out
    for line in p.read_text(encoding="utf-8", errors="replace").splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and "type" in rec:
            out.append(rec)
    return out


def iter_type(records: list[dict], record_type: str) -> Iterator[dict]:
    return (r for r in records if r.get("type") == record_type)
