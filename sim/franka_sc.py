"""The box's self-collision model: Franka's published self-collision volumes of the Panda.

The real controller box checks its own model of the arm, not the planner's. The closest
public description of that model is franka_description's self-collision geometry: the
``<link>_sc`` links that its xacro generates with ``with_sc`` (``--with-sc``), one or two
capsules per link, each radius grown by a ``safety_distance`` (franka_description's default
0). The package says these volumes approximate the real robot's internal self-collision
model. The values (``drivers.franka_volumes``) are the table in ../shared/docs/PANDA_FACTS.md,
section "Franka's published self-collision volumes"; they are NOT the planner's capsules
(``drivers.robot_model.LINK_CAPSULES``, which enclose pybullet_data's visual meshes and are
larger almost everywhere). The planner checks them only when asked to
(``planning.box_model_check``).

The holder (link 8, on the flange frame) replaces Franka's hand: it is checked as
``drivers.robot_model.holder_capsules``, which bound its primitives exactly (the gripper
part is a capsule of the gripper cylinder's own radius on its axis; the POM cylinder's
capsule touches the cylinder's rim circles; the config validation keeps the helix spheres,
the mounting plate and the sample inside that cylinder, so inside the capsule). Every
radius, Franka's and the holder's, grows by the box's safety distance
``box.self_collision_margin_m``, like franka_description's ``safety_distance``: two volumes
trip the box when their bare surfaces come closer than twice that distance.

Pairs the box checks (``BOX_SELF_COLLISION_PAIRS``, links a < b, 8 = holder): every pair at
least two links apart in the chain, except link 1 against link 3:

* adjacent links (and the holder with link 7, which carries it rigidly) are never checked:
  their volumes overlap at the joint by construction;
* link 1 / link 3 is left out because Franka's own volumes overlap there at ordinary valid
  configurations: link 3's capsule starts 96 mm from the shoulder along the upper arm with a
  60 mm radius, and link 1's ends in a 60 mm sphere 50 mm below the shoulder, so from
  |q2| = 73.8 deg on they intersect (by 11.8 mm at q2 = +-90 deg, 20.6 mm at the limit; in
  27 % of random configurations). The distance depends on q2 alone (joint 3 turns link 3's
  capsule about its own axis). The real arm reaches those postures freely, so the real box
  cannot be checking that pair; the shoulder's construction keeps the parts apart. The
  planner's model leaves it out as well;
* every other pair two or more apart is clear at home and is checked, including three the
  planner's model leaves out (its capsules overlap there by construction): link 3 / link 5
  (the folded elbow: Franka's volumes stay at least 12.8 mm apart inside the joint limits,
  so a fully folded elbow comes within twice the default safety distance), link 5 / link 7
  (the wrist folded back onto the forearm with q6 near either limit: at least 0.8 mm apart;
  the planner's bare capsules of these links overlap in 62 % of uniformly random
  configurations, which is why the planner cannot check them, while the issue measured the
  meshes about 20 mm apart) and
  the holder / link 6 (only joint 7 lies between them: 73.5 mm for the straight holder at
  every configuration, at least 73.2 mm for the old 70 / 70 mm curved one). Pairs whose volumes cannot come
  near inside the limits (link 0 / link 2, 2 / 4, 4 / 6, ...) cost one exact check when a
  motion starts and then hardly any: the conservative advancement of ``sim.self_collision``
  skips them. (Minima over 20000 random configurations refined by local search, bare
  volumes.)

Lengths in m, angles in rad, every volume in its link's own frame.
"""

from __future__ import annotations


import numpy as np

from drivers.franka_volumes import BOX_SELF_COLLISION_PAIRS, franka_sc_segments
from drivers.robot_model import holder_capsules
from sim.self_collision import HOLDER_LINK, Capsule, SelfCollisionModel


def franka_sc_capsules(safety_distance_m: float) -> tuple[Capsule, ...]:
    """Franka's volumes as capsules in the link frames (link 7's 45 deg turn applied), each
    radius plus ``safety_distance_m`` (m)."""
    return tuple(Capsule(link, p0, p1, r, name) for link, p0, p1, r, name in franka_sc_segments(safety_distance_m))


def box_capsules(holder, sample, safety_distance_m: float) -> tuple[Capsule, ...]:
    """Everything the box checks: Franka's volumes and the holder's capsules (link 8, on the
    flange frame), every radius plus ``safety_distance_m`` (m)."""
    names = (["holder gripper"] if holder.gripper == "straight" else ["holder gripper leg 1", "holder gripper leg 2"])
    names.append("holder cylinder")
    hold = tuple(Capsule(HOLDER_LINK, np.array(p0, dtype=float), np.array(p1, dtype=float), r + safety_distance_m,
                         name) for (p0, p1, r), name in zip(holder_capsules(holder, sample), names, strict=True))
    return franka_sc_capsules(safety_distance_m) + hold


def box_self_collision_model(holder, sample, safety_distance_m: float) -> SelfCollisionModel:
    """The box's model: ``box_capsules`` on ``BOX_SELF_COLLISION_PAIRS``."""
    return SelfCollisionModel(box_capsules(holder, sample, safety_distance_m), BOX_SELF_COLLISION_PAIRS,
                              margin_m=safety_distance_m)
