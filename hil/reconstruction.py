"""Reconstruct a run's acquisition with RTK (itk-rtk): FDK for circular runs, conjugate
gradient (Tikhonov-regularised weighted least squares) for any trajectory.

Input: a run directory written by ``hil run`` (``hil.results`` for the files): the usable
views (``geometry/usable.txt``: way-point exposures, not homing, whose calibration
succeeded), their TIFFs (``projections/exp_NNNNN.tif``, raw uint16 counts), the flat fields
(``projections/flat_NNN.tif``), the detector (``geometry/detector.json``) and the per-view
geometry: ``calibrated`` from ``geometry/rtk_geometry.xml`` (read by RTK's own reader and
checked against ``geometry/projection_matrices.txt``), or ``reported`` from the joint
sensors' poses in ``journal.jsonl`` (the exposure records' ``reported_pose``; uncalibrated,
through the same export functions as the calibrated one).

Frames and units
----------------
The volume is in the SAMPLE frame of ``hil.results`` (the holder's cylinder frame moved
along its axis to the sample centre; z along the holder axis), millimetres. It is cubic,
``size`` voxels of ``spacing_mm`` along each axis, centred on the origin: voxel (ix, iy, iz)
is centred at ``((ix - (n-1)/2) s, (iy - (n-1)/2) s, (iz - (n-1)/2) s)`` mm, and the numpy
array is indexed ``volume[iz, iy, ix]`` (ITK's order). Values are linear attenuation
coefficients in 1/mm (line integrals are dimensionless, lengths mm).

Counts to line integrals
------------------------
``p = ln(flat) - ln(max(I, 1/2))`` per pixel, ``flat`` the mean of the run's flat fields
(without flats: ``detector.photons`` everywhere, gain 1, and the result says so). Zero
counts are clipped to half a count (about ln(2 flat) at most, no infinities); negative ``p``
from noise in air are kept (clipping them would bias the air). The weights of the weighted
least squares are the transmission ``I / flat`` (the inverse variance of ``p`` under Poisson
noise, up to the flat's counts): photon-starved rays through the steel screws count little.
With ``binning`` n > 1, line integrals and weights are averaged over n x n pixels (and the
detector geometry coarsened to match).

FDK (circular runs)
-------------------
RTK's FDK assumes a circular source orbit about its y axis and filters along detector rows.
A circular run turns the sample about its own z axis, but the planner's free roll about the
beam tilts that axis on the detector (multiples of 30 degrees, changing along the run). So
FDK reconstructs in the frame ``FDK_FRAME`` (sample z -> reconstruction y) and each view's
line integrals are resampled (bilinear, in the detector plane, about the detector centre)
onto a virtual detector with the same plane, centre and pitch whose columns run along the
projected rotation axis: the geometry stays exact, only the pixel grid turns. The volume is
turned back to the sample frame exactly (a permutation of axes). The ramp filter has a Hann
window cut at ``hann_cut`` of Nyquist.

Conjugate gradient (any run)
----------------------------
``rtk.ConjugateGradientConeBeamReconstructionFilter``: minimises
``1/2 ||sqrt(W) (R f - p)||^2 + 1/2 lambda ||f||^2`` with Joseph's forward projector and its
adjoint, ``iterations`` iterations from zero, in the sample frame directly (no resampling).
``lambda = regularisation * views * s^4 / p_iso^2`` (mm^2; s the voxel size, p_iso the
pixel pitch at the isocentre, mm): that scale is about twice the diagonal of ``R^T R``, so
``regularisation`` means the same at any voxel size or view count (0.01, the default, gave
the smallest error of 0, 0.01 and 0.1 on the tests' sphere).

Unlike FDK, CG must explain every ray with the voxels it has: the POM tube (90 mm across)
and the helix outside a sample-sized volume would leak into it as artefacts. So with
``outer_size`` > 0 (and a volume smaller than the holder) a coarse CG pass first covers the
holder's cylinder box (``holder_box_mm``); its voxels outside the volume are forward-projected
(Joseph) into the projections and subtracted, then the fine pass reconstructs the volume.

Output (``reconstruct_run``): ``volume.mha``, three central slices as PNG, ``summary.json``
and the RTK geometry XML used. Errors: ``ReconstructionError``.
"""

from __future__ import annotations

import json
import math
import os
import resource
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from drivers.config import ConfigError, ReconstructionConfig, Scenario, load_scenario
from drivers.detector import ConeBeamGeometry
from hil.geometry_export import (MM_PER_M, project, projection_matrix, read_rtk_geometry, rtk_projection_image_info,
                                 rtk_projection_stack, view_vectors, view_vectors_from_rtk, write_rtk_geometry)
from hil.progress import Progress

Log = Callable[[str], None]

#: Reconstruction-from-sample rotation of FDK: x -> x, sample z (the circular run's rotation
#: axis) -> y (RTK's FDK axis), sample y -> -z. A proper rotation and a signed permutation.
FDK_FRAME = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

#: Largest disagreement (px) accepted between geometry/projection_matrices.txt and
#: geometry/rtk_geometry.xml (both written from the same calibration, 10 significant digits).
MATRIX_TOL_PX = 1e-3

#: Sources farther than this (deg) from FDK's orbit plane get a warning: FDK is then approximate.
FDK_MAX_ELEVATION_DEG = 5.0

#: Counts below this are clipped before the logarithm (no infinities at zero counts).
MIN_COUNTS = 0.5


class ReconstructionError(Exception):
    """A run directory cannot be reconstructed as asked. ``exit_code`` 2: missing or
    inconsistent input (the message names the file or field, the value and what is
    expected); 1: RTK itself failed."""

    def __init__(self, message: str, exit_code: int = 2):
        super().__init__(message)
        self.exit_code = exit_code


# ---------------------------------------------------------------------------------------
# the run directory

@dataclass(frozen=True)
class RunViews:
    """The usable views of a run and their geometry.

    Attributes:
        run_dir: the run directory.
        scenario: its effective scenario (``scenario.toml``).
        detector: the detector's static geometry (lab frame, m; ``geometry/detector.json``).
        images: the usable images' names (relative to ``run_dir``), in view order.
        views: per view, the geometry in the OBJECT (sample) frame, metres: a
            ``ConeBeamGeometry`` whose source, detector centre and pixel steps are those of
            the view seen from the sample (``lab_from_obj`` = identity for every export).
        geometry: "calibrated" or "reported".
        geometry_source: where the geometry came from (file and field).
        notes: things the user should know (no journal, ...).
    """

    run_dir: Path
    scenario: Scenario
    detector: ConeBeamGeometry
    images: tuple[str, ...]
    views: tuple[ConeBeamGeometry, ...]
    geometry: str
    geometry_source: str
    notes: tuple[str, ...] = ()


def _object_view(vv: dict[str, np.ndarray], cols: int, rows: int) -> ConeBeamGeometry:
    """A ``ConeBeamGeometry`` in the object frame (m) from ``view_vectors``-style mm vectors."""
    return ConeBeamGeometry(vv["source_mm"] / MM_PER_M, vv["detector_centre_mm"] / MM_PER_M, vv["u_mm"] / MM_PER_M,
                            vv["v_mm"] / MM_PER_M, cols, rows)


def _load_detector(run_dir: Path) -> ConeBeamGeometry:
    path = run_dir / "geometry" / "detector.json"
    if not path.is_file():
        raise ReconstructionError(f"{path}: missing; expected the detector geometry the run saves at the start of "
                                  f"imaging (a run with detector.backend = 'none' has no images to reconstruct)")
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ReconstructionError(f"{path}: not readable JSON ({exc})") from None
    if not isinstance(d, dict):
        raise ReconstructionError(f"{path}: expected a JSON object, got {type(d).__name__}")
    for key, n in (("source_m", 3), ("detector_centre_m", 3), ("u_m", 3), ("v_m", 3)):
        v = d.get(key)
        if not (isinstance(v, list) and len(v) == n and all(isinstance(x, (int, float)) for x in v)):
            raise ReconstructionError(f"{path}: field {key!r} = {v!r}; expected a list of {n} numbers (lab frame, m)")
    for key in ("cols", "rows"):
        v = d.get(key)
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
            raise ReconstructionError(f"{path}: field {key!r} = {v!r}; expected a positive integer (binned pixels)")
    try:
        g = ConeBeamGeometry(np.array(d["source_m"], float), np.array(d["detector_centre_m"], float),
                             np.array(d["u_m"], float), np.array(d["v_m"], float), d["cols"], d["rows"])
    except ValueError as exc:
        raise ReconstructionError(f"{path}: {exc}") from None
    if abs(float(np.dot(g.u_m, g.v_m))) > 1e-9 * np.linalg.norm(g.u_m) * np.linalg.norm(g.v_m):
        raise ReconstructionError(f"{path}: u_m = {d['u_m']} and v_m = {d['v_m']} are not orthogonal; RTK needs "
                                  f"orthogonal detector axes")
    return g


def _read_usable(run_dir: Path) -> list[str]:
    path = run_dir / "geometry" / "usable.txt"
    if not path.is_file():
        raise ReconstructionError(f"{path}: missing; expected the list of usable images (hil report {run_dir} "
                                  f"rewrites the geometry from the journal)")
    names = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    if not names:
        raise ReconstructionError(f"{path}: empty: no view of this run was calibrated, nothing to reconstruct "
                                  f"(see {run_dir / 'report.txt'} for why)")
    seen = set()
    for k, name in enumerate(names):
        if name in seen:
            raise ReconstructionError(f"{path} line {k + 1}: {name!r} is listed twice; expected each image once")
        seen.add(name)
        if not (run_dir / name).is_file():
            raise ReconstructionError(f"{path} line {k + 1}: names {name!r}, but {run_dir / name} does not exist; "
                                      f"expected an image of the run (projections/exp_NNNNN.tif)")
    return names


def _journal_records(run_dir: Path) -> Optional[list[dict]]:
    from hil.journal import read_journal

    path = run_dir / "journal.jsonl"
    if not path.is_file():
        return None
    try:
        return read_journal(path)
    except (OSError, ValueError) as exc:
        raise ReconstructionError(f"{path}: not readable ({exc})") from None


def _check_against_journal(run_dir: Path, names: Sequence[str], records: list[dict]) -> dict[str, dict]:
    """The exposure record of each usable image; ReconstructionError for an image that is not
    a way-point exposure with a successful calibration (homing, failed, unknown)."""
    from hil.results import calibrations, image_exposures

    by_name = {r["image"]: r for r in image_exposures(records)}
    cal = calibrations(records)
    usable = run_dir / "geometry" / "usable.txt"
    for k, name in enumerate(names):
        r = by_name.get(name)
        if r is None:
            raise ReconstructionError(f"{usable} line {k + 1}: {name!r} has no exposure record in "
                                      f"{run_dir / 'journal.jsonl'}; expected an image the run took")
        if r.get("homing") or not r.get("use"):
            raise ReconstructionError(f"{usable} line {k + 1}: {name!r} is a homing exposure (not for use); expected "
                                      f"only way-point exposures")
        c = cal.get(int(r["exposure"]))
        if not (c and c.get("ok")):
            why = "not calibrated" if c is None else f"its calibration failed: {c.get('reason')}"
            raise ReconstructionError(f"{usable} line {k + 1}: {name!r} is {why}; expected only calibrated views")
    return by_name


def _calibrated_views(run_dir: Path, detector: ConeBeamGeometry, n: int) -> list[ConeBeamGeometry]:
    """Per-view object-frame geometry from geometry/rtk_geometry.xml (RTK's reader must accept
    it), checked against geometry/projection_matrices.txt."""
    xml = run_dir / "geometry" / "rtk_geometry.xml"
    usable = run_dir / "geometry" / "usable.txt"
    if not xml.is_file():
        raise ReconstructionError(f"{xml}: missing; expected the calibrated RTK geometry of the {n} usable views")
    try:
        params = read_rtk_geometry(xml)
    except Exception as exc:  # ElementTree's ParseError, ValueError for a wrong root or numbers
        raise ReconstructionError(f"{xml}: not an RTK geometry file ({type(exc).__name__}: {exc})") from None
    if len(params) != n:
        raise ReconstructionError(f"{xml}: {len(params)} projections, but {usable} names {n} images; expected one "
                                  f"projection per usable image, in the same order")
    _rtk_read(xml)  # RTK's own reader: it checks each <Matrix> against its parameters
    mats_path = run_dir / "geometry" / "projection_matrices.txt"
    if not mats_path.is_file():
        raise ReconstructionError(f"{mats_path}: missing; expected the {n} projection matrices of the usable views")
    try:
        mats = np.loadtxt(mats_path, ndmin=2)
    except ValueError as exc:
        raise ReconstructionError(f"{mats_path}: not a table of numbers ({exc})") from None
    if mats.size == 0:
        mats = mats.reshape(0, 12)
    if mats.shape[1] != 12 or len(mats) != n:
        raise ReconstructionError(f"{mats_path}: {len(mats)} rows of {mats.shape[1]} numbers, but {usable} names {n} "
                                  f"images; expected {n} rows of 12 (one 3x4 matrix per usable view)")
    pu = MM_PER_M * float(np.linalg.norm(detector.u_m))
    pv = MM_PER_M * float(np.linalg.norm(detector.v_m))
    probe = np.array([[x, y, z] for x in (-20.0, 20.0) for y in (-20.0, 20.0) for z in (-20.0, 20.0)])
    views = []
    for k, (p, m) in enumerate(zip(params, mats, strict=True)):
        g = _object_view(view_vectors_from_rtk(p, pu, pv), detector.cols, detector.rows)
        try:
            ours = project(projection_matrix(g, np.eye(4)), probe)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise ReconstructionError(f"{xml} projection {k + 1}: not a valid view ({exc})") from None
        err = float(np.max(np.abs(project(m.reshape(3, 4), probe) - ours)))
        if not err <= MATRIX_TOL_PX:
            raise ReconstructionError(f"{mats_path} row {k + 1} disagrees with {xml} projection {k + 1} by "
                                      f"{err:.3g} px "
                                      f"(expected at most {MATRIX_TOL_PX} px): the geometry files are inconsistent; "
                                      f"hil report {run_dir} rewrites them from the journal")
        views.append(g)
    return views


def _reported_views(run_dir: Path, scenario: Scenario, detector: ConeBeamGeometry, names: Sequence[str],
                    by_name: dict[str, dict]) -> list[ConeBeamGeometry]:
    """Per-view object-frame geometry from the joint sensors' poses (uncalibrated)."""
    from hil.results import lab_from_object

    views = []
    for name in names:
        pose = np.asarray(by_name[name].get("reported_pose", np.nan), dtype=float)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ReconstructionError(f"{run_dir / 'journal.jsonl'}: the exposure record of {name!r} has no valid "
                                      f"reported_pose (got shape {pose.shape}); expected a 4x4 lab-from-cylinder pose")
        try:
            vv = view_vectors(detector, lab_from_object(scenario, pose))
        except ValueError as exc:
            raise ReconstructionError(f"{run_dir / 'journal.jsonl'}: reported_pose of {name!r}: {exc}") from None
        views.append(_object_view(vv, detector.cols, detector.rows))
    return views


def load_scenario_of(run_dir: "str | Path", overrides: Sequence[str] = ()) -> Scenario:
    """The run's effective scenario (``scenario.toml``) with ``key=value`` overrides;
    ReconstructionError when it is missing or invalid (naming every problem)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ReconstructionError(f"{run_dir}: not a directory; expected a run directory written by hil run")
    path = run_dir / "scenario.toml"
    if not path.is_file():
        raise ReconstructionError(f"{path}: missing; {run_dir} is not a run directory (hil run writes scenario.toml)")
    try:
        return load_scenario(path, tuple(overrides))
    except ConfigError as exc:
        raise ReconstructionError(str(exc)) from None


def load_run(run_dir: "str | Path", geometry: str = "calibrated", scenario: Optional[Scenario] = None) -> RunViews:
    """The usable views of a run directory and their ``geometry`` ("calibrated" or "reported").

    Checks, each a ReconstructionError naming file, value and expectation: the directory and
    its scenario, ``geometry/`` (detector.json, usable.txt, rtk_geometry.xml,
    projection_matrices.txt) present, readable and agreeing in view count and values,
    every usable image present, and (when the run has its journal) every usable image a
    calibrated way-point exposure. The images themselves are read by ``projections``.
    """
    run_dir = Path(run_dir)
    if geometry not in ("calibrated", "reported"):
        raise ReconstructionError(f"geometry = {geometry!r}: expected 'calibrated' or 'reported'")
    scenario = scenario if scenario is not None else load_scenario_of(run_dir)
    if not (run_dir / "geometry").is_dir():
        raise ReconstructionError(f"{run_dir / 'geometry'}: missing; the run has no calibrated geometry (a run "
                                  f"without images, or one that did not finish: hil report {run_dir} writes it from "
                                  f"the journal)")
    detector = _load_detector(run_dir)
    names = _read_usable(run_dir)
    records = _journal_records(run_dir)
    notes: list[str] = []
    by_name = _check_against_journal(run_dir, names, records) if records is not None else {}
    if records is None:
        notes.append(f"no {run_dir / 'journal.jsonl'}: the usable views are taken from geometry/usable.txt unchecked")
    if geometry == "calibrated":
        views = _calibrated_views(run_dir, detector, len(names))
        source = "geometry/rtk_geometry.xml (the helix calibration)"
    else:
        if records is None:
            raise ReconstructionError(f"{run_dir / 'journal.jsonl'}: missing; the reported (sensor) geometry comes "
                                      f"from the journal's exposure records")
        views = _reported_views(run_dir, scenario, detector, names, by_name)
        source = "journal.jsonl reported_pose (joint sensors, uncalibrated)"
    return RunViews(run_dir, scenario, detector, tuple(names), tuple(views), geometry, source, tuple(notes))


def _rtk_read(path: Path):
    """RTK's ThreeDCircularProjectionGeometry of an XML file, read by RTK's own reader."""
    from itk import RTK as rtk

    reader = rtk.ThreeDCircularProjectionGeometryXMLFileReader.New()
    reader.SetFilename(str(path))
    try:
        reader.GenerateOutputInformation()
    except RuntimeError as exc:
        raise ReconstructionError(f"{path}: RTK's reader refuses it: {str(exc).strip().splitlines()[-1]}") from None
    return reader.GetOutputObject()


# ---------------------------------------------------------------------------------------
# images: counts to line integrals

def _read_image(run_dir: Path, name: str, detector: ConeBeamGeometry) -> np.ndarray:
    from hil.projections import read_projection

    path = run_dir / name
    try:
        image, _ = read_projection(path)
    except Exception as exc:  # tifffile raises its own TiffFileError, ValueError, OSError, ...
        raise ReconstructionError(f"{path}: not a readable TIFF ({type(exc).__name__}: {exc})") from None
    if image.shape != (detector.rows, detector.cols):
        raise ReconstructionError(f"{path}: image of {image.shape[-1] if image.ndim else '?'} x "
                                  f"{image.shape[0] if image.ndim else '?'} px (shape {image.shape}), but "
                                  f"{run_dir / 'geometry' / 'detector.json'} says {detector.cols} x {detector.rows} "
                                  f"(cols x rows); expected every image the detector's size")
    return image.astype(np.float64)


def flat_field(run_dir: "str | Path", scenario: Scenario, detector: ConeBeamGeometry) -> tuple[np.ndarray, int, str]:
    """(flat (rows, cols) counts, number of flats used, description): the mean of the run's
    ``projections/flat_NNN.tif``; without any, ``detector.photons`` everywhere (gain 1)."""
    from hil.projections import flat_names

    run_dir = Path(run_dir)
    names = flat_names(run_dir)
    if not names:
        photons = float(scenario.detector.photons)
        return (np.full((detector.rows, detector.cols), photons), 0,
                f"no flat fields in {run_dir / 'projections'}: assuming the nominal detector.photons = {photons:g} "
                f"counts with gain 1 (the detector's gain pattern, +-{scenario.detector.gain_amplitude:g}, is then "
                f"not corrected)")
    acc = np.zeros((detector.rows, detector.cols))
    for name in names:
        acc += _read_image(run_dir, name, detector)
    flat = acc / len(names)
    if not np.all(flat > 0):
        bad = int(np.sum(~(flat > 0)))
        raise ReconstructionError(f"{run_dir / names[0]} ...: the mean of the {len(names)} flat fields is zero at "
                                  f"{bad} pixel(s); expected counts > 0 everywhere (a dead detector region or a bad flat)")
    return flat, len(names), f"mean of {len(names)} flat field(s) ({names[0]} ...)"


def line_integrals(counts: np.ndarray, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p, w): line integrals ``ln(flat) - ln(max(counts, MIN_COUNTS))`` (dimensionless) and
    weights ``max(counts, 0) / flat`` (the transmission), float64, of one image."""
    c = np.asarray(counts, dtype=np.float64)
    c = np.where(np.isfinite(c), c, 0.0)
    p = np.log(flat) - np.log(np.maximum(c, MIN_COUNTS))
    return p, np.maximum(c, 0.0) / flat


def bin_image(image: np.ndarray, n: int) -> np.ndarray:
    """The mean over n x n blocks (rows and cols cut to a multiple of n at their end)."""
    if n == 1:
        return image
    r, c = (image.shape[0] // n) * n, (image.shape[1] // n) * n
    return image[:r, :c].reshape(r // n, n, c // n, n).mean(axis=(1, 3))


def binned_geometry(g: ConeBeamGeometry, n: int) -> ConeBeamGeometry:
    """The geometry of ``bin_image(image, n)``: pixel steps n times longer, the first binned
    pixel centred on the first n x n block, ``cols // n`` x ``rows // n`` pixels."""
    if n == 1:
        return g
    cols, rows = g.cols // n, g.rows // n
    if cols < 1 or rows < 1:
        raise ReconstructionError(f"binning = {n}: larger than the {g.cols} x {g.rows} px images")
    first = g.first_pixel_m + 0.5 * (n - 1) * (g.u_m + g.v_m)
    u, v = n * g.u_m, n * g.v_m
    centre = first + 0.5 * (cols - 1) * u + 0.5 * (rows - 1) * v
    return ConeBeamGeometry(g.source_m, centre, u, v, cols, rows)


def pixel_at_isocentre_mm(view: ConeBeamGeometry) -> float:
    """The pixel pitch (mm) of a view scaled to the object origin (source-to-origin over
    source-to-detector-plane distance): the size of a ray bundle at the volume's centre."""
    n = np.cross(view.u_m, view.v_m)
    n = n / np.linalg.norm(n)
    sdd = abs(float(np.dot(view.detector_centre_m - view.source_m, n)))
    sod = abs(float(np.dot(-view.source_m, n)))
    pitch = 0.5 * (np.linalg.norm(view.u_m) + np.linalg.norm(view.v_m))
    return MM_PER_M * float(pitch) * sod / sdd


def auto_binning(view: ConeBeamGeometry, spacing_mm: float) -> int:
    """The largest n >= 1 whose binned pixel at the isocentre is at most the voxel size
    (leaving at least 8 binned pixels a side)."""
    n = max(1, int(math.floor(spacing_mm / pixel_at_isocentre_mm(view) + 1e-9)))
    return max(1, min(n, view.cols // 8, view.rows // 8))


# ---------------------------------------------------------------------------------------
# FDK's frame and virtual detectors

def rotate_view(view: ConeBeamGeometry, rotation: np.ndarray) -> ConeBeamGeometry:
    """The view with all its points and vectors turned by ``rotation`` (3x3, new-from-old)."""
    q = np.asarray(rotation, dtype=float)
    return ConeBeamGeometry(q @ view.source_m, q @ view.detector_centre_m, q @ view.u_m, q @ view.v_m,
                            view.cols, view.rows)


def upright_view(view: ConeBeamGeometry, axis=(0.0, 1.0, 0.0)) -> ConeBeamGeometry:
    """A virtual detector in the view's plane (same centre, pitch and size) whose columns run
    along ``axis`` projected onto the plane: RTK's y' (up the image) along the axis, x'
    (along a row) = normal x y', so that the ramp filter runs across the axis."""
    a = np.asarray(axis, dtype=float)
    n = np.cross(view.u_m, view.v_m)
    n = n / np.linalg.norm(n)  # from the source towards the detector
    up = a - np.dot(a, n) * n
    if np.linalg.norm(up) < 1e-6:
        raise ReconstructionError("a view looks along the rotation axis: FDK needs a circular trajectory (use cg)")
    up = up / np.linalg.norm(up)
    x = np.cross(n, up)
    return ConeBeamGeometry(view.source_m, view.detector_centre_m, np.linalg.norm(view.u_m) * x,
                            -np.linalg.norm(view.v_m) * up, view.cols, view.rows)


def resample_to(image: np.ndarray, src: ConeBeamGeometry, dst: ConeBeamGeometry) -> np.ndarray:
    """``image`` (on ``src``'s pixels) resampled bilinearly at the pixel centres of ``dst``, a
    detector in the same plane (0 outside ``src``'s pixel centres)."""
    from scipy.ndimage import map_coordinates

    d = dst.pixel_centres() - src.first_pixel_m
    col = d @ src.u_m / float(np.dot(src.u_m, src.u_m))
    row = d @ src.v_m / float(np.dot(src.v_m, src.v_m))
    return map_coordinates(image, [row, col], order=1, mode="constant", cval=0.0)


def to_sample_frame(volume: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """A cubic volume ``[z, y, x]`` on a grid centred on the origin in the frame
    ``rotation @ sample`` (a signed permutation matrix) as the same grid in the sample frame."""
    q = np.rint(np.asarray(rotation, dtype=float)).astype(int)
    if not (np.allclose(q, rotation) and np.all(np.abs(q).sum(axis=0) == 1) and np.all(np.abs(q).sum(axis=1) == 1)):
        raise ValueError("rotation must be a signed permutation matrix")
    # recon coordinate j = sign * sample coordinate i, with j = argmax |q[:, i]|
    src_axis = [int(np.argmax(np.abs(q[:, i]))) for i in range(3)]  # per sample coordinate i
    sign = [int(q[src_axis[i], i]) for i in range(3)]
    perm = [2 - src_axis[2 - d] for d in range(3)]  # array dim d of the output is coordinate 2 - d
    out = np.transpose(volume, perm)
    for d in range(3):
        if sign[2 - d] < 0:
            out = np.flip(out, axis=d)
    return np.ascontiguousarray(out)


# ---------------------------------------------------------------------------------------
# RTK

@dataclass(frozen=True)
class Grid:
    """A box of cubic voxels in the reconstruction frame.

    Attributes:
        size: voxels (nx, ny, nz).
        spacing_mm: voxel size, mm.
        origin_mm: centre of voxel (0, 0, 0), (x, y, z) mm.
    """

    size: tuple[int, int, int]
    spacing_mm: float
    origin_mm: tuple[float, float, float]

    @classmethod
    def cube(cls, n: int, spacing_mm: float) -> "Grid":
        """n^3 voxels of ``spacing_mm`` centred on the origin."""
        o = -0.5 * (int(n) - 1) * float(spacing_mm)
        return cls((int(n),) * 3, float(spacing_mm), (o, o, o))

    @classmethod
    def around(cls, lo_mm, hi_mm, longest: int) -> "Grid":
        """The smallest grid of ``longest`` voxels along the longest side of the box
        [lo, hi] (mm) that covers it, centred on the box."""
        lo, hi = np.asarray(lo_mm, float), np.asarray(hi_mm, float)
        s = float(np.max(hi - lo)) / int(longest)
        n = np.maximum(np.ceil((hi - lo) / s - 1e-9).astype(int), 1)
        origin = 0.5 * (lo + hi) - 0.5 * (n - 1) * s
        return cls(tuple(int(k) for k in n), s, tuple(float(o) for o in origin))

    def axis_mm(self, i: int) -> np.ndarray:
        """Voxel centres (mm) along axis i (0: x, 1: y, 2: z)."""
        return self.origin_mm[i] + self.spacing_mm * np.arange(self.size[i])

    def contains(self, other: "Grid") -> bool:
        """Whether this grid's box covers the other's."""
        h, ho = 0.5 * self.spacing_mm, 0.5 * other.spacing_mm
        return all(self.axis_mm(i)[0] - h <= other.axis_mm(i)[0] - ho and
                   self.axis_mm(i)[-1] + h >= other.axis_mm(i)[-1] + ho for i in range(3))


def holder_box_mm(scenario: Scenario, margin_mm: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) corners (mm, sample frame) of the box around the holder's POM cylinder (the
    whole phantom: tube, helix, plate and sample lie inside it), plus ``margin_mm``."""
    h = scenario.holder
    zc = scenario.sample.plate_height_m + scenario.sample.size_m[2] / 2  # sample centre above the tube bottom
    r = 0.5 * h.cylinder_outer_diameter_m
    lo = MM_PER_M * np.array([-r, -r, -zc]) - margin_mm
    hi = MM_PER_M * np.array([r, r, h.cylinder_height_m - zc]) + margin_mm
    return lo, hi


def _itk_image(array: np.ndarray, spacing, origin):
    import itk

    img = itk.image_view_from_array(array)
    img.SetSpacing([float(s) for s in spacing])
    img.SetOrigin([float(o) for o in origin])
    return img


def _projection_image(stack: np.ndarray, view: ConeBeamGeometry):
    """(ITK image, the flipped array it views) of (views, rows, cols) data laid out for RTK."""
    info = rtk_projection_image_info(view)
    arr = rtk_projection_stack(stack.astype(np.float32, copy=False))
    return _itk_image(arr, info["spacing_mm"], info["origin_mm"]), arr


def _volume_source(grid: Grid):
    import itk
    from itk import RTK as rtk

    image_type = itk.Image[itk.F, 3]
    src = rtk.ConstantImageSource[image_type].New()
    src.SetOrigin([float(o) for o in grid.origin_mm])
    src.SetSpacing([grid.spacing_mm] * 3)
    src.SetSize([int(n) for n in grid.size])
    src.SetConstant(0.0)
    return src


def _run_filter(flt, what: str) -> None:
    try:
        flt.Update()
    except RuntimeError as exc:
        lines = [s for s in str(exc).strip().splitlines() if s.strip()]
        raise ReconstructionError(f"RTK's {what} failed: {lines[-1] if lines else exc}", exit_code=1) from None
    except MemoryError:
        raise ReconstructionError(f"RTK's {what} ran out of memory; use a smaller reconstruction.size or a larger "
                                  f"reconstruction.binning", exit_code=1) from None


def set_threads(threads: int) -> int:
    """Set ITK's default thread count (0: every CPU); returns the count set."""
    import itk

    n = int(threads) if threads and threads > 0 else (os.cpu_count() or 1)
    itk.MultiThreaderBase.SetGlobalDefaultNumberOfThreads(n)
    return n


def fdk(projections: np.ndarray, geometry_xml: Path, view: ConeBeamGeometry, grid: Grid, hann_cut: float,
        progress: bool = True) -> np.ndarray:
    """FDK volume ``[z, y, x]`` (1/mm) on ``grid``, in the frame of ``geometry_xml`` (its orbit
    about y).

    Args:
        projections: (views, rows, cols) line integrals, our row order (flipped here).
        geometry_xml: RTK geometry of the views (read by RTK's reader).
        view: any view (pixel pitch and size of the projection images).
        grid: the volume's voxels.
        hann_cut: Hann window cut frequency of the ramp filter, fraction of Nyquist (0: none).
    """
    import itk
    from itk import RTK as rtk

    image_type = itk.Image[itk.F, 3]
    geo = _rtk_read(geometry_xml)
    proj, keep = _projection_image(projections, view)
    vol = _volume_source(grid)
    flt = rtk.FDKConeBeamReconstructionFilter[image_type].New()
    flt.SetInput(0, vol.GetOutput())
    flt.SetInput(1, proj)
    flt.SetGeometry(geo)
    flt.GetRampFilter().SetHannCutFrequency(float(hann_cut))
    flt.SetProjectionSubsetSize(min(32, len(projections)))
    with Progress("fdk", 100, progress) as bar:
        def on_progress() -> None:
            step = int(100 * flt.GetProgress()) - bar.done
            if step > 0:
                bar.update(step)

        flt.AddObserver(itk.ProgressEvent(), on_progress)
        _run_filter(flt, "FDK reconstruction")
    out = itk.array_from_image(flt.GetOutput())
    del keep
    return out


def conjugate_gradient(projections: np.ndarray, weights: np.ndarray, geometry_xml: Path, view: ConeBeamGeometry,
                       grid: Grid, iterations: int, tikhonov_mm2: float, progress: bool = True,
                       label: str = "cg") -> np.ndarray:
    """Conjugate-gradient volume ``[z, y, x]`` (1/mm) on ``grid``, frame of ``geometry_xml``.

    Minimises ``1/2 ||sqrt(W) (R f - p)||^2 + 1/2 tikhonov_mm2 ||f||^2`` (RTK's
    ConjugateGradientConeBeamReconstructionFilter, Joseph forward projector and its adjoint,
    ``iterations`` iterations from zero); ``projections`` and ``weights`` (views, rows,
    cols) in our row order. Progress per iteration (ITK IterationEvent).
    """
    import itk
    from itk import RTK as rtk

    image_type = itk.Image[itk.F, 3]
    geo = _rtk_read(geometry_xml)
    proj, keep_p = _projection_image(projections, view)
    wimg, keep_w = _projection_image(weights, view)
    vol = _volume_source(grid)
    flt = rtk.ConjugateGradientConeBeamReconstructionFilter[image_type].New()
    flt.SetInputVolume(vol.GetOutput())
    flt.SetInputProjectionStack(proj)
    flt.SetInputWeights(wimg)
    flt.SetGeometry(geo)
    flt.SetNumberOfIterations(int(iterations))
    flt.SetTikhonov(float(tikhonov_mm2))
    flt.SetGamma(0.0)
    flt.SetDisableDisplacedDetectorFilter(True)  # a centred detector: nothing to compensate
    flt.SetForwardProjectionFilter(flt.ForwardProjectionType_FP_JOSEPH)
    flt.SetBackProjectionFilter(flt.BackProjectionType_BP_JOSEPH)  # the adjoint: CG needs R^T W R symmetric
    with Progress(label, int(iterations), progress) as bar:
        flt.AddObserver(itk.IterationEvent(), lambda: bar.update())
        _run_filter(flt, "conjugate-gradient reconstruction")
    out = itk.array_from_image(flt.GetOutput())
    del keep_p, keep_w
    return out


def forward_project(volume: np.ndarray, grid: Grid, geometry_xml: Path, view: ConeBeamGeometry,
                    views: int) -> np.ndarray:
    """(views, rows, cols) line integrals (our row order) of a ``[z, y, x]`` volume (1/mm) on
    ``grid``, by RTK's Joseph forward projector through ``geometry_xml``."""
    import itk
    from itk import RTK as rtk

    image_type = itk.Image[itk.F, 3]
    geo = _rtk_read(geometry_xml)
    empty, keep_e = _projection_image(np.zeros((views, view.rows, view.cols), np.float32), view)
    arr = np.ascontiguousarray(volume, dtype=np.float32)
    vol = _itk_image(arr, [grid.spacing_mm] * 3, grid.origin_mm)
    flt = rtk.JosephForwardProjectionImageFilter[image_type, image_type].New()
    flt.SetInput(0, empty)
    flt.SetInput(1, vol)
    flt.SetGeometry(geo)
    _run_filter(flt, "forward projection")
    out = rtk_projection_stack(itk.array_from_image(flt.GetOutput()))  # unflip: our rows
    del keep_e, arr
    return out


# ---------------------------------------------------------------------------------------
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
            pk, wk = line_integrals(_read_image(run.run_dir, name, run.detector), flat)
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
        "origin_mm": list(grid.origin_mm), "frame": "sample frame of hil.results (z along the holder axis), mm; "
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


# ---------------------------------------------------------------------------------------
# output

def write_volume(out_dir: "str | Path", volume: np.ndarray, spacing_mm: float, title: str = "") -> list[Path]:
    """Write ``volume.mha`` (MetaImage, float32 1/mm, spacing and origin in mm, sample frame,
    identity direction) and the central slices ``slice_xy.png`` (z = 0), ``slice_xz.png``
    (y = 0) and ``slice_yz.png`` (x = 0) into ``out_dir``; returns the paths."""
    import itk

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = volume.shape[0]
    origin = -0.5 * (n - 1) * spacing_mm
    img = itk.image_from_array(np.ascontiguousarray(volume, dtype=np.float32))
    img.SetSpacing([float(spacing_mm)] * 3)
    img.SetOrigin([origin] * 3)
    path = out / "volume.mha"
    itk.imwrite(img, str(path), compression=True)
    return [path] + write_slices(out, volume, spacing_mm, title)


def write_slices(out_dir: Path, volume: np.ndarray, spacing_mm: float, title: str = "") -> list[Path]:
    """PNGs of the three central planes of a ``[z, y, x]`` volume (sample frame, mm axes,
    one grey scale for all three: the volume's 0.5 to 99.95 percentiles)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nz, ny, nx = volume.shape
    half = lambda m: 0.5 * m * spacing_mm  # noqa: E731
    lo, hi = (float(v) for v in np.percentile(volume, [0.5, 99.95]))
    hi = hi if hi > lo else lo + 1e-6
    pos = lambda m: (m // 2 - 0.5 * (m - 1)) * spacing_mm  # noqa: E731  coordinate of the central index
    planes = (("xy", volume[nz // 2], ("x", nx), ("y", ny), f"z = {pos(nz):+.2f} mm"),
              ("xz", volume[:, ny // 2, :], ("x", nx), ("z", nz), f"y = {pos(ny):+.2f} mm"),
              ("yz", volume[:, :, nx // 2], ("y", ny), ("z", nz), f"x = {pos(nx):+.2f} mm"))
    paths = []
    for name, plane, (h, nh), (v, nv), where in planes:
        fig, ax = plt.subplots(figsize=(5.2, 4.4), dpi=110)
        im = ax.imshow(plane, cmap="gray", vmin=lo, vmax=hi, origin="lower", interpolation="nearest",
                       extent=(-half(nh), half(nh), -half(nv), half(nv)))
        ax.set_xlabel(f"{h} (mm)")
        ax.set_ylabel(f"{v} (mm)")
        ax.set_title(f"{name} plane at {where}" + (f"\n{title}" if title else ""), fontsize=9)
        fig.colorbar(im, ax=ax, label="attenuation (1/mm)")
        fig.tight_layout()
        path = Path(out_dir) / f"slice_{name}.png"
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


def read_volume(path: "str | Path") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(volume [z, y, x], spacing (x, y, z) mm, origin (x, y, z) mm) of a ``volume.mha``."""
    import itk

    img = itk.imread(str(path))
    return (itk.array_from_image(img), np.array(img.GetSpacing(), dtype=float),
            np.array(img.GetOrigin(), dtype=float))
