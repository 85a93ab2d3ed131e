"""Build the arm driver named in the scenario (``driver.arm``)."""

from __future__ import annotations

from drivers.base import ArmDriver
from drivers.config import ARM_DRIVERS, Scenario
from drivers.errors import ConfigurationError


def make_arm(scenario: Scenario, **kwargs) -> ArmDriver:
    """The arm driver of ``scenario.driver.arm``: "sim" (in-process emulated box) or
    "franka" (pylibfranka). Extra keyword arguments go to the driver's constructor."""
    name = scenario.driver.arm
    if name == "sim":
        from drivers.sim_arm import SimArmDriver
        return SimArmDriver(scenario, **kwargs)
    if name == "franka":
        from drivers.franka_arm import FrankaArmDriver
        return FrankaArmDriver(scenario, **kwargs)
    raise ConfigurationError(f"driver.arm = {name!r}: unknown arm driver, allowed: {', '.join(ARM_DRIVERS)}")


# ---------------------------------------------------------------------------------------
# depth cameras

from typing import TYPE_CHECKING  # noqa: E402

if TYPE_CHECKING:  # pragma: no cover
    from drivers.depth_camera import DepthCamera


def make_cameras(scenario: Scenario, arm=None) -> list[DepthCamera]:
    """The depth cameras of ``scenario.cameras``, one per row of ``positions_m`` / ``look_at_m``
    (named camera0, camera1, ...; poses from ``camera_pose_look_at``).

    Backends: "none" -> []; "sim" -> ``SimDepthCamera`` rendering ``arm.lab`` (``arm`` must be a
    ``SimArmDriver``), each frame at the arm's ``live_state()`` (time, q) where the driver has
    it, else at the box's committed state; "realsense" -> ``RealSenseCamera`` per row, on
    ``cameras.serials`` or the first devices found.

    Raises:
        ConfigurationError: unknown backend, "sim" without a sim arm, or a RealSense problem.
    """
    import warnings

    from drivers.depth_camera import Intrinsics, camera_pose_look_at

    cfg = scenario.cameras
    if cfg.backend == "none":
        return []
    poses = [camera_pose_look_at(p, t) for p, t in zip(cfg.positions_m, cfg.look_at_m, strict=True)]
    if cfg.backend == "sim":
        from drivers.sim_depth_camera import SimDepthCamera, camera_seed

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
            def source():
                return arm.box.time_s, arm.box.q
        lab_cfg = scenario.lab
        (hx, hy), (sx, sy, sz) = lab_cfg.hutch_centre_xy_m, lab_cfg.hutch_size_m
        z0 = lab_cfg.hutch_floor_z_m
        for k, p in enumerate(cfg.positions_m):
            if not (abs(p[0] - hx) < sx / 2 and abs(p[1] - hy) < sy / 2 and z0 < p[2] < z0 + sz):
                warnings.warn(
                    f"cameras.positions_m[{k}] = {list(p)} is outside the hutch (x {hx - sx / 2:.3f}.."
                    f"{hx + sx / 2:.3f}, y {hy - sy / 2:.3f}..{hy + sy / 2:.3f}, z {z0:.3f}..{z0 + sz:.3f} m): "
                    f"the sim camera sees the hutch wall from behind, not the arm", stacklevel=2)
        intr = Intrinsics.from_fov(cfg.width_px, cfg.height_px, cfg.hfov_deg, cfg.vfov_deg)
        return [SimDepthCamera(f"camera{k}", lab, intr, pose, cfg, camera_seed(scenario.seed, k), source)
                for k, pose in enumerate(poses)]
    if cfg.backend == "realsense":
        from drivers.realsense_camera import RealSenseCamera, pick_serials

        serials = pick_serials(cfg.serials, len(poses))
        cams: list = []
        try:
            for k, (pose, serial) in enumerate(zip(poses, serials, strict=True)):
                cams.append(RealSenseCamera(f"camera{k}", serial, pose, cfg))
        except BaseException:
            for c in cams:
                c.close()
            raise
        return cams
    raise ConfigurationError(f"cameras.backend = {cfg.backend!r}: unknown depth camera backend, allowed: "
                             f"sim, realsense, none")


# ---------------------------------------------------------------------------------------
# the X-ray detector

LOOPBACK = ("127.0.0.1", "localhost", "::1")


def make_detector(scenario: Scenario, arm=None):
    """The X-ray detector of ``scenario.detector`` or None ("none").

    "sim": ``sim.sim_detector.SimDetector`` imaging the holder at the sim arm's TRUE pose
    (``arm.true_cylinder_pose``): ``arm`` is the ``SimArmDriver``, or the franka driver
    connected to the FCI emulator on loopback (the truth is then the same seeded arm model
    at the joints the emulated box reports).

    Raises:
        ConfigurationError: unknown backend, or "sim" without a sim arm.
    """
    cfg = scenario.detector
    if cfg.backend == "none":
        return None
    if cfg.backend == "sim":
        truth = getattr(arm, "true_cylinder_pose", None)
        if not callable(truth):
            if scenario.driver.arm == "franka" and scenario.driver.host in LOOPBACK and arm is not None:
                # the FCI emulator on this machine runs the same simulated arm (same scenario
                # and seed): its true kinematics at the joints the box reports
                from sim.arm_accuracy import ArmErrorModel

                model = ArmErrorModel.from_scenario(scenario)

                def truth():
                    return model.true_cylinder_pose(arm.read_state().q)
            else:
                raise ConfigurationError(
                    f"detector.backend = 'sim' images the simulated arm's holder: it needs driver.arm = 'sim', or "
                    f"'franka' against the emulator on this machine (driver.host = {scenario.driver.host!r} is not "
                    f"loopback); with a real arm set detector.backend = 'none'")
        from sim.sim_detector import SimDetector, scenario_spectrum
        return SimDetector(scenario, truth, binning=cfg.binning, photons=cfg.photons,
                           gain_amplitude=cfg.gain_amplitude, noise=cfg.noise, spectrum=scenario_spectrum(scenario))
    raise ConfigurationError(f"detector.backend = {cfg.backend!r}: unknown detector backend, allowed: sim, none")


def ground_truth(scenario: Scenario):
    """The simulated phantom's attenuation as a function of points: ``mu(points_mm)`` takes
    (n, 3) points in the SAMPLE frame (``hil.reporting.results``: the cylinder frame moved along its
    axis to the sample centre), mm, and returns (n,) linear attenuation coefficients, 1/mm.
    Monochromatic: the detector's coefficients; polychromatic (``detector.spectrum =
    'poly'``): each material's at the spectrum's signal-weighted mean energy.

    Raises:
        ConfigurationError: the detector is not simulated (a real sample has no ground truth).
    """
    if scenario.detector.backend != "sim":
        raise ConfigurationError(f"detector.backend = {scenario.detector.backend!r}: a ground truth exists only "
                                 f"for the simulated detector (backend 'sim')")
    import numpy as np

    from drivers.robot_model import holder_frames
    from sim import phantom
    from sim.sim_detector import attenuation_coefficients

    solids = phantom.solids(scenario.holder, scenario.sample)
    mu = attenuation_coefficients(scenario)
    frames = holder_frames(scenario.holder, scenario.sample)
    cylinder_from_sample = np.linalg.inv(frames["cylinder"]) @ frames["sample_centre"]

    def mu_at(points_mm) -> "np.ndarray":
        p = np.asarray(points_mm, dtype=float).reshape(-1, 3) * 1e-3
        p = p @ cylinder_from_sample[:3, :3].T + cylinder_from_sample[:3, 3]
        return phantom.attenuation_at(solids, mu, p) * 1e-3

    return mu_at
