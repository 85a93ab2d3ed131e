"""Reading a run directory for reconstruction: its usable views, their geometry (calibrated
from ``geometry/``, or reported from the journal), and its images as line integrals
(flat-field correction, binning). Errors: ``ReconstructionError``."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from drivers.config import ConfigError, Scenario, load_scenario
from drivers.detector import ConeBeamGeometry
from hil.common.journal import read_journal
from hil.imaging.geometry_export import (
    MM_PER_M,
    project,
    projection_matrix,
    read_rtk_geometry,
    view_vectors,
    view_vectors_from_rtk,
)
from hil.imaging.projections import flat_names, read_projection
from hil.imaging.records import calibrations, image_exposures, lab_from_object

Log = Callable[[str], None]


#: Largest disagreement (px) accepted between geometry/projection_matrices.txt and
#: geometry/rtk_geometry.xml (both written from the same calibration, 10 significant digits).
MATRIX_TOL_PX = 1e-3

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
    read_rtk_xml(xml)  # RTK's own reader: it checks each <Matrix> against its parameters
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
    views = []
    for name in names:
        pose = np.asarray(by_name[name].get("reported_pose", np.nan), dtype=float)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ReconstructionError(f"{run_dir / 'journal.jsonl'}: the exposure record of {name!r} has no valid "
                                      f"reported_pose (got shape {pose.shape}); expected a 4x4 lab-from-cylinder pose")
        try:
            vv = view_vectors(detector, lab_from_object(scenario.payload, pose))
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


def read_rtk_xml(path: Path):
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

def read_image(run_dir: Path, name: str, detector: ConeBeamGeometry) -> np.ndarray:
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
        acc += read_image(run_dir, name, detector)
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


