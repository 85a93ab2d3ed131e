"""Backend ``detector.backend = "ophyd"``: any ophyd detector as our X-ray detector.

A lab names its own device in the scenario (``detector.ophyd_device = "module:name"``): an
ophyd ``Device`` instance, or a class or factory that builds one (called with
``detector.ophyd_prefix`` as its first argument when that is set, and ``name="detector"``).
Each exposure sets the exposure time where the device has one (``detector.ophyd_exposure``,
a dotted attribute such as ``cam.acquire_time``), triggers the device, waits for the
trigger's status for at most ``detector.ophyd_timeout_s`` s, reads it, and takes the image
from the reading ``detector.ophyd_image_key`` (default: the first reading whose value is a
2-D array). The other scalar readings go into the Exposure's metadata.

Anything that goes wrong (the trigger fails or times out, the reading has no image, the
image is not what the geometry says) raises ``DetectorError`` naming the device, the
exposure and the cause; the acquisition journals it (``hil.execution.acquisition``).

The geometry is the lab's static one (``ConeBeamGeometry.from_lab``): the device's image
must have ``lab.detector_rows // detector.binning`` x ``lab.detector_cols // binning``
pixels. This module imports ophyd only when the backend is built.
"""

from __future__ import annotations

import importlib
from typing import Any, Optional

import numpy as np

from drivers.config import Scenario
from drivers.detector import ConeBeamGeometry, Detector, Exposure
from drivers.errors import ConfigurationError, DetectorError


def load_object(spec: str, key: str = "detector.ophyd_device") -> Any:
    """The object ``"package.module:attribute"`` names (the attribute may be dotted).

    Raises:
        ConfigurationError: the spec is malformed, or the module or attribute is missing.
    """
    mod_name, sep, attr = spec.partition(":")
    if not sep or not mod_name or not attr:
        raise ConfigurationError(f"{key} = {spec!r}: expected 'package.module:name'")
    try:
        obj: Any = importlib.import_module(mod_name)
    except ImportError as exc:
        raise ConfigurationError(f"{key} = {spec!r}: cannot import {mod_name!r} ({exc})") from exc
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ConfigurationError(f"{key} = {spec!r}: {mod_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


def as_counts(image: Any, what: str) -> np.ndarray:
    """``image`` as uint16 detector counts; DetectorError (naming ``what``) unless every value
    is a finite integer in 0..65535."""
    a = np.asarray(image)
    if a.dtype == np.uint16:
        return a
    if not np.issubdtype(a.dtype, np.number) or a.size == 0 or not np.all(np.isfinite(a)) \
            or a.min() < 0 or a.max() > 65535 or not np.array_equal(a, np.round(a)):
        rng = f", range {a.min()}..{a.max()}" if a.size and np.issubdtype(a.dtype, np.number) else ""
        raise DetectorError(f"{what} ({a.dtype}{rng}) is not integer counts in 0..65535")
    return a.astype(np.uint16)


def _attr(device: Any, dotted: str) -> Any:
    obj = device
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


class OphydDetector(Detector):
    """An ophyd detector behind our ``Detector`` interface (see the module docstring).

    Args:
        device: the ophyd device (it has ``trigger()`` returning a status, and ``read()``).
        geometry: the static cone-beam geometry its images have.
        binning: the binning the images carry (recorded in each Exposure).
        timeout_s: how long a trigger may take, s.
        image_key: the reading holding the image ("" : the first 2-D one).
        exposure_attr: dotted attribute of a settable exposure-time signal, s ("": none).
    """

    def __init__(self, device: Any, geometry: ConeBeamGeometry, binning: int, timeout_s: float,
                 image_key: str = "", exposure_attr: str = ""):
        if not callable(getattr(device, "trigger", None)) or not callable(getattr(device, "read", None)):
            raise ConfigurationError(f"detector.ophyd_device: {device!r} is not an ophyd detector "
                                     "(it needs trigger() and read())")
        if exposure_attr:
            try:
                _attr(device, exposure_attr)
            except AttributeError:
                raise ConfigurationError(f"detector.ophyd_exposure = {exposure_attr!r}: device "
                                         f"{getattr(device, 'name', device)!r} has no such attribute") from None
        self.device = device
        self._geometry = geometry
        self.binning = int(binning)
        self.timeout_s = float(timeout_s)
        self.image_key = image_key
        self.exposure_attr = exposure_attr
        self._count = 0
        self._last_exposure_s: Optional[float] = None

    @property
    def name(self) -> str:
        return str(getattr(self.device, "name", type(self.device).__name__))

    @property
    def geometry(self) -> ConeBeamGeometry:
        return self._geometry

    def _acquire(self, what: str, exposure_s: float) -> tuple[np.ndarray, dict[str, Any]]:
        """Set the exposure, trigger, wait, read: (image uint16, metadata)."""
        dev = self.device
        try:
            if self.exposure_attr and exposure_s != self._last_exposure_s:
                _attr(dev, self.exposure_attr).set(exposure_s).wait(timeout=self.timeout_s)
                self._last_exposure_s = exposure_s
            status = dev.trigger()
            status.wait(timeout=self.timeout_s)
            reading = dev.read()
        except Exception as exc:  # noqa: BLE001 - ophyd raises many kinds; each becomes one clear error
            kind = type(exc).__name__
            if "Timeout" in kind:
                raise DetectorError(f"detector {self.name!r}: {what} did not complete within "
                                    f"detector.ophyd_timeout_s = {self.timeout_s:g} s ({kind})") from exc
            raise DetectorError(f"detector {self.name!r}: {what} failed: {kind}: {exc}") from exc
        key = self.image_key
        if not key:
            key = next((k for k, v in reading.items() if np.ndim(v.get("value")) == 2), "")
        if key not in reading:
            raise DetectorError(f"detector {self.name!r}: {what}: no image in its reading (detector.ophyd_image_key "
                                f"= {self.image_key!r}; keys: {', '.join(reading)})")
        image = np.asarray(reading[key]["value"])
        g = self._geometry
        if image.shape != (g.rows, g.cols):
            raise DetectorError(f"detector {self.name!r}: {what}: image {key!r} has shape {image.shape}, the lab's "
                                f"geometry expects ({g.rows}, {g.cols}) (lab.detector_rows/cols // detector.binning)")
        image = as_counts(image, f"detector {self.name!r}: {what}: image {key!r}")
        meta: dict[str, Any] = {"device": self.name, "image_key": key}
        for k, v in reading.items():
            if k != key and np.ndim(v.get("value")) == 0:
                val = v["value"]
                meta[k] = val.item() if hasattr(val, "item") else val
        return image, meta

    def expose(self, time_s: float, reported_pose: np.ndarray, exposure_s: float,
               index: Optional[int] = None) -> Exposure:
        idx = self._count if index is None else int(index)
        image, meta = self._acquire(f"exposure {idx}", exposure_s)
        self._count = idx + 1
        return Exposure(image, time_s, self.binning, exposure_s, reported_pose, idx, meta)

    def expose_flat(self, time_s: float, exposure_s: float, index: int = 0) -> Exposure:
        image, meta = self._acquire(f"flat {index}", exposure_s)
        meta["flat"] = True
        return Exposure(image, time_s, self.binning, exposure_s, np.full((4, 4), np.nan), int(index), meta)

    def close(self) -> None:
        pass  # the lab owns its device (it may be shared with its RunEngine)


def ophyd_detector(scenario: Scenario, arm: Any = None) -> OphydDetector:
    """Backend ``detector.backend = "ophyd"`` (``drivers.registry``): the device that
    ``detector.ophyd_device`` names.

    Raises:
        ConfigurationError: no device named, it cannot be loaded or built, or it is no detector.
    """
    cfg = scenario.detector
    if not cfg.ophyd_device:
        raise ConfigurationError("detector.backend = 'ophyd' needs detector.ophyd_device = 'package.module:name' "
                                 "(an ophyd device, or a class or factory that builds one)")
    obj = load_object(cfg.ophyd_device)
    if isinstance(obj, type) or not callable(getattr(obj, "trigger", None)):  # a class or factory: build it
        try:
            obj = obj(cfg.ophyd_prefix, name="detector") if cfg.ophyd_prefix else obj(name="detector")
        except Exception as exc:  # noqa: BLE001 - the lab's code: report what it raised
            raise ConfigurationError(f"detector.ophyd_device = {cfg.ophyd_device!r}: building the device failed: "
                                     f"{type(exc).__name__}: {exc}") from exc
    if callable(getattr(obj, "wait_for_connection", None)):  # EPICS devices: connected, or say which PVs not
        try:
            obj.wait_for_connection(timeout=cfg.ophyd_timeout_s)
        except Exception as exc:  # noqa: BLE001 - ophyd's TimeoutError names the PVs
            raise ConfigurationError(f"detector.ophyd_device = {cfg.ophyd_device!r} (prefix {cfg.ophyd_prefix!r}) "
                                     f"did not connect within detector.ophyd_timeout_s = {cfg.ophyd_timeout_s:g} s: "
                                     f"{exc}") from exc
    geometry = ConeBeamGeometry.from_lab(scenario.lab, cfg.binning)
    return OphydDetector(obj, geometry, cfg.binning, cfg.ophyd_timeout_s, cfg.ophyd_image_key, cfg.ophyd_exposure)
