"""The completeness score, the greedy and integer-program selection, and selected plans (issue 15)."""

from __future__ import annotations

import math
from pathlib import Path

import healpy
import numpy as np
import pytest

from drivers.config import ConfigError, LabConfig, SelectionConfig, load_scenario
from hil.planning.completeness import (coverage, coverage_for, grid_points, hemisphere_normals,
                                       plane_tolerance_rad, point_rotations, source_positions)
from hil.planning.selection import brute_force, even, greedy, merged_elements, optimal

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "configs" / "default.toml"


def _circle(n: int, radius: float = 1.0) -> np.ndarray:
    t = 2 * np.pi * np.arange(n) / n
    return radius * np.stack([np.cos(t), np.sin(t), np.zeros(n)], axis=1)


def _sphere(n_side: int, radius: float = 1.0) -> np.ndarray:
    return radius * np.stack(healpy.pix2vec(n_side, np.arange(healpy.nside2npix(n_side))), axis=1)


# ---------------------------------------------------------------------------------------
# the score's known cases

def test_hemisphere_normals_are_one_per_plane():
    for n in (1, 2, 4, 8):
        nrm = hemisphere_normals(n)
        assert len(nrm) == 6 * n * n
        # no plane twice: no normal is (anti)parallel to another
        dots = np.abs(nrm @ nrm.T) - np.eye(len(nrm))
        assert dots.max() < 1 - 1e-9


def test_rotations_are_rotations_and_fixed():
    r = point_rotations(20)
    assert np.allclose(r @ np.transpose(r, (0, 2, 1)), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1.0)
    assert np.array_equal(r, point_rotations(20))


def test_a_dense_sphere_measures_every_plane_everywhere():
    pts = grid_points((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3), 3)
    cov = coverage(_sphere(32), pts, hemisphere_normals(8), math.radians(2.0), rotations=point_rotations(len(pts)))
    assert cov.best() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("h", [0.0, 0.2, 0.5, 1.0])
def test_a_dense_circle_is_complete_only_in_its_own_plane(h):
    """Through a point at height h above a circle of radius R, a plane with normal at angle
    theta from the axis meets the circle (within eps) iff theta >= atan(h / R) - eps: a
    fraction cos(atan(h / R) - eps) of uniformly spread normals."""
    eps = math.radians(0.5)
    nrm = hemisphere_normals(16)
    cov = coverage(_circle(20000), np.array([[0.0, 0.0, h]]), nrm, eps)
    cos_limit = math.cos(max(0.0, math.atan(h) - eps))
    if h == 0.0:
        assert cov.best() == pytest.approx(1.0, abs=1e-12)
    else:
        assert cov.best() < 1.0
        # exactly the normals inside the limit (but for a few on its edge), and about the
        # continuous fraction (HEALPix's rings quantise it)
        inside = np.abs(nrm[:, 2]) <= cos_limit
        assert abs(cov.best() - inside.mean()) <= 3 / len(nrm)
        assert cov.best() == pytest.approx(cos_limit, abs=0.02)


def test_redundancy_counts_sources_up_to_r():
    src = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    nrm = np.array([[0.0, 0.0, 1.0]])  # the plane z = 0 through the origin holds all three
    one = coverage(src, np.zeros((1, 3)), nrm, 1e-3, redundancy=1)
    two = coverage(src, np.zeros((1, 3)), nrm, 1e-3, redundancy=2)
    assert one.score([0]) == 1.0
    assert two.score([0]) == 0.5 and two.score([0, 2]) == 1.0 and two.score([0, 1, 2]) == 1.0


def test_the_task_weight_favours_the_faces_planes():
    pts = np.zeros((1, 3))
    nrm = hemisphere_normals(4)
    src = _sphere(2)
    plain = coverage(src, pts, nrm, math.radians(3))
    weighted = coverage(src, pts, nrm, math.radians(3), face_normals=[(0, 0, 1)], face_weight=9.0,
                        face_angle_rad=math.radians(20))
    near = np.abs(nrm[:, 2]) >= math.cos(math.radians(20))
    assert 0 < near.sum() < len(nrm)
    assert np.allclose(weighted.weights[near], 10 * weighted.weights[~near][0])
    assert np.allclose(plain.weights, 1 / len(nrm))


def test_the_tolerance_follows_the_resolution():
    sel = SelectionConfig()
    d = float(np.linalg.norm(np.subtract(sel.region_hi_m, sel.region_lo_m)))
    assert plane_tolerance_rad(sel) == pytest.approx(math.atan(sel.resolution_m / (2 * d)))


def test_sources_sit_opposite_the_view_direction():
    s = source_positions(np.array([[2.0, 0.0, 0.0]]), LabConfig())
    assert np.allclose(s, [[-LabConfig().source_to_isocentre_m, 0, 0]])


# ---------------------------------------------------------------------------------------
# selection

def _tiny(redundancy: int = 1):
    """12 candidates (HEALPix N_side 1) on the lab's source sphere, a coarse score."""
    sel = SelectionConfig(region_points=3, plane_n_side=2, resolution_m=0.004, redundancy=redundancy)
    return coverage_for(sel, LabConfig(), _sphere(1))


@pytest.mark.parametrize("redundancy", [1, 2])
@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_greedy_equals_brute_force_on_a_tiny_instance(k, redundancy):
    cov = _tiny(redundancy)
    g = greedy(cov, k=k)
    best, value = brute_force(cov, k)
    assert len(g.chosen) == k == len(best)
    assert g.score == pytest.approx(cov.score(g.chosen))
    assert g.score == pytest.approx(value, rel=1e-9)


def test_greedy_is_within_its_guarantee_and_monotone():
    sel = SelectionConfig(region_points=2, plane_n_side=2, resolution_m=0.01)
    cov = coverage_for(sel, LabConfig(), _sphere(2)[::3])  # 16 candidates
    for k in (2, 3, 4):
        _, opt = brute_force(cov, k)
        g = greedy(cov, k=k)
        assert g.score >= (1 - 1 / math.e) * opt - 1e-12
        assert all(b >= a for a, b in zip(g.scores, g.scores[1:], strict=False))


def test_greedy_to_a_target_stops_there():
    cov = coverage_for(SelectionConfig(region_points=3, plane_n_side=4, resolution_m=0.004), LabConfig(), _sphere(4))
    allowed = list(range(0, 192, 2))
    g = greedy(cov, target=0.9, allowed=allowed)
    best = cov.score(allowed)
    assert set(g.chosen) <= set(allowed)
    assert g.score >= 0.9 * best - 1e-12
    assert cov.score(g.chosen[:-1]) < 0.9 * best  # one fewer would not do


def test_the_integer_program_bounds_greedy_and_certifies_the_gap():
    cov = coverage_for(SelectionConfig(region_points=3, plane_n_side=2, resolution_m=0.004), LabConfig(), _sphere(2))
    for k in (2, 4):
        g = greedy(cov, k=k)
        opt = optimal(cov, k, time_limit_s=120)
        assert opt.optimal
        _, brute = brute_force(cov, k) if k == 2 else (None, None)
        if brute is not None:
            assert opt.value == pytest.approx(brute)
        assert len(opt.chosen) == k
        assert opt.value == pytest.approx(cov.score(opt.chosen))
        assert opt.value >= g.score - 1e-12
        assert opt.bound == pytest.approx(opt.value, abs=1e-7)
        assert opt.gap(g.score) == pytest.approx((opt.value - g.score) / opt.value, abs=1e-6)


def test_merging_elements_keeps_the_score():
    cov = _tiny()
    a, w = merged_elements(cov)
    assert a.shape[1] < cov.cover.shape[1]
    assert w.sum() == pytest.approx(cov.best())  # only the measured elements remain
    for chosen in ([0], [1, 5], [0, 3, 7, 11]):
        c = np.asarray(a[chosen].sum(axis=0)).ravel()
        assert float(w @ np.minimum(c, 1)) == pytest.approx(cov.score(chosen))


def test_even_spreads_the_allowed_candidates():
    d = _sphere(4)
    allowed = [i for i in range(len(d)) if d[i, 2] > -0.5]
    e = even(d, 20, allowed)
    assert len(e) == 20 and set(e) <= set(allowed)
    assert even(d, 1000, allowed) == tuple(allowed)


# ---------------------------------------------------------------------------------------
# config and plans

def test_a_selected_trajectory_needs_a_count_or_a_target():
    with pytest.raises(ConfigError, match=r"trajectory.select_count = 0, trajectory.select_target = 0.0"):
        load_scenario(CONFIG, ("trajectory.kind='selected'",))
    with pytest.raises(ConfigError, match=r"trajectory.select_count = 5, trajectory.select_target = 0.5"):
        load_scenario(CONFIG, ("trajectory.kind='selected'", "trajectory.select_count=5", "trajectory.select_target=0.5"))
    with pytest.raises(ConfigError, match=r"selection.method = 'even' picks a view count"):
        load_scenario(CONFIG, ("trajectory.kind='selected'", "trajectory.select_target=0.5", "selection.method='even'"))
    with pytest.raises(ConfigError, match=r"selection.region_lo_m"):
        load_scenario(CONFIG, ("selection.region_lo_m=[0.1, 0.0, 0.0]",))
    with pytest.raises(ConfigError, match=r"selection.face_normals\[1\]"):
        load_scenario(CONFIG, ("selection.face_normals=[[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]",))


def test_the_ids_of_other_plans_do_not_change():
    from hil.planning.identifiers import request_payload

    sc = load_scenario(CONFIG)
    assert "selection" not in request_payload(sc)
    sel = load_scenario(CONFIG, ("trajectory.kind='selected'", "trajectory.select_count=8"))
    other = load_scenario(CONFIG, ("trajectory.kind='selected'", "trajectory.select_count=8",
                                   "selection.redundancy=2"))
    assert request_payload(sel)["selection"]["select_count"] == 8
    from hil.planning.identifiers import request_id
    assert request_id(sel) != request_id(other)


@pytest.mark.parametrize("method", ["completeness", "even"])
def test_a_selected_plan_holds_the_chosen_views(tmp_path, method):
    from hil.planning.plan_store import load_plan_file, save_plan_file
    from hil.planning.planner import plan_acquisition

    sc = load_scenario(CONFIG, ("trajectory.kind='selected'", "trajectory.n_side=3", "trajectory.select_count=10",
                                f"selection.method='{method}'", f"planning.cache_dir='{tmp_path}'",
                                "planning.workers=1"))
    lines: list[str] = []
    res = plan_acquisition(sc, use_cache=False, progress=False, log=lines.append)
    plan = res.plan
    st = list(plan.status)
    assert len(st) == 108
    assert st.count("planned") == 10
    assert st.count("not_selected") > 0
    assert sorted(plan.order.tolist()) == [i for i, s in enumerate(st) if s == "planned"]
    assert any(line.startswith("selection: 10 of ") for line in lines)
    save_plan_file(plan, tmp_path / "p.json")
    assert load_plan_file(tmp_path / "p.json", plan.env_id, plan.request_id) == plan
    if method == "completeness":  # greedy's pick is what the score prefers among the reachable
        from hil.planning.selection import greedy as g

        reach = [i for i, s in enumerate(st) if s in ("planned", "not_selected")]
        cov = coverage_for(sc.selection, sc.lab, plan.directions)
        assert sorted(g(cov, k=10, allowed=reach).chosen) == sorted(plan.order.tolist())


def test_a_selected_plan_executes_with_every_selected_view_imaged_once(tmp_path):
    """A selected plan through ``hil run``: the sim arm, the simulated detector, the journal."""
    import json
    import subprocess
    import sys

    out = tmp_path / "runs"
    overrides = ["trajectory.kind='selected'", "trajectory.n_side=3", "trajectory.select_count=8", "faults=[]",
                 "planning.workers=1", "calibration.enabled=false", "cameras.backend='none'", "detector.flats=0",
                 f"planning.cache_dir='{tmp_path / 'cache'}'", f"run.output_dir='{out}'", "run.exposure_s=0.1"]
    args = [sys.executable, "-m", "hil.cli", "run", "--config", str(CONFIG)]
    for o in overrides:
        args += ["--set", o]
    res = subprocess.run(args, capture_output=True, text=True, cwd=tmp_path, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "selection: 8 of " in res.stdout
    (run_dir,) = [d for d in out.iterdir() if d.is_dir()]
    from hil.planning.plan_store import load_plan_file

    plan = load_plan_file(run_dir / "plan.json", None, None)
    selected = sorted(int(i) for i in plan.order)
    assert len(selected) == 8 and sorted(np.flatnonzero(plan.status == "planned").tolist()) == selected
    records = [json.loads(line) for line in (run_dir / "journal.jsonl").read_text().splitlines()]
    imaged = [int(r["waypoint"]) for r in records if r["type"] == "exposure" and r.get("use") and not r.get("homing")]
    assert sorted(imaged) == selected  # each selected view exactly once, nothing else
    assert all((run_dir / r["image"]).exists() for r in records if r["type"] == "exposure" and "image" in r)
    assert (run_dir / "coverage.png").exists()
