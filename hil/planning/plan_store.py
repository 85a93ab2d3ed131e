"""The on-disk plan format and the plan cache.

A plan is cached under its two identifiers (``hil.planning.identifiers``): the environment id (the
configuration space) and the request id (the trajectory asked for). It is reused only when
the file is intact and both ids inside it equal the current ones; otherwise the caller
replans, as the paper does.

File
----
One UTF-8 JSON file per plan, ``<cache_dir>/plan-<env_id[:16]>-<request_id[:16]>.json``,
written atomically (``hil.common.atomic``: a temporary file in the same directory, fsync, ``os.replace``), so a
crash never leaves a half-written file under the final name. The layout is meant to be read
by people: the header first, one key per line, every joint configuration or direction on
its own line. Top level, in this order::

    {
      "format":  "hil-plan",          # what this file is
      "version": 2,                   # FORMAT_VERSION; other versions are rejected
      "sha256":  "<64 hex>",          # integrity: sha256 of canonical_json(document without "sha256")
      "meta": {
        "env_id":     "<64 hex>",     # hil.planning.identifiers.environment_id
        "request_id": "<64 hex>",     # hil.planning.identifiers.request_id
        "created":    "2025-01-31T12:00:00+00:00",   # ISO 8601, informational only
        "kind":       "spherical",    # trajectory kind (trajectory.kind)
        "summary": {                  # redundant counts for a reader; checked on load
          "waypoints": N, "planned": M, "unreachable_ik": ..., "unreachable_path": ...,
          "not_selected": ...,        # (only when some way-point is: trajectory.kind = "selected")
          "pieces": M, "motion_time_s": sum of every piece's durations
        }
      },
      "data": {
        "start_q":    [7 floats],           # rad, J1..J7: where the plan starts (home)
        "directions": [[x, y, z], ...],     # N unit view directions of the way-points (lab frame)
        "pixels":     [int, ...],           # N way-point ids (HEALPix pixel index, or circle index)
        "status":     ["planned" | "unreachable_ik" | "unreachable_path" | "not_selected", ...],   # N
        "q":          [[7 floats] | null, ...],   # N chosen configurations, rad; null = not planned
        "order":      [int, ...],           # M indices of the planned way-points, visiting order
        "valid_counts": [int, ...],         # N valid IK configurations found per way-point (-1: unknown)
        "clearance_m": [float | null, ...], # N clearance of the chosen configuration, m (null: none)
        "pieces": [                         # M pieces: start -> order[0] -> order[1] -> ...
          {"from": -1 | int,                # way-point index the piece leaves (-1: start_q)
           "to": int,                       # way-point index it reaches
           "method": "straight" | ...,      # how it was planned (informational)
           "durations_s": [k-1 floats],     # s, Ruckig time of each straight sub-segment
           "waypoints": [[7 floats], ...]}  # k >= 2 joint configurations, rad, both ends included
        ]
      }
    }

Numbers are written with ``repr`` (shortest round-trip text), so loading gives every float
back bit for bit. ``q`` rows of way-points that were not planned are NaN in memory and
``null`` in the file (JSON has no NaN).

Checks on load (``load_plan_file`` raises ``PlanFileError`` naming the first failed one):
the file is readable and complete JSON (a truncated file fails here); ``format`` and
``version`` are this format's; ``sha256`` matches the content (an edited number fails
here); ``meta.env_id`` / ``meta.request_id`` equal the expected ids (a plan for another
environment or request, "foreign", fails here; an id passed as None is not compared, which
is only for reading an archived copy, e.g. a run directory's plan.json for a report); and the
content is consistent (``check_plan``): shapes N x 3, N, N, N x 7, M, 7; statuses from the allowed set; q finite
exactly on the planned rows and NaN elsewhere; ``order`` a permutation of the planned
way-points; pieces chaining start_q -> q[order[0]] -> q[order[1]] -> ... with equal ends
(within CHAIN_TOL_RAD) and ``from``/``to`` following ``order``; k - 1 finite non-negative
durations per piece; every joint value finite; the summary equal to the recomputed one.

``load_plan`` returns None (and logs the reason at WARNING on logger ``hil.planning.plan_store``;
a missing file at INFO) so the caller replans; ``save_plan`` refuses an inconsistent plan
with ``ValueError``.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, cast

import numpy as np

from hil.common.atomic import atomic_write_text
from hil.planning.identifiers import canonical_json

__all__ = ["Piece", "Plan", "PlanFileError", "PlanCacheError", "STATUSES", "FORMAT", "FORMAT_VERSION", "CHAIN_TOL_RAD",
           "plan_path", "save_plan", "save_plan_file", "plan_file_text", "load_plan", "load_plan_file",
           "check_plan", "now_iso"]

log = logging.getLogger("hil.planning.plan_store")

FORMAT = "hil-plan"
FORMAT_VERSION = 2  # 2: valid_counts and clearance_m per way-point
#: Way-point statuses of a plan.
STATUSES = ("planned", "unreachable_ik", "unreachable_path", "not_selected")
#: Statuses counted in ``meta.summary`` only when some way-point has them (so the files of the
#: plans made before them keep their summary).
_OPTIONAL_STATUSES = ("not_selected",)
#: Largest joint difference, rad, between the ends of consecutive pieces (and between a piece
#: end and its way-point's q): both are copies of the same configuration, so only roundoff of
#: a planner that recomputes them is allowed; 1e-9 rad is ~1e-9 m at the flange.
CHAIN_TOL_RAD = 1e-9
_N_JOINTS = 7
_HEX64 = re.compile(r"[0-9a-f]{64}")


class PlanFileError(Exception):
    """A plan file that must not be used; ``reason`` says why, ``path`` which file."""

    def __init__(self, path: "str | Path", reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


def now_iso() -> str:
    """The current UTC time as an ISO 8601 string (seconds), for ``Plan.created``."""
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


def _frozen_array(a: Any, dtype: Any) -> np.ndarray:
    arr = np.array(a, dtype=dtype)  # always a copy: the caller's array stays theirs
    arr.setflags(write=False)
    return arr


def _same_array(a: np.ndarray, b: np.ndarray) -> bool:
    """Bitwise equality: dtype, shape and bytes (NaN equals NaN of the same bits)."""
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@dataclass(frozen=True, eq=False)
class Piece:
    """One planned joint path between two consecutive stops of the plan.

    Attributes:
        from_index: way-point index the piece leaves (-1: the plan's start_q).
        to_index: way-point index the piece reaches.
        waypoints: (k, 7) joint configurations, rad, J1..J7, k >= 2, both ends included;
            consecutive rows are joined by straight joint-space segments.
        durations_s: k - 1 durations, s, one per straight sub-segment (rest to rest).
        method: how the piece was planned (e.g. "straight", "rrtconnect"), informational.
    """

    from_index: int
    to_index: int
    waypoints: np.ndarray
    durations_s: tuple[float, ...]
    method: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "waypoints", _frozen_array(self.waypoints, np.float64))
        object.__setattr__(self, "durations_s", tuple(float(d) for d in self.durations_s))
        object.__setattr__(self, "from_index", int(self.from_index))
        object.__setattr__(self, "to_index", int(self.to_index))

    @property
    def duration_s(self) -> float:
        """Total time of the piece, s."""
        return math.fsum(self.durations_s)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Piece):
            return NotImplemented
        return (self.from_index == other.from_index and self.to_index == other.to_index
                and self.method == other.method and _same_array(self.waypoints, other.waypoints)
                and np.array(self.durations_s).tobytes() == np.array(other.durations_s).tobytes())

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class Plan:
    """A planned trajectory: the way-points, their status and configuration, and the pieces.

    Attributes:
        env_id, request_id: the identifiers (hil.planning.identifiers) the plan was made for.
        created: ISO 8601 time of planning, informational.
        kind: trajectory kind ("spherical" or "circular").
        directions: (N, 3) unit view directions of the way-points, lab frame.
        pixels: (N,) int way-point ids (HEALPix pixel index, or index on the circle).
        status: (N,) str, one of STATUSES per way-point.
        q: (N, 7) chosen joint configuration per way-point, rad; NaN rows where not planned.
        order: (M,) int indices of the planned way-points in visiting order.
        start_q: (7,) joint configuration the plan starts at, rad.
        pieces: M pieces, start -> order[0] -> order[1] -> ... -> order[M-1].
        valid_counts: (N,) int, valid IK configurations the planner found per way-point (the
            complete search: every valid grid configuration); -1 where unknown.
        clearance_m: (N,) float, clearance of the chosen configuration in the planning scene,
            m; NaN where not planned or unknown.

    Arrays are copied to read-only float64 / int64 / str arrays on construction. Equality is
    bitwise on every array.
    """

    env_id: str
    request_id: str
    created: str
    kind: str
    directions: np.ndarray
    pixels: np.ndarray
    status: np.ndarray
    q: np.ndarray
    order: np.ndarray
    start_q: np.ndarray
    pieces: tuple[Piece, ...] = field(default=())
    valid_counts: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    clearance_m: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        n = len(np.asarray(self.status))
        if np.asarray(self.valid_counts).size == 0 and n:
            object.__setattr__(self, "valid_counts", np.full(n, -1, dtype=np.int64))
        if np.asarray(self.clearance_m).size == 0 and n:
            object.__setattr__(self, "clearance_m", np.full(n, np.nan))
        for name, dtype in (("directions", np.float64), ("pixels", np.int64), ("q", np.float64),
                            ("order", np.int64), ("start_q", np.float64), ("valid_counts", np.int64),
                            ("clearance_m", np.float64)):
            object.__setattr__(self, name, _frozen_array(getattr(self, name), dtype))
        object.__setattr__(self, "status", _frozen_array(self.status, str))
        if self.directions.size == 0:
            object.__setattr__(self, "directions", _frozen_array(self.directions.reshape(0, 3), np.float64))
        if self.q.size == 0:
            object.__setattr__(self, "q", _frozen_array(self.q.reshape(0, _N_JOINTS), np.float64))
        object.__setattr__(self, "pieces", tuple(self.pieces))

    @property
    def planned(self) -> np.ndarray:
        """(N,) bool: the way-points with status "planned"."""
        return self.status == "planned"

    @property
    def motion_time_s(self) -> float:
        """Sum of every piece's durations, s."""
        return math.fsum(d for p in self.pieces for d in p.durations_s)

    def summary(self) -> dict:
        """Counts per status, pieces and total motion time (the file's ``meta.summary``)."""
        counts = {s: int(np.count_nonzero(self.status == s)) for s in STATUSES}
        counts = {s: c for s, c in counts.items() if c or s not in _OPTIONAL_STATUSES}
        return {"waypoints": int(self.status.shape[0]), **counts, "pieces": len(self.pieces),
                "motion_time_s": self.motion_time_s}

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Plan):
            return NotImplemented
        return (self.env_id == other.env_id and self.request_id == other.request_id
                and self.created == other.created and self.kind == other.kind
                and all(_same_array(getattr(self, n), getattr(other, n))
                        for n in ("directions", "pixels", "status", "q", "order", "start_q", "valid_counts",
                                  "clearance_m"))
                and self.pieces == other.pieces)

    __hash__ = None  # type: ignore[assignment]


# ---------------------------------------------------------------------------------------
# consistency

def check_plan(plan: Plan) -> list[str]:
    """Every inconsistency of ``plan`` (empty list: consistent). See the module docstring."""
    p: list[str] = []
    for name in ("env_id", "request_id"):
        v = getattr(plan, name)
        if not isinstance(v, str) or not _HEX64.fullmatch(v):
            p.append(f"{name} = {v!r}: expected 64 lowercase hex digits (a sha256)")
    if not isinstance(plan.created, str):
        p.append(f"created = {plan.created!r}: expected an ISO time string")
    if not isinstance(plan.kind, str) or not plan.kind:
        p.append(f"kind = {plan.kind!r}: expected a trajectory kind")

    d, px, st, q, order, start = plan.directions, plan.pixels, plan.status, plan.q, plan.order, plan.start_q
    if d.ndim != 2 or d.shape[1] != 3:
        p.append(f"directions has shape {d.shape}, expected (N, 3)")
        return p
    n = d.shape[0]
    for name, a, shape in (("pixels", px, (n,)), ("status", st, (n,)), ("q", q, (n, _N_JOINTS)),
                           ("start_q", start, (_N_JOINTS,)), ("valid_counts", plan.valid_counts, (n,)),
                           ("clearance_m", plan.clearance_m, (n,))):
        if a.shape != shape:
            p.append(f"{name} has shape {a.shape}, expected {shape} (N = {n} way-points)")
    if order.ndim != 1:
        p.append(f"order has shape {order.shape}, expected (M,)")
    if p:
        return p
    if not np.all(np.isfinite(d)):
        p.append("directions has non-finite values")
    elif n and np.max(np.abs(np.linalg.norm(d, axis=1) - 1.0)) > 1e-6:
        p.append("directions are not unit vectors (|norm - 1| > 1e-6)")
    bad = sorted(set(st.tolist()) - set(STATUSES))
    if bad:
        p.append(f"status has unknown value(s) {bad}, allowed {list(STATUSES)}")
    if not np.all(np.isfinite(start)):
        p.append("start_q has non-finite joint values")
    planned = st == "planned"
    fin = np.isfinite(q)
    rows_bad = np.flatnonzero(planned & ~fin.all(axis=1))
    if rows_bad.size:
        p.append(f"q of planned way-point(s) {rows_bad[:5].tolist()} has non-finite joint values")
    rows_bad = np.flatnonzero(~planned & ~np.isnan(q).all(axis=1))
    if rows_bad.size:
        p.append(f"q of way-point(s) {rows_bad[:5].tolist()} that are not planned is not NaN")
    if order.size and (order.min() < 0 or order.max() >= n):
        p.append(f"order has indices outside 0..{n - 1}")
        return p
    if len(set(order.tolist())) != order.size:
        p.append("order visits a way-point twice")
    if set(order.tolist()) != set(np.flatnonzero(planned).tolist()):
        p.append(f"order ({order.size} way-points) is not the set of planned way-points "
                 f"({int(planned.sum())})")
    if p:
        return p

    if len(plan.pieces) != order.size:
        p.append(f"{len(plan.pieces)} pieces for {order.size} planned way-points, expected one each")
        return p
    prev_index, prev_q = -1, start
    for k, pc in enumerate(plan.pieces):
        where = f"piece {k}"
        if not isinstance(pc, Piece):
            p.append(f"{where} is {type(pc).__name__}, expected Piece")
            return p
        if pc.from_index != prev_index or pc.to_index != int(order[k]):
            p.append(f"{where} goes {pc.from_index} -> {pc.to_index}, expected {prev_index} -> {int(order[k])} "
                     "(pieces must chain start -> order[0] -> order[1] -> ...)")
            return p
        w = pc.waypoints
        if w.ndim != 2 or w.shape[1] != _N_JOINTS or w.shape[0] < 2:
            p.append(f"{where} waypoints have shape {w.shape}, expected (k >= 2, 7)")
            return p
        if not np.all(np.isfinite(w)):
            p.append(f"{where} has non-finite joint values")
            return p
        if len(pc.durations_s) != w.shape[0] - 1:
            p.append(f"{where} has {len(pc.durations_s)} durations for {w.shape[0] - 1} sub-segments")
        elif not all(math.isfinite(t) and t >= 0.0 for t in pc.durations_s):
            p.append(f"{where} has a negative or non-finite duration")
        if not isinstance(pc.method, str) or not pc.method:
            p.append(f"{where} method = {pc.method!r}: expected a non-empty string")
        gap = float(np.max(np.abs(w[0] - prev_q)))
        if not gap <= CHAIN_TOL_RAD:
            src = "start_q" if prev_index < 0 else f"q[{prev_index}]"
            p.append(f"{where} does not chain: its first configuration is {gap:.3g} rad from {src} "
                     f"(allowed {CHAIN_TOL_RAD:g} rad)")
        target = q[pc.to_index]
        gap = float(np.max(np.abs(w[-1] - target)))
        if not gap <= CHAIN_TOL_RAD:
            p.append(f"{where} does not chain: its last configuration is {gap:.3g} rad from "
                     f"q[{pc.to_index}] (allowed {CHAIN_TOL_RAD:g} rad)")
        if p:
            return p
        prev_index, prev_q = pc.to_index, w[-1]
    return p


# ---------------------------------------------------------------------------------------
# (de)serialisation

def plan_path(cache_dir: "str | Path", env_id: str, request_id: str) -> Path:
    """``<cache_dir>/plan-<env_id[:16]>-<request_id[:16]>.json``."""
    return Path(cache_dir) / f"plan-{env_id[:16]}-{request_id[:16]}.json"


def _to_document(plan: Plan) -> dict:
    q_rows = [None if not np.all(np.isfinite(row)) else row.tolist() for row in plan.q]
    doc = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "meta": {"env_id": plan.env_id, "request_id": plan.request_id, "created": plan.created,
                 "kind": plan.kind, "summary": plan.summary()},
        "data": {
            "start_q": plan.start_q.tolist(),
            "directions": plan.directions.tolist(),
            "pixels": plan.pixels.tolist(),
            "status": plan.status.tolist(),
            "q": q_rows,
            "order": plan.order.tolist(),
            "valid_counts": plan.valid_counts.tolist(),
            "clearance_m": [None if not math.isfinite(c) else c for c in plan.clearance_m.tolist()],
            "pieces": [{"from": pc.from_index, "to": pc.to_index, "method": pc.method,
                        "durations_s": list(pc.durations_s), "waypoints": pc.waypoints.tolist()}
                       for pc in plan.pieces],
        },
    }
    return doc


def _body_sha256(doc: dict) -> str:
    return hashlib.sha256(canonical_json({k: v for k, v in doc.items() if k != "sha256"})).hexdigest()


def _readable(obj: Any, indent: str = "") -> str:
    """JSON with one key per line and one innermost row per line; leaves in canonical form."""
    inner = indent + "  "
    if isinstance(obj, dict) and obj:
        items = [f"{inner}{json.dumps(k)}: {_readable(v, inner)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    if isinstance(obj, list) and obj and any(isinstance(v, (list, dict)) for v in obj):
        items = [f"{inner}{_readable(v, inner)}" for v in obj]
        return "[\n" + ",\n".join(items) + "\n" + indent + "]"
    return canonical_json(obj).decode("ascii")


def plan_file_text(plan: Plan) -> str:
    """The file content of ``plan`` (see the module docstring). Raises ValueError (listing
    every problem) for an inconsistent plan."""
    problems = check_plan(plan)
    if problems:
        raise ValueError("refusing to save an inconsistent plan:\n" + "\n".join(f"  - {x}" for x in problems))
    doc = _to_document(plan)
    ordered = {"format": doc["format"], "version": doc["version"], "sha256": _body_sha256(doc),
               "meta": doc["meta"], "data": doc["data"]}
    return _readable(ordered) + "\n"


def save_plan_file(plan: Plan, path: "str | Path") -> Path:
    """Write ``plan`` atomically to ``path`` (``hil.common.atomic``: the file is either the old one or
    complete; a failed write raises ``FileWriteError`` naming ``path``). Raises ValueError for an
    inconsistent plan. Used for the cache and for a run directory's ``plan.json``."""
    return atomic_write_text(path, plan_file_text(plan), encoding="ascii")


class PlanCacheError(OSError):
    """The plan cache file cannot be written, for a reason the user must fix (the message says how)."""

    def __str__(self) -> str:
        return str(self.strerror)


def save_plan(plan: Plan, cache_dir: "str | Path") -> Path:
    """Write ``plan`` atomically to its file in ``cache_dir`` (created if missing).

    Returns the path. Raises ValueError (listing every problem) for an inconsistent plan,
    ``PlanCacheError`` when a directory stands at the cache file's path, another OSError
    (``FileWriteError`` naming the file) when the write fails otherwise.
    """
    path = plan_path(cache_dir, plan.env_id, plan.request_id)
    try:
        return save_plan_file(plan, path)
    except OSError as exc:
        if not path.is_dir():
            raise
        raise PlanCacheError(exc.errno, f"cannot write the plan cache file {path}: it is a directory; remove that "
                                        f"directory, or choose another planning.cache_dir") from exc


def _reject(path: Path, reason: str) -> PlanFileError:
    return PlanFileError(path, reason)


def _array(path: Path, value: Any, dtype: Any, name: str, row_len: Optional[int] = None) -> np.ndarray:
    """A JSON list as an array, with type errors as PlanFileError."""
    try:
        if row_len is not None:
            if not isinstance(value, list):
                raise TypeError("not a list")
            for i, r in enumerate(value):
                if r is not None and (not isinstance(r, list) or len(r) != row_len):
                    raise TypeError(f"row {i} is not a list of {row_len} numbers")
            rows = [[math.nan] * row_len if r is None else r for r in value]
            arr = np.array(rows, dtype=dtype)
            return arr.reshape(0, row_len) if arr.size == 0 else arr
        if dtype is np.int64:
            if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
                raise TypeError("not a list of integers")
        elif dtype is str:
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise TypeError("not a list of strings")
        elif not isinstance(value, list) or not all(
                isinstance(v, (int, float, list)) and not isinstance(v, bool) for v in value):
            raise TypeError("not a list of numbers")
        return np.array(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise _reject(path, f"inconsistent content: data.{name} is malformed ({exc})") from None


def load_plan_file(path: "str | Path", expected_env_id: Optional[str] = None,
                   expected_request_id: Optional[str] = None) -> Plan:
    """Read and verify one plan file; raises PlanFileError saying why it cannot be used.

    The checks, in order: readable, complete JSON (truncated files fail), format and version,
    sha256 of the content (edited files fail), the two ids (foreign files fail), consistency
    (check_plan). An expected id given as None is not compared: only for reading an archived
    plan (e.g. a run directory's copy for a report), never for a plan that is to be executed.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise _reject(path, "no such file") from None
    except OSError as exc:
        raise _reject(path, f"cannot read: {exc.strerror or exc}") from None
    if not raw.strip():
        raise _reject(path, "empty file (truncated)")
    try:
        doc = json.loads(raw.decode("utf-8"), parse_constant=_no_constant)
    except (UnicodeDecodeError, json.JSONDecodeError, ValueError) as exc:
        raise _reject(path, f"not complete JSON (truncated or corrupted): {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise _reject(path, f"not a plan file (format {got!r}, expected {FORMAT!r})")
    if doc.get("version") != FORMAT_VERSION:
        raise _reject(path, f"wrong format version {doc.get('version')!r}, this software reads "
                            f"version {FORMAT_VERSION}")
    stored = doc.get("sha256")
    try:
        actual = _body_sha256(doc)
    except (TypeError, ValueError) as exc:
        raise _reject(path, f"content cannot be hashed: {exc}") from None
    if stored != actual:
        raise _reject(path, f"integrity check failed: the content's sha256 is {actual[:16]}..., the file "
                            f"records {str(stored)[:16]}... (the file was edited or corrupted)")
    meta, data = doc.get("meta"), doc.get("data")
    if not isinstance(meta, dict) or not isinstance(data, dict):
        raise _reject(path, "inconsistent content: 'meta' and 'data' must be objects")
    env_id, req_id = meta.get("env_id"), meta.get("request_id")
    if expected_env_id is not None and env_id != expected_env_id:
        raise _reject(path, f"foreign plan: made for another environment (env_id {str(env_id)[:16]}..., "
                            f"expected {expected_env_id[:16]}...)")
    if expected_request_id is not None and req_id != expected_request_id:
        raise _reject(path, f"foreign plan: made for another trajectory request (request_id "
                            f"{str(req_id)[:16]}..., expected {expected_request_id[:16]}...)")
    missing = [k for k in ("start_q", "directions", "pixels", "status", "q", "order", "valid_counts",
                           "clearance_m", "pieces") if k not in data]
    if missing:
        raise _reject(path, f"inconsistent content: data lacks {missing}")
    pieces = []
    if not isinstance(data["pieces"], list):
        raise _reject(path, "inconsistent content: data.pieces is not a list")
    for k, pc in enumerate(data["pieces"]):
        if not isinstance(pc, dict) or set(pc) != {"from", "to", "method", "durations_s", "waypoints"}:
            raise _reject(path, f"inconsistent content: piece {k} is malformed")
        if not all(isinstance(pc[x], int) and not isinstance(pc[x], bool) for x in ("from", "to")):
            raise _reject(path, f"inconsistent content: piece {k} from/to are not integers")
        pieces.append(Piece(pc["from"], pc["to"],
                            _array(path, pc["waypoints"], np.float64, f"pieces[{k}].waypoints"),
                            tuple(_array(path, pc["durations_s"], np.float64, f"pieces[{k}].durations_s").tolist()),
                            pc["method"]))
    # the four strings are as read; check_plan below rejects any that is not one
    plan = Plan(env_id=cast(str, env_id), request_id=cast(str, req_id), created=cast(str, meta.get("created")),
                kind=cast(str, meta.get("kind")),
                directions=_array(path, data["directions"], np.float64, "directions", 3),
                pixels=_array(path, data["pixels"], np.int64, "pixels"),
                status=_array(path, data["status"], str, "status"),
                q=_array(path, data["q"], np.float64, "q", _N_JOINTS),
                order=_array(path, data["order"], np.int64, "order"),
                start_q=_array(path, data["start_q"], np.float64, "start_q"),
                pieces=tuple(pieces),
                valid_counts=_array(path, data["valid_counts"], np.int64, "valid_counts"),
                clearance_m=_array(path, [math.nan if v is None else v for v in data["clearance_m"]]
                                   if isinstance(data["clearance_m"], list) else data["clearance_m"],
                                   np.float64, "clearance_m"))
    problems = check_plan(plan)
    if problems:
        raise _reject(path, "inconsistent content: " + "; ".join(problems))
    if meta.get("summary") != plan.summary():
        raise _reject(path, f"inconsistent content: meta.summary {meta.get('summary')} does not match the "
                            f"data {plan.summary()}")
    return plan


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed in a plan file")


def load_plan(cache_dir: "str | Path", env_id: str, request_id: str) -> Optional[Plan]:
    """The cached plan for (env_id, request_id), or None when there is none usable.

    A missing file is logged at INFO, a rejected one (PlanFileError) at WARNING with its
    reason, on logger ``hil.planning.plan_store``; either way the caller replans (and save_plan then
    replaces the rejected file).
    """
    path = plan_path(cache_dir, env_id, request_id)
    if not path.exists():
        log.info("no cached plan at %s", path)
        return None
    try:
        plan = load_plan_file(path, env_id, request_id)
    except PlanFileError as exc:
        log.warning("cached plan rejected, replanning: %s", exc)
        return None
    log.info("using cached plan %s", path)
    return plan
