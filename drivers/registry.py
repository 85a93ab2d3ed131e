"""Backends by name: the arm drivers, depth cameras and X-ray detectors a scenario names are
found through Python entry points, the packaging ecosystem's plugin convention.

A backend is a callable registered under one of these entry-point groups (in its
distribution's ``pyproject.toml``, ``[project.entry-points."<group>"]``, ``name =
"module:callable"``); the scenario key on the right names it:

============================  ===================  ===========================================
group                         scenario key         the callable
============================  ===================  ===========================================
``robotic_ct_hil.arm``        ``driver.arm``       ``(scenario, **kwargs) -> ArmDriver``
``robotic_ct_hil.depth_camera``  ``cameras.backend``  ``(scenario, arm) -> list[DepthCamera]``
``robotic_ct_hil.detector``   ``detector.backend``  ``(scenario, arm) -> Detector``
``robotic_ct_hil.ground_truth``  ``detector.backend``  ``(scenario) -> mu(points_mm) (1/mm)``
============================  ===================  ===========================================

A backend's callable is the one place that unpacks the scenario for its device: it builds
the device from the config sections the device uses (and the objects it depends on, e.g.
the arm a simulated camera renders). ``"none"`` (no cameras, no detector) is built in. This
project registers its own backends the same way (``sim`` in ``sim.backends``, ``franka`` and
``realsense`` here in ``drivers``), so ``drivers`` imports no simulator code: a name is
resolved, and its module imported, only when a run asks for it.

A lab's own detector therefore needs no change to this code: a package that declares, for
example, ``[project.entry-points."robotic_ct_hil.detector"] flatpanel = "labdet:make"`` is
chosen with ``detector.backend = "flatpanel"`` once installed.
"""

from __future__ import annotations

import importlib.metadata
from typing import TYPE_CHECKING, Any, Callable, Optional

from drivers.errors import ConfigurationError

if TYPE_CHECKING:  # pragma: no cover
    from drivers.base import ArmDriver
    from drivers.config_schema import Scenario
    from drivers.depth_camera import DepthCamera
    from drivers.detector import Detector

#: Device kind -> entry-point group.
GROUPS = {"arm": "robotic_ct_hil.arm", "depth_camera": "robotic_ct_hil.depth_camera",
          "detector": "robotic_ct_hil.detector", "ground_truth": "robotic_ct_hil.ground_truth"}

#: Device kind -> the scenario key that names its backend.
KEYS = {"arm": "driver.arm", "depth_camera": "cameras.backend", "detector": "detector.backend",
        "ground_truth": "detector.backend"}

#: Hosts that are this machine: a franka driver connected there talks to our FCI emulator
#: (whose simulated arm a simulated detector can image), not to a real controller.
LOOPBACK = ("127.0.0.1", "localhost", "::1")

#: Built-in names meaning "no device", per kind.
NONE = {"depth_camera": "none", "detector": "none"}


def _entry_points(kind: str) -> dict[str, importlib.metadata.EntryPoint]:
    if kind not in GROUPS:
        raise ValueError(f"unknown device kind {kind!r}, allowed: {', '.join(GROUPS)}")
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=GROUPS[kind])}


def available(kind: str) -> tuple[str, ...]:
    """The backend names of ``kind`` ("arm", "depth_camera", "detector", "ground_truth")
    installed in this environment, sorted, plus the built-in "none" where it exists."""
    names = set(_entry_points(kind))
    if kind in NONE:
        names.add(NONE[kind])
    return tuple(sorted(names))


def problem(kind: str, name: str) -> Optional[str]:
    """Why ``name`` is no installed backend of ``kind``, or None (for the config's checks)."""
    allowed = available(kind)
    if name in allowed:
        return None
    if not _entry_points("arm"):
        return (f"unknown {kind.replace('_', ' ')} backend, allowed: {', '.join(allowed)} (no backends are "
                f"registered at all: the project is not installed; run `bash scripts/bootstrap.sh`)")
    return f"unknown {kind.replace('_', ' ')} backend, allowed: {', '.join(allowed)}"


def load(kind: str, name: str) -> Callable[..., Any]:
    """The callable registered as backend ``name`` of ``kind`` (its module imported now).

    Raises:
        ConfigurationError: no such backend is installed (the message names the scenario
            key, the value and the installed names), or its module cannot be imported.
    """
    eps = _entry_points(kind)
    if name not in eps:
        raise ConfigurationError(f"{KEYS[kind]} = {name!r}: {problem(kind, name)}")
    try:
        return eps[name].load()
    except (ImportError, AttributeError) as exc:
        raise ConfigurationError(f"{KEYS[kind]} = {name!r}: its backend {eps[name].value!r} cannot be loaded: "
                                 f"{type(exc).__name__}: {exc}") from exc


def make_arm(scenario: Scenario, **kwargs: Any) -> ArmDriver:
    """The arm driver named by ``driver.arm`` ("sim": the emulated box in-process; "franka":
    pylibfranka). Extra keyword arguments go to the backend."""
    return load("arm", scenario.driver.arm)(scenario, **kwargs)


def make_cameras(scenario: Scenario, arm: Optional[ArmDriver] = None) -> list[DepthCamera]:
    """The depth cameras named by ``cameras.backend`` ([] for "none"); ``arm`` is the run's
    arm driver (a simulated camera renders the sim arm's lab).

    Raises:
        ConfigurationError: an unknown backend, or one that cannot run with this arm.
    """
    if scenario.cameras.backend == NONE["depth_camera"]:
        return []
    return list(load("depth_camera", scenario.cameras.backend)(scenario, arm))


def make_detector(scenario: Scenario, arm: Optional[ArmDriver] = None) -> Optional[Detector]:
    """The X-ray detector named by ``detector.backend`` (None for "none"); ``arm`` is the
    run's arm driver (the simulated detector images the holder at the sim arm's true pose).

    Raises:
        ConfigurationError: an unknown backend, or one that cannot run with this arm.
    """
    if scenario.detector.backend == NONE["detector"]:
        return None
    return load("detector", scenario.detector.backend)(scenario, arm)


def ground_truth(scenario: Scenario) -> Callable[[Any], Any]:
    """The sample's true attenuation ``mu(points_mm) -> 1/mm`` (points (n, 3) in the SAMPLE
    frame, mm), from the detector backend that knows one (the simulated phantom).

    Raises:
        ConfigurationError: the detector backend has no ground truth (a real sample has none).
    """
    name = scenario.detector.backend
    if name not in _entry_points("ground_truth"):
        raise ConfigurationError(f"detector.backend = {name!r}: a ground truth exists only for a simulated "
                                 f"detector (backends with one: {', '.join(available('ground_truth')) or 'none'})")
    return load("ground_truth", name)(scenario)
