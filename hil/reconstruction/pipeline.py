"""The whole reconstruction job: prepare a run's stack, reconstruct with FDK or CG (with the
coarse outer pass), write the output (``reconstruct_run``)."""

from __future__ import annotations

import json
import resource
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from drivers.config import ReconstructionConfig
from drivers.detector import ConeBeamGeometry
from hil.common.progress import Progress
from hil.imaging.geometry_export import write_rtk_geometry
from hil.reconstruction.rtk import conjugate_gradient, fdk, forward_project, set_threads
from hil.reconstruction.run import (
    ReconstructionError,
    RunViews,
    auto_binning,
    bin_image,
    binned_geometry,
    flat_field,
    line_integrals,
    load_run,
    load_scenario_of,
    pixel_at_isocentre_mm,
    read_image,
)
from hil.reconstruction.views import (
    FDK_FRAME,
    FDK_MAX_ELEVATION_DEG,
    Grid,
    holder_box_mm,
    resample_to,
    rotate_view,
    to_sample_frame,
    upright_view,
)
from hil.reconstruction.volumes import write_volume

Log = Callable[[str], None]


# the whole job

@dataclass
class Reconstruction:
    """A reconstructed volume and what it was made from.

    Attributes:
        volume: ``[z, y, x]`` float32, 1/mm, sample frame (see the module docstring).
        spacing_mm: voxel size, mm.
        origin_mm: centre of voxel (0, 0, 0), mm (x, y, z; the same on every axis).
        summary: the JSON summary (settings, counts, times, memory, files).
        out_dir: where the files were written (None: not written).
    """

    volume: np.ndarray
    spacing_mm: float
    origin_mm: float
    summary: dict = field(default_factory=dict)
    out_dir: Optional[Path] = None


@dataclass(frozen=True)
class Stack:
    """Line integrals of the views at one binning.

    Attributes:
        projections: (views, rows, cols) float32 line integrals, our pixel convention.
        weights: the same shape, the transmission (cg's weights), or None.
        views: per view, the geometry of these pixels in the object frame (m).
    """

    projections: np.ndarray
    weights: Optional[np.ndarray]
    views: tuple[ConeBeamGeometry, ...]


def even_subset(count: int, keep: int) -> np.ndarray:
    """``keep`` distinct indices of ``range(count)`` spread evenly, first and last included."""
    if not 1 <= keep <= count:
        raise ReconstructionError(f"cannot keep {keep} of {count} views: expected 1 to {count}")
    return np.round(np.linspace(0, count - 1, keep)).astype(int)


def resolve_method(method: str, trajectory: str) -> str:
    """``auto``: fdk for a circular trajectory, cg otherwise; fdk and cg as given."""
    if method == "auto":
        return "fdk" if trajectory == "circular" else "cg"
    if method not in ("fdk", "cg"):
        raise ReconstructionError(f"method = {method!r}: expected 'fdk', 'cg' or 'auto'")
    return method


def peak_rss_mib() -> float:
    """This process's peak resident memory so far, MiB (ru_maxrss: C++ allocations included)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def tikhonov_mm2(regularisation: float, views: Sequence[ConeBeamGeometry], spacing_mm: float) -> float:
    """RTK's Tikhonov weight (mm^2) of a relative ``regularisation``: times views x s^4 / p_iso^2
    (s the voxel size, p_iso the mean pixel pitch at the isocentre, mm; see the module doc)."""
    p_iso = float(np.mean([pixel_at_isocentre_mm(v) for v in views]))
    return float(regularisation) * len(views) * float(spacing_mm) ** 4 / p_iso ** 2


def reconstruct_fdk(stack: Stack, grid: Grid, hann_cut: float, work_dir: Path, log: Log = print,
                    progress: bool = True) -> tuple[np.ndarray, dict]:
    """(volume [z, y, x] float32 1/mm in the sample frame, facts) by FDK (see the module
    docstring: the frame ``FDK_FRAME``, virtual upright detectors, resampling). The RTK
    geometry used is written to ``work_dir/geometry.xml``. ``grid`` must be a cube centred on
    the origin (it is turned with the frame)."""
    if len(set(grid.size)) != 1 or not np.allclose(grid.origin_mm, Grid.cube(grid.size[0], grid.spacing_mm).origin_mm):
        raise ValueError("fdk needs a cubic grid centred on the origin")
    facts: dict = {"warnings": []}
    turned = [upright_view(rotate_view(v, FDK_FRAME)) for v in stack.views]
    src = np.array([v.source_m for v in turned])
    elev = np.degrees(np.arcsin(np.abs(src[:, 1]) / np.linalg.norm(src, axis=1)))
    ang = np.sort(np.degrees(np.arctan2(src[:, 0], src[:, 2])) % 360.0)
    gap = float(np.max(np.diff(np.r_[ang, ang[0] + 360.0]))) if len(ang) > 1 else 360.0
    facts.update(orbit_elevation_max_deg=float(elev.max()), largest_angular_gap_deg=gap)
    if elev.max() > FDK_MAX_ELEVATION_DEG:
        facts["warnings"].append(f"fdk assumes a circular orbit about the sample axis, but sources lie up to "
                                 f"{elev.max():.1f} deg off its plane: the volume is approximate (use cg)")
    if gap > 30.0:
        facts["warnings"].append(f"the views leave a {gap:.0f} deg gap in the orbit: fdk needs a full circle")
    for w in facts["warnings"]:
        log(f"  warning: {w}")
    out = np.empty((len(turned), turned[0].rows, turned[0].cols), np.float32)
    with Progress("resample", len(turned), progress) as bar:
        for k, (v, t) in enumerate(zip(stack.views, turned, strict=True)):
            out[k] = resample_to(stack.projections[k], rotate_view(v, FDK_FRAME), t)
            bar.update()
    xml = Path(work_dir) / "geometry.xml"
    write_rtk_geometry(xml, [(t, np.eye(4)) for t in turned])
    vol = fdk(out, xml, turned[0], grid, hann_cut, progress)
    return to_sample_frame(vol, FDK_FRAME).astype(np.float32, copy=False), facts


def reconstruct_cg(stack: Stack, grid: Grid, iterations: int, regularisation: float, work_dir: Path,
                   outer: Optional[tuple[Stack, Grid]] = None, log: Log = print,
                   progress: bool = True) -> tuple[np.ndarray, dict]:
    """(volume [z, y, x] float32 1/mm on ``grid`` in the sample frame, facts) by conjugate
    gradient. The RTK geometry used is written to ``work_dir/geometry.xml``.

    ``outer`` = (coarser stack, grid over the whole object): first a CG pass on that grid;
    its voxels outside ``grid`` are forward-projected (Joseph) into ``stack``'s pixels and
    subtracted, so material outside the volume does not leak into it (CG, unlike FDK, must
    explain every ray with the voxels it has).
    """
    if stack.weights is None:
        raise ValueError("cg needs weights")
    work_dir = Path(work_dir)
    xml = work_dir / "geometry.xml"
    facts: dict = {"warnings": []}
    write_rtk_geometry(xml, [(v, np.eye(4)) for v in stack.views])
    p = stack.projections
    if outer is not None:
        ostack, ogrid = outer
        if ostack.weights is None:
            raise ValueError("cg needs weights (outer pass)")
        oxml = work_dir / "geometry_outer.xml"
        write_rtk_geometry(oxml, [(v, np.eye(4)) for v in ostack.views])
        lam = tikhonov_mm2(regularisation, ostack.views, ogrid.spacing_mm)
        log(f"  outer pass: {ogrid.size[0]} x {ogrid.size[1]} x {ogrid.size[2]} voxels of {ogrid.spacing_mm:.3g} mm "
            f"over the holder, from {ostack.views[0].cols} x {ostack.views[0].rows} px projections")
        ovol = conjugate_gradient(ostack.projections, ostack.weights, oxml, ostack.views[0], ogrid, iterations,
                                  lam, progress, label="cg outer")
        h = 0.5 * grid.spacing_mm
        inside = [(ogrid.axis_mm(i) > grid.axis_mm(i)[0] - h) & (ogrid.axis_mm(i) < grid.axis_mm(i)[-1] + h)
                  for i in range(3)]
        ovol[np.ix_(inside[2], inside[1], inside[0])] = 0.0
        p = p - forward_project(ovol, ogrid, xml, stack.views[0], len(stack.views))
        facts.update(outer_grid={"size": list(ogrid.size), "spacing_mm": ogrid.spacing_mm,
                                 "origin_mm": list(ogrid.origin_mm), "tikhonov_mm2": lam,
                                 "projection_px": [ostack.views[0].cols, ostack.views[0].rows]})
    lam = tikhonov_mm2(regularisation, stack.views, grid.spacing_mm)
    facts.update(tikhonov_mm2=lam)
    vol = conjugate_gradient(p, stack.weights, xml, stack.views[0], grid, iterations, lam, progress)
    return vol.astype(np.float32, copy=False), facts


def prepare(run: RunViews, binnings: Sequence[int], with_weights: bool, log: Log = print,
            progress: bool = True) -> tuple[list[Stack], dict]:
    """(one Stack per binning, facts) of a run's usable views: each image read once, checked
    against the detector's size, divided by the flat field, logged and binned n x n for each
    of ``binnings`` (see the module docstring)."""
    flat, n_flats, how = flat_field(run.run_dir, run.scenario, run.detector)
    log(f"  flat field: {how}")
    shapes = [binned_geometry(run.detector, b) for b in binnings]
    ps = [np.empty((len(run.images), g.rows, g.cols), np.float32) for g in shapes]
    ws = [np.empty_like(p) if with_weights else None for p in ps]
    with Progress("load", len(run.images), progress) as bar:
        for k, name in enumerate(run.images):
            pk, wk = line_integrals(read_image(run.run_dir, name, run.detector), flat)
            for b, p, w in zip(binnings, ps, ws, strict=True):
                p[k] = bin_image(pk, b)
                if w is not None:
                    w[k] = bin_image(wk, b)
            bar.update()
    stacks = [Stack(p, w, tuple(binned_geometry(v, b) for v in run.views))
              for b, p, w in zip(binnings, ps, ws, strict=True)]
    facts = {"flats": n_flats, "flat_field": how, "projection_px": [shapes[0].cols, shapes[0].rows],
             "line_integral_max": float(ps[0].max()), "line_integral_median": float(np.median(ps[0]))}
    return stacks, facts


def reconstruct_run(run_dir: "str | Path", cfg: Optional[ReconstructionConfig] = None,
                    out_dir: "str | Path | None" = None, log: Log = print, progress: bool = True,
                    overrides: Sequence[str] = (), max_views: int = 0) -> Reconstruction:
    """Reconstruct a run directory and write the volume, slices and summary.

    Args:
        run_dir: the run directory.
        cfg: the settings (default: the run's own ``[reconstruction]`` with ``overrides``).
        out_dir: output directory (default ``RUN_DIR/reconstruction-<method>-<geometry>``):
            ``volume.mha`` (MetaImage, float 1/mm, spacing and origin in mm, sample frame),
            ``slice_xy.png``, ``slice_xz.png``, ``slice_yz.png`` (the central planes),
            ``summary.json`` and ``geometry.xml`` (the RTK geometry used).
        overrides: ``key=value`` on the run's scenario (e.g. ``reconstruction.size=64``).
        max_views: > 0: use at most this many usable views, spread evenly over the run's
            order (``even_subset``); 0: all.

    Raises:
        ReconstructionError: missing or inconsistent input (exit code 2), RTK failed (1).
    """
    t0 = time.perf_counter()
    run_dir = Path(run_dir)
    scenario = load_scenario_of(run_dir, overrides)
    cfg = cfg if cfg is not None else scenario.reconstruction
    method = resolve_method(cfg.method, scenario.trajectory.kind)
    run = load_run(run_dir, cfg.geometry, scenario)
    usable = len(run.images)
    if max_views < 0:
        raise ReconstructionError(f"max_views = {max_views}: must be >= 0 (0: every usable view)")
    if 0 < max_views < usable:
        keep = even_subset(usable, max_views)
        run = replace(run, images=tuple(run.images[i] for i in keep), views=tuple(run.views[i] for i in keep))
    grid = Grid.cube(cfg.size, cfg.spacing_mm)
    binning = int(cfg.binning) or auto_binning(run.views[0], cfg.spacing_mm)
    outer_grid = None
    if method == "cg" and cfg.outer_size > 0:
        outer_grid = Grid.around(*holder_box_mm(scenario), cfg.outer_size)
        if grid.contains(outer_grid):
            outer_grid = None  # the volume covers the whole holder already
    binnings = [binning] + ([auto_binning(run.views[0], outer_grid.spacing_mm)] if outer_grid else [])
    threads = set_threads(cfg.threads)
    out = Path(out_dir) if out_dir is not None else run_dir / f"reconstruction-{method}-{cfg.geometry}"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReconstructionError(f"--out {out}: cannot create the output directory ({exc.strerror or exc})") from None
    log(f"reconstructing {run_dir}: {len(run.images)} usable views ({scenario.trajectory.kind} trajectory), "
        f"{cfg.geometry} geometry, {method}"
        + (f" ({cfg.iterations} iterations, regularisation {cfg.regularisation:g})" if method == "cg" else
           f" (Hann cut {cfg.hann_cut:g})")
        + f"; {cfg.size}^3 voxels of {cfg.spacing_mm:g} mm, projections binned {binning} x {binning}, "
          f"{threads} thread(s)")
    for note in run.notes:
        log(f"  note: {note}")
    if method == "fdk" and scenario.trajectory.kind != "circular":
        log(f"  warning: fdk on a {scenario.trajectory.kind} trajectory: FDK assumes a circular orbit")
    t_load = time.perf_counter()
    stacks, facts = prepare(run, binnings, method == "cg", log, progress)
    t_rec = time.perf_counter()
    if method == "fdk":
        volume, rec_facts = reconstruct_fdk(stacks[0], grid, cfg.hann_cut, out, log, progress)
    else:
        volume, rec_facts = reconstruct_cg(stacks[0], grid, cfg.iterations, cfg.regularisation, out,
                                           (stacks[1], outer_grid) if outer_grid else None, log, progress)
    del stacks
    t_write = time.perf_counter()
    summary = {
        "run_dir": str(run_dir), "method": method, "method_setting": cfg.method,
        "trajectory": scenario.trajectory.kind, "geometry": cfg.geometry, "geometry_source": run.geometry_source,
        "views": len(run.images), "usable_views": usable, "size_voxels": int(cfg.size), "spacing_mm": float(cfg.spacing_mm),
        "origin_mm": list(grid.origin_mm), "frame": "sample frame of hil.reporting.results (z along the holder axis), mm; "
                                                    "array [z, y, x]; values 1/mm",
        "binning": binning, "threads": threads, **facts, **rec_facts, "notes": list(run.notes),
    }
    if method == "cg":
        summary.update(iterations=int(cfg.iterations), regularisation=float(cfg.regularisation),
                       outer_size=int(cfg.outer_size) if outer_grid else 0)
    else:
        summary.update(hann_cut=float(cfg.hann_cut))
    summary["volume_min"], summary["volume_max"] = float(volume.min()), float(volume.max())
    files = write_volume(out, volume, cfg.spacing_mm, f"{method}, {cfg.geometry} geometry, {len(run.images)} views")
    t_end = time.perf_counter()
    summary["times_s"] = {"setup": round(t_load - t0, 3), "load": round(t_rec - t_load, 3),
                          "reconstruct": round(t_write - t_rec, 3), "write": round(t_end - t_write, 3),
                          "total": round(t_end - t0, 3)}
    summary["peak_rss_mib"] = round(peak_rss_mib(), 1)
    xmls = ["geometry.xml"] + (["geometry_outer.xml"] if outer_grid else [])
    summary["files"] = [str(f.relative_to(out)) for f in files] + xmls + ["summary.json"]
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    log(f"  volume: {volume.min():.4f} .. {volume.max():.4f} 1/mm; {t_end - t0:.1f} s, peak memory "
        f"{summary['peak_rss_mib']:.0f} MiB; wrote {out}/ ({', '.join(summary['files'])})")
    return Reconstruction(volume, float(cfg.spacing_mm), grid.origin_mm[0], summary, out)


