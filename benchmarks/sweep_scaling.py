"""How ``hil sweep`` scales: points per minute serially, on Ray with 1 and with 2 workers.

The same points (a Sobol sample of the robot base's yaw on the default lab, N_side = 4 by
default: 192 way-points a plan, planning only, no plan cache) are evaluated serially in this
process, then on a local Ray cluster with 1 and with 2 worker actors. The cluster and its
actors are started once and warmed (their imports done), and that start-up is printed apart:
a sweep pays it once, not per point. Median of --runs runs each. Efficiency with 2 workers is
serial / (2 x ray2); Ray's overhead per point is (ray1 - serial) / serial. Last line:
``points=... serial_s=... ray1_s=... ray2_s=... efficiency_2=... overhead_pct=...``.

    .venv/bin/python benchmarks/sweep_scaling.py [--points 8] [--runs 3] [--n-side 4]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from machine import describe  # noqa: E402
from drivers.config import load_scenario  # noqa: E402
from hil.studies.sweep import make_points, run_points, start_workers  # noqa: E402
from hil.studies.sweep_space import parse_space  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=8)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--n-side", type=int, default=4)
    args = ap.parse_args()
    import ray

    base = load_scenario(Path(__file__).resolve().parent.parent / "configs" / "default.toml",
                         (f"trajectory.n_side={args.n_side}", "faults=[]"))
    space = parse_space({"sweep": {"budget": args.points, "seed": 0},
                         "keys": {"lab.robot_base_yaw_deg": {"range": [70.0, 110.0]}}})
    points = make_points(space, base)
    print(f"machine: {describe('no pinning', f'ray {ray.__version__}')}")
    print(f"{len(points)} points, N_side {args.n_side} ({12 * args.n_side ** 2} way-points each), planning only, "
          f"no plan cache; median of {args.runs} runs\n", flush=True)
    quiet = lambda s: None  # noqa: E731

    def timed(**kw) -> float:
        with tempfile.TemporaryDirectory() as out:
            t = time.perf_counter()
            res = run_points(points, Path(out), execute=False, use_cache=False, log=quiet, **kw)
            dt = time.perf_counter() - t
        assert len(res) == len(points) and all(r["status"] == "ok" for r in res.values()), res
        return dt

    serial = [timed(serial=True) for _ in range(args.runs)]
    print(f"  serial: {', '.join(f'{s:.1f}' for s in serial)} s", flush=True)
    t = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    init_s = time.perf_counter() - t
    try:
        t = time.perf_counter()
        actors = start_workers(2)
        actors_s = time.perf_counter() - t
        ray1 = [timed(actors=actors[:1]) for _ in range(args.runs)]
        print(f"  Ray, 1 worker: {', '.join(f'{s:.1f}' for s in ray1)} s", flush=True)
        ray2 = [timed(actors=actors) for _ in range(args.runs)]
        print(f"  Ray, 2 workers: {', '.join(f'{s:.1f}' for s in ray2)} s", flush=True)
    finally:
        ray.shutdown()
    s, r1, r2 = statistics.median(serial), statistics.median(ray1), statistics.median(ray2)
    n = len(points)
    eff = s / (2 * r2)
    over = 100 * (r1 - s) / s
    print("\n| how | wall s (median) | points/min | s/point |\n|---|---|---|---|")
    for name, v in (("serial", s), ("Ray, 1 worker", r1), ("Ray, 2 workers", r2)):
        print(f"| {name} | {v:.1f} | {60 * n / v:.1f} | {v / n:.2f} |")
    print(f"\nstart-up, once per sweep and not in the times above: ray.init {init_s:.1f} s, two warm worker "
          f"actors {actors_s:.1f} s")
    print(f"points={n} serial_s={s:.2f} ray1_s={r1:.2f} ray2_s={r2:.2f} efficiency_2={eff:.3f} overhead_pct={over:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
