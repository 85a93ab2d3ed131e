"""Reconstruction time and memory (hil.reconstruction, itk-rtk on the CPU): FDK and conjugate
gradient for a 128^3 volume from 300 views of 180 x 180 px, on ``--threads`` threads.

The projections are synthetic but realistic: the lab's detector at binning 16 (180 x 180 px of
2.4 mm; 1.52 mm at the isocentre) on a circular orbit about the sample axis (the object turns
about its z axis, as in a circular run), the analytic line integrals of RTK's 3-D Shepp-Logan
phantom (``rtk.SheppLoganPhantomFilter``, scaled to 95 mm, densities times 0.02 /mm: about
water), then Beer-Lambert with ``--photons`` counts and seeded Poisson noise; line integrals
and weights as hil.reconstruction makes them from a run's counts. The volume's voxels are the
pixel pitch at the isocentre (1.52 mm: a 194 mm cube), centred on the orbit's axis.

Each timed run is a fresh child process (so its peak resident memory, VmHWM of
/proc/self/status (what ru_maxrss reports), is its own; C++ allocations included) that
builds the projections (not timed), then times ``reconstruct_fdk`` (the sample-frame turn, the upright resampling, RTK's FDK with the Hann
window) or ``reconstruct_cg`` (RTK's CG, ``--iterations`` iterations, Joseph projector pair,
Tikhonov weight of ``reconstruction.regularisation``; no outer pass: the phantom lies in the
volume). Prints the machine, per run the wall time, the peak memory and the RMSE against
RTK's voxelised phantom (``rtk.DrawSheppLoganFilter``), a table of the medians, and last
``fdk_s=... cg_s=... peak_mib=...`` (medians of the wall times; peak_mib: the largest peak
resident memory of any run during the reconstruction call, i.e. VmHWM reset
(``/proc/self/clear_refs``) just before it: what a reconstruction of this size holds, ITK and
Python and the input projections included, without the benchmark's own building of the
synthetic data, whose peak the table shows as the process peak). The machine is not pinned
or reserved: the load average is printed with each run.

    .venv/bin/python benchmarks/reconstruction_speed.py [--runs 3] [--cg-runs 1] [--iterations 30]
        [--size 128] [--views 300] [--binning 16] [--threads 2] [--seed 0]

CG-30 at 128^3 takes minutes on 2 threads: ``--cg-runs`` is 1 by default.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from machine import describe  # noqa: E402  (benchmarks/machine.py)
from drivers.config import Scenario  # noqa: E402
from drivers.detector import ConeBeamGeometry  # noqa: E402
from hil.imaging.geometry_export import MM_PER_M, view_vectors, write_rtk_geometry  # noqa: E402
from hil import reconstruction as rec  # noqa: E402

#: Shepp-Logan scale (mm) and density scale (1/mm per phantom unit).
PHANTOM_MM = 95.0
MU_PER_UNIT = 0.02


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def circular_views(views: int, binning: int) -> list[ConeBeamGeometry]:
    """Object-frame geometry (m) of ``views`` equally spaced turns of the object about its z
    axis (lab z, roll 0) in the lab's static geometry at ``binning``."""
    det = ConeBeamGeometry.from_lab(Scenario().lab, binning)
    out = []
    for k in range(views):
        a = 2.0 * math.pi * k / views
        pose = np.eye(4)
        pose[:3, :3] = [[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]]
        vv = view_vectors(det, pose)
        out.append(ConeBeamGeometry(vv["source_mm"] / MM_PER_M, vv["detector_centre_mm"] / MM_PER_M,
                                    vv["u_mm"] / MM_PER_M, vv["v_mm"] / MM_PER_M, det.cols, det.rows))
    return out


def synthetic_stack(views, photons: float, seed: int, work: Path) -> rec.Stack:
    """Noisy line integrals and weights of the Shepp-Logan phantom through the views."""
    import itk
    from itk import RTK as rtk

    xml = work / "synthetic.xml"
    write_rtk_geometry(xml, [(v, np.eye(4)) for v in views])
    image_type = itk.Image[itk.F, 3]
    empty, keep = rec._projection_image(np.zeros((len(views), views[0].rows, views[0].cols), np.float32), views[0])
    sl = rtk.SheppLoganPhantomFilter[image_type, image_type].New()
    sl.SetInput(empty)
    sl.SetGeometry(rec.read_rtk_xml(xml))
    sl.SetPhantomScale(PHANTOM_MM)
    sl.Update()
    truth = MU_PER_UNIT * rtk_rows(itk.array_from_image(sl.GetOutput()))
    rng = np.random.default_rng([seed, 0x5EC0])
    counts = rng.poisson(photons * np.exp(-truth)).astype(float)
    p, w = rec.line_integrals(counts, np.full(counts.shape[1:], photons))
    del keep
    return rec.Stack(p.astype(np.float32), w.astype(np.float32), tuple(views))


def rtk_rows(stack: np.ndarray) -> np.ndarray:
    """RTK's row order back to ours (the flip is its own inverse)."""
    return stack[:, ::-1, :].astype(np.float64)


def phantom_volume(grid: rec.Grid) -> np.ndarray:
    """RTK's voxelised Shepp-Logan (1/mm) on the grid, in the sample frame."""
    import itk
    from itk import RTK as rtk

    image_type = itk.Image[itk.F, 3]
    src = rec._volume_source(grid)
    src.Update()
    draw = rtk.DrawSheppLoganFilter[image_type, image_type].New()
    draw.SetInput(src.GetOutput())
    draw.SetPhantomScale(PHANTOM_MM)
    draw.Update()
    return MU_PER_UNIT * itk.array_from_image(draw.GetOutput()).astype(np.float64)


def reset_peak_rss() -> bool:
    """Reset this process's peak resident memory (VmHWM) to its current size (Linux:
    ``/proc/self/clear_refs`` = 5); False where that is not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def vm_hwm_mib() -> float:
    """VmHWM of /proc/self/status (peak resident memory since start or the last reset), MiB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    return float("nan")


def worker(args) -> int:
    """One timed reconstruction; prints one JSON line."""
    from drivers.config import ReconstructionConfig

    rec.set_threads(args.threads)
    cfg = ReconstructionConfig()
    with tempfile.TemporaryDirectory(prefix="recon-bench-") as tmp:
        work = Path(tmp)
        views = circular_views(args.views, args.binning)
        spacing = rec.pixel_at_isocentre_mm(views[0])
        grid = rec.Grid.cube(args.size, spacing)
        t = time.perf_counter()
        stack = synthetic_stack(views, args.photons, args.seed, work)
        build_s = time.perf_counter() - t
        quiet = lambda m: None  # noqa: E731
        gc.collect()
        before = vm_hwm_mib()  # the peak so far (building the projections)
        base = vm_hwm_mib() if reset_peak_rss() else float("nan")  # after the reset: the resident size going in
        t = time.perf_counter()
        if args.worker == "fdk":
            volume, _ = rec.reconstruct_fdk(stack, grid, cfg.hann_cut, work, quiet, progress=True)
        else:
            volume, _ = rec.reconstruct_cg(stack, grid, args.iterations, cfg.regularisation, work, None, quiet,
                                           progress=True)
        wall = time.perf_counter() - t
        now = vm_hwm_mib()
        peak = max(before, now)  # the whole process (the reset also resets ru_maxrss)
        during = now if base == base else peak  # the peak since the reset (no reset: the process's)
        # the truth in RTK's frame is the same object frame; FDK's volume came back to it too
        truth = phantom_volume(grid)
        rmse = float(np.sqrt(np.mean((volume - truth) ** 2)))
    print(json.dumps({"method": args.worker, "wall_s": wall, "peak_mib": peak, "base_mib": base,
                      "during_mib": during, "rmse": rmse, "build_s": build_s, "spacing_mm": spacing}), flush=True)
    return 0


def child(method: str, args) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", method, "--size", str(args.size),
           "--views", str(args.views), "--binning", str(args.binning), "--threads", str(args.threads),
           "--iterations", str(args.iterations), "--seed", str(args.seed), "--photons", str(args.photons)]
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)  # progress goes to our stderr
    if proc.returncode != 0:
        raise SystemExit(f"the {method} run failed (exit code {proc.returncode})")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3, help="timed FDK runs (each a fresh process)")
    ap.add_argument("--cg-runs", type=int, default=1, help="timed CG runs (about 5 min each at 128^3)")
    ap.add_argument("--iterations", type=int, default=30, help="CG iterations")
    ap.add_argument("--size", type=int, default=128, help="voxels along each axis")
    ap.add_argument("--views", type=int, default=300, help="projections on the circle")
    ap.add_argument("--binning", type=int, default=16, help="binning of the lab's 2880 px panel (16: 180 px)")
    ap.add_argument("--threads", type=int, default=2, help="RTK threads")
    ap.add_argument("--photons", type=float, default=20000.0, help="unattenuated counts per pixel")
    ap.add_argument("--seed", type=int, default=0, help="seed of the Poisson noise")
    ap.add_argument("--worker", choices=("fdk", "cg"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args)
    if min(args.runs, args.cg_runs, args.iterations, args.size, args.views, args.threads) < 1:
        ap.error("--runs, --cg-runs, --iterations, --size, --views and --threads must be >= 1")

    import itk  # noqa: F401  (versions only)

    det = ConeBeamGeometry.from_lab(Scenario().lab, args.binning)
    libs = f"itk {itk.Version.GetITKVersion()}, numpy {np.__version__}"
    print(f"machine: {describe(f'{args.threads} RTK thread(s), not pinned', libs)}")
    print(f"problem: {args.size}^3 voxels, {args.views} views of {det.cols} x {det.rows} px (binning {args.binning}), "
          f"circular orbit, Shepp-Logan {PHANTOM_MM:g} mm x {MU_PER_UNIT:g} /mm, {args.photons:g} photons, seed "
          f"{args.seed}; FDK Hann cut 0.8; CG {args.iterations} iterations, Joseph pair, regularisation 0.01")
    results: dict[str, list[dict]] = {"fdk": [], "cg": []}
    for method, n in (("fdk", args.runs), ("cg", args.cg_runs)):
        for k in range(n):
            log(f"{method} run {k + 1}/{n} ...")
            r = child(method, args)
            results[method].append(r)
            print(f"  {method} run {k + 1}: {r['wall_s']:.2f} s, peak {r['peak_mib']:.0f} MiB (process), "
                  f"{r['during_mib']:.0f} MiB during the reconstruction from {r['base_mib']:.0f} MiB resident "
                  f"before it, RMSE {r['rmse']:.5f} /mm (voxel {r['spacing_mm']:.3f} mm; projections built in "
                  f"{r['build_s']:.1f} s); load average {os.getloadavg()[0]:.2f}", flush=True)
    med = {m: statistics.median(r["wall_s"] for r in rs) for m, rs in results.items()}
    peak = {m: max(r["peak_mib"] for r in rs) for m, rs in results.items()}
    rmse = {m: statistics.median(r["rmse"] for r in rs) for m, rs in results.items()}
    during = {m: max(r["during_mib"] for r in rs) for m, rs in results.items()}
    base = {m: min(r["base_mib"] for r in rs) for m, rs in results.items()}
    print("\n| method | runs | wall time (s, median) | peak resident memory (MiB): process / during the call "
          "(resident before it) | RMSE vs phantom (1/mm) |")
    print("|---|---|---|---|---|")
    for m, label in (("fdk", "FDK (Hann 0.8)"), ("cg", f"CG-{args.iterations}")):
        print(f"| {label} | {len(results[m])} | {med[m]:.2f} | {peak[m]:.0f} / {during[m]:.0f} ({base[m]:.0f}) | "
              f"{rmse[m]:.5f} |")
    print(f"(per run: a fresh process; wall time of the reconstruction call only; process peak = VmHWM over the "
          f"whole process (ITK and Python loaded, the synthetic projections built), 'during' = VmHWM reset just before the call; "
          f"{args.views} x {det.rows} x {det.cols} float32 projections = "
          f"{args.views * det.rows * det.cols * 4 / 2 ** 20:.0f} MiB; load average at the end "
          f"{', '.join(f'{x:.2f}' for x in os.getloadavg())})")
    print(f"fdk_s={med['fdk']:.2f} cg_s={med['cg']:.1f} peak_mib={max(during.values()):.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
