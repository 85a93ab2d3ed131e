"""The sha256 identifiers of the environment (configuration space) and of the trajectory request.

The paper (Pekel et al., section "Path planning") gives every plan two identifiers: one of the
arm's environment, the *configuration space*, and one of the trajectory the user requested.
A cached plan is reused only when both match. Both are the sha256 (lowercase hex, 64
characters) of the canonical JSON (``canonical_json``) of a payload built from the scenario.

``environment_id(scene_description, scenario)`` hashes::

    {"schema":   "hil.environment/1",        # changes when this derivation changes
     "scene":    [...],                      # every collision object of the planning scene, as
                                             # PlanningScene.describe() gives them, sorted by their
                                             # canonical JSON (the set matters, not the order)
     "lab":      asdict(scenario.lab),       # the lab geometry, including the robot base pose
     "holder":   asdict(scenario.holder),    # gripper shape and sizes, cylinder, helix, payload
     "sample":   asdict(scenario.sample),
     "robot":    {"model": scenario.robot.model,
                  "limits": {q_min, q_max, dq_max, ddq_max, dddq_max, tau_max}},  # limits_for(model)
     "capsules": {"links": LINK_CAPSULES,    # the arm's capsule model, link -> [[p0, p1, r], ...]
                  "holder": holder_capsules(holder, sample)}}

``request_id(scenario)`` hashes::

    {"schema":       "hil.request/1",
     "trajectory":   {"kind", "n_side", "count", "circular_count", "order"},  # all of trajectory.*
     "speed_factor": scenario.speed_factor,  # the timing of every piece depends on it
     "start_deg":    scenario.robot.home_deg,  # the plan starts at the home configuration
     "planning":     asdict(scenario.planning) without "workers" and "cache_dir",
     "selection":    {select_count, select_target, **asdict(scenario.selection)}}  # kind "selected" only

All three trajectory parameters are hashed whatever the kind (a circular request also carries
n_side and count): conservative, a change never reuses a plan it should not. The start (home)
configuration is part of the request because the first piece of every plan starts there; the
whole ``lab`` section is part of the environment because the robot base pose and the lab
geometry change every configuration even where no collision object moves. Not hashed by either
id: ``name``, ``seed``, ``run.*`` (output directory, exposure, recoveries), ``driver.*``,
``sim.*``, the box emulation (``box.*``), ``faults``, ``demo.*``, ``planning.workers`` and
``planning.cache_dir`` -- none of them changes the plan.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np

from drivers.robot_model import LINK_CAPSULES, holder_capsules, limits_for

if TYPE_CHECKING:  # pragma: no cover
    from drivers.config import Scenario

__all__ = ["canonical_json", "sha256_hex", "environment_id", "request_id",
           "environment_payload", "request_payload", "ENVIRONMENT_SCHEMA", "REQUEST_SCHEMA"]

#: Version tags hashed into the ids: bump them when what goes into an id changes.
ENVIRONMENT_SCHEMA = "hil.environment/1"
REQUEST_SCHEMA = "hil.request/2"  # 2: the ordering optimises the leg from the start pose

#: planning.* keys that do not change the plan (excluded from the request id).
_PLANNING_NOT_HASHED = ("workers", "cache_dir")


# ---------------------------------------------------------------------------------------
# canonical JSON

def canonical_json(obj: Any) -> bytes:
    """Deterministic UTF-8 JSON of ``obj``: the bytes hashed by the identifiers.

    Rules: object keys sorted (keys must be str, or int which is written as its decimal
    string; two keys that become the same string are an error); no whitespace; tuples and
    lists both as arrays; numpy arrays as nested arrays and numpy scalars as Python numbers;
    dataclass instances as their ``dataclasses.asdict``; bools as true/false; ints exactly;
    floats with ``repr`` (the shortest text that parses back to the same double, so 0.1 is
    ``0.1`` and 1.0 is ``1.0``, distinct from the int ``1``); strings ASCII-escaped. NaN and
    +-inf are rejected (JSON has no such numbers) with a ``ValueError`` naming where they are.
    Other types raise ``TypeError``.
    """
    parts: list[str] = []
    _emit(obj, parts, "$")
    return "".join(parts).encode("utf-8")


def _emit(obj: Any, out: list[str], where: str) -> None:
    if obj is None:
        out.append("null")
    elif isinstance(obj, (bool, np.bool_)):
        out.append("true" if obj else "false")
    elif isinstance(obj, (int, np.integer)):
        out.append(str(int(obj)))
    elif isinstance(obj, (float, np.floating)):
        f = float(obj)
        if not math.isfinite(f):
            raise ValueError(f"canonical_json: non-finite number {f!r} at {where}; "
                             "NaN and infinity have no JSON form")
        out.append(repr(f))
    elif isinstance(obj, str):
        out.append(json.dumps(obj, ensure_ascii=True))
    elif isinstance(obj, dict):
        items = {}
        for k, v in obj.items():
            if isinstance(k, (bool, np.bool_)) or not isinstance(k, (str, int, np.integer)):
                raise TypeError(f"canonical_json: key {k!r} at {where} is {type(k).__name__}, "
                                "expected str or int")
            ks = k if isinstance(k, str) else str(int(k))
            if ks in items:
                raise ValueError(f"canonical_json: keys {k!r} and {ks!r} at {where} are the same "
                                 "JSON key")
            items[ks] = v
        out.append("{")
        for i, ks in enumerate(sorted(items)):
            if i:
                out.append(",")
            out.append(json.dumps(ks, ensure_ascii=True))
            out.append(":")
            _emit(items[ks], out, f"{where}.{ks}")
        out.append("}")
    elif isinstance(obj, (list, tuple)):
        _emit_seq(obj, out, where)
    elif isinstance(obj, np.ndarray):
        if obj.ndim == 0:
            _emit(obj.item(), out, where)
        else:  # tolist gives Python scalars; complex or datetime elements are rejected there
            _emit_seq(obj.tolist(), out, where)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        _emit(dataclasses.asdict(obj), out, where)
    else:
        raise TypeError(f"canonical_json: {type(obj).__name__} at {where} has no canonical JSON form")


def _emit_seq(seq: Iterable[Any], out: list[str], where: str) -> None:
    out.append("[")
    for i, v in enumerate(seq):
        if i:
            out.append(",")
        _emit(v, out, f"{where}[{i}]")
    out.append("]")


def sha256_hex(obj: Any) -> str:
    """sha256 (lowercase hex) of ``canonical_json(obj)``."""
    return hashlib.sha256(canonical_json(obj)).hexdigest()


# ---------------------------------------------------------------------------------------
# the two identifiers

def environment_payload(scene_description: list[dict], scenario: "Scenario") -> dict:
    """What ``environment_id`` hashes (see the module docstring); for inspection and tests."""
    if not isinstance(scene_description, (list, tuple)):
        raise TypeError(f"scene_description must be a list of dicts (PlanningScene.describe()), "
                        f"got {type(scene_description).__name__}")
    for i, obj in enumerate(scene_description):
        if not isinstance(obj, dict):
            raise TypeError(f"scene_description[{i}] is {type(obj).__name__}, expected a dict")
    scene = sorted(scene_description, key=canonical_json)
    lim = limits_for(scenario.robot.model)
    return {
        "schema": ENVIRONMENT_SCHEMA,
        "scene": scene,
        "lab": dataclasses.asdict(scenario.lab),
        "holder": dataclasses.asdict(scenario.holder),
        "sample": dataclasses.asdict(scenario.sample),
        "robot": {"model": scenario.robot.model,
                  "limits": {name: getattr(lim, name) for name in
                             ("q_min", "q_max", "dq_max", "ddq_max", "dddq_max", "tau_max")}},
        "capsules": {"links": LINK_CAPSULES,
                     "holder": holder_capsules(scenario.holder, scenario.sample)},
    }


def environment_id(scene_description: list[dict], scenario: "Scenario") -> str:
    """sha256 hex of the arm's environment: the collision objects of the planning scene, the
    lab, holder and sample config, the robot model with its official limits and the capsule
    model (exact contents: module docstring).

    Args:
        scene_description: every collision object of the planning scene, one dict each
            (PlanningScene.describe()); lengths in m, angles in rad as that function gives them.
        scenario: the validated scenario.
    """
    return sha256_hex(environment_payload(scene_description, scenario))


def request_payload(scenario: "Scenario") -> dict:
    """What ``request_id`` hashes (see the module docstring); for inspection and tests."""
    t = scenario.trajectory
    planning = dataclasses.asdict(scenario.planning)
    for key in _PLANNING_NOT_HASHED:
        planning.pop(key, None)
    out: dict = {
        "schema": REQUEST_SCHEMA,
        "trajectory": {"kind": t.kind, "n_side": t.n_side, "count": t.count,
                       "circular_count": t.circular_count, "order": t.order},
        "speed_factor": scenario.speed_factor,
        "start_deg": scenario.robot.home_deg,
        "planning": planning,
    }
    if t.kind == "selected":  # only then: the ids of every other plan stay what they were
        out["selection"] = {"select_count": t.select_count, "select_target": t.select_target,
                            **dataclasses.asdict(scenario.selection)}
    return out


def request_id(scenario: "Scenario") -> str:
    """sha256 hex of the trajectory request: trajectory.* (kind, n_side, count, circular_count,
    order), speed_factor, the start (home) configuration and planning.* except workers and
    cache_dir (exact contents: module docstring)."""
    return sha256_hex(request_payload(scenario))
