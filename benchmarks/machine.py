"""What the benchmarks print about the machine they ran on."""

from __future__ import annotations

import os
import platform


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo where there is one)."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return model


def describe(pinned: str, libraries: str) -> str:
    """One line: CPU, core count, the pinning, Python and the given library versions, OS."""
    return (f"{cpu_model()}; {os.cpu_count()} logical CPUs, {pinned}; Python {platform.python_version()}, "
            f"{libraries}; {platform.system()} {platform.release()}")
