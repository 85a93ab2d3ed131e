"""How late this machine wakes a 1 kHz loop: the floor under the FCI emulator's tick timing.

One process set up as the emulator sets itself up (``sim.fci.realtime``: pinned to the last
core, SCHED_FIFO at ``--priority``, 1 ns timer slack, the garbage collector frozen and off;
``--normal`` skips that) sleeps to absolute 1 ms deadlines with ``select.select`` (the
emulator's own wait) and does nothing else, for ``--duration`` s, beside ``--load`` busy
processes (a Python loop each, as in ``benchmarks/emulator_timing.py``). It measures each
wake-up's lateness after its deadline; a wake-up more than 0.25 ms late restarts the
schedule from itself (the emulator's rule), so one stall counts once.

If this loop, which computes nothing, wakes milliseconds late, the emulator's late ticks
and the client's long periods of that size come from the machine, not from the emulator;
the CPU it uses (user + system, ``os.times``) is what 1000 wake-ups a second cost here.

    .venv/bin/python benchmarks/wakeup_jitter.py [--duration 60] [--load 1] [--runs 3] [--normal]
"""

from __future__ import annotations

import argparse
import json
import os
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from machine import describe  # noqa: E402  (benchmarks/machine.py)
from sim.fci import realtime  # noqa: E402

CYCLE_S = 1e-3
LATE_RESTART_S = 0.25e-3


def one_run(duration_s: float, rt: bool, priority: int) -> dict:
    """A child process's loop (this function runs in the child): lateness statistics, ms."""
    line = realtime.set_up(rt, priority, -1)
    realtime.quiet_gc()
    n = int(round(duration_s / CYCLE_S))
    late = np.empty(n)
    cpu0 = os.times()
    anchor = t0 = time.monotonic()
    k = 0
    for i in range(n):
        k += 1
        due = anchor + k * CYCLE_S
        left = due - time.monotonic()
        if left > 0:
            select.select([], [], [], left)
        now = time.monotonic()
        while now < due:  # select may return a few microseconds early
            now = time.monotonic()
        late[i] = now - due
        if late[i] > LATE_RESTART_S:
            anchor, k = now, 0
    cpu1, wall = os.times(), time.monotonic() - t0
    cpu_pct = 100.0 * ((cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)) / wall
    ms = late * 1e3
    return {"scheduling": line, "median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)),
            "max": float(ms.max()), "late_pct": float(100.0 * np.mean(late > LATE_RESTART_S)),
            "over_5ms": int(np.sum(ms > 5.0)), "n": n, "cpu_pct": cpu_pct}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="s per run (default 60)")
    ap.add_argument("--load", type=int, default=1, help="busy processes beside the loop (default 1)")
    ap.add_argument("--runs", type=int, default=3, help="runs (default 3)")
    ap.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority (default 80)")
    ap.add_argument("--normal", action="store_true", help="normal scheduling, not pinned")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.duration <= 0 or a.runs < 1 or a.load < 0:
        print(f"error: --duration {a.duration} must be > 0, --runs {a.runs} >= 1 and --load {a.load} >= 0",
              file=sys.stderr)
        return 2
    if a.child:
        print(json.dumps(one_run(a.duration, not a.normal, a.priority)))
        return 0
    print("machine: " + describe(f"{a.load} busy process(es) beside the loop", f"numpy {np.__version__}"))
    rows = []
    for r in range(a.runs):
        load = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(a.load)]
        try:
            print(f"run {r + 1}/{a.runs}: {a.duration:g} s of 1 ms wake-ups ...", file=sys.stderr, flush=True)
            cmd = [sys.executable, __file__, "--child", "--duration", str(a.duration), "--priority", str(a.priority)]
            out = subprocess.run(cmd + (["--normal"] if a.normal else []), capture_output=True, text=True,
                                 check=True, env=dict(os.environ, PYTHONPATH=str(REPO)))
        finally:
            for p in load:
                p.kill()
                p.wait()
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"scheduling: {rows[0]['scheduling']}\n")
    print("| run | wake-ups | lateness median / p99 / max ms | late > 0.25 ms | over 5 ms | CPU % of one core |")
    print("|---|---|---|---|---|---|")
    for i, s in enumerate(rows, 1):
        print(f"| {i} | {s['n']} | {s['median']:.3f} / {s['p99']:.3f} / {s['max']:.2f} | "
              f"{s['late_pct']:.3f} % | {s['over_5ms']} | {s['cpu_pct']:.1f} |")
    print(f"wakeup_p99_ms={np.median([s['p99'] for s in rows]):.3f} "
          f"wakeup_max_ms={max(s['max'] for s in rows):.2f} "
          f"late_pct={max(s['late_pct'] for s in rows):.3f} over_5ms={sum(s['over_5ms'] for s in rows)} "
          f"cpu_pct={np.median([s['cpu_pct'] for s in rows]):.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
