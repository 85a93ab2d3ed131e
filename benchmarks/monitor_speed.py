"""Update time of the point-cloud collision monitor, per stage, on one core.

Two depth frames (the scenario's two cameras) are rendered once from the pybullet lab with
the arm at home (the Panda meshes, as the sim camera draws them), at 212 x 120 and at 424 x 240, with the D435-like
noise and dropout of the cameras section. Then ``--updates`` monitor updates run per case,
the arm state moving along a timed trajectory (J1 and J4 swinging about home at the
scenario's speed factor), with the look-ahead over ``monitor.horizon_s`` every 10 ms as
hil.execution.guard passes it, and the frames re-stamped each update as if just taken.

Cases:

* ``clear``: the joint-state history says the arm stood at home when the frames were taken
  (it matches the frames): the self-filter removes the arm and nothing is flagged; only
  ``q_now`` and the look-ahead move. The everyday path.
* ``moving``: the history is the moving trajectory itself, while the frames still show the
  arm at home: the arm's own points no longer match the self-filter's pose and are flagged
  as intruders (hundreds of points within the safety distance): the heavy path of a stop.

``--capsules`` draws the arm links as the capsule model instead (every surface point on a
capsule: the self-filter's worst case).

    .venv/bin/python benchmarks/monitor_speed.py [--updates 200] [--capsules]

Prints the machine, a table of the median and 95th percentile per stage, and a last line
``update_ms_median=... update_ms_p95=... stop_latency_ms=...`` for the configured
resolution (212 x 120), ``moving`` case. ``stop_latency_ms`` is simulated: the median over
5 runs of the box time from the first camera frame that shows a hand-sized box appearing
in the path of a moving arm to the arm at rest (sim D435s, the monitor as the driver's stop
condition, the box's braking).
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # one core, before numpy / open3d load
os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import open3d as o3d  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from machine import describe  # noqa: E402  (benchmarks/machine.py)
from drivers.config import Scenario  # noqa: E402
from sim.sim_depth_camera import render_true_depth  # noqa: E402
from drivers.depth_camera import DepthFrame, Intrinsics, camera_pose_look_at  # noqa: E402
from drivers.robot_model import capsule_frame, home_rad, limits_for  # noqa: E402
from hil.planning.timing import time_segment  # noqa: E402
from safety.monitor import STAGES, CollisionMonitor, monitor_for  # noqa: E402
from safety.self_filter import HOLDER_LINK  # noqa: E402
from sim.lab import Lab  # noqa: E402
from sim.backends import lab_for
from sim.backends import sim_arm

NEAR_M, FAR_M = 0.01, 8.0


def render_depth(lab: Lab, pose: np.ndarray, k: Intrinsics) -> np.ndarray:
    """(H, W) true z depth, m, of the lab seen from ``pose`` (OpenCV axes); 0 = nothing."""
    return render_true_depth(lab.client, pose, k, FAR_M, NEAR_M)


def draw_capsule_arm(lab: Lab, monitor: CollisionMonitor, q: np.ndarray) -> None:
    """Hide the Panda meshes of links 0..7 and draw their capsules at ``q`` instead."""
    c, body = lab.client, monitor.body
    for k in range(8):
        c.changeVisualShape(lab.arm_id, lab.link_index[k], rgbaColor=[0, 0, 0, 0])
    ends = body.capsules_at(q)[0]
    for i, link in enumerate(body.links):
        if link == HOLDER_LINK:
            continue
        p0, p1 = ends[i]
        vis = c.createVisualShape(c.GEOM_CAPSULE, radius=float(body.radii[i]), length=float(np.linalg.norm(p1 - p0)))
        t = capsule_frame(p0, p1)
        c.createMultiBody(baseMass=0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=vis,
                          basePosition=t[:3, 3].tolist(), baseOrientation=Rotation.from_matrix(t[:3, :3]).as_quat().tolist())


def render_frames(scenario: Scenario, monitor: CollisionMonitor, size, capsules: bool, seed: int) -> list[DepthFrame]:
    cams = scenario.cameras
    k = Intrinsics.from_fov(size[0], size[1], cams.hfov_deg, cams.vfov_deg)
    rng = np.random.default_rng(seed)
    q = home_rad(scenario)
    with lab_for(scenario, gui=False) as lab:
        lab.set_joint_positions(q)
        if capsules:
            draw_capsule_arm(lab, monitor, q)
        out = []
        for i, (pos, target) in enumerate(zip(cams.positions_m, cams.look_at_m, strict=True)):
            pose = camera_pose_look_at(pos, target)
            z = render_depth(lab, pose, k)
            hit = z > 0
            z = z + rng.standard_normal(z.shape) * cams.noise_per_m2 * z * z
            z[~hit | (rng.random(z.shape) < cams.dropout) | (z < cams.min_range_m) | (z > cams.max_range_m)] = 0.0
            out.append(DepthFrame(f"camera{i}", z.astype(np.float32), k, pose, 0.0, 0))
    return out


def trajectory(scenario: Scenario) -> np.ndarray:
    """(N, 7) 1 ms samples: J1 and J4 swing about home and back, twice, at the speed factor."""
    lim = limits_for(scenario.robot.model)
    home = home_rad(scenario)
    swing = np.array([0.4, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0])
    stops = [home, home + swing, home - swing, home + swing, home - swing, home]
    parts = [time_segment(a, b, lim, scenario.speed_factor).sample().positions
             for a, b in zip(stops[:-1], stops[1:], strict=True)]
    return np.vstack([parts[0]] + [p[1:] for p in parts[1:]])


def run(monitor: CollisionMonitor, frames, traj: np.ndarray, case: str, n: int, period_s: float, horizon_s: float,
        home: np.ndarray):
    dt = 0.001
    ahead = int(round(horizon_s / dt))
    history = np.column_stack([np.arange(len(traj)) * dt, traj])
    stage = {s: [] for s in STAGES + ("total",)}
    counts, stops = [], 0
    for u in range(n + 5):  # 5 warm-up updates, not counted
        k = int(round(u * period_s / dt)) % (len(traj) - 1)
        now = k * dt
        stamped = [dataclasses.replace(f, time_s=max(0.0, now - 0.5 * period_s), index=u) for f in frames]
        future = traj[k:k + ahead + 1:10]
        hist = (lambda t: home) if case == "clear" else history
        dec = monitor.update(stamped, hist, traj[k], future, now)
        if u < 5:
            continue
        for s in stage:
            stage[s].append(dec.stage_ms[s])
        counts.append(dec.counts)
        stops += dec.stop
    return stage, counts, stops


def machine() -> str:
    return describe(f"pinned to {sorted(os.sched_getaffinity(0))}", f"numpy {np.__version__}, open3d {o3d.__version__}")


def measured_stop_latency(runs: int = 5) -> list[float]:
    """Simulated latency (s) from the first camera frame that shows an object appearing in
    the arm's path to the arm at rest: sim D435s, the monitor as the driver's stop condition,
    the box braking. One value per run (objects at different points of the path)."""
    from drivers.config import FaultConfig, scenario_from_dict
    from drivers.registry import make_cameras
    from hil.execution.guard import MonitorGuard
    from hil.planning.timing import time_segment

    out = []
    for k in range(runs):
        sc = scenario_from_dict({"seed": 3 + k, "cameras": {"backend": "sim"}})
        drv = sim_arm(sc)
        try:
            cams = make_cameras(sc, drv)
            guard = MonitorGuard(monitor_for(sc), cams, sc.cameras.fps, sc.monitor.horizon_s)
            home = drv.read_state().q
            q1 = home.copy()
            q1[0] += 0.9
            traj = time_segment(home, q1, limits_for(sc.robot.model), sc.speed_factor).sample()
            frac = 0.55 + 0.05 * k
            where = drv.lab.link_frames(traj.positions[int(frac * traj.n_cycles)])[8][:3, 3]
            appear = 0.15 + 0.02 * k  # s into the motion
            drv.box.inject(FaultConfig(kind="obstacle", shape="box", size_m=(0.08, 0.08, 0.08), motion=0,
                                       after_s=appear, position_m=tuple(where), duration_s=0.0))
            t0 = drv.read_state().time_s
            res = drv.execute(traj, guard.condition(traj))
            if res.completed:
                raise RuntimeError("the monitor did not stop the arm in the latency run")
            t_appear = t0 + appear
            period = 1.0 / sc.cameras.fps
            first_frame = np.ceil(t_appear / period - 1e-9) * period
            out.append(drv.read_state().time_s - first_frame)
        finally:
            drv.close()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--updates", type=int, default=200, help="updates per case (>= 200 for the record)")
    ap.add_argument("--capsules", action="store_true", help="draw the arm as its capsule model, not the Panda meshes")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)

    if hasattr(os, "sched_setaffinity"):  # one core
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    if hasattr(o3d.utility, "set_max_threads"):
        o3d.utility.set_max_threads(1)

    scenario = Scenario()
    monitor = monitor_for(scenario)
    traj = trajectory(scenario)
    period = 1.0 / scenario.cameras.fps
    print(f"machine: {machine()}")
    print(f"monitor: safety {scenario.monitor.safety_distance_m} m, voxel {scenario.monitor.voxel_m} m, "
          f"self-filter offset {monitor.self_filter.offset_m} m scale {monitor.self_filter.scale}, horizon "
          f"{scenario.monitor.horizon_s} s (future every 10 ms), look-ahead step {monitor.lookahead_step_m} m; "
          f"arm drawn as {'the capsule model' if args.capsules else 'Panda meshes'}; cameras at "
          f"{[list(p) for p in scenario.cameras.positions_m]}; {args.updates} updates per case")
    results = {}
    for size in ((212, 120), (424, 240)):
        frames = render_frames(scenario, monitor, size, args.capsules, args.seed)
        for case in ("clear", "moving"):
            results[(size, case)] = run(monitor, frames, traj, case, args.updates, period, scenario.monitor.horizon_s,
                                        home_rad(scenario))

    cols = STAGES + ("total",)
    print()
    print(f"{'case':<18} {'stat':<6} " + " ".join(f"{c:>9}" for c in cols) + "   points raw/static/self/fused, "
          "flagged, configs, stops")
    for (size, case), (stage, counts, stops) in results.items():
        label = f"{size[0]}x{size[1]} {case}"
        c = {k: int(np.median([x[k] for x in counts])) for k in counts[0]}
        for stat, fn in (("median", np.median), ("p95", lambda v: np.percentile(v, 95))):
            row = " ".join(f"{fn(stage[s]):9.2f}" for s in cols)
            extra = (f"   {c['raw']}/{c['static']}/{c['self']}/{c['fused']}, {c['flagged']}, {c['configs']}, "
                     f"{stops}/{len(counts)}") if stat == "median" else ""
            print(f"{label:<18} {stat:<6} {row}{extra}")
    print("(ms per update; point counts are medians; 'cloud' includes the workspace crop)")

    stage, _, _ = results[((212, 120), "moving")]
    med, p95 = float(np.median(stage["total"])), float(np.percentile(stage["total"], 95))
    lat = measured_stop_latency()
    latency = float(np.median(lat)) * 1e3
    print()
    print(f"stop latency, simulated (first frame showing the object -> arm at rest; sim D435s at "
          f"{scenario.cameras.fps:g} fps, speed factor {scenario.speed_factor}): "
          f"{', '.join(f'{x * 1e3:.0f}' for x in lat)} ms, median {latency:.1f} ms")
    target = "met" if p95 < 10.0 else "NOT met"
    print(f"target update < 10 ms on one core (212x120, moving): p95 {p95:.2f} ms, {target}")
    print(f"update_ms_median={med:.2f} update_ms_p95={p95:.2f} stop_latency_ms={latency:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
