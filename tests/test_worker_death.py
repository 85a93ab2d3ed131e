"""Worker processes die with their parent: a killed ``hil plan`` leaves no planning worker behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.procs import alive as _alive
from tests.procs import children as _children

ROOT = Path(__file__).resolve().parent.parent


def test_planning_workers_exit_within_2_s_of_a_killed_parent(tmp_path):
    cmd = [sys.executable, "-m", "hil.cli", "plan", "--no-cache",
           "--set", "trajectory.kind='spherical'", "--set", "trajectory.n_side=3", "--set", "planning.workers=2",
           "--set", f"planning.cache_dir='{tmp_path / 'cache'}'", "--set", f"run.output_dir='{tmp_path / 'runs'}'"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            workers = [w for w in _children(proc.pid) if _alive(w)]
            if len(workers) >= 2:
                break
            time.sleep(0.05)
        time.sleep(0.5)  # the workers are at work (their initializer has run)
        workers = [w for w in _children(proc.pid) if _alive(w)]
        assert proc.poll() is None, "planning finished before it could be killed"
        assert len(workers) >= 2, f"no planning pool found (children {workers})"
        os.kill(proc.pid, signal.SIGKILL)  # no cleanup, as a crash or the OOM killer
        proc.wait(timeout=30)
        t_kill = time.monotonic()
        while time.monotonic() - t_kill < 2.0:
            workers = [w for w in workers if _alive(w)]
            if not workers:
                break
            time.sleep(0.05)
        assert not workers, f"planning workers {workers} outlived the killed 'hil plan' by more than 2 s"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for w in workers:  # a failed run of this test must not leave them running either
            try:
                os.kill(w, signal.SIGKILL)
            except ProcessLookupError:
                pass
