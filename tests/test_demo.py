"""The demo motion end to end (`hil demo` on the shipped default config), and the driver factory."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from drivers.config import scenario_from_dict
from drivers.errors import ConfigurationError
from drivers.registry import make_arm
from drivers.franka_arm import franka_arm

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
    with pytest.raises(ConfigurationError, match=r"driver.arm = 'kuka'.*allowed: franka, sim"):
        make_arm(bad)


# ---------------------------------------------------------------------------------------
# a reflex without a state log (issue 11, item 2): the franka driver's MotionAborted has log=None

def _quiet(_line: str) -> None:
    pass


def test_demo_recovers_from_a_reflex_whose_exception_carries_no_log():
    """The sim driver, but its MotionAborted re-raised as the franka driver raises it (log=None):
    the demo must recover and complete, not crash on ``len(exc.log)``."""
    from drivers.config import load_scenario
    from drivers.errors import MotionAborted
    from sim.sim_arm import SimArmDriver
    from sim.backends import sim_arm
    from hil.execution.demo import run_demo

    class NoLogArm(SimArmDriver):
        def execute(self, trajectory, stop_condition=None):
            try:
                return super().execute(trajectory, stop_condition)
            except MotionAborted as exc:
                raise MotionAborted(exc.errors, exc.time_s, exc.cycle, None, exc.detail) from exc

    sc = load_scenario(ROOT / "configs" / "default.toml", ("demo.exposure_s=0",))
    assert sc.faults, "the default scenario injects a reflex"
    lines: list[str] = []
    with sim_arm(sc, cls=NoLogArm) as arm:
        report = run_demo(sc, arm, lines.append)
    assert report.reached == report.segments and len(report.reflexes) == 1, (report, lines)
    rec = next(ln for ln in lines if "recovered" in ln)
    assert "nan" not in rec, rec  # the rest pose comes from the arm's state, not from the log


def test_demo_through_the_franka_driver_against_the_emulator(tmp_path):
    """`hil demo`'s motion through pylibfranka against the FCI emulator, which injects the default
    scenario's reflex (cartesian_reflex 0.4 s into motion 2): recovered, every way-point reached."""
    import gc

    from drivers.config import load_scenario
    from hil.execution.demo import run_demo

    sys.path.insert(0, str(ROOT / "tests"))
    from fci_server_process import ServerProcess

    srv = ServerProcess(tmp_path).start()  # the default config: its fault schedule included
    try:
        sc = load_scenario(ROOT / "configs" / "default.toml",
                           ("driver.arm='franka'", f"driver.host='{srv.host}'", "driver.realtime='ignore'",
                            "demo.exposure_s=0"))
        lines: list[str] = []
        arm = franka_arm(sc)
        try:
            report = run_demo(sc, arm, lines.append)
        finally:
            arm.close()
            del arm
            gc.collect()
    finally:
        assert srv.stop() == 0, srv.stderr()
    assert report.reached == report.segments, (report, lines)
    assert len(report.reflexes) >= 1 and "cartesian_reflex" in report.reflexes[0], (report, lines)
    rec = next(ln for ln in lines if "recovered" in ln)
    assert "nan" not in rec, rec
