"""Projections of a run: TIFF files, calibration in a worker pool beside the arm, and the
journal records the results become.

Files (in the run directory):

* ``projections/exp_NNNNN.tif``: exposure NNNNN (0-based, in the order taken), the uint16
  binned detector image as the detector returned it (no flat-field correction), with a JSON
  ImageDescription: exposure index, way-point (-1: homing), homing, box time (s), binning,
  exposure time (s), reported pose (4x4 lab-from-cylinder, m).
* ``projections/flat_NNN.tif``: flat field NNN (0-based), ``detector.flats`` of them taken at
  the start of imaging, before the arm moves (only if the holder is out of the beam there, as
  at the home pose: ``holder_in_beam``; ``take_flats``), uint16 like the exposures, with a JSON ImageDescription: flat (true), flat index, box time
  (s), binning, exposure time (s). A resumed run takes only the ones missing.

Calibration runs in ``calibration.workers`` processes (``0``: in the main process, in line).
Each worker reads the TIFF back from disk, so what is calibrated is what was saved and a
resumed run can calibrate exposures a killed run did not get to. The main process journals
each result as a ``calibration`` record as soon as it is ready, so a kill loses no finished
calibration.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator, Optional

import numpy as np

from drivers.config import Scenario
from drivers.detector import ConeBeamGeometry
from drivers.errors import DetectorError
from hil.common.journal import _plain
from hil.common.workers import exit_with_parent

if TYPE_CHECKING:
    from hil.imaging.calibration import HelixCalibrator

PROJECTIONS_DIR = "projections"


def projection_name(index: int) -> str:
    """The file name (relative to the run directory) of exposure ``index``."""
    return f"{PROJECTIONS_DIR}/exp_{int(index):05d}.tif"


def flat_name(index: int) -> str:
    """The file name (relative to the run directory) of flat field ``index``."""
    return f"{PROJECTIONS_DIR}/flat_{int(index):03d}.tif"


def flat_names(run_dir: Path) -> list[str]:
    """The flat-field files of a run directory (names relative to it), in index order."""
    d = Path(run_dir) / PROJECTIONS_DIR
    return sorted(f"{PROJECTIONS_DIR}/{p.name}" for p in d.glob("flat_*.tif")) if d.is_dir() else []


def write_projection(run_dir: Path, index: int, image: np.ndarray, meta: dict, name: Optional[str] = None) -> str:
    """Write one exposure (or, with ``name``, any image such as a flat) as TIFF (written to a
    temporary name, then renamed: a kill never leaves half a file under the final name).
    Returns the name relative to ``run_dir``."""
    import tifffile

    name = projection_name(index) if name is None else name
    path = Path(run_dir) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tif.part")
    tifffile.imwrite(tmp, np.asarray(image), description=json.dumps(_plain(meta)), metadata=None)
    tmp.replace(path)
    return name


def read_projection(path: "str | Path") -> tuple[np.ndarray, dict]:
    """(image, metadata) of a projection TIFF written by ``write_projection``."""
    import tifffile

    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        if not isinstance(page, tifffile.TiffPage):  # the first page is never a frame (tifffile's default)
            raise ValueError(f"{path}: the first TIFF page is a {type(page).__name__}, not a page")
        image = page.asarray()
        desc = page.description
    try:
        meta = json.loads(desc) if desc else {}
    except json.JSONDecodeError:
        meta = {}
    return image, meta


GEOMETRY_FILE = "geometry/detector.json"


def save_geometry(run_dir: Path, geometry) -> None:
    """Write the detector's static geometry (lab frame, m) to ``geometry/detector.json``."""
    path = Path(run_dir) / GEOMETRY_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"frame": "lab (origin at the isocentre, x from the source to the detector, z up), metres",
            "source_m": list(map(float, geometry.source_m)),
            "detector_centre_m": list(map(float, geometry.detector_centre_m)),
            "u_m": list(map(float, geometry.u_m)), "v_m": list(map(float, geometry.v_m)),
            "cols": int(geometry.cols), "rows": int(geometry.rows)}
    path.write_text(json.dumps(data, indent=1) + "\n")


def load_geometry(run_dir: Path):
    """The ``ConeBeamGeometry`` saved by ``save_geometry``, or None if the run has none."""
    path = Path(run_dir) / GEOMETRY_FILE
    if not path.exists():
        return None
    d = json.loads(path.read_text())
    return ConeBeamGeometry(np.array(d["source_m"]), np.array(d["detector_centre_m"]), np.array(d["u_m"]),
                            np.array(d["v_m"]), int(d["cols"]), int(d["rows"]))


# ---------------------------------------------------------------------------------------
# the worker side

_CALIBRATOR = None


def _init_worker(scenario: Scenario, geometry, parent: int) -> None:
    global _CALIBRATOR
    # local (also below): cv2 only where images are calibrated; `hil reconstruct` and
    # `hil compare` import this module just to read them
    from hil.imaging.calibration import HelixCalibrator

    exit_with_parent(parent)  # a killed run must not leave workers behind
    _CALIBRATOR = HelixCalibrator.from_scenario(scenario, geometry)


def result_fields(result) -> dict:
    """The journal fields of a ``CalibrationResult``."""
    return {"ok": bool(result.ok), "reason": result.reason, "pose": result.pose, "rms_px": result.rms_px,
            "predicted_px": result.predicted_px,
            "detected": result.detected, "rejected": result.rejected, "matched": result.matched,
            "times_ms": result.times_ms}


def _calibrate_file(path: str, reported_pose: np.ndarray, calibrator=None) -> dict:
    """Calibrate one saved projection; never raises for a bad image (the reason says why)."""
    from hil.imaging.calibration import ImageError  # local: cv2 (see _init_worker)

    cal = calibrator or _CALIBRATOR
    if cal is None:
        raise RuntimeError("no calibrator: neither given nor set up in this worker (_init_worker)")
    try:
        image, _ = read_projection(path)
        return result_fields(cal.calibrate(image, reported_pose))
    except (ImageError, OSError, ValueError) as exc:
        return {"ok": False, "reason": f"bad image {Path(path).name}: {exc}", "pose": np.asarray(reported_pose),
                "rms_px": float("nan"), "predicted_px": float("nan"), "detected": 0, "rejected": 0, "matched": 0, "times_ms": {}}


# ---------------------------------------------------------------------------------------
# the pool

class CalibrationPool:
    """Calibrates projections beside the arm.

    Args:
        scenario: the run's scenario (``calibration`` section; holder geometry).
        geometry: the detector's ``ConeBeamGeometry``.
        run_dir: the run directory (image names are relative to it).
    """

    def __init__(self, scenario: Scenario, geometry, run_dir: Path, log: Callable[[str], None] = print):
        self.run_dir = Path(run_dir)
        self.workers = int(scenario.calibration.workers)
        self.log = log
        self._scenario, self._geometry = scenario, geometry
        self._pending: dict[int, tuple[Future, str, np.ndarray]] = {}
        self._done: list[tuple[int, dict]] = []
        self._pool: Optional[ProcessPoolExecutor] = None
        self._calibrator: Optional[HelixCalibrator] = None
        if self.workers > 0:
            # spawn, not fork: the main process holds a pybullet client and threads
            ctx = multiprocessing.get_context("spawn")
            self._pool = ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=_init_worker,
                                             initargs=(scenario, geometry, os.getpid()))
        else:
            self._in_line()

    def _in_line(self) -> None:
        from hil.imaging.calibration import HelixCalibrator  # local: cv2 (see _init_worker)

        self._calibrator = HelixCalibrator.from_scenario(self._scenario, self._geometry)

    def _pool_broke(self, exc: BaseException) -> None:
        """The worker pool died (a worker killed, out of memory, ...): go on in the main
        process, redoing what was pending; the run and the journal lose nothing."""
        self.log(f"  calibration workers failed ({type(exc).__name__}: {exc}); calibrating in the main process")
        pool, self._pool = self._pool, None
        if pool is not None:
            # a worker killed while it held the call queue's lock leaves its siblings blocked on
            # that lock for ever, and Python 3.11's broken-pool handling joins them without
            # terminating them: the interpreter then hangs at exit. End them here.
            for proc in list((getattr(pool, "_processes", None) or {}).values()):
                if proc.is_alive():
                    proc.kill()
            pool.shutdown(wait=False, cancel_futures=True)
        self._in_line()
        pending, self._pending = self._pending, {}
        for idx, (_, path, pose) in sorted(pending.items()):
            self._done.append((idx, _calibrate_file(path, pose, self._calibrator)))

    def submit(self, index: int, image_name: str, reported_pose: np.ndarray) -> None:
        """Queue exposure ``index`` (its TIFF ``image_name``) for calibration."""
        path = str(self.run_dir / image_name)
        pose = np.asarray(reported_pose, dtype=float)
        if self._pool is not None:
            try:
                self._pending[int(index)] = (self._pool.submit(_calibrate_file, path, pose), path, pose)
                return
            except (BrokenProcessPool, OSError, ValueError, RuntimeError) as exc:
                # a killed worker can also surface here as the executor failing to spawn its
                # replacement (ValueError "bad value(s) in fds_to_keep", OSError) before it
                # has noticed the pool is broken: either way the pool cannot be trusted
                self._pool_broke(exc)
        self._done.append((int(index), _calibrate_file(path, pose, self._calibrator)))

    @property
    def pending(self) -> int:
        return len(self._pending)

    def finished(self, wait: bool = False) -> list[tuple[int, dict]]:
        """(exposure index, result fields) of the calibrations finished since the last call;
        with ``wait``, blocks for at least one if any is pending."""
        if wait and self._pending and not self._done:
            from concurrent.futures import FIRST_COMPLETED
            from concurrent.futures import wait as wait_futures

            wait_futures([f for f, _, _ in self._pending.values()], return_when=FIRST_COMPLETED)
        for idx, (fut, _, _) in sorted(self._pending.items()):
            if idx not in self._pending or not fut.done():
                continue
            try:
                res = fut.result()
            except BrokenProcessPool as exc:
                self._pool_broke(exc)  # redoes this one and the rest in line
                break
            except Exception as exc:  # a bug in a worker: a failed calibration, not a lost run
                res = {"ok": False, "reason": f"calibration worker failed: {type(exc).__name__}: {exc}",
                       "pose": self._pending[idx][2], "rms_px": float("nan"), "predicted_px": float("nan"),
                       "detected": 0, "rejected": 0, "matched": 0, "times_ms": {}}
            del self._pending[idx]
            self._done.append((idx, res))
        out, self._done = self._done, []
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> "CalibrationPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def holder_in_beam(scenario: Scenario, geometry, lab_from_cylinder: np.ndarray) -> bool:
    """Whether the holder's POM cylinder (its bounding box, at the 4x4 lab-from-cylinder pose,
    m) can cast a shadow on the detector: the bounding box of its corners' projections meets
    the image, or a corner is not in front of the source."""
    h = scenario.holder
    r = 0.5 * h.cylinder_outer_diameter_m
    corners = np.array([[x, y, z, 1.0] for x in (-r, r) for y in (-r, r) for z in (0.0, h.cylinder_height_m)])
    lab = (np.asarray(lab_from_cylinder, float) @ corners.T).T[:, :3]
    hom = np.hstack([lab, np.ones((8, 1))]) @ geometry.projection_matrix().T
    if np.any(hom[:, 2] <= 0.0):
        return True
    cr = hom[:, :2] / hom[:, 2:3]
    return bool(cr[:, 0].max() >= -0.5 and cr[:, 0].min() <= geometry.cols - 0.5
                and cr[:, 1].max() >= -0.5 and cr[:, 1].min() <= geometry.rows - 0.5)


def take_flats(detector, run_dir: Path, count: int, exposure_s: float, time_s: float = 0.0,
               log: Callable[[str], None] = print) -> int:
    """Take the flat fields ``0 .. count-1`` the run directory does not have yet
    (``projections/flat_NNN.tif``) with ``detector.expose_flat``; returns how many were taken.
    The caller makes sure nothing is in the beam. A detector that cannot take flats
    (NotImplementedError) gets a log line and none."""
    missing = [k for k in range(int(count)) if not (Path(run_dir) / flat_name(k)).exists()]
    taken = 0
    for k in missing:
        try:
            exp = detector.expose_flat(time_s, exposure_s, index=k)
        except NotImplementedError as exc:
            log(f"  no flat fields: {exc}")
            break
        except DetectorError as exc:  # the exposures that follow meet the same detector, and its policy
            log(f"  flat field {k} failed, no more flats taken: {exc}")
            break
        write_projection(run_dir, k, exp.image, dict(flat=True, index=k, time_s=exp.time_s, binning=exp.binning,
                                                    exposure_s=exp.exposure_s), name=flat_name(k))
        taken += 1
    return taken


def _start_flats(scenario: Scenario, arm, detector, run_dir: Path, log: Callable[[str], None]) -> None:
    """The flat fields at the start of imaging, if the holder is out of the beam where the
    joint sensors say the arm is (at the home pose it is); otherwise none, said so."""
    # local: pinocchio and healpy, which `hil reconstruct`, `hil report` and the spawned
    # calibration workers (they import this module) do not need
    from hil.planning.ik import kinematics_for

    try:
        st = arm.read_state()
        if holder_in_beam(scenario, detector.geometry, kinematics_for(scenario).cylinder_pose(st.q)):
            log("  no flat fields taken: the holder is in the beam at the start pose (they need an empty beam; "
                "the reconstruction then assumes nominal counts)")
            return
        now = st.time_s
    except Exception as exc:  # a flat field must never stop the run
        log(f"  no flat fields taken: cannot tell where the holder is ({type(exc).__name__}: {exc})")
        return
    n = take_flats(detector, run_dir, scenario.detector.flats, scenario.run.exposure_s, now, log)
    if n:
        log(f"  {n} flat field(s) taken (nothing in the beam): {PROJECTIONS_DIR}/flat_NNN.tif")


@contextmanager
def imaging(scenario: Scenario, arm, detector, run_dir: Path,
            log: Callable[[str], None] = print) -> Iterator[tuple[object, Optional[CalibrationPool]]]:
    """The run's X-ray ``detector`` (``hil.wiring.open_detector``; None: no images) and its
    calibration pool (None without a detector or with ``calibration.enabled = false``);
    saves the detector geometry into the run directory and takes the ``detector.flats``
    flat fields it does not have yet (now, before the arm moves, and only if the holder is out
    of the beam there, as at the home pose); closes both at the end."""
    pool = None
    try:
        if detector is not None:
            g = detector.geometry
            save_geometry(run_dir, g)
            if scenario.calibration.enabled:
                pool = CalibrationPool(scenario, g, run_dir, log)
            how = ("off" if pool is None else
                   f"in {pool.workers} worker process(es)" if pool.workers else "in the main process")
            log(f"X-ray detector: {scenario.detector.backend}, {g.cols} x {g.rows} px (binning "
                f"{scenario.detector.binning}); calibration {how}")
            if scenario.detector.flats:
                _start_flats(scenario, arm, detector, run_dir, log)
        elif scenario.detector.backend == "none":
            log("X-ray detector: none (no images)")
        yield detector, pool
    finally:
        if pool is not None:
            pool.close()
        if detector is not None:
            detector.close()
