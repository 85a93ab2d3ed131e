"""The scenario's schema: every config section as a frozen dataclass, each field with its
unit, meaning and allowed range (``_f``). Loading, validation and the key table are in
``drivers.config``, which re-exports everything here.

Frames and units. The lab frame has its origin at the isocentre, x along the central
ray from the source to the detector, z up; lengths are in m (the ``reconstruction`` section:
mm, as the reconstruction tools), angles in the config in deg (converted to rad by the code
that uses them), times in s.
"""

from __future__ import annotations

import difflib
import math
import typing
from dataclasses import dataclass, field
from typing import Any, Optional

from drivers.errors import ERROR_INDEX, ERROR_NAMES


class ConfigError(ValueError):
    """One or more problems in a scenario; ``problems`` lists them, one line each."""

    def __init__(self, problems: list[str], source: str = "config"):
        self.problems = problems
        lines = "\n".join(f"  - {p}" for p in problems)
        super().__init__(f"{source}: {len(problems)} problem(s):\n{lines}")


def _f(default: Any, unit: str, doc: str, lo: Optional[float] = None, hi: Optional[float] = None,
       lo_open: bool = False, choices: Optional[tuple] = None, length: Optional[int] = None,
       check: Optional[typing.Callable[[Any], Optional[str]]] = None) -> Any:
    """A config field with its unit, meaning and allowed range (closed unless lo_open).

    ``check`` (strings only): a validator run in the per-key pass, for names that are not a
    fixed ``choices`` tuple of this module; it returns why the value is not allowed, or None.
    """
    meta = {"unit": unit, "doc": doc, "lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices,
            "length": length, "check": check}
    if isinstance(default, (list, tuple)):
        return field(default=tuple(default), metadata=meta)
    return field(default=default, metadata=meta)


def _arm_driver_problem(name: str) -> Optional[str]:
    """Why ``name`` is no installed arm backend (``drivers.registry``), or None."""
    from drivers.registry import problem

    return problem("arm", name)


def _camera_backend_problem(name: str) -> Optional[str]:
    """Why ``name`` is no installed depth camera backend, nor "none", or None."""
    from drivers.registry import problem

    return problem("depth_camera", name)


def _detector_backend_problem(name: str) -> Optional[str]:
    """Why ``name`` is no installed detector backend, nor "none", or None."""
    from drivers.registry import problem

    return problem("detector", name)


def _reflex_problem(name: str) -> Optional[str]:
    """Why ``name`` is not an error flag name of the box (``drivers.errors.ERROR_NAMES``), or None."""
    if name in ERROR_INDEX:
        return None
    close = difflib.get_close_matches(name, ERROR_NAMES, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"not an error flag name of the box{hint}, allowed: {', '.join(ERROR_NAMES)}"


@dataclass(frozen=True)
class LabConfig:
    source_to_isocentre_m: float = _f(1.36, "m", "X-ray source focal spot to isocentre", 0.1, 10.0)
    isocentre_to_detector_m: float = _f(0.79, "m", "isocentre to detector surface", 0.05, 10.0)
    detector_cols: int = _f(2880, "px", "detector columns (unbinned)", 1, 20000)
    detector_rows: int = _f(2880, "px", "detector rows (unbinned)", 1, 20000)
    detector_pixel_pitch_m: float = _f(150e-6, "m", "detector pixel pitch (unbinned)", 1e-6, 0.01)
    detector_housing_depth_m: float = _f(0.06, "m", "detector housing thickness along the beam", 0.005, 0.5)
    detector_housing_margin_m: float = _f(0.03, "m", "housing border around the active area", 0.0, 0.5)
    source_housing_size_m: tuple[float, ...] = _f((0.30, 0.20, 0.25), "m",
        "source housing box (x along beam, y, z); its beam-side face is 0.05 m behind the focal spot",
        0.01, 3.0, length=3)
    table_size_m: tuple[float, ...] = _f((1.2, 1.2, 0.05), "m", "optical table top (x, y, thickness)",
                                         0.01, 10.0, length=3)
    table_centre_xy_m: tuple[float, ...] = _f((0.0, -0.35), "m", "table centre in the lab frame (x, y)",
                                              -10.0, 10.0, length=2)
    table_top_z_m: float = _f(-0.40, "m", "height of the table surface (the isocentre is z=0)", -3.0, 0.0)
    hutch_size_m: tuple[float, ...] = _f((3.1, 1.6, 2.0), "m", "inner size of the hutch (x, y, z)",
                                         0.5, 20.0, length=3)
    hutch_centre_xy_m: tuple[float, ...] = _f((-0.25, -0.2), "m", "hutch centre in the lab frame (x, y)",
                                              -10.0, 10.0, length=2)
    hutch_floor_z_m: float = _f(-1.2, "m", "hutch floor height", -5.0, 0.0)
    wall_thickness_m: float = _f(0.05, "m", "hutch wall thickness", 0.005, 1.0)
    robot_base_xyz_m: tuple[float, ...] = _f((0.0, -0.55, -0.40), "m",
        "robot base (link0 origin) in the lab frame; must stand on the table", -5.0, 5.0, length=3)
    robot_base_yaw_deg: float = _f(90.0, "deg", "robot base rotation about z (0: arm x along lab x)",
                                   -180.0, 180.0)


@dataclass(frozen=True)
class HolderConfig:
    gripper: str = _f("straight", "", "gripper part shape: straight, or curved (an L with a 90 deg bend)",
                      choices=("straight", "curved"))
    gripper_length_m: float = _f(0.070, "m", "straight part length (straight gripper)", 0.0, 0.5, lo_open=True)
    # the curved gripper's defaults: the best design of `hil reachability --gripper-search` (docs/reachability.md)
    curved_leg1_m: float = _f(0.150, "m", "curved gripper: leg along the flange axis", 0.0, 0.5, lo_open=True)
    curved_leg2_m: float = _f(0.150, "m", "curved gripper: leg after the 90 deg bend", 0.0, 0.5, lo_open=True)
    curved_bend_deg: float = _f(-135.0, "deg", "curved gripper: direction of the second leg about the flange axis, "
                                "from the flange's x axis", -180.0, 180.0)
    gripper_diameter_m: float = _f(0.030, "m", "gripper part diameter", 0.005, 0.2)
    cylinder_height_m: float = _f(0.118, "m", "POM cylinder height", 0.01, 0.5)
    cylinder_inner_diameter_m: float = _f(0.050, "m", "POM cylinder bore", 0.005, 0.3)
    cylinder_outer_diameter_m: float = _f(0.090, "m", "POM cylinder outer diameter", 0.01, 0.4)
    helix_radius_m: float = _f(0.0425, "m", "radius of the helix of sphere centres", 0.001, 0.2)
    helix_rate_rad_per_m: float = _f(151.991, "rad/m", "helix angle per unit height (w)", 0.0, 1e4)
    helix_phase_rad: float = _f(-1.166393, "rad", "helix angle at height 0 (phi)", -math.pi, math.pi)
    helix_z_start_m: float = _f(0.005, "m", "height of the first sphere above the cylinder bottom", 0.0, 0.5)
    helix_z_end_m: float = _f(0.096639, "m", "height of the last sphere above the cylinder bottom", 0.0, 0.5)
    sphere_count: int = _f(50, "", "aluminium spheres on the helix", 3, 500)
    sphere_diameter_m: float = _f(0.002, "m", "aluminium sphere diameter", 1e-4, 0.02)
    mass_kg: float = _f(0.35, "kg", "holder mass with sample (payload)", 0.0, 3.0)


@dataclass(frozen=True)
class SampleConfig:
    kind: str = _f("brick", "", "sample shape on the mounting plate (brick: a box)", choices=("brick",))
    size_m: tuple[float, ...] = _f((0.031, 0.021, 0.031), "m", "sample box (x, y, height)", 0.001, 0.3, length=3)
    plate_height_m: float = _f(0.045, "m", "mounting plate top above the cylinder bottom", 0.0, 0.5)
    plate_thickness_m: float = _f(0.003, "m", "mounting plate thickness", 0.0005, 0.05)


@dataclass(frozen=True)
class RobotConfig:
    model: str = _f("panda", "", "arm model: official limits of the Panda (FER) or FR3", choices=("panda", "fr3"))
    home_deg: tuple[float, ...] = _f((0.0, -45.0, 0.0, -135.0, 0.0, 90.0, 45.0), "deg",
                                     "home (start) joint configuration J1..J7", -360.0, 360.0, length=7)


@dataclass(frozen=True)
class DriverConfig:
    arm: str = _f("sim", "", "arm driver by name (an entry point of group robotic_ct_hil.arm): sim (in-process "
                  "emulated box) or franka (pylibfranka)",
                  check=_arm_driver_problem)
    host: str = _f("127.0.0.1", "", "controller box address (franka driver)")
    realtime: str = _f("enforce", "", "franka driver: enforce (a real robot: needs a real-time kernel) or ignore "
                       "(the emulator on a normal kernel)", choices=("enforce", "ignore"))


@dataclass(frozen=True)
class SimConfig:
    gui: bool = _f(False, "", "open the pybullet GUI instead of DIRECT")
    realtime: bool = _f(False, "", "pace the simulated clock to wall time (to watch the GUI); default: as fast as "
                        "the CPU allows")
    # the simulated arm's inaccuracy: where the sample truly is differs from what the joint
    # sensors report (they report the nominal kinematics of the commanded joints)
    joint_offset_std_rad: float = _f(7e-4, "rad", "std of the seeded constant joint angle offsets (encoder zero "
                                     "errors) of the simulated arm", 0.0, 0.05)
    link_length_std_m: float = _f(2e-4, "m", "std of the seeded errors of each joint origin's translation "
                                  "(link lengths) of the simulated arm", 0.0, 0.01)
    joint_compliance_rad_per_nm: tuple[float, ...] = _f(
        (2e-5, 3e-5, 2e-5, 3e-5, 1e-4, 1e-4, 1e-4), "rad/Nm",
        "joint compliance J1..J7 of the simulated arm: each joint sags by this times its gravity torque "
        "(a deflection that depends on the pose)", 0.0, 0.01, length=7)
    mount_rotation_std_rad: float = _f(4e-3, "rad", "std of the seeded rotation error of the holder's seat in "
                                       "the gripper (about a random axis through the flange)", 0.0, 0.1)
    mount_translation_std_m: float = _f(3e-4, "m", "std (per axis) of the seeded translation error of the "
                                        "holder's seat in the gripper", 0.0, 0.01)


@dataclass(frozen=True)
class BoxConfig:
    self_collision_check: bool = _f(True, "", "check self-collision on the box's internal model")
    contact_check: bool = _f(True, "", "estimate external torques from lab contacts and raise reflexes")
    self_collision_margin_m: float = _f(0.01, "m",
        "safety distance added to every radius of the box's self-collision model (Franka's published link "
        "volumes and the holder's capsules): two volumes closer than twice this trip the box", 0.0, 0.2)
    self_collision_lookahead_s: float = _f(0.005, "s",
        "horizon of the constant-acceleration extrapolation the self-collision check looks at", 0.0, 0.1)
    limit_tolerance: float = _f(1e-6, "", "relative tolerance on velocity/acceleration/jerk limits", 0.0, 0.1)
    start_pose_tolerance_rad: float = _f(1e-4, "rad",
        "largest allowed difference between the first command and the measured position", 0.0, 0.1)
    bridge_cycles: int = _f(20, "cycles",
        "ASSUMPTION: consecutive missing commands bridged by constant-acceleration extrapolation "
        "before communication_constraints_violation", 0, 1000)
    min_success_rate: float = _f(0.0, "",
        "ASSUMPTION: reflex when control_command_success_rate over 100 cycles falls below this", 0.0, 1.0)
    contact_stiffness_n_per_m: float = _f(1e6, "N/m",
        "contact stiffness of the lab's bodies: force per m of penetration (rigid next to the arm, whose "
        "own stiffness under the joint impedance is 1e4 to 1e5 N/m at the flange)", 1.0, 1e8)
    torque_noise_nm: float = _f(0.0, "Nm", "std of the noise on the external torque estimate", 0.0, 10.0)
    joint_stiffness_nm_per_rad: tuple[float, ...] = _f(
        (3000, 3000, 3000, 2500, 2500, 2000, 2000), "Nm/rad",
        "joint impedance stiffness K_theta J1..J7 until a client sets its own (setJointImpedance): how far "
        "the arm yields to a contact", 0.0, 1e5, True, length=7)
    lower_torque_nm: tuple[float, ...] = _f((20, 20, 18, 18, 16, 14, 12), "Nm",
                                            "contact-flag torque thresholds J1..J7", 0.0, 1000.0, True, length=7)
    upper_torque_nm: tuple[float, ...] = _f((20, 20, 18, 18, 16, 14, 12), "Nm",
                                            "reflex torque thresholds J1..J7", 0.0, 1000.0, True, length=7)
    lower_force: tuple[float, ...] = _f((20, 20, 20, 25, 25, 25), "N, Nm",
                                        "contact-flag Cartesian thresholds (x y z rx ry rz)", 0.0, 1e4, True, length=6)
    upper_force: tuple[float, ...] = _f((20, 20, 20, 25, 25, 25), "N, Nm",
                                        "reflex Cartesian thresholds (x y z rx ry rz)", 0.0, 1e4, True, length=6)
    recovery_max_offset_rad: float = _f(0.01, "rad",
        "largest joint displacement automatic error recovery makes", 0.0, 0.2)
    recovery_duration_s: float = _f(0.5, "s", "duration of the recovery motion", 0.01, 10.0)
    log_tail_cycles: int = _f(50, "cycles", "cycles of state attached to a motion error", 1, 10000)


@dataclass(frozen=True)
class FaultConfig:
    """One scheduled fault. Trigger: ``at_s`` (box time) or ``motion`` + ``after_s``."""

    kind: str = _f("reflex", "", "reflex, lost_commands, joint_offset, external_force, user_stop or obstacle "
                   "(an object entering the lab)",
                   choices=("reflex", "lost_commands", "joint_offset", "external_force", "user_stop", "obstacle"))
    at_s: float = _f(-1.0, "s", "box time of the fault (-1: use motion/after_s)", -1.0, 1e7)
    motion: int = _f(-1, "", "0-based index of the motion the fault happens in (-1: use at_s)", -1, 10**7)
    after_s: float = _f(0.0, "s", "time into that motion: the fault hits the command due then", 0.0, 1e5)
    reflex: str = _f("cartesian_reflex", "", "reflex kind: an error flag name (kind=reflex)",
                     check=_reflex_problem)
    cycles: int = _f(0, "cycles", "commands lost (kind=lost_commands)", 0, 10**6)
    joint: int = _f(1, "", "joint 1..7 (kind=joint_offset)", 1, 7)
    offset_rad: float = _f(0.0, "rad", "joint offset added to the measured position (kind=joint_offset)",
                           -0.5, 0.5)
    link: int = _f(7, "", "link 1..7 the force acts on (kind=external_force)", 1, 7)
    force_n: tuple[float, ...] = _f((0.0, 0.0, 0.0), "N", "force in the lab frame (kind=external_force)",
                                    -1e4, 1e4, length=3)
    duration_s: float = _f(0.1, "s", "how long the force, user stop or obstacle lasts (obstacle: 0 = stays)",
                           0.0, 1e5)
    shape: str = _f("box", "", "obstacle shape: box, or rod (a cylinder along lab z)", choices=("box", "rod"))
    size_m: tuple[float, ...] = _f((0.08, 0.08, 0.08), "m",
                                   "obstacle size: box (x, y, z); rod (diameter, length, unused)", 0.001, 5.0, length=3)
    position_m: tuple[float, ...] = _f((0.0, 0.0, 0.0), "m", "obstacle centre when it appears (lab frame)",
                                       -20.0, 20.0, length=3)
    velocity_m_s: tuple[float, ...] = _f((0.0, 0.0, 0.0), "m/s", "obstacle velocity after it appears (lab frame)",
                                         -10.0, 10.0, length=3)
    move_s: float = _f(0.0, "s", "how long the obstacle moves, then it stays (0: as long as it exists)", 0.0, 1e5)


@dataclass(frozen=True)
class DemoConfig:
    waypoints_deg: tuple[tuple[float, ...], ...] = _f(
        ((10.0, -30.0, 10.0, -120.0, 5.0, 95.0, 60.0),
         (30.0, -20.0, 20.0, -110.0, -10.0, 100.0, 20.0),
         (0.0, 10.0, 0.0, -100.0, 0.0, 115.0, 45.0),
         (-30.0, -10.0, -20.0, -125.0, 15.0, 110.0, 90.0),
         (-10.0, -40.0, 0.0, -140.0, 0.0, 100.0, 10.0),
         (0.0, -45.0, 0.0, -135.0, 0.0, 90.0, 45.0)),
        "deg", "joint way-points of the demo motion (one straight segment each)", -360.0, 360.0, length=7)
    exposure_s: float = _f(1.0, "s", "still time at each way-point (skipped by the sim clock)", 0.0, 60.0)


@dataclass(frozen=True)
class TrajectoryConfig:
    kind: str = _f("spherical", "", "way-point set: spherical (HEALPix), circular, or selected (views chosen from "
                   "the reachable HEALPix way-points by [selection], docs/view-selection.md)",
                   choices=("spherical", "circular", "selected"))
    n_side: int = _f(10, "", "HEALPix resolution; N_pix = 12 n_side^2 way-points (spherical)", 1, 64)
    count: int = _f(0, "", "spherical: use this many way-points, an even subset of the finest grid with at "
                    "least as many pixels (0: all 12 n_side^2)", 0, 50000)
    circular_count: int = _f(900, "", "way-points on the circle (circular)", 2, 100000)
    select_count: int = _f(0, "", "selected: the number of views K to choose (0: as many as select_target "
                           "needs)", 0, 50000)
    select_target: float = _f(0.0, "", "selected: choose views until the completeness reaches this fraction of "
                              "what every reachable candidate gives together (0: use select_count)", 0.0, 1.0)
    order: str = _f("optimised", "", "visiting order: healpix (ring order, as the paper) or optimised "
                    "(shorter total motion time)", choices=("healpix", "optimised"))


@dataclass(frozen=True)
class PlanningConfig:
    scene: str = _f("full", "", "planning scene: full (table, housings, walls, beam box), table_only (the "
                    "paper's wide-hutch variant: only the table and the beam), table_only_no_beam (only the table)",
                    choices=("full", "table_only", "table_only_no_beam"))
    beam_size_m: tuple[float, ...] = _f((0.10, 0.10), "m",
        "cross-section (y, z) of the beam box from source to detector that no arm link may enter (default: the "
        "sample's bounding sphere, 49 mm, with 25 mm to spare on each side, so no link hides the sample)", 0.0, 1.0, length=2)
    link_padding_m: float = _f(0.01, "m", "safety distance of the arm from lab obstacles and the beam in planning: "
                               "the smallest signed distance a link (hull) or the holder may keep from them", 0.0, 0.2)
    self_collision_padding_m: float = _f(0.01, "m",
        "self-collision safety distance in planning: with hulls the smallest distance between two parts of "
        "the arm (links, holder); with capsules the padding of each capsule (so 2x apart). The box checks "
        "Franka's published volumes instead, see box.self_collision_margin_m", 0.0, 0.2)
    link_geometry: str = _f("hulls", "", "shape of the arm's links in planning: hulls (the convex hulls of their "
                            "meshes and the holder's primitives, exact; capsules as the broad phase) or capsules "
                            "(around the meshes, coarse, the model before issue 12)", choices=("capsules", "hulls"))
    box_model_check: bool = _f(False, "", "also keep every planned configuration clear on the controller box's own "
                               "self-collision model (Franka's published volumes and the holder), which the box checks "
                               "and the planner's geometry does not match: avoids its reflexes at a cost in coverage")
    box_model_distance_m: float = _f(0.015, "m", "added to every radius of the box's model when box_model_check is "
                                     "on (the box's own 10 mm plus 5 mm for the command extrapolation it looks at)",
                                     0.0, 0.2)
    ik_search: str = _f("complete", "", "IK of each way-point: complete (closed-form IK with every branch on a "
                        "grid of rolls about the beam and q7: candidates from the candidate grid, and a way-point "
                        "without any is searched again on the finer completeness grid before it is called "
                        "unreachable) or seeded (damped least squares from seeds at planning.ik_rolls rolls: not "
                        "exhaustive)", choices=("complete", "seeded"))
    ik_roll_step_deg: float = _f(10.0, "deg", "roll step of the completeness grid (ik_search = complete): "
                                 "unreachable means no valid configuration on it", 0.5, 360.0)
    ik_q7_step_deg: float = _f(3.0, "deg", "q7 step of the completeness grid (ik_search = complete)", 0.25, 360.0)
    ik_candidate_roll_step_deg: float = _f(20.0, "deg", "roll step of the candidate grid (ik_search = complete): "
                                           "its valid configurations are counted and the candidates chosen "
                                           "from them", 0.5, 360.0)
    ik_candidate_q7_step_deg: float = _f(10.0, "deg", "q7 step of the candidate grid (ik_search = complete)",
                                         0.25, 360.0)
    ik_rolls: int = _f(12, "", "rolls about the beam axis tried per way-point (ik_search = seeded)", 1, 360)
    ik_candidates: int = _f(6, "", "diverse valid IK solutions kept per way-point", 1, 64)
    check_step_rad: float = _f(0.01, "rad", "joint-space step at which straight segments are collision-checked",
                               1e-4, 0.2)
    verify_step_rad: float = _f(0.005, "rad", "step of the exact re-verification of every final path",
                                1e-4, 0.2)
    rrt_iterations: int = _f(1000, "", "OMPL RRTConnect budget per attempt, in iterations (machine-independent: "
                             "the plan does not depend on the machine's speed)", 1, 10_000_000)
    rrt_time_s: float = _f(5.0, "s", "wall-clock safety net of one RRTConnect attempt (normally the iteration "
                           "budget ends it first)", 0.01, 600.0)
    workers: int = _f(2, "", "planning processes", 1, 64)
    cache_dir: str = _f(".hil_cache", "", "directory of cached plans (relative to the working directory)")


_PVC_TILT_RAD = math.radians(15.0)  # the default phantom's absorber plate (sim/phantom.py)


@dataclass(frozen=True)
class SelectionConfig:
    """How ``trajectory.kind = "selected"`` scores and chooses views (docs/view-selection.md).
    Positions in the sample frame (``sample_centre`` of drivers.robot_model.holder_frames), m."""

    method: str = _f("completeness", "", "completeness (greedy on the Tuy/Radon completeness score) or even (an "
                     "even subset of the reachable candidates, the baseline)", choices=("completeness", "even"))
    region_lo_m: tuple[float, ...] = _f((-0.0175, -0.0175, -0.019), "m", "low corner of the region whose "
                                        "completeness is scored (default: the sample, its absorber plate, screw "
                                        "heads and the top of the mounting plate)", -0.5, 0.5, length=3)
    region_hi_m: tuple[float, ...] = _f((0.0175, 0.0235, 0.0165), "m", "high corner of the scored region",
                                        -0.5, 0.5, length=3)
    region_points: int = _f(7, "", "points per axis of the region's grid (the voxels scored)", 1, 64)
    plane_n_side: int = _f(8, "", "planes through each point: the 6 n^2 HEALPix normals of a hemisphere, turned "
                           "by a fixed rotation per point", 1, 64)
    resolution_m: float = _f(0.0004, "m", "the resolution the views must support: a plane counts as measured "
                             "when a source lies within atan(resolution / (2 x region diagonal)) of it, seen "
                             "from the point", 1e-6, 0.1, lo_open=True)
    redundancy: int = _f(1, "", "sources a plane needs to count fully (a plane with c < r scores c / r)", 1, 100)
    face_normals: tuple[tuple[float, ...], ...] = _f(
        ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0),
         (0.0, math.cos(_PVC_TILT_RAD), math.sin(_PVC_TILT_RAD))), "",
        "task weight: normals of the sample's faces of interest (default: the brick's and mounting plate's "
        "faces, the absorber plate)", -1.0, 1.0, length=3)
    face_weight: float = _f(0.0, "", "task weight: planes within face_angle_deg of a face normal count 1 + this "
                            "(0: every plane alike)", 0.0, 1000.0)
    face_angle_deg: float = _f(5.0, "deg", "task weight: how close a plane's normal must be to a face normal",
                               0.0, 90.0)


@dataclass(frozen=True)
class RunConfig:
    output_dir: str = _f("runs", "", "parent directory of run directories")
    exposure_s: float = _f(1.0, "s", "exposure at each way-point (the sim clock skips it)", 0.0, 600.0)
    max_recoveries: int = _f(50, "", "reflex recoveries allowed in one run before it aborts", 0, 100000)
    user_stop_wait_s: float = _f(60.0, "s", "how long a run waits for a pressed user stop to be released before "
                                 "it stops (resumable)", 0.0, 86400.0)
    on_detector_error: str = _f("stop", "", "a failed exposure (trigger failed or timed out, no image): stop the run "
                                "(resumable; the way-point is exposed again) or continue (the way-point is failed)",
                                choices=("stop", "continue"))


@dataclass(frozen=True)
class CamerasConfig:
    backend: str = _f("none", "", "depth cameras by name (an entry point of group robotic_ct_hil.depth_camera): "
                      "sim (rendered from the pybullet lab), realsense (pyrealsense2), or none",
                      check=_camera_backend_problem)
    positions_m: tuple[tuple[float, ...], ...] = _f(((0.9, -0.95, 0.7), (-1.0, -0.95, 0.7)), "m",
        "camera positions in the lab frame, one row per camera", -20.0, 20.0, length=3)
    look_at_m: tuple[tuple[float, ...], ...] = _f(((0.0, -0.45, 0.0), (0.0, -0.45, 0.0)), "m",
        "point each camera looks at (lab frame), one row per camera", -20.0, 20.0, length=3)
    width_px: int = _f(212, "px", "depth image width the monitor gets (the D435 mode's width / decimation)",
                       16, 1280)
    height_px: int = _f(120, "px", "depth image height the monitor gets (the D435 mode's height / decimation)",
                        16, 720)
    decimation: int = _f(2, "", "realsense: the SDK's decimation filter magnitude; the device streams "
                         "width x decimation by height x decimation (default: the D435's 424 x 240 mode, "
                         "decimated to 212 x 120)", 1, 8)
    hfov_deg: float = _f(87.0, "deg", "horizontal field of view (D435 depth: 87 deg)", 10.0, 170.0)
    vfov_deg: float = _f(58.0, "deg", "vertical field of view (D435 depth: 58 deg)", 10.0, 170.0)
    fps: float = _f(30.0, "1/s", "frame rate the monitor works at (the D435 delivers up to 90)", 1.0, 300.0)
    min_range_m: float = _f(0.28, "m", "closer than this a pixel is invalid (D435 min-Z at full resolution)",
                            0.0, 5.0)
    max_range_m: float = _f(4.0, "m", "farther than this a pixel is invalid", 0.1, 20.0)
    noise_per_m2: float = _f(0.002, "1/m", "depth noise std = noise_per_m2 * z^2 (D435 RMS error, about 2 % at "
                             "2 m for a subpixel of 0.08)", 0.0, 1.0)
    dropout: float = _f(0.01, "", "fraction of pixels randomly invalid (0)", 0.0, 0.9)
    serials: tuple[str, ...] = field(default=(), metadata={
        "unit": "", "doc": "realsense backend: device serial numbers, one per camera (empty: the first found)"})


@dataclass(frozen=True)
class MonitorConfig:
    enabled: bool = _f(True, "", "run the point-cloud collision monitor alongside execution when cameras exist")
    safety_distance_m: float = _f(0.05, "m", "stop when an unexpected point is closer than this to a link", 0.0, 1.0)
    horizon_s: float = _f(0.3, "s", "look-ahead along the remaining timed trajectory", 0.0, 5.0)
    self_filter_offset_m: float = _f(0.015, "m", "self-filter padding added to every link capsule radius "
                                     "(with the scale: a band of 1.7 to 2.6 cm, below the 3 cm an object must be seen at)",
                                     0.0, 0.5)
    self_filter_scale: float = _f(1.1, "", "self-filter scale of every link capsule radius", 1.0, 3.0)
    static_margin_m: float = _f(0.03, "m", "points this close to a known lab object are the lab, not intruders",
                                0.0, 0.5)
    voxel_m: float = _f(0.01, "m", "voxel size of the downsampled cloud", 0.001, 0.2)
    min_cluster_points: int = _f(3, "", "flagged points needed near each other (noise rejection)", 1, 1000)
    max_frame_age_s: float = _f(0.15, "s", "a frame older than this (camera stalled) stops the arm", 0.001, 10.0)
    workspace_min_m: tuple[float, ...] = _f((-1.0, -1.2, -0.45), "m", "crop box lower corner (lab frame)",
                                            -20.0, 20.0, length=3)
    workspace_max_m: tuple[float, ...] = _f((1.0, 0.6, 1.2), "m", "crop box upper corner (lab frame)",
                                            -20.0, 20.0, length=3)
    clear_wait_s: float = _f(2.0, "s", "after a stop: how long the workspace must stay clear before resuming",
                             0.0, 3600.0)
    on_stop: str = _f("resume", "", "after a stop: resume at the current way-point once clear, or abort the run",
                      choices=("resume", "abort"))
    max_wait_s: float = _f(60.0, "s", "after a stop: give up (abort) if the workspace is not clear by then",
                           0.0, 86400.0)
    debug_dir: str = _f("", "", "write the filtered cloud (PLY) and an image of the flagged points for every stop "
                        "here (empty: the run directory's monitor/ when a run, else nothing)")


@dataclass(frozen=True)
class EmulatorConfig:
    host: str = _f("127.0.0.1", "", "FCI emulator: address to bind (loopback by default; libfranka always uses TCP "
                   "port 1337, so a second emulator on one machine takes another 127.0.0.N)")
    port: int = _f(1337, "", "FCI emulator: TCP command port (the client always connects to 1337)", 1, 65535)
    fault_port: int = _f(1338, "", "FCI emulator: UDP fault-injection side channel on loopback (0: any free port, "
                         "-1: off)", -1, 65535)
    command_window_s: float = _f(0.0009, "s", "FCI emulator ASSUMPTION: how long after a state the client's answer "
                                 "counts for the next tick (a tick waits for a late command up to then)",
                                 0.0, 0.01)
    max_command_lag: int = _f(0, "ticks", "FCI emulator ASSUMPTION: an answer to a state this many ids older than "
                              "the latest still counts as received", 0, 100)
    busy_grace_s: float = _f(1.0, "s", "FCI emulator: how long a second client waits for the first to leave "
                             "before it is refused", 0.0, 60.0)
    lab: bool = _f(True, "", "FCI emulator: run the pybullet lab (contact reflexes, obstacle faults)")
    realtime: bool = _f(True, "", "FCI emulator: run the 1 kHz loop in SCHED_FIFO on a pinned core where the "
                        "process may (root or CAP_SYS_NICE; the log says when it may not)")
    rt_priority: int = _f(80, "", "FCI emulator: SCHED_FIFO priority of the loop (libfranka's own control "
                          "thread asks for the maximum, 99)", 1, 99)
    cpu: int = _f(-1, "", "FCI emulator: the core the loop is pinned to (-1: the last core it may use)", -1, 1023)


@dataclass(frozen=True)
class DetectorConfig:
    backend: str = _f("sim", "", "X-ray detector by name (an entry point of group robotic_ct_hil.detector): sim "
                      "(simulated flat panel at the true holder pose), ophyd (the lab's ophyd device, "
                      "detector.ophyd_device) or none (no images)",
                      check=_detector_backend_problem)
    binning: int = _f(4, "", "n x n binning of the panel (4: 2880 -> 720 px)", 1, 16)
    photons: float = _f(20000.0, "counts", "sim: expected unattenuated counts per binned pixel (Poisson noise)",
                        1.0, 1e7)
    gain_amplitude: float = _f(0.02, "", "sim: flat-field gain map range 1 +- this (smooth, seeded)", 0.0, 0.5)
    noise: bool = _f(True, "", "sim: Poisson noise on (false: expected counts, rounded)")
    spectrum: str = _f("mono", "", "sim: mono (one effective energy, no beam hardening) or poly (a tungsten tube "
                       "spectrum from SpekPy and attenuation from xraydb per energy bin: beam hardening)",
                       choices=("mono", "poly"))
    kvp: float = _f(45.0, "kV", "sim, poly: tube voltage (the paper: 45 kV)", 10.0, 300.0)
    filter_al_mm: float = _f(1.0, "mm", "sim, poly: aluminium filtration added to the tube's 1 mm beryllium window",
                             0.0, 50.0)
    energy_bin_kev: float = _f(2.0, "keV", "sim, poly: width of the spectrum's energy bins", 0.1, 20.0)
    ophyd_device: str = _f("", "", "ophyd: the lab's detector as 'package.module:name', an ophyd device or a class "
                           "or factory that builds one (drivers/ophyd_detector.py)")
    ophyd_prefix: str = _f("", "", "ophyd: the first argument when ophyd_device is a class or factory (an EPICS "
                           "PV prefix, e.g. 'XRAY:'); empty: called with name only")
    ophyd_image_key: str = _f("", "", "ophyd: the reading that holds the image (empty: the first 2-D one)")
    ophyd_exposure: str = _f("", "", "ophyd: dotted attribute of the device's exposure-time signal, set to "
                             "run.exposure_s in s before a trigger (e.g. cam.acquire_time; empty: not set)")
    ophyd_timeout_s: float = _f(10.0, "s", "ophyd: how long a trigger may take before it is a detector error",
                                0.0, 3600.0, lo_open=True)
    flats: int = _f(10, "", "flat-field images (nothing in the beam) taken at the start of imaging, "
                    "projections/flat_NNN.tif; the reconstruction divides by their mean (0: none, it then assumes "
                    "detector.photons with gain 1)", 0, 1000)


@dataclass(frozen=True)
class CalibrationConfig:
    enabled: bool = _f(True, "", "calibrate every exposure from the helix (needs a detector)")
    workers: int = _f(2, "", "calibration worker processes beside the arm (0: calibrate in the main process)",
                      0, 64)
    min_contrast: float = _f(0.15, "", "smallest top-hat attenuation ln(I0/I) of a circle candidate (an "
                             "aluminium sphere gives about 0.5)", 0.0, 10.0, lo_open=True)
    search_margin_px: float = _f(25.0, "px", "segmentation window: the reported helix's bounding box padded "
                                 "by this, binned px", 0.0, 10000.0)
    max_candidates: int = _f(400, "", "most circle candidates kept per image (the strongest)", 1, 100000)
    reject_false_positives: bool = _f(True, "", "drop candidates farther than match_threshold_px from every "
                                      "sphere projected with the reported pose (the paper's rule)")
    match_threshold_px: float = _f(10.0, "px", "false-positive gate around each projected sphere, binned px",
                                   0.0, 1000.0, lo_open=True)
    gates_px: tuple[float, ...] = _f((4.0, 2.0, 1.0), "px", "shrinking re-matching gates after each refit, "
                                     "binned px", 0.0, 1000.0, lo_open=True)
    min_separation_px: float = _f(6.5, "px", "spheres whose projection lies closer than this to another "
                                  "sphere's are not used (overlapping shadows bias the centres), binned px",
                                  0.0, 1000.0)
    robust_scale_px: float = _f(0.5, "px", "soft-L1 loss scale of the pose fit, binned px", 0.0, 100.0,
                                lo_open=True)
    min_spheres: int = _f(12, "", "fewest matched spheres for a successful calibration", 4, 1000)
    max_rms_px: float = _f(0.5, "px", "largest RMS residual of a successful calibration, binned px", 0.0, 100.0,
                           lo_open=True)
    max_predicted_px: float = _f(0.1, "px", "largest predicted reprojection error of the sample volume (the "
                                 "fit's covariance) of a successful calibration, binned px", 0.0, 100.0,
                                 lo_open=True)
    max_correction_m: float = _f(0.01, "m", "largest plausible translation correction of the reported pose",
                                 0.0, 1.0, lo_open=True)
    max_correction_rad: float = _f(0.05, "rad", "largest plausible rotation correction of the reported pose",
                                   0.0, 3.2, lo_open=True)


@dataclass(frozen=True)
class ReconstructionConfig:
    """``hil reconstruct``: lengths in mm here, as in the reconstruction tools (RTK)."""

    method: str = _f("auto", "", "fdk (filtered back-projection, a circular orbit about the sample axis), cg "
                     "(conjugate gradient, Tikhonov-regularised weighted least squares, any trajectory) or auto "
                     "(fdk for a circular trajectory, cg otherwise)", choices=("auto", "fdk", "cg"))
    size: int = _f(128, "voxels", "voxels along each axis of the cubic volume (centred on the sample centre)",
                   8, 1024)
    spacing_mm: float = _f(0.4, "mm", "voxel size", 0.001, 100.0, lo_open=True)
    iterations: int = _f(30, "", "cg: iterations (the paper: 30)", 1, 10000)
    regularisation: float = _f(0.01, "", "cg: Tikhonov weight relative to the data term's scale (views x voxel^4 / "
                               "pixel at the isocentre^2, about twice the diagonal of the normal matrix; 0: none)",
                               0.0, 1e6)
    binning: int = _f(0, "", "n x n binning of the line integrals before reconstruction (0: auto, the largest n "
                      "whose pixel at the isocentre is at most the voxel size)", 0, 64)
    outer_size: int = _f(48, "voxels", "cg: voxels along the longest side of a coarse first pass over the whole "
                         "holder (its cylinder's box); what it finds outside the volume is forward-projected and "
                         "subtracted, so material outside the volume does not leak into it (0: off)", 0, 1024)
    hann_cut: float = _f(0.8, "", "fdk: cut frequency of the Hann window of the ramp filter, fraction of Nyquist "
                         "(0: no window)", 0.0, 1.0)
    threads: int = _f(0, "", "threads RTK uses (0: every CPU)", 0, 1024)
    geometry: str = _f("calibrated", "", "per-view geometry: calibrated (from the helix, geometry/rtk_geometry.xml) "
                       "or reported (the joint sensors' poses in the journal, uncalibrated)",
                       choices=("calibrated", "reported"))


@dataclass(frozen=True)
class Payload:
    """What the arm carries past its flange: the holder (gripper part, POM cylinder with the
    calibration helix) and the sample on its mounting plate. The components that model the
    arm's geometry or load (the box, the lab, the planning scene, the monitor's self filter,
    the detector) take this, not the two sections separately."""
    holder: HolderConfig = field(default_factory=HolderConfig)
    sample: SampleConfig = field(default_factory=SampleConfig)


@dataclass(frozen=True)
class Scenario:
    name: str = _f("default", "", "scenario name")
    seed: int = _f(0, "", "seed of every random process of the run", 0, 2**63 - 1)
    speed_factor: float = _f(0.5, "", "fraction of the velocity, acceleration and jerk limits used",
                             0.0, 1.0, lo_open=True)
    lab: LabConfig = field(default_factory=LabConfig)
    holder: HolderConfig = field(default_factory=HolderConfig)
    sample: SampleConfig = field(default_factory=SampleConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    driver: DriverConfig = field(default_factory=DriverConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    box: BoxConfig = field(default_factory=BoxConfig)
    faults: tuple[FaultConfig, ...] = field(default=(), metadata={
        "unit": "", "doc": "fault schedule: a list of [[faults]] tables (see the faults.* keys)"})
    demo: DemoConfig = field(default_factory=DemoConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    planning: PlanningConfig = field(default_factory=PlanningConfig)
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    run: RunConfig = field(default_factory=RunConfig)
    cameras: CamerasConfig = field(default_factory=CamerasConfig)
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    emulator: EmulatorConfig = field(default_factory=EmulatorConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    reconstruction: ReconstructionConfig = field(default_factory=ReconstructionConfig)

    @property
    def payload(self) -> Payload:
        """The holder and the sample together (``holder``, ``sample``)."""
        return Payload(self.holder, self.sample)

#: The arm drivers this project registers itself (``drivers.registry`` finds every installed one).
ARM_DRIVERS = ("sim", "franka")
