"""The typed scenario: every setting of a run, loaded from TOML into frozen dataclasses.

Frames and units. The lab frame has its origin at the isocentre, x along the central
ray from the source to the detector, z up; lengths are in m (the ``reconstruction`` section:
mm, as the reconstruction tools), angles in the config in deg (converted to rad by the code
that uses them), times in s.

Layering: file, then ``--set key=value`` overrides (dotted keys, TOML values). Every
problem (unknown key, wrong type, out of range, impossible geometry) is collected and
reported at once in one ``ConfigError`` naming key, value and what is allowed. The sections'
dataclasses are in ``drivers.config_schema`` and re-exported here.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import tomllib
import typing
from pathlib import Path
from typing import Any, Optional

# the schema (drivers.config_schema), re-exported: the rest of the project imports it from here
from drivers.config_schema import (
    ARM_DRIVERS, BoxConfig, CalibrationConfig, CamerasConfig, ConfigError, DemoConfig, DetectorConfig,
    DriverConfig, EmulatorConfig, FaultConfig, HolderConfig, LabConfig, MonitorConfig, Payload, PlanningConfig,
    ReconstructionConfig, RobotConfig, RunConfig, SampleConfig, Scenario, SelectionConfig, SimConfig, TrajectoryConfig,
    _arm_driver_problem, _reflex_problem)
from drivers.robot_model import ARM_REACH_M, holder_frames, limits_for

__all__ = [
    "ARM_DRIVERS", "BoxConfig", "CalibrationConfig", "CamerasConfig", "ConfigError", "DemoConfig",
    "DetectorConfig", "DriverConfig", "EmulatorConfig", "FaultConfig", "HolderConfig", "LabConfig",
    "MonitorConfig", "Payload", "PlanningConfig", "ReconstructionConfig", "RobotConfig", "RunConfig", "SampleConfig",
    "Scenario", "SelectionConfig", "SimConfig", "TrajectoryConfig", "check_geometry", "iter_keys", "key_table_markdown",
    "load_scenario", "parse_override", "scenario_from_dict"]

# ---------------------------------------------------------------------------------------
# loading and validation

_SECTIONS = {f.name: f.type for f in dataclasses.fields(Scenario)}
_HINTS_CACHE: dict[type, dict[str, Any]] = {}
_FLOATS = tuple[float, ...]
_FLOAT_ROWS = tuple[tuple[float, ...], ...]
_STRINGS = tuple[str, ...]
_FAULTS = tuple[FaultConfig, ...]


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS_CACHE:
        _HINTS_CACHE[cls] = typing.get_type_hints(cls)
    return _HINTS_CACHE[cls]


def _num(v: Any) -> str:
    """A bound as text: integers exactly (no 9.22337e+18 for 2**63 - 1), floats short."""
    return str(v) if isinstance(v, int) else f"{v:g}"


def _short(value: Any, limit: int = 80) -> str:
    """``repr`` of a user value, cut short so a huge table or list cannot flood the message."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _kind(value: Any) -> str:
    """What a user value is, in TOML words."""
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a float"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, (list, tuple)):
        return f"a list of {len(value)}"
    if isinstance(value, dict):
        return "a table"
    return type(value).__name__


def _range_text(f: dataclasses.Field) -> str:
    """``[lo, hi] unit`` (``(lo, hi]`` if lo_open), or "" when the field has no range."""
    m = f.metadata
    lo, hi = m.get("lo"), m.get("hi")
    if lo is None or hi is None:
        return ""
    return f"{'(' if m.get('lo_open') else '['}{_num(lo)}, {_num(hi)}] {m.get('unit', '')}".strip()


def _describe_allowed(f: dataclasses.Field, hint: Any) -> str:
    """The allowed values, short (the key table's "meaning" column)."""
    m = f.metadata
    if m.get("choices"):
        return "one of " + ", ".join(repr(c) for c in m["choices"])
    parts = []
    if m.get("length"):
        parts.append(f"{m['length']} numbers" if hint != _FLOAT_ROWS
                     else f"a list of lists of {m['length']} numbers")
    rng = _range_text(f)
    if rng:
        parts.append(rng)
    return ", each in ".join(parts) if parts else _type_name(hint)


def _expected(f: dataclasses.Field, hint: Any) -> str:
    """The allowed values as a phrase: "a number in (0, 1]", "a list of 3 numbers, each in ..."."""
    m = f.metadata
    if m.get("choices"):
        return "one of " + ", ".join(repr(c) for c in m["choices"])
    rng = _range_text(f)
    if hint in (_FLOATS, _FLOAT_ROWS):
        n = m.get("length")
        what = (f"a list of {n} numbers" if hint == _FLOATS
                else f"a non-empty list of lists of {n} numbers")
        return what + (f", each in {rng}" if rng else "")
    return _type_name(hint) + (f" in {rng}" if rng else "")


def _type_name(hint: Any) -> str:
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string"}.get(hint, str(hint))


def _check_number(key: str, value: Any, hint: type, f: dataclasses.Field, problems: list[str]) -> Any:
    """Check one number (or bool); ``f``'s range applies. Returns the value, or None on a problem."""
    rng = _range_text(f)
    expected = _type_name(hint) + (f" in {rng}" if rng and hint is not bool else "")
    if hint is bool:
        if not isinstance(value, bool):
            problems.append(f"{key} = {_short(value)}: wrong type ({_kind(value)}), expected true or false")
            return None
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (hint is int and not isinstance(value, int)):
        problems.append(f"{key} = {_short(value)}: wrong type ({_kind(value)}), expected {expected}")
        return None
    if isinstance(value, float) and not math.isfinite(value):
        problems.append(f"{key} = {value!r}: not a finite number, expected {expected}")
        return None
    m = f.metadata
    lo, hi = m.get("lo"), m.get("hi")
    if lo is not None and (value < lo or (m.get("lo_open") and value == lo)) or hi is not None and value > hi:
        problems.append(f"{key} = {value!r}: out of range, allowed {rng}")
        return None
    return hint(value)


def _convert(key: str, value: Any, hint: Any, f: dataclasses.Field, problems: list[str]) -> Any:
    if hint in (float, int, bool):
        return _check_number(key, value, hint, f, problems)
    if hint is str:
        if not isinstance(value, str):
            problems.append(f"{key} = {_short(value)}: wrong type ({_kind(value)}), expected {_expected(f, hint)}")
            return None
        choices = f.metadata.get("choices")
        if choices and value not in choices:
            problems.append(f"{key} = {value!r}: not allowed, expected {_expected(f, hint)}")
            return None
        why = f.metadata["check"](value) if f.metadata.get("check") else None
        if why:
            problems.append(f"{key} = {value!r}: {why}")
            return None
        return value
    if hint == _FLOATS:
        n = f.metadata.get("length")
        if not isinstance(value, (list, tuple)) or (n and len(value) != n):
            problems.append(f"{key} = {_short(value)}: wrong length or type ({_kind(value)}), "
                            f"expected {_expected(f, hint)}")
            return None
        out = [_check_number(f"{key}[{i}]", v, float, f, problems) for i, v in enumerate(value)]
        return None if any(o is None for o in out) else tuple(out)
    if hint == _STRINGS:
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            problems.append(f"{key} = {_short(value)}: wrong type ({_kind(value)}), expected a list of strings")
            return None
        return tuple(value)
    if hint == _FLOAT_ROWS:
        if not isinstance(value, (list, tuple)) or not value:
            problems.append(f"{key} = {_short(value)}: wrong type ({_kind(value)}), expected {_expected(f, hint)}")
            return None
        if not any(isinstance(row, (list, tuple)) for row in value):  # a flat list: one problem, not one per item
            problems.append(f"{key} = {_short(value)}: a flat list, expected {_expected(f, hint)} "
                            "(one inner list per way-point)")
            return None
        rows = [_convert(f"{key}[{i}]", row, _FLOATS, f, problems) for i, row in enumerate(value)]
        return None if any(r is None for r in rows) else tuple(rows)
    raise TypeError(f"unsupported config type {hint} for {key}")  # a schema bug, not user input


def _unknown_key(full: str, key: Any, value: Any, fields: typing.Iterable[str]) -> str:
    names = sorted(fields)
    close = difflib.get_close_matches(str(key), names, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"{full} = {_short(value, 60)}: unknown key{hint}, allowed keys here: {', '.join(names)}"


def _build(cls: type, data: Any, prefix: str, problems: list[str]) -> Any:
    if not isinstance(data, dict):
        where = prefix.rstrip(".")
        if not where:
            problems.append(f"top level: got {_kind(data)}, expected a table of keys")
        elif where.endswith("]"):
            problems.append(f"{where} = {_short(data)}: wrong type ({_kind(data)}), expected a table "
                            f"(a [[{where.split('[')[0]}]] entry)")
        else:
            problems.append(f"{where} = {_short(data)}: wrong type ({_kind(data)}), expected a table ([{where}])")
        return cls()
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        full = f"{prefix}{key}"
        if key not in fields:
            problems.append(_unknown_key(full, key, value, fields))
            continue
        hint = hints[key]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            kwargs[key] = _build(hint, value, f"{full}.", problems)
        elif hint == _FAULTS:
            if not isinstance(value, (list, tuple)):
                problems.append(f"{full} = {_short(value)}: wrong type ({_kind(value)}), "
                                "expected a list of [[faults]] tables")
                continue
            kwargs[key] = tuple(_build(FaultConfig, v, f"{full}[{i}].", problems) for i, v in enumerate(value))
        else:
            converted = _convert(full, value, hint, fields[key], problems)
            if converted is not None:
                kwargs[key] = converted
    return cls(**kwargs)


def _override_problem(dotted: str, value: Any) -> Optional[str]:
    """Why ``--set dotted=value`` names no key of the schema, or None if it does."""
    parts = dotted.split(".")
    if any(not p for p in parts):
        return f"--set {dotted}: empty part in the dotted key"
    cls: Any = Scenario
    for i, part in enumerate(parts):
        here = ".".join(parts[:i + 1])
        if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
            return (f"--set {dotted}: {'.'.join(parts[:i])} is not a table, "
                    f"so it has no key {part!r}")
        fields = {f.name for f in dataclasses.fields(cls)}
        if part not in fields:
            if "[" in part and part.split("[")[0] in fields:
                return (f"--set {dotted}: --set cannot index a list; give the whole list as a TOML value, "
                        f"e.g. --set '{part.split('[')[0]}=[...]'")
            return "--set " + _unknown_key(here, part, value, fields)
        cls = _hints(cls)[part]
        if cls == _FAULTS and i < len(parts) - 1:
            return (f"--set {dotted}: {here} is a list of [[faults]] tables; --set cannot set a key inside one, "
                    "give the whole list, e.g. --set 'faults=[{kind=\"reflex\", motion=1, after_s=0.2}]'")
    return None


def _set_dotted(data: dict, dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = data
    for i, p in enumerate(parts[:-1]):
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ConfigError([f"--set {dotted}: {'.'.join(parts[:i + 1])} = {_short(nxt)} in the file "
                               "is not a table"], "override")
        node = nxt
    node[parts[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``key=value`` with a TOML value; a bare word is taken as a string."""
    if not isinstance(text, str) or "=" not in text:
        raise ConfigError([f"--set {text!r}: expected key=value"], "override")
    key, raw = (s.strip() for s in text.split("=", 1))
    key = ".".join(p.strip() for p in key.split("."))
    if not key:
        raise ConfigError([f"--set {text!r}: empty key"], "override")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError as exc:
        if raw[:1] in ("[", "{", '"', "'"):  # meant as a TOML list, table or string, but malformed
            raise ConfigError([f"--set {key}={raw}: not a valid TOML value ({exc})"], "override") from None
        value = raw
    return key, value


def scenario_from_dict(data: dict, overrides: tuple[str, ...] = (), source: str = "config") -> Scenario:
    """Build and validate a Scenario from parsed TOML plus ``key=value`` overrides."""
    if isinstance(overrides, str):  # a single override passed bare
        overrides = (overrides,)
    problems: list[str] = []
    data = _deep_copy(data)
    for text in overrides:
        try:
            key, value = parse_override(text)
            bad = _override_problem(key, value)
            if bad:
                problems.append(bad)
            elif isinstance(data, dict):
                _set_dotted(data, key, value)
        except ConfigError as exc:
            problems.extend(exc.problems)
    n_override = len(problems)
    scenario = _build(Scenario, data, "", problems)
    # cross-field checks run too, but none on a key whose own value was bad (the scenario
    # holds its default then): every per-key problem names its key first
    bad_keys = frozenset(_problem_key(p) for p in problems[n_override:])
    problems.extend(check_geometry(scenario, bad_keys))
    if problems:
        raise ConfigError(problems, source)
    return scenario


def load_scenario(path: "str | Path", overrides: tuple[str, ...] = ()) -> Scenario:
    """Load a TOML scenario file; raises ConfigError with every problem found."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError([f"cannot read {path}: {exc.strerror or exc}"], str(path)) from None
    except UnicodeDecodeError as exc:
        raise ConfigError([f"{path} is not UTF-8 text (byte {exc.start}), a TOML file must be"], str(path)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([_duplicate_key_problem(path, text, exc) or f"{path}: not valid TOML: {exc}"],
                          str(path)) from None
    return scenario_from_dict(data, overrides, str(path))


_HEADER = re.compile(r"""^\s*(\[\[?)\s*([A-Za-z0-9_\-."' ]+?)\s*\]\]?\s*(#.*)?$""")
_KEY = re.compile(r"""^\s*([A-Za-z0-9_\-."' ]+?)\s*=""")


def _dotted(key: str) -> str:
    """A TOML key as written (``a . "b"``) in our dotted form (``a.b``)."""
    return ".".join(part.strip().strip("\"'") for part in key.split("."))


def _duplicate_key_problem(path: Path, text: str, exc: tomllib.TOMLDecodeError) -> Optional[str]:
    """``file:line: key 'lab.x' defined twice ...`` for tomllib's "Cannot overwrite a value (at
    line N, ...)", which does not say which key; None for any other TOML error."""
    m = re.search(r"Cannot overwrite a value \(at line (\d+), column \d+\)", str(exc))
    lines = text.splitlines()
    if not m or not 1 <= int(m.group(1)) <= len(lines):
        return None
    n = int(m.group(1))
    table = ""
    seen: dict[str, int] = {}  # full key -> the line it was first set on
    entries: dict[str, int] = {}  # [[table]] name -> index of its last entry
    for i, line in enumerate(lines[:n], start=1):
        h, k = _HEADER.match(line), _KEY.match(line)
        if h:
            name = _dotted(h.group(2))
            if h.group(1) == "[[":  # an array of tables: each [[faults]] header starts entry k
                entries[name] = entries.get(name, -1) + 1
                table = f"{name}[{entries[name]}]"
            else:
                table = name
            full = name
        elif k:
            full = f"{table}.{_dotted(k.group(1))}" if table else _dotted(k.group(1))
        else:
            continue
        if i == n:
            break
        seen.setdefault(full, i)
    else:  # line n is no key or table header (inside a multi-line value): say what tomllib says
        return None
    first = seen.get(full)
    where = f" (first at line {first})" if first is not None else ""
    return f"{path}:{n}: key '{full}' defined twice{where}; TOML allows a key once per table: keep one of them"


def _deep_copy(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _deep_copy(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_deep_copy(v) for v in d]
    return d


# ---------------------------------------------------------------------------------------
# cross-field checks (impossible geometry)

def _problem_key(problem: str) -> str:
    """The key a per-key problem names first ("lab.robot_base_xyz_m[2] = ...", "faults[0]: ...")."""
    return problem.split(" ", 1)[0].rstrip(":")


def _key_parts(key: str) -> list[str]:
    return key.replace("]", "").replace("[", ".").split(".")


def _overlaps(bad: "frozenset[str] | set[str]", *keys: str) -> bool:
    """True if a bad key is one of ``keys``, inside one (an element, a section's key) or
    contains one (a whole section or list)."""
    for b in bad:
        pb = _key_parts(b)
        for k in keys:
            pk = _key_parts(k)
            n = min(len(pb), len(pk))
            if pb[:n] == pk[:n]:
                return True
    return False


def check_geometry(s: Scenario, bad: "frozenset[str] | set[str]" = frozenset()) -> list[str]:
    """Problems no single key shows: geometry that cannot be built or reached, unknown names,
    a home pose outside the joint limits.

    Independent checks all run, so every problem is reported at once; only the reach check is
    skipped while the holder or sample itself is impossible (its flange distance would be moot).
    ``bad``: keys whose own value was invalid (``s`` holds the default there); the checks that
    read one of them are skipped, so they report nothing about a value the user did not give.
    """

    p: list[str] = []
    h, smp, lab = s.holder, s.sample, s.lab

    def ok(*keys: str) -> bool:
        return not _overlaps(bad, *keys)

    # the holder and the sample in it
    holder_ok = False
    if ok("holder", "sample"):
        n0 = len(p)
        r_in, r_out, r_s = h.cylinder_inner_diameter_m / 2, h.cylinder_outer_diameter_m / 2, h.sphere_diameter_m / 2
        if h.cylinder_inner_diameter_m >= h.cylinder_outer_diameter_m:
            p.append(f"holder.cylinder_inner_diameter_m = {h.cylinder_inner_diameter_m}: must be smaller than "
                     f"holder.cylinder_outer_diameter_m = {h.cylinder_outer_diameter_m}, allowed "
                     f"< {h.cylinder_outer_diameter_m} m")
        elif not (r_in + r_s <= h.helix_radius_m <= r_out - r_s):  # (no wall at all: reported above)
            p.append(f"holder.helix_radius_m = {h.helix_radius_m}: the spheres must sit in the cylinder wall, allowed "
                     f"[{r_in + r_s:.4f}, {r_out - r_s:.4f}] m for the given diameters")
        if h.helix_z_end_m <= h.helix_z_start_m:
            p.append(f"holder.helix_z_end_m = {h.helix_z_end_m}: must be above holder.helix_z_start_m = {h.helix_z_start_m}")
        if h.helix_z_start_m < r_s:
            p.append(f"holder.helix_z_start_m = {h.helix_z_start_m}: the first sphere sticks out of the cylinder bottom, "
                     f"allowed heights [{r_s:.4f}, {h.cylinder_height_m - r_s:.4f}] m")
        if h.helix_z_end_m + r_s > h.cylinder_height_m:
            p.append(f"holder.helix_z_end_m = {h.helix_z_end_m}: the last sphere sticks out of the cylinder top "
                     f"(holder.cylinder_height_m = {h.cylinder_height_m}), allowed heights "
                     f"[{r_s:.4f}, {h.cylinder_height_m - r_s:.4f}] m")
        top = smp.plate_height_m + smp.size_m[2]
        if smp.plate_height_m < smp.plate_thickness_m:
            p.append(f"sample.plate_height_m = {smp.plate_height_m}: must be at least the plate thickness "
                     f"sample.plate_thickness_m = {smp.plate_thickness_m} m")
        if top > h.cylinder_height_m:
            p.append(f"sample.size_m[2] = {smp.size_m[2]}: the sample on the plate at {smp.plate_height_m} m ends at "
                     f"{top:.4f} m, above the cylinder top at holder.cylinder_height_m = {h.cylinder_height_m} m; "
                     f"allowed at most {h.cylinder_height_m - smp.plate_height_m:.4f} m")
        half_diag = 0.5 * math.hypot(smp.size_m[0], smp.size_m[1])
        if half_diag > r_in:
            p.append(f"sample.size_m = {list(smp.size_m)}: the sample footprint (diagonal {2 * half_diag:.4f} m) does "
                     f"not fit the bore, holder.cylinder_inner_diameter_m = {h.cylinder_inner_diameter_m} m; "
                     f"allowed a diagonal of at most the bore")
        holder_ok = len(p) == n0

    # the robot base on the table
    base = lab.robot_base_xyz_m
    tx, ty = lab.table_centre_xy_m
    if ok("lab.robot_base_xyz_m", "lab.table_top_z_m") and abs(base[2] - lab.table_top_z_m) > 1e-6:
        p.append(f"lab.robot_base_xyz_m[2] = {base[2]}: the base must stand on the table, "
                 f"allowed only lab.table_top_z_m = {lab.table_top_z_m}")
    if ok("lab.robot_base_xyz_m", "lab.table_centre_xy_m", "lab.table_size_m") and (
            abs(base[0] - tx) > lab.table_size_m[0] / 2 or abs(base[1] - ty) > lab.table_size_m[1] / 2):
        p.append(f"lab.robot_base_xyz_m = {list(base)}: the base is off the table, allowed x in "
                 f"[{tx - lab.table_size_m[0] / 2:.3f}, {tx + lab.table_size_m[0] / 2:.3f}] m and y in "
                 f"[{ty - lab.table_size_m[1] / 2:.3f}, {ty + lab.table_size_m[1] / 2:.3f}] m "
                 f"(lab.table_centre_xy_m = {list(lab.table_centre_xy_m)}, "
                 f"lab.table_size_m = {list(lab.table_size_m)})")
    if ok("lab.table_top_z_m") and lab.table_top_z_m >= 0.0:
        p.append(f"lab.table_top_z_m = {lab.table_top_z_m}: the table must be below the isocentre, allowed < 0 m (z=0)")

    # reach: the sample centre sits at the isocentre; the flange is a fixed distance from it,
    # and the flange can be at most ARM_REACH_M from the shoulder (joint 2).
    if holder_ok and ok("lab.robot_base_xyz_m"):
        d_flange = float(math.dist((0, 0, 0), holder_frames(s.holder, s.sample)["sample_centre"][:3, 3]))
        shoulder = (base[0], base[1], base[2] + 0.333)
        d = math.dist(shoulder, (0.0, 0.0, 0.0))
        if d > ARM_REACH_M + d_flange:
            p.append(f"lab.robot_base_xyz_m = {list(base)}: the isocentre is {d:.3f} m from the shoulder, beyond the "
                     f"arm's reach of {ARM_REACH_M:.3f} m plus the holder's {d_flange:.3f} m: the sample cannot be "
                     f"reached; allowed a shoulder-isocentre distance of at most {ARM_REACH_M + d_flange:.3f} m")

    # everything inside the hutch
    hx, hy = lab.hutch_centre_xy_m
    hsx, hsy, hsz = lab.hutch_size_m
    x0, x1, y0, y1 = hx - hsx / 2, hx + hsx / 2, hy - hsy / 2, hy + hsy / 2
    face_x = -lab.source_to_isocentre_m - 0.05
    ssx, ssy, ssz = lab.source_housing_size_m
    det_w = lab.detector_cols * lab.detector_pixel_pitch_m + 2 * lab.detector_housing_margin_m
    det_h = lab.detector_rows * lab.detector_pixel_pitch_m + 2 * lab.detector_housing_margin_m
    det_x0 = lab.isocentre_to_detector_m
    det_x1 = det_x0 + lab.detector_housing_depth_m
    footprints = (("source housing", (face_x - ssx, face_x, -ssy / 2, ssy / 2)),
                  ("detector housing", (det_x0, det_x1, -det_w / 2, det_w / 2)),
                  ("table", (tx - lab.table_size_m[0] / 2, tx + lab.table_size_m[0] / 2,
                             ty - lab.table_size_m[1] / 2, ty + lab.table_size_m[1] / 2)),
                  ("robot base", (base[0], base[0], base[1], base[1])))
    if ok("lab"):
        for name, (a0, a1, b0, b1) in footprints:
            if a0 < x0 - 1e-9 or a1 > x1 + 1e-9 or b0 < y0 - 1e-9 or b1 > y1 + 1e-9:
                where = f"({a0:.3f}, {b0:.3f})" if (a0, b0) == (a1, b1) else \
                    f"(x {a0:.3f}..{a1:.3f}, y {b0:.3f}..{b1:.3f})"
                p.append(f"lab.hutch_size_m = {list(lab.hutch_size_m)}: the {name} at {where} m is outside the hutch "
                         f"centred at lab.hutch_centre_xy_m = {list(lab.hutch_centre_xy_m)}, which spans "
                         f"x {x0:.3f}..{x1:.3f}, y {y0:.3f}..{y1:.3f} m")
        table_bottom = lab.table_top_z_m - lab.table_size_m[2]
        if lab.hutch_floor_z_m >= table_bottom:
            p.append(f"lab.hutch_floor_z_m = {lab.hutch_floor_z_m}: must be below the table bottom at "
                     f"z = {table_bottom:.3f} m (lab.table_top_z_m - lab.table_size_m[2])")
        ceiling = lab.hutch_floor_z_m + hsz
        for name, half_h in (("source housing", ssz / 2), ("detector housing", det_h / 2)):
            if half_h > ceiling or -half_h < lab.hutch_floor_z_m:
                p.append(f"lab.hutch_size_m[2] = {hsz}: the {name} (z {-half_h:.3f}..{half_h:.3f} m) does not fit "
                         f"between the hutch floor at lab.hutch_floor_z_m = {lab.hutch_floor_z_m} m and the "
                         f"ceiling at z = {ceiling:.3f} m")

    # the robot's home pose within the official joint limits of its model
    if ok("robot.model", "robot.home_deg"):
        lim = limits_for(s.robot.model)
        for k, v in enumerate(s.robot.home_deg):
            lo, hi = float(lim.q_min[k]), float(lim.q_max[k])
            if not lo - 1e-9 <= math.radians(v) <= hi + 1e-9:
                p.append(f"robot.home_deg[{k}] = {v:g}: joint {k + 1} is outside the {s.robot.model}'s joint "
                         f"limits, allowed [{math.degrees(lo):.2f}, {math.degrees(hi):.2f}] deg "
                         f"([{lo:.4f}, {hi:.4f}] rad, robot.model = {s.robot.model!r})")

    # the depth cameras and the monitor's workspace
    cam = s.cameras
    cams_ok = ok("cameras")
    if cams_ok and len(cam.positions_m) != len(cam.look_at_m):
        p.append(f"cameras.look_at_m: {len(cam.look_at_m)} rows, but cameras.positions_m has {len(cam.positions_m)}; "
                 f"give one look-at point per camera")
    for k, (pos, at) in enumerate(zip(cam.positions_m, cam.look_at_m, strict=False)):  # (lengths: above)
        if cams_ok and math.dist(pos, at) < 1e-3:
            p.append(f"cameras.look_at_m[{k}] = {list(at)}: the camera cannot look at its own position")
    for k, pos in enumerate(cam.positions_m if cams_ok and ok("lab") else ()):
        if (abs(pos[0] - hx) > lab.hutch_size_m[0] / 2 or abs(pos[1] - hy) > lab.hutch_size_m[1] / 2
                or not lab.hutch_floor_z_m < pos[2] < lab.hutch_floor_z_m + lab.hutch_size_m[2]):
            p.append(f"cameras.positions_m[{k}] = {list(pos)}: outside the hutch (centre {list(lab.hutch_centre_xy_m)}, "
                     f"size {list(lab.hutch_size_m)}, floor {lab.hutch_floor_z_m} m)")
    if cams_ok and cam.serials and len(cam.serials) != len(cam.positions_m):
        p.append(f"cameras.serials = {list(cam.serials)}: give one serial per camera ({len(cam.positions_m)})")
    if cams_ok and cam.min_range_m >= cam.max_range_m:
        p.append(f"cameras.min_range_m = {cam.min_range_m}: must be below cameras.max_range_m = {cam.max_range_m}")
    mon = s.monitor
    if ok("monitor.workspace_min_m", "monitor.workspace_max_m") and any(
            a >= b for a, b in zip(mon.workspace_min_m, mon.workspace_max_m, strict=False)):
        p.append(f"monitor.workspace_min_m = {list(mon.workspace_min_m)}: must be below monitor.workspace_max_m = "
                 f"{list(mon.workspace_max_m)} on every axis")
    # names (checked per key on loading; here again for a Scenario built in code)
    why = _arm_driver_problem(s.driver.arm) if ok("driver.arm") else None
    if why:
        p.append(f"driver.arm = {s.driver.arm!r}: {why}")
    for i, fc in enumerate(s.faults):  # (a bad entry: its keys are in ``bad``)
        key = f"faults[{i}]"
        if ok(f"{key}.at_s", f"{key}.motion") and (fc.at_s < 0) == (fc.motion < 0):
            p.append(f"{key}: give exactly one trigger, at_s >= 0 or motion >= 0 (got at_s={fc.at_s}, "
                     f"motion={fc.motion}; -1 means not set)")
        if ok(f"{key}.at_s") and -1.0 < fc.at_s < 0.0:
            p.append(f"{key}.at_s = {fc.at_s}: allowed -1 (not set) or a box time >= 0 s")
        why = _reflex_problem(fc.reflex) if ok(f"{key}.reflex") else None
        if why:
            p.append(f"{key}.reflex = {fc.reflex!r}: {why}")
        if ok(f"{key}.kind", f"{key}.cycles") and fc.kind == "lost_commands" and fc.cycles < 1:
            p.append(f"{key}.cycles = {fc.cycles}: lost_commands needs at least 1 cycle")
    p += _selection_problems(s, ok)
    if s.detector.backend == "ophyd" and not s.detector.ophyd_device and ok("detector.backend", "detector.ophyd_device"):
        p.append("detector.ophyd_device = '': detector.backend = 'ophyd' needs the lab's device as "
                 "'package.module:name' (an ophyd device, or a class or factory that builds one)")
    return p


def _selection_problems(s: Scenario, ok: typing.Callable[..., bool]) -> list[str]:
    """A selected trajectory's size and the [selection] region and faces."""
    p: list[str] = []
    t, sel = s.trajectory, s.selection
    if t.kind == "selected" and ok("trajectory.select_count", "trajectory.select_target"):
        if (t.select_count > 0) == (t.select_target > 0):
            p.append(f"trajectory.select_count = {t.select_count}, trajectory.select_target = {t.select_target}: "
                     f"a selected trajectory needs exactly one of them, a view count > 0 or a completeness "
                     f"target in (0, 1]")
        elif sel.method == "even" and t.select_count == 0 and ok("selection.method"):
            p.append(f"trajectory.select_target = {t.select_target}: selection.method = 'even' picks a view "
                     f"count, give trajectory.select_count instead")
    if ok("selection.region_lo_m", "selection.region_hi_m") and any(
            a >= b for a, b in zip(sel.region_lo_m, sel.region_hi_m, strict=False)):
        p.append(f"selection.region_lo_m = {list(sel.region_lo_m)}: must be below selection.region_hi_m = "
                 f"{list(sel.region_hi_m)} on every axis")
    if ok("selection.face_normals"):
        for i, n in enumerate(sel.face_normals):
            if math.hypot(*n) < 1e-6:
                p.append(f"selection.face_normals[{i}] = {list(n)}: a normal must not be zero")
    return p




# ---------------------------------------------------------------------------------------
# the key table (docs/config-keys.md)

def iter_keys(cls: type = Scenario, prefix: str = "") -> typing.Iterator[tuple[str, str, Any, str, str]]:
    """Yield (key, type, default, unit, meaning) for every leaf key of the schema."""
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            yield from iter_keys(hint, f"{prefix}{f.name}.")
        elif hint == tuple[FaultConfig, ...]:
            yield from iter_keys(FaultConfig, f"{prefix}{f.name}[].")
        else:
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore
            tname = {float: "float", int: "int", bool: "bool", str: "string",
                     tuple[float, ...]: f"float[{f.metadata.get('length')}]",
                     tuple[tuple[float, ...], ...]: f"float[][{f.metadata.get('length')}]",
                     tuple[str, ...]: "string[]"}[hint]
            doc = f.metadata.get("doc", "")
            allowed = _describe_allowed(f, hint) if (f.metadata.get("choices") or f.metadata.get("lo") is not None) else ""
            yield (prefix + f.name, tname, default, f.metadata.get("unit", ""), doc + (f" ({allowed})" if allowed else ""))


def _fmt_default(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, tuple):
        return "[" + ", ".join(_fmt_default(x) for x in v) + "]"
    return f"{v:g}" if isinstance(v, float) else str(v)


def key_table_markdown() -> str:
    """The table (docs/config-keys.md) of every config key, generated from the schema."""
    rows = ["| key | type | default | unit | meaning |", "|---|---|---|---|---|"]
    for key, tname, default, unit, doc in iter_keys():
        d = _fmt_default(default)
        if len(d) > 60:
            d = "see configs/default.toml"
        rows.append(f"| `{key}` | {tname} | `{d}` | {unit} | {doc.replace('|', '/')} |")
    return "\n".join(rows)
