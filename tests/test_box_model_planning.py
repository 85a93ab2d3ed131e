"""Planning against the controller box's own model (issue 12, item 4): the planner's check of
Franka's published volumes agrees with the box's, and a plan made with it does not trip the
box's self-collision reflex where the default plan does."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.config import scenario_from_dict
from drivers.errors import ArmError
from drivers.robot_model import limits_for
from sim.backends import sim_arm
from hil.execution.acquisition import Acquisition
from hil.planning.box_model import BoxModelCheck
from hil.common.journal import read_journal
from hil.planning.planner import plan_acquisition
from sim.franka_sc import box_self_collision_model

LIM = limits_for("panda")


def _scenario(tmp_path, box_margin_m=0.01, **planning):
    return scenario_from_dict({"seed": 4, "trajectory": {"kind": "spherical", "n_side": 3},
                               "box": {"self_collision_margin_m": box_margin_m},
                               "planning": {"workers": 1, "cache_dir": str(tmp_path / "cache"), **planning},
                               "run": {"output_dir": str(tmp_path / "runs"), "exposure_s": 0.1}})


def test_the_planners_box_model_agrees_with_the_box(tmp_path):
    """Over random configurations, the planner's check at distance d says valid exactly when
    the box's own model (sim.franka_sc, the code the box runs) at safety distance d is clear."""
    sc = _scenario(tmp_path)
    rng = np.random.default_rng(8)
    qs = rng.uniform(LIM.q_min, LIM.q_max, size=(3000, 7))
    for d in (0.0, 0.01, 0.015):
        mine = BoxModelCheck(sc.lab, sc.payload, d).valid_many(qs)
        box = box_self_collision_model(sc.holder, sc.sample, d)
        theirs = np.array([box.min_distance(q)[0] > 0 for q in qs])
        assert 0.05 < mine.mean() < 0.995
        assert np.array_equal(mine, theirs), int((mine != theirs).sum())


def _box_self_collision_reflexes(sc, plan, run_dir):
    run_dir.mkdir()
    drv = sim_arm(sc)
    try:
        Acquisition(sc, plan, drv, run_dir, log=lambda s: None, progress=False).run()
    except ArmError:  # a box this strict may trip on the way home too often: the run stops, journaled
        pass
    finally:
        drv.close()
    return [r for r in read_journal(run_dir / "journal.jsonl") if r["type"] == "reflex"
            and "self_collision_avoidance_violation" in r["errors"]]


@pytest.mark.slow  # the default suite's time (CI's 15 minutes); scripts/test.sh --slow runs it
def test_planning_against_the_box_model_avoids_its_reflexes(tmp_path):
    """A box with a 30 mm safety distance (a stricter box than the default, so this small
    acquisition shows the disagreement) trips on the plan made without its model, and not on
    the plan made with it at 35 mm."""
    default = _scenario(tmp_path, box_margin_m=0.03)
    plan0 = plan_acquisition(default, progress=False, log=lambda s: None).plan
    careful = _scenario(tmp_path, box_margin_m=0.03, box_model_check=True, box_model_distance_m=0.035)
    plan1 = plan_acquisition(careful, progress=False, log=lambda s: None).plan
    assert plan1.request_id != plan0.request_id
    assert plan1.planned.sum() <= plan0.planned.sum()  # the extra constraint costs coverage, never adds
    box = BoxModelCheck(careful.lab, careful.payload, careful.planning.box_model_distance_m)
    for piece in plan1.pieces:
        assert box.valid_many(piece.waypoints).all()
    tripped0 = _box_self_collision_reflexes(default, plan0, tmp_path / "run0")
    tripped1 = _box_self_collision_reflexes(careful, plan1, tmp_path / "run1")
    assert tripped0, "the default plan of this scenario trips the box (the case the models disagree on)"
    assert not tripped1, tripped1


def test_the_plan_does_not_depend_on_the_number_of_workers(tmp_path):
    """Candidates are chosen per way-point (nearest home first), not from the previous
    way-point of a worker's chunk: one and two workers give the same plan."""
    one = plan_acquisition(_scenario(tmp_path / "a"), progress=False, log=lambda s: None).plan
    two = plan_acquisition(_scenario(tmp_path / "b", workers=2), progress=False, log=lambda s: None).plan
    assert np.array_equal(one.q, two.q, equal_nan=True) and np.array_equal(one.order, two.order)
