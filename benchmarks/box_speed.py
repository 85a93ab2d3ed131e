"""Real-time factor of the emulated controller box.

Streams a 60 s timed joint trajectory (straight Ruckig-timed segments between way-points,
one motion per segment, 1 s exposures between them skipped by the simulated clock) through
the box with every check on (limits, discontinuities, start pose, self-collision,
contacts with the pybullet lab, communication), and again with the self-collision check
off. Prints a table of the median of 5 runs and a last line of key=value pairs.

    .venv/bin/python benchmarks/box_speed.py [--runs 5] [--seconds 60]

The real-time factor counts motion time only (simulated seconds of commanded motion per
wall second); the skipped exposures would inflate it.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core, as the target says
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drivers.config import load_scenario  # noqa: E402
from drivers.robot_model import home_rad, limits_for  # noqa: E402
from hil.planning.timing import time_segment  # noqa: E402
from sim.box import ControllerBox  # noqa: E402
from sim.lab import Lab  # noqa: E402
from sim.backends import lab_for
from sim.backends import box_for


def make_waypoints(scenario, lab: Lab, box: ControllerBox, seconds: float, rng: np.random.Generator):
    """Random way-points near home whose straight segments are clear of self-collision and
    of the lab, until the timed motion reaches ``seconds``."""
    lim = limits_for(scenario.robot.model)
    q = home_rad(scenario)
    segs, total = [], 0.0
    while total < seconds:
        target = np.clip(q + rng.uniform(-0.6, 0.6, 7), lim.q_min + 0.05, lim.q_max - 0.05)
        checks = [q + t * (target - q) for t in np.linspace(0, 1, 25)]
        if min(box.self_collision.min_distance(c)[0] for c in checks) < 0.02:
            continue
        if min(lab.arm_obstacle_distances(c, 0.1)[1:].min() for c in checks) < 0.05:
            continue
        seg = time_segment(q, target, lim, scenario.speed_factor)
        segs.append(seg.sample().positions)
        total += seg.duration_s
        q = target
    return segs, total


def one_run(scenario, lab: Lab, segs, self_collision: bool) -> tuple[float, float]:
    box = box_for(scenario, lab)
    box.set_self_collision_check(self_collision)
    motion_s = 0.0
    t0 = time.perf_counter()
    for rows in segs:
        box.start_motion()
        out = box.stream(rows)
        if out.status != "finished":
            raise RuntimeError(f"benchmark trajectory tripped the box: {out.errors} {out.detail}")
        motion_s += (len(rows) - 1) * 1e-3
        box.idle(1.0)
    wall = time.perf_counter() - t0
    return motion_s / wall, wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--config", default=str(Path(__file__).resolve().parent.parent / "configs" / "default.toml"))
    args = ap.parse_args()
    scenario = load_scenario(args.config, ("faults=[]",))
    lab = lab_for(scenario, gui=False)
    probe = box_for(scenario, lab)
    segs, total = make_waypoints(scenario, lab, probe, args.seconds, np.random.default_rng(scenario.seed))
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")),
               platform.processor())
    print(f"machine: {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}")
    print(f"trajectory: {len(segs)} segments, {total:.1f} s of motion ({sum(len(s) for s in segs)} cycles), "
          f"speed factor {scenario.speed_factor}; {args.runs} runs each\n")
    rows = []
    for label, sc in (("all checks", True), ("no self-collision", False)):
        rtfs = []
        for k in range(args.runs):
            rtf, wall = one_run(scenario, lab, segs, sc)
            rtfs.append(rtf)
            print(f"  {label:18s} run {k + 1}/{args.runs}: {wall:.3f} s wall, rtf {rtf:.1f}", flush=True)
        rows.append((label, statistics.median(rtfs), min(rtfs), max(rtfs)))
    print("\n| checks | median RTF | min | max |\n|---|---|---|---|")
    for label, med, lo, hi in rows:
        print(f"| {label} | {med:.1f}x | {lo:.1f}x | {hi:.1f}x |")
    lab.close()
    print(f"rtf_all_checks={rows[0][1]:.1f} rtf_no_self_collision={rows[1][1]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
