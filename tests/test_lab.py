"""The pybullet lab (sim.lab): the generated arm URDF, its kinematics against
drivers.robot_model, the holder geometry, the lab objects, distances and contacts."""

from __future__ import annotations

import dataclasses
import math
import os
import xml.etree.ElementTree as ET

import numpy as np
import pybullet
import pytest

from drivers.config import HolderConfig, RobotConfig, Scenario
from drivers.robot_model import (forward_kinematics, holder_frames, home_rad, limits_for,
                                 transform)
from sim.lab import Contact, Lab
from sim.lab_urdf import PANDA_URDF
from sim.backends import lab_for
from tests.labs import lab_base

STATIC = ("table", "source_housing", "detector_housing", "floor",
          "wall_x_minus", "wall_x_plus", "wall_y_minus", "wall_y_plus")




def _box_faces(lab: Lab, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(min corner, max corner) of an axis-aligned box obstacle from its shape data, m."""
    body = lab.obstacles[name]
    pos, orn = lab.client.getBasePositionAndOrientation(body)
    assert np.allclose(orn, (0, 0, 0, 1))
    (shape,) = lab.client.getCollisionShapeData(body, -1)
    assert shape[2] == pybullet.GEOM_BOX
    half = np.array(shape[3]) / 2  # pybullet reports full extents for boxes
    return np.array(pos) - half, np.array(pos) + half


# ---------------------------------------------------------------------------------------
# the URDF

@pytest.mark.parametrize("model", ["panda", "fr3"])
def test_joint_limits_are_the_official_ones(model):
    s = dataclasses.replace(Scenario(), robot=RobotConfig(model=model))
    lim = limits_for(model)
    with lab_for(s, gui=False) as lab:
        for i, j in enumerate(lab.joint_indices):
            info = lab.client.getJointInfo(lab.arm_id, j)
            assert info[1].decode() == f"panda_joint{i + 1}"
            assert info[2] == pybullet.JOINT_REVOLUTE
            assert info[8] == lim.q_min[i] and info[9] == lim.q_max[i]
            assert info[11] == pytest.approx(lim.dq_max[i])


def test_stock_urdf_limits_are_wider():
    """What the generated URDF corrects: the stock file is 0.0698 rad wider per side."""
    lim = limits_for("panda")
    joints = {j.get("name"): j for j in ET.parse(PANDA_URDF).getroot().iter("joint")}
    for i in range(7):
        el = joints[f"panda_joint{i + 1}"].find("limit")
        assert float(el.get("lower")) == pytest.approx(lim.q_min[i] - 0.0698, abs=1e-4)
        assert float(el.get("upper")) == pytest.approx(lim.q_max[i] + 0.0698, abs=1e-4)


def test_no_hand_and_holder_is_primitive(lab):
    c = lab.client
    names = [c.getJointInfo(lab.arm_id, j)[12].decode() for j in range(c.getNumJoints(lab.arm_id))]
    assert not [n for n in names if "hand" in n or "finger" in n or "grasp" in n]
    assert [n for n in names if n.startswith("panda_link")] == [f"panda_link{k}" for k in range(1, 9)]
    assert {names[i] for i in lab.holder_link_indices} == {
        "holder_gripper", "holder_cylinder", "holder_helix", "holder_plate", "holder_sample"}
    root = ET.parse(lab.urdf_path).getroot()
    for link in root.iter("link"):
        meshes = [m.get("filename") for m in link.iter("mesh")]
        if link.get("name").startswith("holder_"):
            assert meshes == []
        for fn in meshes:
            assert os.path.isabs(fn) and os.path.isfile(fn)
    helix = next(l for l in root.iter("link") if l.get("name") == "holder_helix")
    assert len(helix.findall("visual")) == lab.payload.holder.sphere_count
    assert helix.findall("collision") == []
    for i in lab.holder_link_indices:  # pybullet accepted a positive mass for each
        assert c.getDynamicsInfo(lab.arm_id, i)[0] > 0


def test_link_index_map(lab):
    assert lab.link_index[0] == -1
    for k in range(1, 8):
        assert lab.link_index[k] == lab.joint_indices[k - 1]  # a joint's child link shares its index
    assert lab.client.getJointInfo(lab.arm_id, lab.link_index[8])[12] == b"panda_link8"


# ---------------------------------------------------------------------------------------
# kinematics

def test_link_frames_match_robot_model(lab):
    s = Scenario()  # the fixture's lab is the default one
    lim = limits_for(s.robot.model)
    rng = np.random.default_rng(12345)
    base = lab_base(s)
    for _ in range(20):
        q = rng.uniform(lim.q_min, lim.q_max)
        ours = forward_kinematics(q, base)
        theirs = lab.link_frames(q)
        assert theirs.shape == (9, 4, 4)
        assert np.abs(ours[:, :3, 3] - theirs[:, :3, 3]).max() < 1e-6
        assert np.abs(ours[:, :3, :3] - theirs[:, :3, :3]).max() < 1e-6
    # the base stands on the table
    assert lab.link_frames()[0][:3, 3] == pytest.approx(s.lab.robot_base_xyz_m, abs=1e-9)
    assert lab.link_frames()[0][2, 3] == pytest.approx(s.lab.table_top_z_m, abs=1e-9)


def test_sample_link_is_at_sample_centre(lab):
    s = Scenario()  # the fixture's lab is the default one
    rng = np.random.default_rng(7)
    lim = limits_for(s.robot.model)
    local = holder_frames(s.holder, s.sample)["sample_centre"]
    for _ in range(5):
        q = rng.uniform(lim.q_min, lim.q_max)
        expected = lab.link_frames(q)[8] @ local
        got = lab.holder_link_frame("holder_sample")
        assert np.abs(got[:3, 3] - expected[:3, 3]).max() < 1e-6
        assert np.abs(got[:3, :3] - expected[:3, :3]).max() < 1e-6
    # the straight holder puts the sample on the flange axis, this far out (m)
    h, smp = s.holder, s.sample
    assert local[:3, 3] == pytest.approx((0, 0, h.gripper_length_m + smp.plate_height_m + smp.size_m[2] / 2))


def test_curved_gripper(lab):
    s = dataclasses.replace(Scenario(), holder=HolderConfig(gripper="curved"))
    h, smp = s.holder, s.sample
    with lab_for(s, gui=False) as curved:
        names = {curved.client.getJointInfo(curved.arm_id, i)[12].decode() for i in curved.holder_link_indices}
        assert {"holder_gripper_leg1", "holder_gripper_leg2"} <= names
        q = home_rad(s)
        flange = curved.link_frames(q)[8]
        centre = curved.holder_link_frame("holder_sample")[:3, 3]
        off = centre - flange[:3, 3]
        axis = flange[:3, 2]
        axial = off @ axis
        radial = np.linalg.norm(off - axial * axis)
        assert axial == pytest.approx(h.curved_leg1_m, abs=1e-6)
        # off the flange axis by leg2 plus the sample's height in the tube, which
        # continues in the direction of leg2 (holder_frames: cylinder z = leg 2)
        assert radial == pytest.approx(h.curved_leg2_m + smp.plate_height_m + smp.size_m[2] / 2, abs=1e-6)
        assert radial > h.curved_leg2_m
        bend = math.radians(h.curved_bend_deg)  # leg 2's direction about the flange axis
        assert off @ (math.cos(bend) * flange[:3, 0] + math.sin(bend) * flange[:3, 1]) == pytest.approx(radial, abs=1e-6)
        assert curved.arm_contacts(q) == []


# ---------------------------------------------------------------------------------------
# the lab objects

def test_static_obstacles(lab):
    L = lab.lab_cfg
    assert set(STATIC) <= set(lab.obstacles)
    for name in STATIC:
        lab.client.getBodyInfo(lab.obstacles[name])  # raises for a missing body
    lo, hi = _box_faces(lab, "source_housing")
    assert hi[0] == pytest.approx(-L.source_to_isocentre_m - 0.05) and hi[0] < -L.source_to_isocentre_m
    assert (hi - lo) == pytest.approx(L.source_housing_size_m)
    assert (lo + hi)[1:] == pytest.approx((0, 0))
    lo, hi = _box_faces(lab, "detector_housing")
    assert lo[0] == pytest.approx(L.isocentre_to_detector_m) and lo[0] >= L.isocentre_to_detector_m - 1e-12
    active_y = L.detector_cols * L.detector_pixel_pitch_m
    active_z = L.detector_rows * L.detector_pixel_pitch_m
    assert (hi - lo) == pytest.approx((L.detector_housing_depth_m, active_y + 2 * L.detector_housing_margin_m,
                                       active_z + 2 * L.detector_housing_margin_m))
    assert (lo + hi)[1:] == pytest.approx((0, 0))
    lo, hi = _box_faces(lab, "table")
    assert hi[2] == pytest.approx(L.table_top_z_m)
    assert ((lo + hi) / 2)[:2] == pytest.approx(L.table_centre_xy_m)
    lo, hi = _box_faces(lab, "floor")
    assert hi[2] == pytest.approx(L.hutch_floor_z_m)
    # the walls bound the inner hutch box exactly
    cx, cy = L.hutch_centre_xy_m
    assert _box_faces(lab, "wall_x_minus")[1][0] == pytest.approx(cx - L.hutch_size_m[0] / 2)
    assert _box_faces(lab, "wall_x_plus")[0][0] == pytest.approx(cx + L.hutch_size_m[0] / 2)
    assert _box_faces(lab, "wall_y_minus")[1][1] == pytest.approx(cy - L.hutch_size_m[1] / 2)
    assert _box_faces(lab, "wall_y_plus")[0][1] == pytest.approx(cy + L.hutch_size_m[1] / 2)
    for w in ("wall_x_minus", "wall_x_plus", "wall_y_minus", "wall_y_plus"):
        lo, hi = _box_faces(lab, w)
        assert lo[2] == pytest.approx(L.hutch_floor_z_m) and hi[2] == pytest.approx(L.hutch_floor_z_m + L.hutch_size_m[2])


def test_home_and_demo_waypoints_are_clear(lab):
    s = Scenario()  # the fixture's lab is the default one
    for q in [home_rad(s)] + [np.radians(w) for w in s.demo.waypoints_deg]:
        assert lab.arm_contacts(q) == []
        d = lab.arm_obstacle_distances(q, 0.5)
        assert d.shape == (9,) and d[0] == np.inf
        assert np.all(d[1:] > 0) and np.all(d[1:] <= 0.5)


# ---------------------------------------------------------------------------------------
# distances and contacts

def _tube_tip(lab: Lab, q) -> np.ndarray:
    """Lab position of the centre of the tube's open end (its far end from the flange)."""
    s = Scenario()  # the fixture's lab is the default one
    return (lab.link_frames(q)[8] @ holder_frames(s.holder, s.sample)["cylinder"]
            @ transform((0, 0, s.holder.cylinder_height_m)))[:3, 3]


def test_holder_distance_and_contact_against_box(fresh_lab):
    lab = fresh_lab
    q = home_rad(Scenario())
    flange = lab.link_frames(q)[8]
    assert flange[:3, 2] == pytest.approx((0, 0, -1), abs=1e-9)  # home: the tube hangs straight down
    tip = _tube_tip(lab, q)
    half = (0.1, 0.1, 0.02)
    v0 = lab.version
    lab.add_box("block", half, (tip[0], tip[1], tip[2] - 0.03 - half[2]))
    assert lab.version > v0
    d = lab.arm_obstacle_distances(q, 0.5)
    assert d[8] == pytest.approx(0.03, abs=1e-4)  # the flat end of the solid tube, 3 cm above the box
    assert np.all(d[1:8] > d[8])
    v1 = lab.version
    lab.move_body("block", (tip[0], tip[1], tip[2] + 0.005 - half[2]))  # 5 mm into the tube
    assert lab.version > v1
    assert lab.arm_obstacle_distances(q, 0.5)[8] == pytest.approx(-0.005, abs=1e-4)
    contacts = [c for c in lab.arm_contacts(q) if c.obstacle == "block"]
    assert contacts and {c.link for c in contacts} == {8}
    deepest = max(contacts, key=lambda c: c.penetration_m)
    assert isinstance(deepest, Contact)
    assert deepest.penetration_m == pytest.approx(0.005, abs=1e-4)
    assert deepest.normal == pytest.approx((0, 0, 1), abs=1e-3)  # the box pushes the arm up
    assert np.linalg.norm(deepest.normal) == pytest.approx(1.0)
    assert deepest.point_on_arm_m[2] == pytest.approx(tip[2], abs=1e-3)
    lab.remove_body("block")
    assert "block" not in lab.obstacles
    assert lab.arm_contacts(q) == []


def test_box_on_link7_gives_contact(fresh_lab):
    lab = fresh_lab
    q = home_rad(Scenario())
    f7 = lab.link_frames(q)[7]
    centre = (f7 @ np.array([0.0, 0.0, 0.08, 1.0]))[:3]  # inside link 7 (its hull spans z 0.052..0.107)
    lab.add_box("probe", (0.02, 0.02, 0.02), centre)
    contacts = lab.arm_contacts(q)
    assert contacts
    assert all(c.obstacle == "probe" for c in contacts)
    assert 7 in {c.link for c in contacts} and {c.link for c in contacts} <= {6, 7, 8}
    for c in contacts:
        assert c.penetration_m > 0
        assert c.point_on_arm_m.shape == (3,) and c.normal.shape == (3,)
        assert np.linalg.norm(c.normal) == pytest.approx(1.0)
    assert lab.arm_obstacle_distances(q, 0.1)[7] < 0
    lab.remove_body("probe")
    assert lab.arm_contacts(q) == []
    assert lab.arm_obstacle_distances(q, 0.1)[7] > 0
    with pytest.raises(KeyError):
        lab.remove_body("probe")


def test_rod_obstacle_and_names(fresh_lab):
    lab = fresh_lab
    q = home_rad(Scenario())
    tip = _tube_tip(lab, q)
    r = 0.004
    # a horizontal rod along lab x, 2 cm below the tube's end
    lab.add_cylinder("rod", r, 0.5, (tip[0], tip[1], tip[2] - 0.02 - r),
                     lab.client.getQuaternionFromEuler((0.0, math.pi / 2, 0.0)))
    assert lab.arm_obstacle_distances(q, 0.5)[8] == pytest.approx(0.02, abs=1e-4)
    with pytest.raises(ValueError):
        lab.add_box("rod", (0.1, 0.1, 0.1), (0, 0, 0))


def test_distance_cap(lab):
    d = lab.arm_obstacle_distances(home_rad(Scenario()), 0.05)
    assert d[0] == np.inf and np.all(d[1:] == 0.05)


def test_two_labs_are_independent():
    s = Scenario()
    with lab_for(s, gui=False) as a, lab_for(s, gui=False) as b:
        assert a.client._client != b.client._client
        assert a.urdf_path != b.urdf_path
        qa = home_rad(s)
        qb = qa + np.array([0.5, 0.3, -0.2, 0.4, 0.1, -0.3, 0.2])
        fa = a.link_frames(qa)
        b.set_joint_positions(qb)
        b.add_box("only_in_b", (0.05, 0.05, 0.05), (0, 0, 0))
        assert np.array_equal(a.link_frames(), fa)
        assert a.joint_positions() == pytest.approx(qa)
        assert b.joint_positions() == pytest.approx(qb)
        assert "only_in_b" not in a.obstacles
        assert not np.allclose(b.link_frames()[8], fa[8])


def test_close_is_idempotent():
    lab = lab_for(Scenario(), gui=False)
    cid, path = lab.client._client, lab.urdf_path
    assert os.path.isfile(path)
    lab.close()
    lab.close()
    assert lab.closed and not pybullet.isConnected(physicsClientId=cid)
    assert not os.path.exists(path)
    with pytest.raises(RuntimeError):
        lab.set_joint_positions(np.zeros(7))
