"""Planning speed of a full spherical acquisition (N_side = 10 by default).

Prints a table: wall time of a cold plan (empty cache, all worker processes), of a cached
plan (load + verify), the reachable fraction, and the total robot motion time of the plan in
HEALPix order and in the optimised order. Median of --runs cold runs; then one cold plan of
the curved gripper. Last line: ``cold_s=... cached_s=... reachable=... motion_s_healpix=...
motion_s_optimised=... reachable_straight=... reachable_curved=... ik_roll_deg=...
ik_redundancy_deg=...`` (the grid on which an unreachable way-point was searched).

    .venv/bin/python benchmarks/plan_speed.py [--runs 3] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drivers.config import load_scenario  # noqa: E402
from hil.planning.planner import plan_acquisition  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--config", default=str(Path(__file__).resolve().parent.parent / "configs" / "default.toml"))
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    base = load_scenario(args.config, tuple(args.overrides))
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")),
               platform.processor())
    print(f"machine: {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}; "
          f"{base.trajectory.kind} n_side={base.trajectory.n_side}, {base.holder.gripper} gripper, "
          f"{base.planning.workers} workers\n")
    results = {}
    for order in ("healpix", "optimised"):
        colds, cacheds, plan = [], [], None
        for k in range(args.runs):
            with tempfile.TemporaryDirectory() as cache:
                sc = dataclasses.replace(base, trajectory=dataclasses.replace(base.trajectory, order=order),
                                         planning=dataclasses.replace(base.planning, cache_dir=cache))
                res = plan_acquisition(sc, use_cache=False, progress=False, log=lambda s: None)
                colds.append(res.wall_s)
                t = time.perf_counter()
                again = plan_acquisition(sc, use_cache=True, progress=False, log=lambda s: None)
                cacheds.append(time.perf_counter() - t)
                assert again.cached, "the plan just written was not reused"
                plan = res.plan
                print(f"  {order:9s} run {k + 1}/{args.runs}: cold {res.wall_s:.2f} s "
                      f"(IK {res.timings['ik_s']:.1f}, order {res.timings['order_s']:.1f}, "
                      f"paths {res.timings['segments_s']:.1f}), cached {cacheds[-1]:.3f} s", flush=True)
        planned = sum(s == "planned" for s in plan.status)
        results[order] = (statistics.median(colds), statistics.median(cacheds), planned / len(plan.status),
                          plan.motion_time_s)
    print("\n| order | cold plan (s) | cached plan (s) | reachable | robot motion time (s) |")
    print("|---|---|---|---|---|")
    for order, (c, ca, r, m) in results.items():
        print(f"| {order} | {c:.2f} | {ca:.3f} | {100 * r:.1f} % | {m:.1f} |")
    h, o = results["healpix"], results["optimised"]
    print(f"\noptimised order: {100 * (1 - o[3] / h[3]):.1f} % less motion time than HEALPix order")
    reach = {}
    for gripper in ("straight", "curved"):
        with tempfile.TemporaryDirectory() as cache:
            sc = dataclasses.replace(base, holder=dataclasses.replace(base.holder, gripper=gripper),
                                     planning=dataclasses.replace(base.planning, cache_dir=cache))
            p = plan_acquisition(sc, use_cache=False, progress=False, log=lambda s: None).plan
            reach[gripper] = float(p.planned.mean())
            print(f"  {gripper} gripper: {int(p.planned.sum())}/{len(p.status)} way-points planned", flush=True)
    pc = base.planning
    grid = (f"ik_roll_deg={pc.ik_roll_step_deg:g} ik_redundancy_deg={pc.ik_q7_step_deg:g}"
            if pc.ik_search == "complete" else f"ik_roll_deg={360.0 / pc.ik_rolls:g} ik_redundancy_deg=seeded")
    print(f"cold_s={o[0]:.2f} cached_s={o[1]:.3f} reachable={o[2]:.3f} motion_s_healpix={h[3]:.1f} "
          f"motion_s_optimised={o[3]:.1f} reachable_straight={reach['straight']:.3f} "
          f"reachable_curved={reach['curved']:.3f} {grid}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
