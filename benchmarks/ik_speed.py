"""Speed of the closed-form IK with q7 given (hil.planning.analytic_ik), on one core.

Targets: the 1200 HEALPix way-points of the scenario (configs/default.toml: N_side = 10,
straight gripper) as flange poses in the robot base frame, the sample centre at the
isocentre, roll 0 (``hil.planning.sampling.lab_from_sample_rotation``); and, for comparison, the
flange poses of 1200 random configurations within the official limits (all reachable).
Each case is solved for every pose x every q7 value x all ``BRANCHES`` (8) branches in one
``ik_flange`` call, the forward-kinematics check of every branch included, and timed
``--runs`` times (median reported; wall clock and process CPU time, which the other load on
the shared machine does not inflate).

q7 values: ``97`` evenly over the official q7 range [-2.8973, 2.8973] (the count the issue
asks for; 3.45 deg apart), and ``q7_grid(3 deg)``, which covers the same range at 3 deg
with both ends and so has 112 values.

    .venv/bin/python benchmarks/ik_speed.py [--runs 5] [--config configs/default.toml]

Prints the machine, a table per case (poses, q7 values, branches evaluated, median wall and
CPU time, valid solutions, of them within the limits, branch solutions per second), and a
last line ``ik_solutions_per_s=... ik_s=... cpu_s=... valid=...`` for the first case
(way-points x 97 q7 values): evaluated branch solutions (poses x q7 x 8) per wall second.
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # one core, before numpy loads
os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from machine import describe  # noqa: E402  (benchmarks/machine.py)
from drivers.config import load_scenario  # noqa: E402
from drivers.robot_model import base_transform, forward_kinematics, holder_frames, limits_for  # noqa: E402
from hil.planning import analytic_ik  # noqa: E402
from hil.planning.sampling import lab_from_sample_rotation, sample_waypoints  # noqa: E402


def waypoint_flange_poses(config: str) -> np.ndarray:
    """(N, 4, 4) base-frame flange poses that put the sample centre at the isocentre, viewed
    along each way-point's direction with roll 0."""
    sc = load_scenario(config)
    base = base_transform(sc.lab.robot_base_xyz_m, math.radians(sc.lab.robot_base_yaw_deg))
    sample_from_flange = np.linalg.inv(holder_frames(sc.holder, sc.sample)["sample_centre"])
    base_inv = np.linalg.inv(base)
    poses = []
    for wp in sample_waypoints(sc.trajectory):
        lab_from_sample = np.eye(4)
        lab_from_sample[:3, :3] = lab_from_sample_rotation(wp.direction, 0.0)
        poses.append(base_inv @ lab_from_sample @ sample_from_flange)
    return np.array(poses)


def time_case(poses: np.ndarray, q7: np.ndarray, runs: int) -> dict:
    walls, cpus = [], []
    q = ok = None
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        q, ok = analytic_ik.ik_flange(poses, q7)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    evaluated = poses.shape[0] * q7.shape[0] * analytic_ik.BRANCHES
    wall = statistics.median(walls)
    return {"poses": poses.shape[0], "q7": q7.shape[0], "evaluated": evaluated, "wall_s": wall,
            "cpu_s": statistics.median(cpus), "valid": int(ok.sum()),
            "inside": int((ok & analytic_ik.within_limits(q)).sum()), "per_s": evaluated / wall}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--config", default=str(Path(__file__).resolve().parent.parent / "configs" / "default.toml"))
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):  # one core
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    pinned = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "not pinned"
    print(f"machine: {describe(f'pinned to {pinned}', f'numpy {np.__version__}')}")
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"load average at start: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (other jobs share the cores)\n")

    lim = limits_for("panda")
    waypoints = waypoint_flange_poses(args.config)
    rng = np.random.default_rng(0)
    random_poses = forward_kinematics(rng.uniform(lim.q_min, lim.q_max, size=(len(waypoints), 7)))[:, 8]
    q7_97 = np.linspace(lim.q_min[6], lim.q_max[6], 97)
    q7_3deg = analytic_ik.q7_grid(math.radians(3.0))
    analytic_ik.ik_flange(waypoints[:10], q7_97)  # warm-up

    cases = [("way-points x 97 q7", waypoints, q7_97), ("way-points x q7_grid(3 deg)", waypoints, q7_3deg),
             ("random configs x 97 q7", random_poses, q7_97)]
    rows = [(name, time_case(poses, q7, args.runs)) for name, poses, q7 in cases]
    head = (f"{'case':30s} {'poses':>6s} {'q7':>5s} {'branches':>9s} {'wall_s':>8s} {'cpu_s':>7s} "
            f"{'valid':>8s} {'in_limits':>9s} {'branch_sol/s':>13s}")
    print(f"median of {args.runs} runs, all 8 branches, FK check of every branch included")
    print(head)
    print("-" * len(head))
    for name, r in rows:
        print(f"{name:30s} {r['poses']:6d} {r['q7']:5d} {r['evaluated']:9d} {r['wall_s']:8.3f} {r['cpu_s']:7.3f} "
              f"{r['valid']:8d} {r['inside']:9d} {r['per_s']:13.3g}")
    first = rows[0][1]
    verdict = "under" if first["wall_s"] < 1.0 else "OVER"
    print(f"\ntarget: 1200 poses x 97 q7 x all branches under 1 s: {first['wall_s']:.3f} s wall, "
          f"{first['cpu_s']:.3f} s CPU ({verdict} the target in wall time)")
    print(f"ik_solutions_per_s={first['per_s']:.4g} ik_s={first['wall_s']:.4f} cpu_s={first['cpu_s']:.4f} "
          f"valid={first['valid']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
