"""The typed scenario config (drivers.config): shipped configs, --set overrides, every kind of
bad input reported as one ConfigError naming key, value and what is allowed, and the CLI."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest
import tomli_w

from drivers.config import (ConfigError, FaultConfig, Scenario, check_geometry, iter_keys, key_table_markdown,
                            load_scenario, parse_override, scenario_from_dict)

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = sorted((ROOT / "configs").glob("*.toml"))


def _problems(exc: pytest.ExceptionInfo) -> list[str]:
    return list(exc.value.problems)


def _load(source: "str | dict", tmp_path: Path, overrides: tuple[str, ...] = ()) -> Scenario:
    """A case given as TOML text goes through a file (load_scenario), a dict through scenario_from_dict."""
    if isinstance(source, str):
        path = tmp_path / "case.toml"
        path.write_text(source)
        return load_scenario(path, overrides)
    return scenario_from_dict(source, overrides)


# ---------------------------------------------------------------------------------------
# the shipped configs

def test_there_are_shipped_configs():
    assert any(p.name == "default.toml" for p in CONFIGS)


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_shipped_config_loads_frozen_with_seed(path: Path):
    s = load_scenario(path)
    assert isinstance(s, Scenario)
    assert check_geometry(s) == []
    # a seed is given in the file itself (reproducible runs), not just the schema default
    raw = tomllib.loads(path.read_text())
    assert "seed" in raw, f"{path.name}: set `seed = ...` explicitly"
    assert isinstance(s.seed, int) and not isinstance(s.seed, bool) and s.seed == raw["seed"]
    # frozen all the way down
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.seed = 7  # type: ignore[misc]
    for section in (s.lab, s.holder, s.sample, s.robot, s.driver, s.sim, s.box, s.demo, *s.faults):
        first = dataclasses.fields(section)[0].name
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(section, first, getattr(section, first))
    # sequences are tuples, not lists someone could mutate
    assert isinstance(s.faults, tuple) and isinstance(s.lab.robot_base_xyz_m, tuple)
    assert all(isinstance(row, tuple) for row in s.demo.waypoints_deg)


def test_defaults_are_consistent():
    assert check_geometry(Scenario()) == []
    assert scenario_from_dict({}) == Scenario()


def test_empty_file_gives_the_defaults(tmp_path: Path):
    path = tmp_path / "empty.toml"
    path.write_text("")
    assert load_scenario(path) == Scenario()


# ---------------------------------------------------------------------------------------
# --set overrides

def test_override_numbers_lists_strings_bools():
    s = scenario_from_dict({}, ("speed_factor=0.3", "seed=42", "box.bridge_cycles=5",
                                "sample.size_m=[0.02, 0.02, 0.02]", "name=scan1", 'driver.host="10.0.0.2"',
                                "sim.gui=true", "box.contact_check=false"))
    assert s.speed_factor == 0.3 and isinstance(s.speed_factor, float)
    assert s.seed == 42 and isinstance(s.seed, int)
    assert s.box.bridge_cycles == 5
    assert s.sample.size_m == (0.02, 0.02, 0.02) and isinstance(s.sample.size_m, tuple)
    assert s.name == "scan1" and s.driver.host == "10.0.0.2"
    assert s.sim.gui is True and s.box.contact_check is False


def test_override_int_given_for_float_becomes_float():
    s = scenario_from_dict({}, ("speed_factor=1",))
    assert s.speed_factor == 1.0 and isinstance(s.speed_factor, float)


def test_override_nested_keys():
    s = scenario_from_dict({}, ("lab.table_top_z_m=-0.5", "lab.robot_base_xyz_m=[0.0, -0.55, -0.5]"))
    assert s.lab.table_top_z_m == -0.5 and s.lab.robot_base_xyz_m == (0.0, -0.55, -0.5)
    s = scenario_from_dict({}, ("holder.gripper=curved",))
    assert s.holder.gripper == "curved"


def test_override_nested_key_alone_reports_the_dependent_key():
    with pytest.raises(ConfigError) as exc:
        scenario_from_dict({}, ("lab.table_top_z_m=-0.5",))
    (p,) = _problems(exc)
    assert "lab.robot_base_xyz_m[2]" in p and "-0.4" in p and "lab.table_top_z_m = -0.5" in p


def test_override_wins_over_file_and_later_over_earlier():
    default = ROOT / "configs" / "default.toml"
    base = load_scenario(default)
    s = load_scenario(default, ("speed_factor=0.3", "holder.gripper=curved", "speed_factor=0.2"))
    assert s.speed_factor == 0.2 and s.holder.gripper == "curved"
    assert dataclasses.replace(s, speed_factor=base.speed_factor, holder=base.holder) == base


def test_override_replaces_the_fault_list():
    default = ROOT / "configs" / "default.toml"
    assert load_scenario(default, ("faults=[]",)).faults == ()
    s = load_scenario(default, ('faults=[{kind="user_stop", at_s=1.0}]',))
    assert s.faults == (FaultConfig(kind="user_stop", at_s=1.0),)


@pytest.mark.parametrize("override, names", [
    ("colour=red", ["colour", "unknown key", "speed_factor"]),
    ("lab.tabel_top_z_m=-0.5", ["lab.tabel_top_z_m", "unknown key", "did you mean 'table_top_z_m'"]),
    ("labb.table_top_z_m=-0.5", ["labb", "unknown key", "did you mean 'lab'"]),
    ("lab.table_top_z_m.x=1", ["lab.table_top_z_m", "not a table"]),
    ("faults.kind=reflex", ["faults", "--set cannot", "faults=["]),
    ("faults[0].kind=reflex", ["faults[0].kind", "cannot index"]),
    ("lab..table_top_z_m=1", ["lab..table_top_z_m", "empty part"]),
    ("speed_factor", ["speed_factor", "key=value"]),
    ("=0.3", ["=0.3", "empty key"]),
    ("sample.size_m=[0.1, 0.2", ["sample.size_m", "not a valid TOML value"]),
])
def test_bad_override_is_an_error_naming_it(override: str, names: list[str]):
    with pytest.raises(ConfigError) as exc:
        scenario_from_dict({}, (override,))
    (p,) = _problems(exc)
    for text in names:
        assert text in p, (text, p)


def test_bad_override_value_names_the_key():
    with pytest.raises(ConfigError) as exc:
        scenario_from_dict({}, ("speed_factor=fast",))
    (p,) = _problems(exc)
    assert "speed_factor = 'fast'" in p and "(0, 1]" in p


def test_all_bad_overrides_reported_together():
    with pytest.raises(ConfigError) as exc:
        scenario_from_dict({}, ("colour=red", "speed_factor=2", "holder.gripper=wavy"))
    assert len(_problems(exc)) == 3


def test_parse_override():
    assert parse_override("lab.table_top_z_m=-0.5") == ("lab.table_top_z_m", -0.5)
    assert parse_override(" holder.gripper = curved ") == ("holder.gripper", "curved")
    assert parse_override("name=a=b") == ("name", "a=b")
    assert parse_override("sample.size_m=[1, 2, 3]") == ("sample.size_m", [1, 2, 3])
    assert parse_override("sim.gui=true") == ("sim.gui", True)


def _toml_value(v: Any) -> str:
    return tomli_w.dumps({"v": v}).split("=", 1)[1].strip().replace("\n", " ")


@pytest.mark.parametrize("key, default", [(k, d) for k, _t, d, _u, _m in iter_keys() if "[]" not in k],
                         ids=lambda v: v if isinstance(v, str) else "")
def test_every_key_can_be_set_to_its_default(key: str, default: Any):
    assert scenario_from_dict({}, (f"{key}={_toml_value(default)}",)) == Scenario()


# ---------------------------------------------------------------------------------------
# bad configs: each reported as one problem naming the key, the bad value and what is allowed

REACH_LAB = """
[lab]
robot_base_xyz_m = [0.0, -2.5, -0.4]
table_centre_xy_m = [0.0, -1.5]
table_size_m = [1.2, 3.0, 0.05]
hutch_centre_xy_m = [-0.25, -1.2]
hutch_size_m = [3.1, 4.0, 2.0]
"""

# (id, TOML text or dict, key, bad value as printed, what is allowed)
BAD = [
    ("unknown-top-level", 'colour = "red"', "colour", "'red'", "allowed keys here: box, calibration, cameras, demo, detector, driver"),
    ("unknown-nested", "[lab]\ntable_hieght_m = 1.0", "lab.table_hieght_m", "1.0",
     "allowed keys here: detector_cols, detector_housing_depth_m"),
    ("unknown-fault-key", '[[faults]]\nkind = "reflex"\nmotion = 1\nwhen = 3', "faults[0].when", "3",
     "allowed keys here: after_s, at_s, cycles"),
    ("string-for-float", 'speed_factor = "fast"', "speed_factor", "'fast'", "a number in (0, 1]"),
    ("float-for-int", "seed = 1.5", "seed", "1.5", "an integer in [0, 9223372036854775807]"),
    ("int-for-bool", "[sim]\ngui = 1", "sim.gui", "1", "true or false"),
    ("string-for-int", '[box]\nbridge_cycles = "20"', "box.bridge_cycles", "'20'", "an integer in [0, 1000]"),
    ("speed-zero", "speed_factor = 0", "speed_factor", "0", "(0, 1]"),
    ("speed-too-big", "speed_factor = 1.5", "speed_factor", "1.5", "(0, 1]"),
    ("negative-distance", "[lab]\nsource_to_isocentre_m = -1.36", "lab.source_to_isocentre_m", "-1.36",
     "[0.1, 10] m"),
    ("int-out-of-range", "[lab]\ndetector_cols = 0", "lab.detector_cols", "0", "[1, 20000] px"),
    ("list-element-out-of-range", "[robot]\nhome_deg = [0, -45, 0, -135, 0, 90, 400]", "robot.home_deg[6]",
     "400", "[-360, 360] deg"),
    ("list-too-short", "[lab]\nrobot_base_xyz_m = [0.0, -0.55]", "lab.robot_base_xyz_m", "[0.0, -0.55]",
     "a list of 3 numbers"),
    ("list-too-long", "[box]\nupper_force = [20, 20, 20, 25, 25, 25, 25]", "box.upper_force",
     "[20, 20, 20, 25, 25, 25, 25]", "a list of 6 numbers, each in (0, 10000]"),
    ("string-for-list", '[sample]\nsize_m = "0.03 0.02 0.03"', "sample.size_m", "'0.03 0.02 0.03'",
     "a list of 3 numbers"),
    ("flat-waypoints", "[demo]\nwaypoints_deg = [0, -45, 0, -135, 0, 90, 45]", "demo.waypoints_deg",
     "[0, -45, 0, -135, 0, 90, 45]", "list of lists of 7 numbers"),
    ("short-waypoint", "[demo]\nwaypoints_deg = [[0, -45, 0, -135, 0, 90]]", "demo.waypoints_deg[0]",
     "[0, -45, 0, -135, 0, 90]", "a list of 7 numbers"),
    ("nan", "speed_factor = nan", "speed_factor", "nan", "a number in (0, 1]"),
    ("inf-in-list", "[sample]\nsize_m = [0.031, inf, 0.031]", "sample.size_m[1]", "inf", "[0.001, 0.3] m"),
    ("nan-dict", {"lab": {"table_top_z_m": float("nan")}}, "lab.table_top_z_m", "nan", "[-3, 0] m"),
    ("list-for-table", "lab = [1, 2]", "lab", "[1, 2]", "expected a table"),
    ("table-for-faults", '[faults]\nkind = "reflex"', "faults", "{'kind': 'reflex'}", "[[faults]] tables"),
    ("string-for-fault", {"faults": ["reflex"]}, "faults[0]", "'reflex'", "expected a table"),
    ("bad-choice", '[holder]\ngripper = "wavy"', "holder.gripper", "'wavy'", "one of 'straight', 'curved'"),
    ("unknown-driver", '[driver]\narm = "ur5"', "driver.arm", "'ur5'", "allowed: franka, sim"),
    ("unreachable-sample", REACH_LAB, "lab.robot_base_xyz_m", "[0.0, -2.5, -0.4]", "cannot be reached"),
    ("sample-too-tall", "[sample]\nsize_m = [0.031, 0.021, 0.08]", "sample.size_m[2]", "0.08",
     "allowed at most 0.0730 m"),
    ("sample-wider-than-bore", "[sample]\nsize_m = [0.045, 0.03, 0.031]", "sample.size_m",
     "[0.045, 0.03, 0.031]", "holder.cylinder_inner_diameter_m = 0.05"),
    ("helix-outside-wall", "[holder]\nhelix_radius_m = 0.02", "holder.helix_radius_m", "0.02",
     "allowed [0.0260, 0.0440] m"),
    ("helix-start-below-bottom", "[holder]\nhelix_z_start_m = 0.0", "holder.helix_z_start_m", "0.0",
     "allowed heights [0.0010,"),
    ("inner-ge-outer", "[holder]\ncylinder_inner_diameter_m = 0.09\ncylinder_outer_diameter_m = 0.09",
     "holder.cylinder_inner_diameter_m", "0.09", "smaller than holder.cylinder_outer_diameter_m = 0.09"),
    ("base-off-table", "[lab]\nrobot_base_xyz_m = [0.0, 0.5, -0.4]", "lab.robot_base_xyz_m",
     "[0.0, 0.5, -0.4]", "allowed x in [-0.600, 0.600] m and y in [-0.950, 0.250] m"),
    ("base-above-table", "[lab]\nrobot_base_xyz_m = [0.0, -0.55, -0.3]", "lab.robot_base_xyz_m[2]", "-0.3",
     "lab.table_top_z_m = -0.4"),
    ("table-outside-hutch", "[lab]\ntable_centre_xy_m = [0.0, -0.5]\ntable_size_m = [1.2, 1.2, 0.05]",
     "lab.hutch_size_m", "the table at", "y -1.000..0.600 m"),
    ("hutch-floor-above-table", "[lab]\nhutch_floor_z_m = -0.42", "lab.hutch_floor_z_m", "-0.42",
     "below the table bottom at z = -0.450 m"),
    ("fault-both-triggers", '[[faults]]\nkind = "reflex"\nat_s = 1.0\nmotion = 1', "faults[0]",
     "at_s=1.0, motion=1", "exactly one trigger"),
    ("fault-no-trigger", '[[faults]]\nkind = "user_stop"', "faults[0]", "at_s=-1.0, motion=-1",
     "exactly one trigger"),
    ("fault-unknown-reflex", '[[faults]]\nkind = "reflex"\nreflex = "cartesian_reflexx"\nmotion = 1',
     "faults[0].reflex", "'cartesian_reflexx'", "did you mean 'cartesian_reflex'"),
    ("fault-bad-kind", '[[faults]]\nkind = "earthquake"\nmotion = 1', "faults[0].kind", "'earthquake'",
     "one of 'reflex', 'lost_commands'"),
    ("lost-commands-zero", '[[faults]]\nkind = "lost_commands"\nmotion = 1', "faults[0].cycles", "0",
     "at least 1 cycle"),
]


@pytest.mark.parametrize("source, key, value, allowed", [c[1:] for c in BAD], ids=[c[0] for c in BAD])
def test_bad_config_names_key_value_and_allowed(tmp_path: Path, source: "str | dict", key: str, value: str,
                                                allowed: str):
    with pytest.raises(ConfigError) as exc:
        _load(source, tmp_path)
    problems = _problems(exc)
    assert len(problems) == 1, problems
    (p,) = problems
    assert p.startswith(key + " ") or p.startswith(key + ":"), (key, p)
    assert value in p, (value, p)
    assert allowed in p, (allowed, p)
    assert p in str(exc.value)  # the message lists it


def test_enough_bad_config_cases():
    assert len(BAD) >= 15


def test_unknown_fault_reflex_lists_the_allowed_names():
    with pytest.raises(ConfigError) as exc:
        scenario_from_dict({"faults": [{"kind": "reflex", "reflex": "boom", "motion": 1}]})
    (p,) = _problems(exc)
    assert "'boom'" in p and "cartesian_reflex" in p and "joint_reflex" in p


def test_several_problems_reported_at_once(tmp_path: Path):
    text = """
colour = "red"
seed = "one"
speed_factor = 2.0
[holder]
gripper = "wavy"
[sample]
size_m = [0.03, 0.02]
[sim]
gui = "yes"
"""
    with pytest.raises(ConfigError) as exc:
        _load(text, tmp_path)
    problems = _problems(exc)
    assert len(problems) == 6, problems
    for key in ("colour", "seed", "speed_factor", "holder.gripper", "sample.size_m", "sim.gui"):
        assert sum(p.startswith(key + " ") for p in problems) == 1, (key, problems)
    assert "6 problem(s)" in str(exc.value)


def test_several_cross_field_problems_reported_at_once(tmp_path: Path):
    # independent cross-field problems are not hidden behind one another
    text = """
[lab]
robot_base_xyz_m = [0.0, 0.5, -0.4]
[driver]
arm = "ur5"
[[faults]]
kind = "reflex"
at_s = 1.0
motion = 1
[[faults]]
kind = "reflex"
reflex = "nope"
motion = 2
"""
    with pytest.raises(ConfigError) as exc:
        _load(text, tmp_path)
    problems = _problems(exc)
    assert len(problems) == 4, problems
    # the names are per-key problems (reported first), the geometry and the trigger cross-field ones
    assert [p.split(" ")[0].rstrip(":") for p in problems] == [
        "driver.arm", "faults[1].reflex", "lab.robot_base_xyz_m", "faults[0]"]


def test_per_key_problems_and_names_reported_together(tmp_path: Path):
    # issue 11: driver.arm and faults[].reflex were checked only when no other key was bad
    text = """
seed = -1
[driver]
arm = "kuka"
[[faults]]
kind = "reflex"
reflex = "cartesian_reflx"
motion = 2
"""
    with pytest.raises(ConfigError) as exc:
        _load(text, tmp_path)
    problems = _problems(exc)
    assert len(problems) == 3, problems
    seed, arm, reflex = problems
    assert seed.startswith("seed = -1: ") and "[0, 9223372036854775807]" in seed
    assert arm.startswith("driver.arm = 'kuka': ") and "allowed: franka, sim" in arm
    assert reflex.startswith("faults[0].reflex = 'cartesian_reflx': ") and "did you mean 'cartesian_reflex'" in reflex
    assert "3 problem(s)" in str(exc.value)


def test_cross_field_checks_run_beside_per_key_problems_but_not_on_a_bad_key(tmp_path: Path):
    # a bad value is replaced by its default in the scenario: no cross-field check may report on it
    text = """
speed_factor = 2.0
[lab]
robot_base_xyz_m = [0.0, 0.5, -0.4]
[robot]
home_deg = [0, -45, 0, -135, 0, 90, 200]
[[faults]]
kind = "reflex"
reflex = "nope"
"""
    with pytest.raises(ConfigError) as exc:
        _load(text, tmp_path)
    keys = [p.split(" ")[0].rstrip(":") for p in _problems(exc)]
    assert keys == ["speed_factor", "faults[0].reflex", "lab.robot_base_xyz_m", "robot.home_deg[6]", "faults[0]"]
    with pytest.raises(ConfigError) as exc:
        _load('[lab]\ntable_top_z_m = "low"\nrobot_base_xyz_m = [0.0, -0.55, -0.5]\n', tmp_path)
    (p,) = _problems(exc)  # not also "the base must stand on the table at -0.4" (the default's height)
    assert p.startswith("lab.table_top_z_m = 'low'"), p


@pytest.mark.parametrize("model, joint, value, allowed", [
    ("panda", 7, 200.0, "allowed [-166.00, 166.00] deg ([-2.8973, 2.8973] rad"),
    ("panda", 4, 10.0, "allowed [-176.00, -4.00] deg ([-3.0718, -0.0698] rad"),
    ("fr3", 6, 10.0, "allowed [25.20, 264.80] deg ([0.4398, 4.6216] rad"),
])
def test_home_pose_outside_the_joint_limits_is_a_config_error(tmp_path: Path, model: str, joint: int, value: float,
                                                              allowed: str):
    home = [0.0, -45.0, 0.0, -135.0, 0.0, 90.0, 45.0]
    home[joint - 1] = value
    with pytest.raises(ConfigError) as exc:
        _load(f'[robot]\nmodel = "{model}"\nhome_deg = {home}\n', tmp_path)
    (p,) = _problems(exc)
    assert p.startswith(f"robot.home_deg[{joint - 1}] = {value:g}: joint {joint} "), p
    assert allowed in p and model in p, p


def test_home_pose_at_the_limits_is_allowed():
    lim = (-166.0, -101.0, 166.0, -176.0, -166.0, -1.0, 166.0)  # just inside the Panda's limits (deg)
    assert scenario_from_dict({"robot": {"home_deg": list(lim)}}).robot.home_deg == lim
    assert scenario_from_dict({"robot": {"home_deg": [0, -45, 0, -4.0, 0, 90, 45]}})


def test_cli_check_reports_a_home_pose_outside_the_limits(tmp_path: Path):
    bad = tmp_path / "home.toml"
    bad.write_text("[robot]\nhome_deg = [0, -45, 0, -135, 0, 90, 200]\n")
    proc = _cli("config", "check", "--config", str(bad), cwd=tmp_path)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "robot.home_deg[6] = 200: joint 7 is outside the panda's joint limits" in proc.stderr, proc.stderr


@pytest.mark.parametrize("text, line, key, first", [
    ("seed = 1\nseed = 2\n", 2, "seed", 1),
    ("[lab]\ntable_top_z_m = -0.4\n  table_top_z_m   = -0.4  # again\n", 3, "lab.table_top_z_m", 2),
    ('[[faults]]\nkind = "reflex"\nmotion = 1\n[[faults]]\nkind = "user_stop"\nat_s = 1.0\nkind = "reflex"\n', 7,
     "faults[1].kind", 5),
    ("[demo]\nwaypoints_deg = [\n  [0, -45, 0, -135, 0, 90, 45],\n]\nwaypoints_deg = []\n", 5, "demo.waypoints_deg", 2),
    ('"seed" = 1\nseed = 2\n', 2, "seed", 1),
])
def test_duplicate_key_names_the_key_and_both_lines(tmp_path: Path, text: str, line: int, key: str, first: int):
    path = tmp_path / "dup.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_scenario(path)
    (p,) = _problems(exc)
    assert p.startswith(f"{path}:{line}: key '{key}' defined twice (first at line {first})"), p
    assert "keep one" in p


def test_cli_check_duplicate_key_names_it(tmp_path: Path):
    path = tmp_path / "dup.toml"
    path.write_text("[lab]\ntable_top_z_m = -0.40\ntable_top_z_m = -0.45\n")
    proc = _cli("config", "check", "--config", str(path), cwd=tmp_path)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert f"{path}:3: key 'lab.table_top_z_m' defined twice (first at line 2)" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("data", [
    [], None, "x", {"lab": "x"}, {"lab": None}, {"faults": "x"}, {"faults": [[1, 2]]}, {"faults": [None]},
    {"sample": {"size_m": {"a": 1}}}, {"sample": {"size_m": [[1], [2], [3]]}}, {"demo": {"waypoints_deg": []}},
    {"demo": {"waypoints_deg": "abc"}}, {"demo": {"waypoints_deg": [[0] * 7, "abcdefg"]}},
    {"robot": {"home_deg": None}}, {"name": ["a"]}, {"seed": 2 ** 70}, {"lab": {"detector_cols": 1e300}},
    {"speed_factor": {"x": 1}}, {"seed": True},
], ids=repr)
@pytest.mark.parametrize("overrides", [(), ("box.bridge_cycles=5",), ("lab.table_top_z_m=-0.5",)],
                         ids=["no-set", "set-elsewhere", "set-inside-lab"])
def test_odd_input_gives_config_error_not_a_crash(data: Any, overrides: tuple[str, ...]):
    with pytest.raises(ConfigError) as exc:
        scenario_from_dict(data, overrides)
    assert exc.value.problems and all(isinstance(p, str) and p for p in exc.value.problems)


def test_huge_value_is_cut_short_in_the_message():
    with pytest.raises(ConfigError) as exc:
        scenario_from_dict({"lab": {"robot_base_xyz_m": list(range(10000))}})
    (p,) = _problems(exc)
    assert len(p) < 300 and "lab.robot_base_xyz_m" in p


# ---------------------------------------------------------------------------------------
# files

def test_invalid_toml_names_the_path(tmp_path: Path):
    path = tmp_path / "broken.toml"
    path.write_text("speed_factor = \n[lab\n")
    with pytest.raises(ConfigError) as exc:
        load_scenario(path)
    assert str(path) in str(exc.value) and "not valid TOML" in str(exc.value)
    assert "line 1" in str(exc.value)


def test_missing_file_names_the_path(tmp_path: Path):
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as exc:
        load_scenario(path)
    assert str(path) in str(exc.value) and "cannot read" in str(exc.value)


def test_directory_and_binary_file_are_config_errors(tmp_path: Path):
    with pytest.raises(ConfigError) as exc:
        load_scenario(tmp_path)
    assert str(tmp_path) in str(exc.value)
    path = tmp_path / "binary.toml"
    path.write_bytes(b"name = \"\xff\xfe\"\n")
    with pytest.raises(ConfigError) as exc:
        load_scenario(path)
    assert str(path) in str(exc.value) and "UTF-8" in str(exc.value)


def test_file_error_message_names_the_path_and_key(tmp_path: Path):
    path = tmp_path / "bad.toml"
    path.write_text("speed_factor = 1.5\n")
    with pytest.raises(ConfigError) as exc:
        load_scenario(path)
    assert str(exc.value).startswith(f"{path}: 1 problem(s):")
    assert "speed_factor = 1.5" in str(exc.value)


# ---------------------------------------------------------------------------------------
# the key table

def test_key_table_has_one_row_per_key():
    keys = [k for k, *_ in iter_keys()]
    assert len(keys) == len(set(keys))
    rows = key_table_markdown().splitlines()
    assert rows[0].startswith("| key |") and len(rows) == len(keys) + 2
    for key, row in zip(keys, rows[2:], strict=True):
        assert row.startswith(f"| `{key}` |") and row.count("|") == 6, row
    for expected in ("speed_factor", "lab.table_top_z_m", "holder.gripper", "faults[].reflex", "demo.waypoints_deg"):
        assert expected in keys


def test_key_table_describes_ranges_exactly():
    table = key_table_markdown()
    waypoints = next(r for r in table.splitlines() if r.startswith("| `demo.waypoints_deg`"))
    assert "a list of lists of 7 numbers" in waypoints
    seed = next(r for r in table.splitlines() if r.startswith("| `seed`"))
    assert "9223372036854775807" in seed and "e+18" not in seed


# ---------------------------------------------------------------------------------------
# the CLI

def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=60)


def test_cli_check_bad_config_exits_2_without_traceback(tmp_path: Path):
    bad = tmp_path / "BAD.toml"
    bad.write_text('speed_factor = 1.5\n[holder]\ngripper = "wavy"\n')
    proc = _cli("config", "check", "--config", str(bad), cwd=tmp_path)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    assert "speed_factor = 1.5" in proc.stderr and "(0, 1]" in proc.stderr
    assert "holder.gripper = 'wavy'" in proc.stderr and str(bad) in proc.stderr
    assert "ok" not in proc.stdout


@pytest.mark.parametrize("args, text", [
    (("--config", "missing.toml"), "missing.toml"),
    (("--config", "broken.toml"), "not valid TOML"),
    (("--set", "lab.tabel_top_z_m=-0.5"), "lab.tabel_top_z_m"),
    (("--set", "speed_factor"), "key=value"),
], ids=["missing", "invalid-toml", "unknown-override", "override-without-value"])
def test_cli_other_bad_input_exits_2_without_traceback(tmp_path: Path, args: tuple[str, ...], text: str):
    (tmp_path / "broken.toml").write_text("[lab\n")
    proc = _cli("config", "check", *args, cwd=tmp_path)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr and text in proc.stderr


def test_cli_check_default_config_exits_0(tmp_path: Path):
    proc = _cli("config", "check", "--config", str(ROOT / "configs" / "default.toml"), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "ok" in proc.stdout and proc.stderr == ""


def test_cli_keys_prints_the_table(tmp_path: Path):
    proc = _cli("config", "keys", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == key_table_markdown().strip()


def test_cli_show_applies_overrides(tmp_path: Path):
    proc = _cli("config", "show", "--set", "speed_factor=0.25", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "'speed_factor': 0.25" in proc.stdout


def test_cli_run_with_no_planned_waypoint_exits_1_and_says_why(tmp_path: Path):
    # issue 11: a home pose that makes every way-point unreachable ran "0 of N executed" and exited 0.
    # This one is inside the joint limits but folded into self-collision, so every path from it fails
    # at once (12 way-points at n_side = 1: a few seconds).
    home = "[0.0, 0.0, 0.0, -176.0, 0.0, 0.0, 45.0]"
    proc = _cli("run", "--config", str(ROOT / "configs" / "default.toml"), "--set", "trajectory.n_side=1",
                "--set", f"robot.home_deg={home}", "--set", "detector.backend=none", "--set", "planning.workers=1",
                "--set", "faults=[]", cwd=tmp_path)
    assert proc.returncode == 1, (proc.stdout, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr
    assert "run stopped: 0 of 12 way-points planned (" in proc.stderr, proc.stderr[-2000:]
    assert "unreachable_path" in proc.stderr and home in proc.stderr
    assert "nothing executed" in proc.stderr
    assert "executed 0/0" not in proc.stdout  # no acquisition, no report of one
