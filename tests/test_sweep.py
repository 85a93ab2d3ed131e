"""``hil sweep`` (hil/studies/sweep.py, sweep_space.py): the space file, its points, the
evaluation serially and on real Ray (local, two workers; a two-node cluster simulated on this
machine), resuming after SIGKILL of a worker and of the driver, and the outputs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from drivers.config import load_scenario
from hil.studies.sweep import JOURNAL, RESULT_FIELDS, make_points, run_points, sweep, table_rows
from hil.studies.sweep_space import SpaceError, parse_space

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = ROOT / "configs" / "default.toml"
#: A tiny lab: N_side = 2 (48 way-points), no injected faults.
TINY = ("trajectory.n_side=2", "faults=[]")

SPACE = {
    "sweep": {"budget": 4, "seed": 3, "execute": True, "best": 2},
    "keys": {"lab.robot_base_yaw_deg": {"range": [80.0, 100.0]},
             "holder.gripper": {"values": ["straight", "curved"]}},
}


def _base(tmp: Path):
    return load_scenario(DEFAULT, TINY + (f'planning.cache_dir="{tmp / "cache"}"',))


def _comparable(results: dict) -> dict:
    """Results by key without the wall times (the only fields that depend on the machine)."""
    return {k: {f: r.get(f) for f in RESULT_FIELDS if f != "plan_wall_s"} | {"overrides": r["overrides"]}
            for k, r in results.items()}


def _journal_keys(out: Path) -> list[str]:
    return [json.loads(line)["key"] for line in (out / JOURNAL).read_text().splitlines() if line.strip()]


# ---------------------------------------------------------------------------------------
# the space file

@pytest.mark.parametrize("keys, sweep_table, needle", [
    ({"lab.robot_base_yawdeg": {"range": [0, 1]}}, {}, "lab.robot_base_yawdeg\": not a scenario key (did you mean"),
    ({"lab.robot_base_yaw_deg": {"range": [2, 1]}}, {}, "lab.robot_base_yaw_deg\".range = [2, 1]: needs finite lo < hi"),
    ({"lab.robot_base_yaw_deg": {"grid": [0, 1]}}, {}, "lab.robot_base_yaw_deg\".grid = [0, 1]: must be [lo, hi, n]"),
    ({"lab.robot_base_yaw_deg": {"values": []}}, {}, "lab.robot_base_yaw_deg\".values = []: must be a non-empty"),
    ({"lab.robot_base_yaw_deg": {"range": [0, 1], "values": [1]}}, {}, "give exactly one of"),
    ({"lab.robot_base_xyz_m[3]": {"range": [0, 1]}}, {}, "element 3 of a vector of 3"),
    ({"holder.gripper[0]": {"values": ["a"]}}, {}, "[0] on a key of type string"),
    ({"planning.workers": {"values": [1, 2]}}, {}, "cannot be swept"),
    ({"holder.gripper": {"values": ["straight", "curved"]}}, {"budget": 1}, "sweep.budget = 1: the values and grid"),
    ({"holder.gripper": {"values": ["straight"]}}, {"budgt": 3}, "sweep.budgt: unknown field"),
])
def test_a_bad_space_file_names_the_key(keys, sweep_table, needle):
    with pytest.raises(SpaceError) as exc:
        parse_space({"sweep": sweep_table, "keys": keys})
    assert needle in str(exc.value), str(exc.value)


def test_a_value_the_schema_refuses_is_a_space_error_naming_the_key(tmp_path):
    space = parse_space({"keys": {"holder.gripper": {"values": ["straight", "bent"]}}})
    with pytest.raises(SpaceError, match=r'keys."holder.gripper": the value \'bent\' is refused: holder.gripper'):
        make_points(space, _base(tmp_path))


def test_points_are_the_crossed_values_times_a_seeded_sobol_sample():
    space = parse_space({"sweep": {"budget": 9, "seed": 1},
                         "keys": {"lab.robot_base_yaw_deg": {"range": [60.0, 120.0]},
                                  "lab.robot_base_xyz_m[0]": {"grid": [-0.1, 0.1, 3]}}})
    pts = space.points()
    assert len(pts) == 9 and pts == space.points()  # 3 grid values x 3 Sobol samples, the same every time
    assert sorted({p["lab.robot_base_xyz_m[0]"] for p in pts}) == [-0.1, 0.0, 0.1]
    yaws = [p["lab.robot_base_yaw_deg"] for p in pts]
    assert all(60.0 <= y <= 120.0 for y in yaws) and len(set(yaws)) == 3
    other = parse_space({"sweep": {"budget": 9, "seed": 2}, "keys": {
        "lab.robot_base_yaw_deg": {"range": [60.0, 120.0]}, "lab.robot_base_xyz_m[0]": {"grid": [-0.1, 0.1, 3]}}})
    assert [p["lab.robot_base_yaw_deg"] for p in other.points()] != yaws  # the seed decides the sample


def test_an_invalid_combination_is_recorded_and_the_sweep_goes_on(tmp_path):
    """Each value is valid on the base alone, but a base near the table's edge on a smaller
    table is off it: that point is recorded as invalid with its problem; the others run."""
    space = parse_space({"sweep": {"budget": 4}, "keys": {"lab.robot_base_xyz_m[0]": {"values": [0.0, 0.55]},
                                                          "lab.table_size_m[0]": {"values": [1.2, 1.0]}}})
    pts = make_points(space, _base(tmp_path))
    bad = [p for p in pts if p.scenario is None]
    assert [p.overrides for p in bad] == [{"lab.robot_base_xyz_m[0]": 0.55, "lab.table_size_m[0]": 1.0}]
    assert "off the table" in bad[0].error
    res = run_points(pts, tmp_path / "out", execute=False, serial=True, log=lambda s: None)
    assert [res[p.key]["status"] for p in pts] == ["ok", "ok", "ok", "invalid"]


def test_a_value_off_the_lab_on_its_own_is_a_space_error(tmp_path):
    space = parse_space({"keys": {"lab.robot_base_xyz_m[0]": {"values": [0.0, 5.0]}}})
    with pytest.raises(SpaceError, match=r'keys."lab.robot_base_xyz_m\[0\]": the value 5.0 is refused: .*off the table'):
        make_points(space, _base(tmp_path))


# ---------------------------------------------------------------------------------------
# Ray: the same results as the serial loop

@pytest.fixture(scope="module")
def serial_results(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("serial")
    space = parse_space(SPACE)
    pts = make_points(space, _base(tmp))
    res = run_points(pts, tmp / "out", execute=True, serial=True, log=lambda s: None)
    assert len(res) == 4 and all(r["status"] == "ok" for r in res.values()), res
    return pts, _comparable(res)


def test_local_ray_with_two_workers_equals_the_serial_evaluation(serial_results, tmp_path):
    import ray

    pts, want = serial_results
    lines: list[str] = []
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        got = run_points(make_points(parse_space(SPACE), _base(tmp_path)), tmp_path / "out", execute=True,
                         workers=2, log=lines.append)
    finally:
        ray.shutdown()
    assert _comparable(got) == want
    assert any("Ray: 2 worker(s)" in ln for ln in lines), lines
    assert any("4/4 done" in ln for ln in lines), lines
    assert sorted(_journal_keys(tmp_path / "out")) == sorted(p.key for p in pts)  # each exactly once


@pytest.mark.slow  # Ray clusters and kills: scripts/test.sh --slow
def test_a_two_node_cluster_gives_the_same_table(serial_results, tmp_path):
    import ray
    from ray.cluster_utils import Cluster

    pts, want = serial_results
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        ray.init(address=cluster.address, log_to_driver=False)
        try:
            assert len([n for n in ray.nodes() if n["Alive"]]) == 2
            got = run_points(make_points(parse_space(SPACE), _base(tmp_path)), tmp_path / "out", execute=True,
                             log=lambda s: None)
        finally:
            ray.shutdown()
    finally:
        cluster.shutdown()
    assert _comparable(got) == want
    rows = table_rows(pts, got, ["holder.gripper", "lab.robot_base_yaw_deg"])
    assert [r["index"] for r in rows] == [0, 1, 2, 3]


# ---------------------------------------------------------------------------------------
# SIGKILL and resume

def _space_file(tmp: Path, budget: int) -> Path:
    p = tmp / "space.toml"
    p.write_text(textwrap.dedent(f"""\
        [sweep]
        budget = {budget}
        seed = 5
        best = 1

        [keys]
        "lab.robot_base_yaw_deg" = {{ range = [75.0, 105.0] }}
        """))
    return p


def _sweep_cmd(tmp: Path, space: Path, out: Path, *extra: str) -> list[str]:
    cmd = [sys.executable, "-m", "hil.cli", "sweep", "--config", str(DEFAULT), "--space", str(space),
           "--out", str(out), "--set", f'planning.cache_dir="{tmp / "cache"}"', *extra]
    for o in TINY:
        cmd += ["--set", o]
    return cmd


def _ray_workers() -> list[int]:
    """PIDs of the processes whose command line Ray set to its actor's name (``ray::_Worker...``)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if b"ray::_Worker" in (d / "cmdline").read_bytes():
                    pids.append(int(d.name))
            except OSError:
                continue
    return pids


@pytest.mark.slow  # Ray clusters and kills: scripts/test.sh --slow
def test_sigkill_of_a_worker_mid_sweep_loses_no_point_and_records_none_twice(tmp_path):
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(_sweep_cmd(tmp_path, _space_file(tmp_path, 6), out, "--workers", "2"), cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        killed = None
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and killed is None and proc.poll() is None:
            busy = [pid for pid in _ray_workers()]
            if busy and (out / JOURNAL).exists() and (out / JOURNAL).read_text().count("\n") >= 1:
                os.kill(busy[0], signal.SIGKILL)
                killed = busy[0]
            time.sleep(0.2)
        stdout, _ = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert killed is not None, "no Ray worker process was seen"
    assert proc.returncode == 0, stdout[-3000:]
    keys = _journal_keys(out)
    assert len(keys) == len(set(keys)) == 6, keys
    assert (out / "table.csv").read_text().count("\n") == 7


def _reap_orphaned_ray_agents() -> None:
    """A SIGKILLed driver takes its local Ray cluster's raylet and GCS with it, but Ray's
    dashboard and runtime-env agents stay behind as orphans (seen with Ray 2.61): end them."""
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes()
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        if ppid == 1 and (b"ray::DashboardAgent" in cmd or b"ray::RuntimeEnvAgent" in cmd):
            try:
                os.kill(int(d.name), signal.SIGKILL)
            except OSError:
                pass


@pytest.mark.slow  # Ray clusters and kills: scripts/test.sh --slow
def test_sigkill_of_the_driver_mid_sweep_then_resume_records_every_point_once(tmp_path):
    out = tmp_path / "out"
    space = _space_file(tmp_path, 6)
    proc = subprocess.Popen(_sweep_cmd(tmp_path, space, out, "--workers", "2"), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / JOURNAL).exists() and (out / JOURNAL).read_text().count("\n") >= 2:
                break
            time.sleep(0.1)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        time.sleep(2.0)
        _reap_orphaned_ray_agents()
    first = _journal_keys(out)
    assert 2 <= len(first) < 6, first
    res = subprocess.run(_sweep_cmd(tmp_path, space, out, "--workers", "2"), cwd=ROOT, capture_output=True,
                         text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert f"{len(first)} already journaled" in res.stdout + res.stderr
    keys = _journal_keys(out)
    assert len(keys) == len(set(keys)) == 6 and keys[:len(first)] == first


def test_the_cli_reports_a_bad_space_file_with_the_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[keys]\n"lab.robot_base_yaw" = { range = [60.0, 120.0] }\n')
    res = subprocess.run([sys.executable, "-m", "hil.cli", "sweep", "--space", str(bad), "--out", str(tmp_path / "o")],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, res.stdout + res.stderr
    assert 'keys."lab.robot_base_yaw": not a scenario key' in res.stderr, res.stderr


def test_the_outputs_of_a_serial_sweep(tmp_path):
    import pyarrow.parquet as pq

    space = parse_space({"sweep": {"budget": 3, "seed": 1, "best": 2},
                         "keys": {"lab.robot_base_yaw_deg": {"range": [80.0, 100.0]}}})
    text = sweep(_base(tmp_path), space, tmp_path / "out", serial=True, log=lambda s: None)
    out = tmp_path / "out"
    for name in ("table.csv", "table.parquet", "pareto.png", "sensitivity_lab_robot_base_yaw_deg.png",
                 "coverage_best_1.png", "coverage_best_2.png", "summary.txt"):
        assert (out / name).stat().st_size > 0, name
    t = pq.read_table(out / "table.parquet").to_pylist()
    assert [r["index"] for r in t] == [0, 1, 2] and all(0 < r["coverage"] <= 1 for r in t)
    assert "best 1: point" in text and "sensitivity: lab.robot_base_yaw_deg" in text and "Pareto front" in text
