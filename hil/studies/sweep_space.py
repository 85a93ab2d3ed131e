"""The design space of ``hil sweep``: which scenario keys vary, how, and the points it gives.

A space file (TOML) names scenario keys and how each varies, plus a budget:

    [sweep]
    budget = 200          # at most this many points
    seed = 0              # seed of the Sobol sequence (the ranges' quasi-random samples)
    execute = false       # also execute each plan, without images, through the sim arm
    best = 3              # coverage maps of this many best layouts

    [keys]
    "lab.robot_base_yaw_deg" = { range = [60.0, 120.0] }         # Sobol samples in [lo, hi]
    "lab.robot_base_xyz_m[0]" = { grid = [-0.1, 0.1, 3] }        # 3 values evenly from lo to hi
    "holder.gripper" = { values = ["straight", "curved"] }        # a list

A key is any scenario key (``hil config keys``); ``[i]`` picks element i of a vector key.
``values`` and ``grid`` keys are crossed (every combination); the ``range`` keys are sampled
jointly, a scrambled Sobol sequence (``scipy.stats.qmc.Sobol``, seeded) of
``budget // combinations`` points, each crossed with every combination. Without range keys
the combinations must fit in the budget. Points are numbered in a fixed order (combinations
in the keys' sorted order, then the Sobol sequence), so the same file always gives the same
points. ``integer = true`` rounds a range or grid key to whole numbers.

Every point is the base scenario with its overrides, validated like any scenario. A problem
of the space file itself (an unknown key, a malformed entry, a value the key's type or range
refuses at the ends of its range) is a ``SpaceError`` naming the key; a point whose
combination breaks a geometric check (e.g. a base off the table) is recorded as invalid with
the problem, and the sweep goes on.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import itertools
import json
import math
import re
import tomllib
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
from scipy.stats import qmc

from drivers.config import ConfigError, Scenario, iter_keys, scenario_from_dict

#: The keys a sweep may not vary (they change where things are written, not the design).
FIXED_KEYS = ("name", "planning.workers", "planning.cache_dir", "run.output_dir")

_KEY = re.compile(r"^(?P<base>[a-z_][a-z0-9_.]*?)(\[(?P<index>\d+)\])?$")


class SpaceError(ValueError):
    """A space file that cannot be swept; ``problems`` lists every problem, each naming its key."""

    def __init__(self, problems: list[str], source: str = "space"):
        self.problems = problems
        super().__init__(f"{source}: {len(problems)} problem(s):\n" + "\n".join(f"  - {p}" for p in problems))


@dataclass(frozen=True)
class Axis:
    """One swept key: ``key`` (with ``[i]`` for a vector element), ``kind`` ("values",
    "grid" or "range"), ``values`` (values, grid) or ``lo``/``hi`` (range), ``integer``."""

    key: str
    kind: str
    values: tuple = ()
    lo: float = math.nan
    hi: float = math.nan
    integer: bool = False

    @property
    def crossed(self) -> bool:
        return self.kind != "range"


@dataclass(frozen=True)
class Space:
    """A parsed space file: its axes (sorted by key), budget, seed, execute, best."""

    axes: tuple[Axis, ...]
    budget: int
    seed: int = 0
    execute: bool = False
    best: int = 3
    source: str = "space"

    def points(self) -> list[dict[str, Any]]:
        """Every point's overrides (key -> value), in the fixed order of the module docstring."""
        crossed = [a for a in self.axes if a.crossed]
        ranged = [a for a in self.axes if not a.crossed]
        combos = list(itertools.product(*[a.values for a in crossed])) or [()]
        if not ranged:
            return [dict(zip([a.key for a in crossed], c, strict=True)) for c in combos]
        n = max(self.budget // len(combos), 1)
        with warnings.catch_warnings():  # n need not be a power of two; the first n are what we want
            warnings.simplefilter("ignore", UserWarning)
            u = qmc.Sobol(d=len(ranged), scramble=True, seed=self.seed).random(n)
        samples = []
        for row in u:
            vals = []
            for a, x in zip(ranged, row, strict=True):
                v = a.lo + float(x) * (a.hi - a.lo)
                vals.append(int(round(v)) if a.integer else round(v, 12))
            samples.append(vals)
        out = []
        for c in combos:
            for s in samples:
                out.append(dict(zip([a.key for a in crossed] + [a.key for a in ranged], list(c) + s, strict=True)))
        return out


def _schema_keys() -> dict[str, str]:
    return {k: t for k, t, *_ in iter_keys() if "[]" not in k}


def _vector_length(tname: str) -> Optional[int]:
    m = re.fullmatch(r"float\[(\d+|None)\]", tname)
    if not m:
        return None
    return int(m.group(1)) if m.group(1) != "None" else -1


def parse_space(data: dict, source: str = "space") -> Space:
    """The ``Space`` of a space file's TOML data (see the module docstring).

    Raises:
        SpaceError: every problem of the file, each naming the key (or the [sweep] field).
    """
    problems: list[str] = []
    known = _schema_keys()
    sweep = data.get("sweep", {})
    keys = data.get("keys")
    for top in data:
        if top not in ("sweep", "keys"):
            problems.append(f"[{top}]: unknown table, allowed: [sweep], [keys]")
    if not isinstance(sweep, dict):
        problems.append("sweep: must be a table ([sweep])")
        sweep = {}
    allowed = {"budget": int, "seed": int, "execute": bool, "best": int}
    for k, v in sweep.items():
        if k not in allowed:
            problems.append(f"sweep.{k}: unknown field, allowed: {', '.join(allowed)}")
        elif type(v) is not allowed[k]:
            problems.append(f"sweep.{k} = {v!r}: must be {allowed[k].__name__}")
    budget = sweep.get("budget", 100)
    if isinstance(budget, int) and not 1 <= budget <= 1_000_000:
        problems.append(f"sweep.budget = {budget}: must be in 1..1000000")
    best = sweep.get("best", 3)
    if isinstance(best, int) and not 0 <= best <= 50:
        problems.append(f"sweep.best = {best}: must be in 0..50")
    if not isinstance(keys, dict) or not keys:
        problems.append("keys: the space needs a [keys] table with at least one key")
        keys = {}
    axes: list[Axis] = []
    for key, spec in sorted(keys.items()):
        where = f'keys."{key}"'
        m = _KEY.match(key)
        base = m.group("base") if m else key
        if not m or base not in known:
            close = difflib.get_close_matches(base, list(known), n=1)
            problems.append(f"{where}: not a scenario key" + (f" (did you mean {close[0]!r}?)" if close else "")
                            + "; `hil config keys` lists them")
            continue
        if base in FIXED_KEYS:
            problems.append(f"{where}: cannot be swept (it says where results go, not what is designed)")
            continue
        length = _vector_length(known[base])
        if m.group("index") is not None:
            if length is None:
                problems.append(f"{where}: [{m.group('index')}] on a key of type {known[base]} (only float "
                                f"vectors have elements)")
                continue
            if length > 0 and int(m.group("index")) >= length:
                problems.append(f"{where}: element {m.group('index')} of a vector of {length}")
                continue
        if not isinstance(spec, dict) or len(set(spec) & {"values", "grid", "range"}) != 1:
            problems.append(f"{where} = {spec!r}: give exactly one of values = [...], grid = [lo, hi, n], "
                            f"range = [lo, hi] (and optionally integer = true)")
            continue
        extra = set(spec) - {"values", "grid", "range", "integer"}
        if extra:
            problems.append(f"{where}: unknown field(s) {', '.join(sorted(extra))}, allowed: values, grid, range, "
                            f"integer")
            continue
        integer = spec.get("integer", False)
        if not isinstance(integer, bool):
            problems.append(f"{where}.integer = {integer!r}: must be true or false")
            continue
        if "values" in spec:
            vals = spec["values"]
            if not isinstance(vals, list) or not vals:
                problems.append(f"{where}.values = {vals!r}: must be a non-empty list")
                continue
            if len({json.dumps(v, sort_keys=True) for v in vals}) != len(vals):
                problems.append(f"{where}.values = {vals!r}: has duplicates")
                continue
            axes.append(Axis(key, "values", tuple(tuple(v) if isinstance(v, list) else v for v in vals),
                             integer=integer))
            continue
        kind = "grid" if "grid" in spec else "range"
        v = spec[kind]
        n_want = 3 if kind == "grid" else 2
        if (not isinstance(v, list) or len(v) != n_want
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
            problems.append(f"{where}.{kind} = {v!r}: must be " + ("[lo, hi, n]" if kind == "grid" else "[lo, hi]")
                            + " (numbers)")
            continue
        lo, hi = float(v[0]), float(v[1])
        if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
            problems.append(f"{where}.{kind} = {v!r}: needs finite lo < hi")
            continue
        if kind == "grid":
            n = v[2]
            if not isinstance(n, int) or not 2 <= n <= 10000:
                problems.append(f"{where}.grid = {v!r}: n must be an integer in 2..10000")
                continue
            vals = np.linspace(lo, hi, n)
            axes.append(Axis(key, "grid", tuple(int(round(x)) if integer else round(float(x), 12) for x in vals),
                             integer=integer))
        else:
            axes.append(Axis(key, "range", lo=lo, hi=hi, integer=integer))
    if not problems:
        crossed = math.prod(len(a.values) for a in axes if a.crossed)
        if all(a.crossed for a in axes) and isinstance(budget, int) and crossed > budget:
            problems.append(f"sweep.budget = {budget}: the values and grid keys give {crossed} combinations; raise "
                            f"the budget or sweep fewer values")
        elif isinstance(budget, int) and crossed > budget:
            problems.append(f"sweep.budget = {budget}: fewer than the {crossed} combinations of the values and grid "
                            f"keys (each needs at least one sample of the range keys)")
    if problems:
        raise SpaceError(problems, source)
    return Space(tuple(axes), int(budget), int(sweep.get("seed", 0)), bool(sweep.get("execute", False)),
                 int(best), source)


def load_space(path: "str | Path") -> Space:
    """``parse_space`` of a space file.

    Raises:
        SpaceError: the file is missing, not TOML, or a problem of ``parse_space``.
    """
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SpaceError([f"{p}: no such file"], str(p)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SpaceError([f"{p}: cannot be read ({exc})"], str(p)) from None
    except tomllib.TOMLDecodeError as exc:
        raise SpaceError([f"{p}: not valid TOML ({exc})"], str(p)) from None
    return parse_space(data, str(p))


def scenario_dict(scenario: Scenario) -> dict:
    """The scenario as plain data (lists for tuples): what a point's overrides edit."""
    def plain(o: Any) -> Any:
        if isinstance(o, dict):
            return {k: plain(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [plain(v) for v in o]
        return o
    return plain(dataclasses.asdict(scenario))


def apply(data: dict, overrides: dict[str, Any]) -> dict:
    """A copy of scenario ``data`` with ``overrides`` (dotted keys, ``[i]`` elements) set."""
    out = json.loads(json.dumps(data))
    for key, value in overrides.items():
        m = _KEY.match(key)
        assert m is not None, key
        *path, leaf = m.group("base").split(".")
        node = out
        for p in path:
            node = node[p]
        if m.group("index") is not None:
            node[leaf][int(m.group("index"))] = value
        else:
            node[leaf] = list(value) if isinstance(value, tuple) else value
    return out


def point_key(scenario: Scenario, execute: bool) -> str:
    """sha256 (hex) of a point's effective scenario (without where it writes) and what is
    asked of it: the key its result is journaled under."""
    d = scenario_dict(scenario)
    d.pop("name", None)
    d["planning"].pop("workers", None)
    d["planning"].pop("cache_dir", None)
    d["run"].pop("output_dir", None)
    text = json.dumps({"scenario": d, "execute": bool(execute)}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def check_axes(space: Space, base: Scenario) -> None:
    """Each axis alone at its extreme values on ``base``: a problem the schema reports for
    the swept key itself (its type, range or choices) is a problem of the space file.

    Raises:
        SpaceError: naming the key and the value the schema refuses.
    """
    data = scenario_dict(base)
    problems = []
    for a in space.axes:
        tests = a.values if a.crossed else ((int(round(a.lo)), int(round(a.hi))) if a.integer else (a.lo, a.hi))
        base_key = a.key.split("[")[0]
        for v in tests:
            try:
                scenario_from_dict(apply(data, {a.key: v}), source="point")
            except ConfigError as exc:
                own = [p for p in exc.problems if p.split(" ")[0].split("[")[0] == base_key]
                if own:
                    problems.append(f'keys."{a.key}": the value {v!r} is refused: {own[0]}')
                    break
    if problems:
        raise SpaceError(problems, space.source)
