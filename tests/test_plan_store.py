"""Tests of hil.planning.identifiers (canonical JSON, the environment and request ids) and hil.planning.plan_store
(the plan file: exact round trip, and every kind of unusable file rejected with its reason).

Units: joint values in rad, lengths in m, durations in s.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.config import scenario_from_dict
from hil.planning.identifiers import canonical_json, environment_id, request_id
from hil.planning.plan_store import (FORMAT_VERSION, Piece, Plan, PlanFileError, check_plan, load_plan,
                            load_plan_file, plan_path, save_plan)

ROOT = Path(__file__).resolve().parent.parent


def _scenario(*overrides: str):
    return scenario_from_dict({}, overrides)


#: A stand-in for PlanningScene.describe(): one dict per collision object, lengths in m.
SCENE = [
    {"name": "table", "shape": "box", "size_m": [1.2, 1.2, 0.05], "xyz_m": [0.0, -0.35, -0.425],
     "quat_xyzw": [0.0, 0.0, 0.0, 1.0]},
    {"name": "detector", "shape": "box", "size_m": [0.06, 0.492, 0.492], "xyz_m": [0.82, 0.0, 0.0],
     "quat_xyzw": [0.0, 0.0, 0.0, 1.0]},
    {"name": "beam", "shape": "box", "size_m": [2.15, 0.16, 0.16], "xyz_m": [-0.285, 0.0, 0.0],
     "quat_xyzw": [0.0, 0.0, 0.0, 1.0]},
]


# ---------------------------------------------------------------------------------------
# canonical JSON

def test_canonical_json_ignores_key_order_and_container_type():
    a = {"b": (1, 2.5, [3, 4]), "a": {"y": 1, "x": [0.1, 0.2]}}
    b = {"a": {"x": (0.1, 0.2), "y": 1}, "b": [1, 2.5, (3, 4)]}
    assert canonical_json(a) == canonical_json(b) == b'{"a":{"x":[0.1,0.2],"y":1},"b":[1,2.5,[3,4]]}'


def test_canonical_json_converts_numpy_exactly():
    plain = {"v": [0.1, 1e-300, -2.0], "n": 3, "f": True}
    numpy = {"f": np.bool_(True), "n": np.int32(3), "v": np.array([0.1, 1e-300, -2.0])}
    assert canonical_json(plain) == canonical_json(numpy)
    # floats round-trip exactly through the text, including ones that need 17 digits
    x = [np.nextafter(1.0, 2.0), 1 / 3, 2.0 ** -1074, 1e16]
    assert json.loads(canonical_json(x)) == x
    # an int and a float of the same value are different numbers in the hash
    assert canonical_json(1) != canonical_json(1.0)
    # 2-D arrays become nested lists; 0-d arrays and scalars the number
    assert canonical_json(np.eye(2)) == b"[[1.0,0.0],[0.0,1.0]]"
    assert canonical_json(np.array(5)) == b"5"


def test_canonical_json_has_no_whitespace_and_escapes_text():
    out = canonical_json({"name": "grüße \"x\"", "k": [1, 2]})
    assert out == b'{"k":[1,2],"name":"gr\\u00fc\\u00dfe \\"x\\""}'
    assert out.decode("ascii")  # pure ASCII


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), np.float64("nan")])
def test_canonical_json_rejects_non_finite(bad):
    with pytest.raises(ValueError, match=r"non-finite.*\$\.a\[1\]"):
        canonical_json({"a": [0.0, bad]})
    with pytest.raises(ValueError, match="non-finite"):
        canonical_json(np.array([1.0, bad]))


def test_canonical_json_rejects_unknown_types_and_colliding_keys():
    with pytest.raises(TypeError, match="set"):
        canonical_json({"a": {1, 2}})
    with pytest.raises(ValueError, match="same JSON key"):
        canonical_json({1: "a", "1": "b"})


# ---------------------------------------------------------------------------------------
# the environment id

def _moved(scene, name, axis, delta_m):
    out = copy.deepcopy(scene)
    for obj in out:
        if obj["name"] == name:
            obj["xyz_m"][axis] += delta_m
    return out


def test_environment_id_is_a_stable_sha256():
    s = _scenario()
    eid = environment_id(SCENE, s)
    assert len(eid) == 64 and int(eid, 16) >= 0
    assert environment_id(copy.deepcopy(SCENE), _scenario()) == eid
    # the set of objects matters, not the order describe() lists them in
    assert environment_id(list(reversed(SCENE)), s) == eid


def test_environment_id_changes_with_the_environment():
    s = _scenario()
    base = environment_id(SCENE, s)
    changed = {
        "detector moved 1 mm": environment_id(_moved(SCENE, "detector", 0, 0.001), s),
        "table moved 1 mm": environment_id(_moved(SCENE, "table", 2, 0.001), s),
        "object removed": environment_id(SCENE[:-1], s),
        "curved gripper": environment_id(SCENE, _scenario("holder.gripper=curved")),
        "longer gripper": environment_id(SCENE, _scenario("holder.gripper_length_m=0.08")),
        "sample size": environment_id(SCENE, _scenario("sample.size_m=[0.031, 0.021, 0.032]")),
        "fr3": environment_id(SCENE, _scenario("robot.model=fr3")),
        "robot base": environment_id(SCENE, _scenario("lab.robot_base_yaw_deg=80.0")),
    }
    for what, eid in changed.items():
        assert eid != base, what
    assert len(set(changed.values())) == len(changed)


def test_environment_id_ignores_unrelated_settings():
    base = environment_id(SCENE, _scenario())
    for o in ("seed=7", "speed_factor=0.3", "run.output_dir=elsewhere", "planning.workers=8",
              "name=other", "trajectory.n_side=8", "box.torque_noise_nm=0.1"):
        assert environment_id(SCENE, _scenario(o)) == base, o


# ---------------------------------------------------------------------------------------
# the request id

def test_request_id_changes_with_the_request():
    base = request_id(_scenario())
    assert len(base) == 64
    ids = {o: request_id(_scenario(o)) for o in
           ("trajectory.n_side=8", "trajectory.order=healpix", "speed_factor=0.3", "trajectory.count=600",
            "trajectory.kind=circular", "trajectory.circular_count=360", "planning.link_padding_m=0.02",
            "planning.scene=table_only", "planning.ik_rolls=24",
            "robot.home_deg=[0.0, -40.0, 0.0, -135.0, 0.0, 90.0, 45.0]")}
    for o, rid in ids.items():
        assert rid != base, o
    assert len(set(ids.values())) == len(ids)


def test_request_id_ignores_seed_workers_and_cache_dir():
    base = request_id(_scenario())
    for o in ("seed=7", "planning.workers=8", "planning.cache_dir=/tmp/other", "run.output_dir=x",
              "holder.gripper=curved"):  # the holder is the environment's, not the request's
        assert request_id(_scenario(o)) == base, o


def test_identifiers_do_not_import_the_simulator(tmp_path):
    code = ("import sys, numpy as np; import hil.planning.identifiers, hil.planning.plan_store, hil.reporting.report as r; "
            "r.coverage_map(sys.argv[1], np.zeros(2), np.zeros(2), ['executed', 'failed'], 't'); "
            "bad = [m for m in sys.modules if m == 'pybullet' or m == 'sim' or m.startswith('sim.') "
            "or m == 'matplotlib.pyplot']; print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path / "map.png")], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr


# ---------------------------------------------------------------------------------------
# plans

ENV = environment_id(SCENE, _scenario())
REQ = request_id(_scenario())
OTHER_ENV = environment_id(SCENE, _scenario("holder.gripper=curved"))
OTHER_REQ = request_id(_scenario("trajectory.n_side=8"))


def _plan(env: str = ENV, req: str = REQ) -> Plan:
    """Six way-points: 0, 1, 3, 5 planned (visited 3, 0, 5, 1), 2 without IK, 4 without a path."""
    rng = np.random.default_rng(1)
    n = 6
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    status = np.array(["planned", "planned", "unreachable_ik", "planned", "unreachable_path", "planned"])
    q = np.full((n, 7), np.nan)
    planned = status == "planned"
    q[planned] = rng.uniform(-2.0, 2.0, size=(int(planned.sum()), 7))
    start = np.radians([0.0, -45.0, 0.0, -135.0, 0.0, 90.0, 45.0])
    order = np.array([3, 0, 5, 1])
    pieces, prev, prev_q = [], -1, start
    for k, to in enumerate(order):
        inner = rng.uniform(-2.0, 2.0, size=(k % 3, 7))  # 0, 1 or 2 intermediate configurations
        w = np.vstack([prev_q, inner, q[to]])
        pieces.append(Piece(prev, int(to), w, tuple(rng.uniform(0.1, 3.0, size=len(w) - 1)),
                            "straight" if len(w) == 2 else "rrtconnect"))
        prev, prev_q = int(to), q[to]
    return Plan(env_id=env, request_id=req, created="2025-01-31T12:00:00+00:00", kind="spherical",
                directions=d, pixels=np.arange(n) * 7, status=status, q=q, order=order, start_q=start,
                pieces=tuple(pieces))


def _rewrite(path: Path, edit) -> None:
    """Apply ``edit`` to the parsed document and write it back with a *valid* sha256 (the hash
    rule of the format: sha256 of the canonical JSON of the document without "sha256"), so
    that only the content check can catch what ``edit`` broke."""
    doc = json.loads(path.read_text())
    edit(doc)
    doc["sha256"] = hashlib.sha256(canonical_json({k: v for k, v in doc.items() if k != "sha256"})).hexdigest()
    path.write_text(json.dumps(doc, indent=1))


def test_the_test_plan_is_consistent():
    assert check_plan(_plan()) == []


def test_round_trip_is_exact(tmp_path):
    plan = _plan()
    path = save_plan(plan, tmp_path / "cache")
    assert path == tmp_path / "cache" / f"plan-{ENV[:16]}-{REQ[:16]}.json" == plan_path(tmp_path / "cache", ENV, REQ)
    loaded = load_plan(tmp_path / "cache", ENV, REQ)
    assert loaded is not None and loaded == plan
    # bitwise, array by array (NaN rows included)
    for name in ("directions", "pixels", "status", "q", "order", "start_q"):
        a, b = getattr(plan, name), getattr(loaded, name)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), name
    for pa, pb in zip(plan.pieces, loaded.pieces, strict=False):
        assert pa.waypoints.tobytes() == pb.waypoints.tobytes()
        assert pa.durations_s == pb.durations_s and pa.method == pb.method
    assert np.isnan(loaded.q[2]).all() and np.isnan(loaded.q[4]).all()
    assert loaded.motion_time_s == plan.motion_time_s
    # saving again gives the same bytes, and no temporary file is left behind
    first = path.read_bytes()
    assert save_plan(loaded, tmp_path / "cache") == path and path.read_bytes() == first
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == [path.name]


def test_plan_file_is_readable(tmp_path):
    text = save_plan(_plan(), tmp_path).read_text()
    lines = text.splitlines()
    assert lines[1] == '  "format": "hil-plan",' and lines[2] == f'  "version": {FORMAT_VERSION},'
    assert f'"env_id": "{ENV}"' in text and f'"request_id": "{REQ}"' in text
    assert '"unreachable_ik": 1' in text  # the summary
    doc = json.loads(text)
    assert doc["meta"]["summary"]["planned"] == 4 and doc["data"]["q"][2] is None
    # one configuration per line
    assert any(line.strip().startswith("[") and line.count(",") == 6 for line in lines)


def test_plan_arrays_are_read_only_copies():
    d = np.array([[1.0, 0.0, 0.0]])
    plan = Plan(ENV, REQ, "t", "circular", d, [0], ["unreachable_ik"], np.full((1, 7), np.nan), [], np.zeros(7))
    d[0, 0] = 5.0
    assert plan.directions[0, 0] == 1.0
    with pytest.raises(ValueError):
        plan.q[0, 0] = 1.0
    assert check_plan(plan) == []  # nothing planned: no order, no pieces


def test_missing_file_gives_none(tmp_path, caplog):
    with caplog.at_level(logging.INFO, logger="hil.planning.plan_store"):
        assert load_plan(tmp_path, ENV, REQ) is None
    assert "no cached plan" in caplog.text


def _assert_rejected(tmp_path, caplog, path: Path, match: str, env: str = ENV, req: str = REQ) -> None:
    with pytest.raises(PlanFileError, match=match) as exc:
        load_plan_file(path, env, req)
    assert exc.value.path == path and exc.value.reason in str(exc.value)
    with caplog.at_level(logging.WARNING, logger="hil.planning.plan_store"):
        assert load_plan(path.parent, env, req) is None
    assert exc.value.reason in caplog.text


def test_truncated_file_is_rejected(tmp_path, caplog):
    path = save_plan(_plan(), tmp_path)
    raw = path.read_bytes()
    for cut in (len(raw) // 2, len(raw) - 3, 0):
        path.write_bytes(raw[:cut])
        _assert_rejected(tmp_path, caplog, path, "truncated")


def test_edited_number_is_rejected(tmp_path, caplog):
    path = save_plan(_plan(), tmp_path)
    text = path.read_text()
    i = text.index('"q": [')
    i += next(k for k, c in enumerate(text[i:]) if c in "123456789")  # first significant digit of q
    edited = text[:i] + ("2" if text[i] != "2" else "3") + text[i + 1:]
    path.write_text(edited)
    _assert_rejected(tmp_path, caplog, path, "integrity check failed.*edited")


def test_edited_id_is_rejected(tmp_path, caplog):
    path = save_plan(_plan(), tmp_path)
    path.write_text(path.read_text().replace(f'"request_id": "{REQ}"', f'"request_id": "{OTHER_REQ}"'))
    _assert_rejected(tmp_path, caplog, path, "integrity check failed")


def test_foreign_environment_is_rejected(tmp_path, caplog):
    src = save_plan(_plan(env=OTHER_ENV), tmp_path / "other")
    path = plan_path(tmp_path, ENV, REQ)
    path.write_bytes(src.read_bytes())  # an intact file under the name of the current ids
    _assert_rejected(tmp_path, caplog, path, "another environment")


def test_foreign_request_is_rejected(tmp_path, caplog):
    src = save_plan(_plan(req=OTHER_REQ), tmp_path / "other")
    path = plan_path(tmp_path, ENV, REQ)
    path.write_bytes(src.read_bytes())
    _assert_rejected(tmp_path, caplog, path, "another trajectory request")


def test_wrong_version_is_rejected(tmp_path, caplog):
    path = save_plan(_plan(), tmp_path)
    _rewrite(path, lambda doc: doc.update(version=FORMAT_VERSION + 1))
    _assert_rejected(tmp_path, caplog, path, "wrong format version")


def test_not_a_plan_file_is_rejected(tmp_path, caplog):
    path = plan_path(tmp_path, ENV, REQ)
    path.write_text('{"hello": 1}')
    _assert_rejected(tmp_path, caplog, path, "not a plan file")


def _set_piece_start(doc, k, j, delta):
    doc["data"]["pieces"][k]["waypoints"][0][j] += delta


BROKEN = {
    "piece start off by 1e-3 rad": (lambda doc: _set_piece_start(doc, 2, 3, 1e-3), "does not chain"),
    "piece ends elsewhere": (lambda doc: doc["data"]["pieces"][0]["waypoints"][-1].__setitem__(0, 0.5),
                             "does not chain"),
    "pieces swapped": (lambda doc: doc["data"]["pieces"].reverse(), "must chain"),
    "piece missing": (lambda doc: doc["data"]["pieces"].pop(), "4 planned way-points"),
    "planned q not finite": (lambda doc: doc["data"]["q"].__setitem__(0, None), "non-finite"),
    "unknown status": (lambda doc: doc["data"]["status"].__setitem__(2, "maybe"), "unknown value"),
    "order misses a planned way-point": (lambda doc: (doc["data"]["status"].__setitem__(2, "planned"),
                                                      doc["data"]["q"].__setitem__(2, [0.0] * 7)),
                                         "not the set of planned"),
    "unplanned q not NaN": (lambda doc: doc["data"]["q"].__setitem__(4, [0.0] * 7), "not NaN"),
    "short direction": (lambda doc: doc["data"]["directions"][1].pop(), "malformed"),
    "durations count": (lambda doc: doc["data"]["pieces"][1]["durations_s"].append(1.0), "durations for"),
    "negative duration": (lambda doc: doc["data"]["pieces"][1]["durations_s"].__setitem__(0, -1.0),
                          "negative"),
    "summary": (lambda doc: doc["meta"]["summary"].__setitem__("planned", 5), "summary"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_inconsistent_content_is_rejected(tmp_path, caplog, case):
    edit, match = BROKEN[case]
    path = save_plan(_plan(), tmp_path)
    _rewrite(path, edit)
    _assert_rejected(tmp_path, caplog, path, f"inconsistent content.*({match})")


def test_save_refuses_an_inconsistent_plan(tmp_path):
    plan = _plan()
    bad_piece = dataclasses.replace(plan.pieces[1], waypoints=plan.pieces[1].waypoints + 0.01)
    broken = dataclasses.replace(plan, pieces=(plan.pieces[0], bad_piece) + plan.pieces[2:])
    with pytest.raises(ValueError, match="does not chain"):
        save_plan(broken, tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_a_replan_replaces_a_rejected_file(tmp_path):
    path = save_plan(_plan(), tmp_path)
    path.write_bytes(path.read_bytes()[:100])
    assert load_plan(tmp_path, ENV, REQ) is None
    save_plan(_plan(), tmp_path)
    assert load_plan(tmp_path, ENV, REQ) == _plan()


def test_archived_copy_can_be_read_without_ids_but_is_still_verified(tmp_path):
    src = save_plan(_plan(env=OTHER_ENV), tmp_path)
    copy_path = tmp_path / "run" / "plan.json"
    copy_path.parent.mkdir()
    copy_path.write_bytes(src.read_bytes())
    assert load_plan_file(copy_path) == _plan(env=OTHER_ENV)
    with pytest.raises(PlanFileError, match="another environment"):
        load_plan_file(copy_path, ENV)
    copy_path.write_bytes(src.read_bytes()[:-40])
    with pytest.raises(PlanFileError, match="truncated"):
        load_plan_file(copy_path)
