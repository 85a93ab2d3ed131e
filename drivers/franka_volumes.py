"""Franka's published self-collision volumes of the Panda (franka_description's ``<link>_sc``
capsules, generated with ``with_sc``): the closest public description of the model the real
controller box checks. Facts from ../shared/docs/PANDA_FACTS.md ("Franka's published
self-collision volumes"). The emulated box (``sim.franka_sc``) checks them; the planner may
plan against them too (``planning.box_model_check``). Lengths in m, every volume in its
link's own frame (the frames of ``drivers.robot_model.forward_kinematics``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ScVolume:
    """One of Franka's self-collision capsules: ``centre`` (m) in the ``_sc`` frame of link
    ``link``, ``axis`` "x" or "z" of that frame, ``radius`` (m, without the safety distance)
    and ``length`` (m, the distance between the centres of the two end spheres)."""

    link: int
    centre: tuple[float, float, float]
    axis: str
    radius: float
    length: float


#: franka_description's ``<link>_sc`` capsules of the Panda (PANDA_FACTS.md, "Franka's
#: published self-collision volumes"), in the order of that table.
FRANKA_SC_VOLUMES: tuple[ScVolume, ...] = (
    ScVolume(0, (-0.075, 0.0, 0.06), "x", 0.06, 0.03),
    ScVolume(1, (0.0, 0.0, -0.1915), "z", 0.06, 0.283),
    ScVolume(2, (0.0, 0.0, 0.0), "z", 0.06, 0.12),
    ScVolume(3, (0.0, 0.0, -0.145), "z", 0.06, 0.15),
    ScVolume(4, (0.0, 0.0, 0.0), "z", 0.06, 0.12),
    ScVolume(5, (0.0, 0.0, -0.26), "z", 0.06, 0.10),
    ScVolume(5, (0.0, 0.08, -0.13), "z", 0.025, 0.14),
    ScVolume(6, (0.0, 0.0, -0.03), "z", 0.05, 0.08),
    ScVolume(7, (0.0, 0.0, 0.01), "z", 0.04, 0.14),
    ScVolume(7, (0.06, 0.0, 0.082), "x", 0.03, 0.01),
)

#: Rotation (rad, about z) of each link's ``_sc`` frame against the link frame: only
#: link 7's is turned, by +45 deg (``p_link = Rz(+45 deg) p_sc``).
SC_FRAME_YAW_RAD: dict[int, float] = {7: math.radians(45.0)}

#: Link pairs (a < b, 8 = holder) the box checks; see the module docstring for why.
BOX_SELF_COLLISION_PAIRS: tuple[tuple[int, int], ...] = tuple(
    (a, b) for a in range(9) for b in range(a + 2, 9) if (a, b) != (1, 3))

_AXES = {"x": np.array([1.0, 0.0, 0.0]), "z": np.array([0.0, 0.0, 1.0])}


def franka_sc_segments(safety_distance_m: float) -> tuple[tuple[int, np.ndarray, np.ndarray, float, str], ...]:
    """Franka's volumes as (link, p0, p1, radius, name): axis end points (m) in the link frame
    (link 7's 45 deg turn applied), radius plus ``safety_distance_m`` (m)."""
    out: list[tuple[int, np.ndarray, np.ndarray, float, str]] = []
    count: dict[int, int] = {}
    for v in FRANKA_SC_VOLUMES:
        yaw = SC_FRAME_YAW_RAD.get(v.link, 0.0)
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        half = 0.5 * v.length * _AXES[v.axis]
        centre = np.array(v.centre, dtype=float)
        k = count.get(v.link, 0)
        count[v.link] = k + 1
        out.append((v.link, rot @ (centre - half), rot @ (centre + half), v.radius + safety_distance_m,
                    f"link{v.link}_sc[{k}]"))
    return tuple(out)
