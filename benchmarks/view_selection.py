"""Task-driven view selection (issue 15): how many views match the full reachable sphere, how
close greedy comes to the optimum, and how fast selection is.

1. **Selection speed** (``select_s``): the completeness coverage of all 1200 HEALPix
   candidates of N_side 10 with the default ``[selection]`` and greedy to K = 400, median of
   ``--runs`` runs.
2. **Greedy against the optimum** (``greedy_ratio``): on instances small enough for the
   integer program (``hil.planning.selection.optimal``, HiGHS via scipy), greedy's value over
   the optimum; the smallest ratio over the instances that HiGHS solved to optimality, and the
   certified gap of the others.
3. **The study** (``hil study views``, ``hil.studies.view_study``): circular, even and selected
   views at K = 50, 100, 200, 400 and the full reachable sphere of the default lab, each
   acquired through the sim arm with images, calibrated, reconstructed by CG-30 at 48^3 voxels
   of 1.1 mm (projections binned 3 x 3), against the phantom's ground truth. The faults of the
   default config are off (``faults=[]``) so that no case loses a view to an injected reflex, and
   ``selection.resolution_m`` is the reconstruction's voxel (1.1 mm). ``k_equal_rmse``: the
   smallest K whose selected set's sample RMSE is within 1 % of the full sphere's.

Last line: ``k_equal_rmse=... views_full=... fewer_pct=... greedy_ratio=... select_s=...``.

    .venv/bin/python benchmarks/view_selection.py [--out DIR] [--k 50,100,200,400] [--runs 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import healpy  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402

from machine import describe  # noqa: E402
from drivers.config import LabConfig, SelectionConfig  # noqa: E402
from hil.planning.completeness import coverage_for  # noqa: E402
from hil.planning.selection import greedy, optimal  # noqa: E402
from hil.studies.view_study import study_views  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent

STUDY_SETTINGS = ("faults=[]", "reconstruction.size=48", "reconstruction.spacing_mm=1.1", "reconstruction.binning=3",
                  "selection.resolution_m=0.0011")

#: (label, N_side of the candidates, [selection] keys, K): instances for the integer program
MILP_CASES = (
    ("48 candidates, 27 points x 24 planes", 2, {"region_points": 3, "plane_n_side": 2, "resolution_m": 0.004}, 6),
    ("192 candidates, 27 points x 96 planes", 4, {"region_points": 3, "plane_n_side": 4, "resolution_m": 0.002}, 10),
    ("192 candidates, 27 points x 96 planes", 4, {"region_points": 3, "plane_n_side": 4, "resolution_m": 0.002}, 20),
)


def _directions(n_side: int) -> np.ndarray:
    return np.stack(healpy.pix2vec(n_side, np.arange(healpy.nside2npix(n_side))), axis=1)


def selection_speed(runs: int) -> tuple[float, float, float]:
    """Median (coverage s, greedy s, total s) for 1200 candidates and K = 400."""
    d = _directions(10)
    cov_s, greedy_s = [], []
    for _ in range(runs):
        t = time.perf_counter()
        cov = coverage_for(SelectionConfig(), LabConfig(), d)
        cov_s.append(time.perf_counter() - t)
        greedy_s.append(greedy(cov, k=400).wall_s)
    c, g = statistics.median(cov_s), statistics.median(greedy_s)
    return c, g, statistics.median(a + b for a, b in zip(cov_s, greedy_s, strict=True))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "views-benchmark",
                    help="the study's directory (resumed when run again)")
    ap.add_argument("--k", default="50,100,200,400")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--milp-time-limit", type=float, default=120.0, metavar="S")
    args = ap.parse_args()
    print(f"machine: {describe('no pinning', f'numpy {np.__version__}, scipy {scipy.__version__} (HiGHS)')}\n",
          flush=True)

    c, g, total = selection_speed(args.runs)
    print(f"selection, 1200 candidates, K = 400, default [selection] (median of {args.runs}): coverage {c:.2f} s, "
          f"greedy {g:.2f} s, total {total:.2f} s\n", flush=True)

    print("| instance | K | greedy | optimum (HiGHS) | upper bound | greedy / optimum | proven | MILP s |")
    print("|---|---|---|---|---|---|---|---|")
    ratios = []
    for label, n_side, keys, k in MILP_CASES:
        cov = coverage_for(SelectionConfig(**keys), LabConfig(), _directions(n_side))
        gr = greedy(cov, k=k)
        opt = optimal(cov, k, time_limit_s=args.milp_time_limit)
        ratio = gr.score / opt.value if opt.value > 0 else 1.0
        if opt.optimal:
            ratios.append(ratio)
        print(f"| {label} ({opt.size[1]} merged elements) | {k} | {gr.score:.4f} | {opt.value:.4f} | "
              f"{opt.bound:.4f} | {ratio:.4f} (gap {100 * opt.gap(gr.score):.2f} %) | "
              f"{'yes' if opt.optimal else 'no'} | {opt.wall_s:.1f} |", flush=True)
    greedy_ratio = min(ratios) if ratios else float("nan")
    print()

    ks = [int(w) for w in args.k.split(",")]
    res = study_views(ROOT / "configs" / "default.toml", STUDY_SETTINGS, args.out, ks, 1.0)
    print(f"\nstudy settings: {' '.join(STUDY_SETTINGS)}; study wall time {res['wall_s'] / 60:.1f} min (this "
          f"invocation; cases already journaled in {args.out} are not rerun)")
    k_eq = res["k_equal_rmse"]
    fewer = res["fewer_pct"]
    print(f"k_equal_rmse={k_eq if k_eq is not None else 'none'} views_full={res['views_full']} "
          f"fewer_pct={fewer:.1f}" if fewer is not None else
          f"k_equal_rmse=none views_full={res['views_full']} fewer_pct=nan", end="")
    print(f" greedy_ratio={greedy_ratio:.4f} select_s={total:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
