"""The ophyd detector backend (detector.backend = "ophyd"): ophyd's simulated signal as the
run's detector, a detector that stops answering mid-run (journaled, the run stops, --resume
continues), and the errors for bad settings."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.config import ConfigError, scenario_from_dict
from drivers.errors import ConfigurationError, DetectorError
from drivers.ophyd_detector import OphydDetector, ophyd_detector
from drivers.registry import problem
from hil.common.journal import read_journal
from tests.ca_detector_ioc import CaDetectorIoc
from tests.ophyd_devices import SHAPE, StallingDetector, image_detector, scenario_file

ROOT = Path(__file__).resolve().parent.parent


def _scenario(**detector):
    return scenario_from_dict({"detector": {"backend": "ophyd", "binning": 16, **detector}})


def test_the_backend_is_found_by_name_and_takes_images_from_ophyds_simulated_signal():
    assert problem("detector", "ophyd") is None
    det = ophyd_detector(_scenario(ophyd_device="tests.ophyd_devices:image_detector"))
    assert (det.geometry.rows, det.geometry.cols) == SHAPE
    pose = np.eye(4)
    a = det.expose(1.5, pose, 0.2)
    b = det.expose(2.5, pose, 0.2)
    assert a.image.shape == SHAPE and a.image.dtype == np.uint16
    assert (a.index, b.index) == (0, 1) and a.time_s == 1.5 and a.binning == 16
    assert not np.array_equal(a.image, b.image)  # a new image per trigger
    assert a.metadata["device"] == "detector" and a.metadata["image_key"] == "detector"
    flat = det.expose_flat(0.0, 0.2, index=3)
    assert flat.metadata["flat"] and flat.index == 3 and np.isnan(flat.reported_pose).all()


def test_a_trigger_that_never_finishes_is_a_detector_error_within_the_timeout():
    geometry = ophyd_detector(_scenario(ophyd_device="tests.ophyd_devices:image_detector")).geometry
    det = OphydDetector(StallingDetector(1), geometry, 16, timeout_s=0.3)
    det.expose(0.0, np.eye(4), 0.1)
    t0 = time.monotonic()
    with pytest.raises(DetectorError, match=r"exposure 1 did not complete within detector.ophyd_timeout_s = 0.3 s"):
        det.expose(0.0, np.eye(4), 0.1)
    assert time.monotonic() - t0 < 2.0


def test_bad_settings_and_bad_images_name_the_key_and_the_value():
    with pytest.raises(ConfigError, match=r"detector.ophyd_device = '': detector.backend = 'ophyd' needs"):
        _scenario()  # refused on loading, with the key
    with pytest.raises(ConfigurationError, match=r"detector.ophyd_device = 'nomodule_xyz:det': cannot import"):
        ophyd_detector(_scenario(ophyd_device="nomodule_xyz:det"))
    with pytest.raises(ConfigurationError, match=r"has no attribute 'nothing'"):
        ophyd_detector(_scenario(ophyd_device="tests.ophyd_devices:nothing"))
    with pytest.raises(ConfigurationError, match=r"expected 'package.module:name'"):
        ophyd_detector(_scenario(ophyd_device="tests.ophyd_devices"))
    with pytest.raises(ConfigurationError, match=r"detector.ophyd_exposure = 'cam.acquire_time'"):
        ophyd_detector(_scenario(ophyd_device="tests.ophyd_devices:image_detector", ophyd_exposure="cam.acquire_time"))
    # the lab's geometry at another binning: the image does not fit it
    det = ophyd_detector(scenario_from_dict({"detector": {"backend": "ophyd", "binning": 4,
                                                           "ophyd_device": "tests.ophyd_devices:image_detector"}}))
    with pytest.raises(DetectorError, match=r"has shape \(180, 180\), the lab's geometry expects \(720, 720\)"):
        det.expose(0.0, np.eye(4), 0.1)
    with pytest.raises(DetectorError, match="no image in its reading"):
        OphydDetector(image_detector(), det.geometry, 4, 1.0, image_key="other").expose(0.0, np.eye(4), 0.1)


def test_a_detector_that_stops_answering_mid_run_stops_the_run_and_resume_exposes_the_rest(tmp_path):
    """hil run with the ophyd backend: the detector answers 5 triggers, then stalls. The run
    stops with the error named, the journal holds the 5 exposures and the detector_error; the
    resumed run (a detector that answers) exposes every other way-point, each exactly once."""
    cfg = scenario_file(tmp_path, "ophydrun", 'kind = "circular"\ncircular_count = 12',
                        'backend = "ophyd"\nbinning = 16\nflats = 0\nophyd_device = "tests.ophyd_devices:stalling"\n'
                        'ophyd_prefix = "5"\nophyd_timeout_s = 0.5')
    faults = ["--set", "faults=[]"]
    cmd = [sys.executable, "-m", "hil.cli", "run", "--config", str(cfg)] + faults
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 1, res.stdout + res.stderr
    assert "did not complete within detector.ophyd_timeout_s = 0.5 s" in res.stderr, res.stderr
    assert "hil run --resume continues" in res.stderr
    journal = next((tmp_path / "runs").glob("ophydrun-*/journal.jsonl"))
    recs = read_journal(journal)
    exposed = [r for r in recs if r["type"] == "exposure" and r["use"]]
    errors = [r for r in recs if r["type"] == "detector_error"]
    assert len(exposed) == 5 and len(errors) == 1 and errors[0]["exposure"] == 5
    assert errors[0]["waypoint"] not in {r["waypoint"] for r in exposed}
    assert all((journal.parent / r["image"]).exists() for r in exposed)
    res = subprocess.run(cmd + ["--resume", str(journal.parent), "--set", "detector.ophyd_prefix='1000'"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    recs = read_journal(journal)
    order = json.loads((journal.parent / "plan.json").read_text())["data"]["order"]
    exposed = [r["waypoint"] for r in recs if r["type"] == "exposure" and r["use"]]
    assert sorted(exposed) == sorted(order)  # every way-point exactly once, the stalled one included
    numbers = [r["exposure"] for r in recs if r["type"] == "exposure"]
    assert sorted(numbers) == list(range(len(numbers)))
    assert recs[-1]["type"] == "done"


def test_continue_policy_marks_the_way_point_failed_and_goes_on(tmp_path):
    """run.on_detector_error = continue: the way-points whose exposure failed are failed (reason
    named), the others exposed, and the run completes (exit 0)."""
    cfg = scenario_file(tmp_path, "ophydcont", 'kind = "circular"\ncircular_count = 8',
                        'backend = "ophyd"\nbinning = 16\nflats = 0\nophyd_device = "tests.ophyd_devices:stalling"\n'
                        'ophyd_prefix = "3"\nophyd_timeout_s = 0.2', run='on_detector_error = "continue"')
    res = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--config", str(cfg), "--set", "faults=[]"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    recs = read_journal(next((tmp_path / "runs").glob("ophydcont-*/journal.jsonl")))
    exposed = [r for r in recs if r["type"] == "exposure" and r["use"]]
    failed = [r for r in recs if r["type"] == "failed"]
    assert len(exposed) == 3 and len(failed) == 5
    assert all(r["reason"].startswith("detector: ") for r in failed)
    assert len([r for r in recs if r["type"] == "detector_error"]) == 5


def test_a_channel_access_detector_that_hangs_mid_run_stops_a_spherical_run_and_resume_finishes_it(tmp_path):
    """A short spherical hil run whose detector is served over EPICS Channel Access by a caproto
    IOC on loopback: each reached way-point has one image of the IOC's shape; the IOC hangs
    after 4 acquisitions, the run stops with the error named and the journal holding what was
    done; with the IOC restarted, --resume exposes every remaining way-point exactly once."""
    ioc = CaDetectorIoc(tmp_path, "CT1:").start(answers=4)
    try:
        cfg = scenario_file(tmp_path, "carun", 'kind = "spherical"\nn_side = 2',
                            'backend = "ophyd"\nbinning = 16\nflats = 0\n'
                            'ophyd_device = "drivers.ophyd_devices:ChannelAccessDetector"\nophyd_prefix = "CT1:"\n'
                            'ophyd_exposure = "acquire_time"\nophyd_timeout_s = 2.0')
        cmd = [sys.executable, "-m", "hil.cli", "run", "--config", str(cfg), "--set", "faults=[]"]
        res = subprocess.run(cmd, cwd=ROOT, env=ioc.env, capture_output=True, text=True, timeout=300)
        assert res.returncode == 1, res.stdout + res.stderr
        assert "exposure 4 did not complete within detector.ophyd_timeout_s = 2 s" in res.stderr, res.stderr
        journal = next((tmp_path / "runs").glob("carun-*/journal.jsonl"))
        recs = read_journal(journal)
        exposed = [r for r in recs if r["type"] == "exposure" and r["use"]]
        assert len(exposed) == 4 and [r["type"] for r in recs].count("detector_error") == 1
        import tifffile

        for r in exposed:
            img = tifffile.imread(journal.parent / r["image"])
            assert img.shape == SHAPE and img.dtype == np.uint16 and img.min() >= 1000
        ioc.start(answers=10**6)  # the detector back
        res = subprocess.run(cmd + ["--resume", str(journal.parent)], cwd=ROOT, env=ioc.env, capture_output=True,
                             text=True, timeout=300)
        assert res.returncode == 0, res.stdout + res.stderr
        recs = read_journal(journal)
        order = json.loads((journal.parent / "plan.json").read_text())["data"]["order"]
        exposed_wps = [r["waypoint"] for r in recs if r["type"] == "exposure" and r["use"]]
        failed = [r["waypoint"] for r in recs if r["type"] == "failed"]
        assert len(order) > 8 and sorted(exposed_wps + failed) == sorted(order)
        assert len(exposed_wps) == len(set(exposed_wps)) and not failed
        assert recs[-1]["type"] == "done"
    finally:
        ioc.stop()


def test_images_other_than_uint16_are_taken_only_as_whole_counts_in_range():
    from drivers.ophyd_detector import as_counts

    assert as_counts(np.array([[0, 65535]], dtype=np.int32), "x").dtype == np.uint16
    assert as_counts(np.array([[3.0, 4.0]]), "x").tolist() == [[3, 4]]
    for bad in (np.array([[-1, 5]]), np.array([[70000]]), np.array([[1.5]]), np.array([[np.nan]])):
        with pytest.raises(DetectorError, match=r"the image \(.*\) is not integer counts in 0..65535"):
            as_counts(bad, "the image")
