"""Our acquisition in a lab's control system (hil/lab_control.py): the Bluesky RunEngine runs
our plan for real, with the arm as an ophyd device; detectors from ophyd's simulated signals
and one served over EPICS Channel Access by a caproto IOC the test starts; the sim arm, and
the pylibfranka driver against our emulator."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bluesky import RunEngine

from drivers.config import scenario_from_dict
from hil.common.journal import read_journal
from hil.execution.acquisition import RunError
from hil.lab_control import acquisition_plan, lab_run
from tests.ca_detector_ioc import CaDetectorIoc
from tests.ophyd_devices import SHAPE, image_detector, scenario_file

ROOT = Path(__file__).resolve().parent.parent


def _scenario(tmp_path: Path, **extra):
    data = {"seed": 3, "trajectory": {"kind": "circular", "circular_count": 8},
            "planning": {"workers": 1, "cache_dir": str(tmp_path / "cache")},
            "run": {"output_dir": str(tmp_path / "runs"), "exposure_s": 0.05},
            "detector": {"backend": "none", "binning": 16}, "calibration": {"enabled": False}, "faults": []}
    for k, v in extra.items():
        data.setdefault(k, {}).update(v) if isinstance(v, dict) else data.__setitem__(k, v)
    return scenario_from_dict(data)


def _run(sc, run_dir: Path, resume: bool = False):
    docs: list = []
    RE = RunEngine({})
    RE.subscribe(lambda name, doc: docs.append((name, doc)))
    with lab_run(sc, run_dir, resume=resume) as arm:
        RE(acquisition_plan(arm, image_detector(name="xray")))
    return docs


def test_the_run_engine_runs_our_plan_with_a_reflex_recovered_inside_the_arm_device(tmp_path):
    """A circular plan of 8 with a reflex on the way to the 3rd way-point: one event per reached
    way-point with the image and the arm's readings; the reflex's way-point has none, the
    device recovered (reflexes = 1 in the readings) and the journal holds the reflex, the
    recovery and the failed way-point, as hil run's would."""
    sc = _scenario(tmp_path, faults=[{"kind": "reflex", "reflex": "joint_reflex", "motion": 3, "after_s": 0.1}])
    run_dir = tmp_path / "run"
    docs = _run(sc, run_dir)
    names = [n for n, _ in docs]
    assert names[0] == "start" and names[-1] == "stop" and docs[-1][1]["exit_status"] == "success"
    start = docs[0][1]
    assert start["plan_name"] == "hil_acquisition" and start["run_dir"] == str(run_dir) and start["planned"] == 8
    events = [d for n, d in docs if n == "event"]
    recs = read_journal(run_dir / "journal.jsonl")
    order = json.loads((run_dir / "plan.json").read_text())["data"]["order"]
    failed = [r["waypoint"] for r in recs if r["type"] == "failed"]
    assert len(failed) == 1 and [r["type"] for r in recs].count("reflex") == 1
    assert any(r["type"] == "recovery" for r in recs)
    evwps = [e["data"]["arm_waypoint"] for e in events]
    assert sorted(evwps + failed) == sorted(order) and len(set(evwps)) == len(evwps)
    for e in events:
        d = e["data"]
        assert np.asarray(d["xray"]).shape == SHAPE and d["arm_reached"]
        assert np.asarray(d["arm_reported_pose"]).shape == (16,) and d["arm_robot_mode"] == "IDLE"
        assert np.allclose(d["arm_q_meas"], d["arm_q_cmd"], atol=1e-3)
    assert events[-1]["data"]["arm_reflexes"] == 1
    exposed = [r for r in recs if r["type"] == "exposure" and r["use"]]
    assert [r["waypoint"] for r in exposed] == evwps  # the journal holds what the documents hold
    assert all((run_dir / r["image"]).exists() for r in exposed)
    assert recs[-1]["type"] == "done"
    with pytest.raises(RunError, match="already holds a run"):
        with lab_run(sc, run_dir):
            pass


def test_bluesky_plan_with_a_channel_access_detector_stops_when_it_hangs_and_resumes(tmp_path):
    """A short spherical acquisition with the detector served over EPICS Channel Access (caproto
    IOC on loopback). The IOC hangs after 4 images: the plan ends with the error, its stop
    document says fail, the journal holds the 4 exposures and the detector error. With the IOC
    restarted, the plan re-run with resume exposes the rest: across both runs every way-point
    has exactly one event with an image of the IOC's shape."""
    cfg = scenario_file(tmp_path, "bluesky-ca", 'kind = "spherical"\nn_side = 2', 'backend = "none"\nbinning = 16')
    run_dir = tmp_path / "run"
    ioc = CaDetectorIoc(tmp_path, "BS1:").start(answers=4)
    try:
        cmd = [sys.executable, "-m", "tests.bluesky_ca_run", str(cfg), str(run_dir), "BS1:"]
        res = subprocess.run(cmd + [str(tmp_path / "docs1.json")], cwd=ROOT, env=ioc.env, capture_output=True,
                             text=True, timeout=300)
        assert res.returncode == 1, res.stdout + res.stderr
        assert "detector 'xray' at way-point" in res.stderr and "re-run with resume=True" in res.stderr, res.stderr
        docs1 = json.loads((tmp_path / "docs1.json").read_text())
        assert docs1[-1][0] == "stop" and docs1[-1][1]["exit_status"] == "fail"
        ev1 = [d for n, d in docs1 if n == "event"]
        assert len(ev1) == 4
        recs = read_journal(run_dir / "journal.jsonl")
        assert [r["type"] for r in recs].count("detector_error") == 1
        assert len([r for r in recs if r["type"] == "exposure" and r["use"]]) == 4
        ioc.start(answers=10**6)
        res = subprocess.run(cmd + [str(tmp_path / "docs2.json"), "--resume"], cwd=ROOT, env=ioc.env,
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stdout + res.stderr
        docs2 = json.loads((tmp_path / "docs2.json").read_text())
        assert docs2[-1][1]["exit_status"] == "success"
        events = ev1 + [d for n, d in docs2 if n == "event"]
        order = json.loads((run_dir / "plan.json").read_text())["data"]["order"]
        wps = [e["data"]["arm_waypoint"] for e in events]
        assert len(order) > 8 and sorted(wps) == sorted(order)  # each way-point exactly once
        assert all(np.asarray(e["data"]["xray_image"]).shape == SHAPE for e in events)
        recs = read_journal(run_dir / "journal.jsonl")
        assert sorted(r["waypoint"] for r in recs if r["type"] == "exposure" and r["use"]) == sorted(order)
    finally:
        ioc.stop()


@pytest.mark.franka_emulator(overrides=["faults=[]"])
def test_the_plan_drives_the_pylibfranka_driver_against_our_emulator(tmp_path, franka_emulator):
    """The same plan with driver.arm = 'franka': the arm device moves the emulated box through
    pylibfranka; one event per way-point, the measured joints from the box's state."""
    sc = _scenario(tmp_path, trajectory={"kind": "circular", "circular_count": 3},
                   driver={"arm": "franka", "host": franka_emulator.host, "realtime": "ignore"})
    docs = _run(sc, tmp_path / "run")
    events = [d for n, d in docs if n == "event"]
    assert docs[-1][1]["exit_status"] == "success" and len(events) == 3
    for e in events:
        assert np.allclose(e["data"]["arm_q_meas"], e["data"]["arm_q_cmd"], atol=2e-3)
    assert franka_emulator.status()["mode"] == "IDLE"


def test_the_simulated_lab_in_the_run_engine_with_calibrated_geometry_in_the_documents(tmp_path):
    """The scenario's own simulated detector wrapped as an ophyd device: real X-ray images of
    the holder; after the way-points the plan emits stream "calibration", one event per image
    with the helix calibration's pose, and the start document carries the detector's static
    geometry, so the catalogue holds each image's projection geometry."""
    sc = _scenario(tmp_path, trajectory={"kind": "circular", "circular_count": 6},
                   detector={"backend": "sim", "binning": 4}, calibration={"enabled": True, "workers": 0})
    docs: list = []
    RE = RunEngine({})
    RE.subscribe(lambda name, doc: docs.append((name, doc)))
    with lab_run(sc, tmp_path / "run") as arm:
        RE(acquisition_plan(arm, arm.scenario_detector()))
    descriptors = {d["uid"]: d["name"] for n, d in docs if n == "descriptor"}
    by_stream: dict = {}
    for n, d in docs:
        if n == "event":
            by_stream.setdefault(descriptors[d["descriptor"]], []).append(d)
    assert len(by_stream["primary"]) == 6 and len(by_stream["calibration"]) == 6
    assert all(np.asarray(e["data"]["xray_image"]).shape == (720, 720) for e in by_stream["primary"])
    cal = by_stream["calibration"]
    assert sorted(e["data"]["calibration_waypoint"] for e in cal) == sorted(
        e["data"]["arm_waypoint"] for e in by_stream["primary"])
    assert sum(e["data"]["calibration_ok"] for e in cal) >= 5
    for e in cal:
        if e["data"]["calibration_ok"]:
            assert e["data"]["calibration_rms_px"] < 0.5 and np.asarray(e["data"]["calibration_pose"]).shape == (16,)
    g = docs[0][1]["detector_geometry"]
    assert (g["cols"], g["rows"]) == (720, 720)
    recs = read_journal(tmp_path / "run" / "journal.jsonl")
    assert len([r for r in recs if r["type"] == "calibration"]) == 6
