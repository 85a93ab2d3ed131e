"""A small progress bar on stderr (a line per 10 % when stderr is not a terminal)."""

from __future__ import annotations

import sys
import time


class Progress:
    """``with Progress("IK", total) as p: ... p.update(k)``; prints rate and time left."""

    def __init__(self, label: str, total: int, enabled: bool = True):
        self.label, self.total, self.enabled = label, max(int(total), 1), enabled
        self.t0 = time.perf_counter()
        self.done = 0
        self._tty = sys.stderr.isatty()
        self._last_decile = -1

    def update(self, n: int = 1) -> None:
        self.done = min(self.done + n, self.total)
        if not self.enabled:
            return
        frac = self.done / self.total
        el = time.perf_counter() - self.t0
        eta = el / frac - el if frac > 0 else 0.0
        if self._tty:
            bar = "#" * int(30 * frac)
            sys.stderr.write(f"\r{self.label:>10s} [{bar:<30s}] {self.done}/{self.total} {el:5.1f}s "
                             f"left {eta:5.1f}s")
            sys.stderr.flush()
        elif int(frac * 10) > self._last_decile:
            self._last_decile = int(frac * 10)
            sys.stderr.write(f"{self.label}: {self.done}/{self.total} ({100 * frac:.0f} %), {el:.1f} s\n")
            sys.stderr.flush()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc: object) -> None:
        if self.enabled and self._tty:
            sys.stderr.write("\n")
            sys.stderr.flush()
