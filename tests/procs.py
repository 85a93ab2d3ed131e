"""/proc helpers for the tests that kill processes and check what is left behind."""

from __future__ import annotations

from pathlib import Path


def status(pid: int) -> dict:
    """The fields of /proc/PID/status ({} if the process is gone)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return {}
    return dict(line.split(":\t", 1) for line in text.splitlines() if ":\t" in line)


def children(pid: int) -> list[int]:
    """PIDs whose parent is ``pid``."""
    return [int(d.name) for d in Path("/proc").iterdir()
            if d.name.isdigit() and status(int(d.name)).get("PPid", "").strip() == str(pid)]


def alive(pid: int) -> bool:
    """Running and not a zombie (a zombie has exited; PID 1 may never reap it)."""
    st = status(pid).get("State", "")
    return bool(st) and not st.startswith("Z")
