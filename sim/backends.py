"""The simulator's parts wired from a scenario, and its backends for ``drivers.registry``.

Every part of the simulator takes the config sections it uses (``sim.lab.Lab``: lab, robot,
payload; ``sim.box.ControllerBox``: box, robot, payload, base pose, seed, faults; the sim
arm: the box and lab it drives; ``sim.sim_detector.SimDetector``: lab, payload). The
functions here are the one place that unpacks a scenario for them: the builders
(``lab_for``, ``box_for``, ``arm_errors_for``) and the entry points registered in
pyproject.toml under the name ``sim`` (``sim_arm``, ``sim_cameras``, ``sim_detector``,
``ground_truth``).
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Callable, Optional

import numpy as np

from drivers.config import Scenario
from drivers.depth_camera import Intrinsics, camera_pose_look_at
from drivers.errors import ConfigurationError
from drivers.registry import LOOPBACK
from drivers.robot_model import base_transform, holder_frames
from sim import phantom
from sim.arm_accuracy import ArmErrorModel
from sim.box import ControllerBox
from sim.lab import Lab
from sim.sim_arm import SimArmDriver
from sim.sim_depth_camera import SimDepthCamera, camera_seed
from sim.sim_detector import SimDetector, attenuation_coefficients, detector_spectrum

def base_pose(scenario: Scenario) -> np.ndarray:
    """4x4 lab-from-link0 of the robot base (``lab.robot_base_xyz_m``, ``robot_base_yaw_deg``)."""
    lab = scenario.lab
    return base_transform(lab.robot_base_xyz_m, math.radians(lab.robot_base_yaw_deg))


def lab_for(scenario: Scenario, gui: Optional[bool] = None) -> Lab:
    """The pybullet lab of ``scenario`` (GUI: ``sim.gui`` unless ``gui`` says otherwise)."""
    return Lab(scenario.lab, scenario.robot, scenario.payload,
               gui=scenario.sim.gui if gui is None else bool(gui))


def box_for(scenario: Scenario, lab: Optional[Lab] = None, q0: Optional[np.ndarray] = None,
            record: bool = False) -> ControllerBox:
    """The emulated controller box of ``scenario`` (contacts against ``lab`` if given)."""
    return ControllerBox(scenario.box, scenario.robot, scenario.payload, base_pose(scenario), scenario.seed,
                         scenario.faults, lab=lab, q0=q0, record=record)


def arm_errors_for(scenario: Scenario) -> ArmErrorModel:
    """The seeded true kinematics of the simulated arm of ``scenario``."""
    return ArmErrorModel.seeded(scenario.sim, scenario.lab, scenario.payload, scenario.seed)


def sim_arm(scenario: Scenario, lab: Optional[Lab] = None, record: bool = False,
            cls: type[SimArmDriver] = SimArmDriver) -> SimArmDriver:
    """Backend ``driver.arm = "sim"``: the emulated box in-process with its pybullet lab.

    Args:
        scenario: the run's scenario.
        lab: an existing lab to drive (the caller keeps it); by default one is built and
            closed with the driver.
        record: keep the box's full per-cycle log (tests, short runs).
        cls: the driver class (a subclass, e.g. a test's fault-injecting arm).
    """
    own = lab is None
    lab = lab_for(scenario) if lab is None else lab
    try:
        box = box_for(scenario, lab, record=record)
        return cls(box, lab, arm_errors_for(scenario), realtime=scenario.sim.realtime, own_lab=own)
    except BaseException:
        if own:
            lab.close()
        raise


def sim_cameras(scenario: Scenario, arm: Any) -> list[SimDepthCamera]:
    """Backend ``cameras.backend = "sim"``: one rendered D435-like camera per row of
    ``cameras.positions_m`` / ``look_at_m`` (named camera0, camera1, ...), rendering the sim
    arm's lab, each frame at the arm's ``live_state()`` (time, q) where the driver has it,
    else at the box's committed state.

    Raises:
        ConfigurationError: ``arm`` is not the sim arm driver.
    """
    cfg = scenario.cameras
    lab = getattr(arm, "lab", None)
    if lab is None or not hasattr(arm, "box"):
        raise ConfigurationError(
            f"cameras.backend = 'sim' renders the sim arm's lab: pass the SimArmDriver as arm "
            f"(got {type(arm).__name__}); with driver.arm = {scenario.driver.arm!r} use cameras.backend = "
            f"'realsense' or 'none'")
    live = getattr(arm, "live_state", None)
    if callable(live):
        source = live
    else:
        def source() -> tuple[float, np.ndarray]:
            return arm.box.time_s, arm.box.q
    lab_cfg = scenario.lab
    (hx, hy), (sx, sy, sz) = lab_cfg.hutch_centre_xy_m, lab_cfg.hutch_size_m
    z0 = lab_cfg.hutch_floor_z_m
    for k, p in enumerate(cfg.positions_m):
        if not (abs(p[0] - hx) < sx / 2 and abs(p[1] - hy) < sy / 2 and z0 < p[2] < z0 + sz):
            warnings.warn(
                f"cameras.positions_m[{k}] = {list(p)} is outside the hutch (x {hx - sx / 2:.3f}.."
                f"{hx + sx / 2:.3f}, y {hy - sy / 2:.3f}..{hy + sy / 2:.3f}, z {z0:.3f}..{z0 + sz:.3f} m): "
                f"the sim camera sees the hutch wall from behind, not the arm", stacklevel=3)
    poses = [camera_pose_look_at(p, t) for p, t in zip(cfg.positions_m, cfg.look_at_m, strict=True)]
    intr = Intrinsics.from_fov(cfg.width_px, cfg.height_px, cfg.hfov_deg, cfg.vfov_deg)
    return [SimDepthCamera(f"camera{k}", lab, intr, pose, cfg, camera_seed(scenario.seed, k), source)
            for k, pose in enumerate(poses)]


def sim_detector(scenario: Scenario, arm: Any) -> SimDetector:
    """Backend ``detector.backend = "sim"``: the simulated flat panel imaging the holder at
    the sim arm's TRUE pose (``arm.true_cylinder_pose``): ``arm`` is the sim arm driver, or
    the franka driver connected to the FCI emulator on loopback (the truth is then the same
    seeded arm model at the joints the emulated box reports).

    Raises:
        ConfigurationError: no simulated arm to image.
    """
    truth = getattr(arm, "true_cylinder_pose", None)
    if not callable(truth):
        if scenario.driver.arm == "franka" and scenario.driver.host in LOOPBACK and arm is not None:
            # the FCI emulator on this machine runs the same simulated arm (same scenario
            # and seed): its true kinematics at the joints the box reports
            model = arm_errors_for(scenario)

            def truth() -> np.ndarray:
                return model.true_cylinder_pose(arm.read_state().q)
        else:
            raise ConfigurationError(
                f"detector.backend = 'sim' images the simulated arm's holder: it needs driver.arm = 'sim', or "
                f"'franka' against the emulator on this machine (driver.host = {scenario.driver.host!r} is not "
                f"loopback); with a real arm set detector.backend = 'none'")
    cfg = scenario.detector
    return SimDetector(scenario.lab, scenario.payload, truth, binning=cfg.binning, photons=cfg.photons,
                       gain_amplitude=cfg.gain_amplitude, seed=scenario.seed, noise=cfg.noise,
                       spectrum=detector_spectrum(cfg))


def ground_truth(scenario: Scenario) -> Callable[[Any], np.ndarray]:
    """Ground truth of ``detector.backend = "sim"``: the simulated phantom's attenuation
    ``mu(points_mm)``: (n, 3) points in the SAMPLE frame (the cylinder frame moved along its
    axis to the sample centre), mm -> (n,) linear attenuation coefficients, 1/mm.
    Monochromatic: the detector's coefficients; polychromatic (``detector.spectrum =
    'poly'``): each material's at the spectrum's signal-weighted mean energy."""
    payload = scenario.payload
    solids = phantom.solids(payload.holder, payload.sample)
    mu = attenuation_coefficients(scenario.detector)
    frames = holder_frames(payload.holder, payload.sample)
    cylinder_from_sample = np.linalg.inv(frames["cylinder"]) @ frames["sample_centre"]

    def mu_at(points_mm: Any) -> np.ndarray:
        p = np.asarray(points_mm, dtype=float).reshape(-1, 3) * 1e-3
        p = p @ cylinder_from_sample[:3, :3].T + cylinder_from_sample[:3, 3]
        return phantom.attenuation_at(solids, mu, p) * 1e-3

    return mu_at
