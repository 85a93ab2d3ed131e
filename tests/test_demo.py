"""The demo motion end to end (`hil demo` on the shipped default config), and the driver factory."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from drivers.config import scenario_from_dict
from drivers.errors import ConfigurationError
from drivers.factory import make_arm

ROOT = Path(__file__).resolve().parent.parent


def test_main_job_prints_box_log_with_reflex_recovery_and_remainder():
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--config", str(ROOT / "configs/default.toml")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    log = out[out.index("--- controller box log ---"):out.index("--- end of box log ---")]
    motions = re.findall(r"Move: motion (\d+) started", log)
    finished = re.findall(r"Idle: motion (\d+) finished", log)
    assert len(finished) >= 5  # at least five segments completed
    assert "Reflex: motion 2 aborted" in log and "[cartesian_reflex]" in log
    assert "AutomaticErrorRecovery" in log and "Idle: recovered" in log
    # the interrupted segment is redone after the recovery and the rest completes
    i_rec = log.index("Idle: recovered")
    assert len(re.findall(r"Idle: motion \d+ finished", log[i_rec:])) >= 4
    assert len(motions) == len(finished) + 1
    assert "reached 6/6 way-points, 1 reflex(es)" in out


def test_main_job_without_faults_has_no_reflex():
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--set", "faults=[]"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "Reflex" not in proc.stdout and "reached 6/6 way-points, 0 reflex(es)" in proc.stdout


def test_unknown_driver_name_is_a_clear_error():
    import dataclasses
    s = scenario_from_dict({})
    bad = dataclasses.replace(s, driver=dataclasses.replace(s.driver, arm="kuka"))
    with pytest.raises(ConfigurationError, match=r"driver.arm = 'kuka'.*allowed: sim, franka"):
        make_arm(bad)
