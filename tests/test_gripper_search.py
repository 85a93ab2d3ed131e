"""The curved gripper's bend direction (``holder.curved_bend_deg``) and its design search
(``hil.studies.gripper_search``, ``hil reachability --gripper-search``)."""

from __future__ import annotations

import csv
import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.config import load_scenario
from drivers.robot_model import holder_capsules, holder_frames, holder_primitives, transform

REPO = Path(__file__).resolve().parents[1]
SC = load_scenario(REPO / "configs" / "default.toml")


def curved(bend_deg: float, leg1: float = 0.09, leg2: float = 0.12):
    return dataclasses.replace(SC.holder, gripper="curved", curved_leg1_m=leg1, curved_leg2_m=leg2,
                               curved_bend_deg=bend_deg)


def test_bend_zero_is_the_l_along_the_flange_x_axis():
    fr = holder_frames(curved(0.0), SC.sample)
    assert np.allclose(fr["cylinder"], transform((0.12, 0.0, 0.09), (0.0, math.pi / 2, 0.0)), atol=1e-12)
    assert np.allclose(fr["cylinder"][:3, 2], (1.0, 0.0, 0.0), atol=1e-12)  # the cylinder axis along the leg


@pytest.mark.parametrize("bend", [-135.0, 30.0, 90.0, 180.0])
def test_the_bend_turns_leg_2_and_everything_on_it_about_the_flange_axis(bend):
    rz = transform((0.0, 0.0, 0.0), (0.0, 0.0, math.radians(bend)))
    f0, fb = holder_frames(curved(0.0), SC.sample), holder_frames(curved(bend), SC.sample)
    for k in ("bend", "cylinder", "sample_centre"):
        assert np.allclose(fb[k], rz @ f0[k], atol=1e-12), k
    leg2_end = (rz @ np.array([0.12, 0.0, 0.09, 1.0]))[:3]
    assert np.allclose(holder_capsules(curved(bend), SC.sample)[1][1], leg2_end, atol=1e-12)
    prims = {name: pose for name, _, _, pose in holder_primitives(curved(bend), SC.sample)}
    assert np.allclose(prims["gripper_leg2"][:3, 3], 0.5 * (leg2_end + np.array([0.0, 0.0, 0.09])), atol=1e-12)
    assert abs(prims["gripper_leg2"][:3, 2] @ rz[:3, 0]) == pytest.approx(1.0)


@pytest.mark.slow  # the default suite's time (CI's 15 minutes); scripts/test.sh --slow runs it
def test_the_search_scores_a_design_as_the_planner_plans_it(tmp_path):
    """Stage 1's count for one design is the number of way-points the planner's own IK stage
    finds reachable for that gripper on the same views (here a plan at N_side = 5 is the
    search's sphere)."""
    from hil.studies.gripper_search import SEARCH_N_SIDE, design_scenario, grid_search
    from hil.planning.planner import plan_acquisition

    (row,) = grid_search(SC, (0.1,), (45.0,), progress=False)
    assert (row["leg1_mm"], row["leg2_mm"], row["bend_deg"]) == (100.0, 100.0, 45.0)
    sc = design_scenario(SC, 0.1, 0.1, 45.0, "spherical")
    sc = dataclasses.replace(sc, trajectory=dataclasses.replace(sc.trajectory, n_side=SEARCH_N_SIDE),
                             planning=dataclasses.replace(sc.planning, cache_dir=str(tmp_path)))
    plan = plan_acquisition(sc, progress=False, log=lambda s: None).plan
    assert row["sphere_of"] == len(plan.status) == 300
    assert row["sphere"] == sum(s != "unreachable_ik" for s in plan.status)
    assert 0 < row["circle"] <= row["circle_of"] == 90


def hil(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=900)


@pytest.mark.slow  # the default suite's time (CI's 15 minutes); scripts/test.sh --slow runs it
def test_cli_gripper_search_writes_the_tables_and_the_plot(tmp_path):
    out = tmp_path / "gs"
    res = hil("reachability", "--gripper-search", "--legs-mm", "60,140", "--bends-deg", "0", "--out", str(out),
              "--set", "trajectory.n_side=1", "--set", "trajectory.circular_count=12",
              "--set", f"planning.cache_dir='{tmp_path / 'cache'}'")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    grid = list(csv.DictReader(open(out / "gripper-grid.csv")))
    assert sorted((float(r["leg1_mm"]), float(r["leg2_mm"])) for r in grid) == [(60, 60), (60, 140), (140, 60),
                                                                                 (140, 140)]
    mean = [0.5 * (int(r["sphere"]) / int(r["sphere_of"]) + int(r["circle"]) / int(r["circle_of"])) for r in grid]
    assert mean == sorted(mean, reverse=True)  # best first
    plans = list(csv.DictReader(open(out / "gripper-plans.csv")))
    # the straight gripper, the best three designs of four and the configured curved one
    assert plans[0]["design"] == "straight" and len(plans) == 5
    assert all(int(p["sphere_of"]) == 12 and int(p["circle_of"]) == 12 for p in plans)
    assert (out / "gripper-grid.png").stat().st_size > 10_000
    assert "Stage 2" in res.stdout and "| leg 1 (mm) |" in res.stdout


@pytest.mark.parametrize("args, text", [
    (("--gripper-search", "--legs-mm", "60,x"), "--legs-mm '60,x': expected millimetres"),
    (("--gripper-search", "--legs-mm", "20"), "[50, 500] mm"),
    (("--gripper-search", "--bends-deg", "270"), "[-180, 180] deg"),
    (("--legs-mm", "60"), "go with --gripper-search"),
])
def test_bad_search_flags_are_clear_errors(tmp_path, args, text):
    res = hil("reachability", *args, "--out", str(tmp_path / "x"))
    assert res.returncode == 2 and text in res.stderr, res.stderr[-2000:]
