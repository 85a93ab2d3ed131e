"""Shared pieces of the fault-injection tests: a small acquisition run in-process through the
sim arm driver, a run "killed" at a chosen motion, and what every run must satisfy."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from drivers.config import Scenario, scenario_from_dict
from drivers.errors import ArmError
from sim.sim_arm import SimArmDriver
from sim.backends import sim_arm
from hil.execution.acquisition import Acquisition, RunError, RunSummary
from hil.common.journal import read_journal


def small_scenario(tmp: Path, faults: list[dict], seed: int = 4, count: int = 6) -> Scenario:
    """A circular acquisition of ``count`` way-points with the given [[faults]]."""
    return scenario_from_dict({
        "seed": seed, "faults": faults,
        "trajectory": {"kind": "circular", "circular_count": count},
        "planning": {"workers": 1, "cache_dir": str(tmp / "cache")},
        "run": {"output_dir": str(tmp / "runs"), "exposure_s": 0.2, "user_stop_wait_s": 5.0}})


class Killed(BaseException):
    """Stands in for SIGKILL: nothing of the run's own error handling sees it."""


class KillAtMotion(SimArmDriver):
    """A sim arm whose process "dies" as motion ``kill_at`` (0-based, counted by the box) is
    about to start."""

    kill_at: int = -1

    @classmethod
    def build(cls, scenario: Scenario, kill_at: int) -> "KillAtMotion":
        arm = sim_arm(scenario, cls=cls)
        assert isinstance(arm, KillAtMotion)
        arm.kill_at = kill_at
        return arm

    def execute(self, trajectory, stop_condition=None):
        if self.box.motion_index + 1 == self.kill_at:
            raise Killed(f"killed before motion {self.kill_at}")
        return super().execute(trajectory, stop_condition)


@dataclass
class Outcome:
    summary: Optional[RunSummary]
    records: list[dict]
    box_events: list[str] = field(default_factory=list)
    fired: list = field(default_factory=list)  # FiredFault of every session, in order
    stops: list[str] = field(default_factory=list)  # clean stops' messages (then resumed)
    phases: list = field(default_factory=list)  # the first session's box phases


def run_session(sc: Scenario, plan, run_dir: Path, out: Outcome, arm: Optional[SimArmDriver] = None,
                resume: bool = False) -> bool:
    """One session of the run; True when it completed. Clean stops are kept in ``out.stops``."""
    arm = arm or sim_arm(sc)
    try:
        out.summary = Acquisition(sc, plan, arm, run_dir, log=lambda s: None, progress=False).run(resume=resume)
        return out.summary.complete
    except (RunError, ArmError) as exc:
        assert str(exc), "a stop without a message"
        out.stops.append(f"{type(exc).__name__}: {exc}")
        return False
    finally:
        out.box_events += arm.event_log()
        out.fired += list(arm.box.fired)
        if not out.phases:
            out.phases = list(arm.box.phases)
        arm.close()


def run_to_completion(sc: Scenario, plan, run_dir: Path, first: Optional[SimArmDriver] = None,
                      max_sessions: int = 3) -> Outcome:
    """Run, and resume after each clean stop or kill, until the run completes."""
    run_dir.mkdir(parents=True, exist_ok=True)
    out = Outcome(None, [])
    for k in range(max_sessions):
        arm = first if k == 0 else None
        try:
            if run_session(sc, plan, run_dir, out, arm, resume=k > 0):
                break
        except Killed:
            out.stops.append("killed")
    out.records = read_journal(run_dir / "journal.jsonl")
    return out


def assert_every_waypoint_once(plan, records: list[dict]) -> None:
    order = [int(i) for i in plan.order]
    exposed = [int(r["waypoint"]) for r in records if r["type"] == "exposure" and r.get("use")]
    failed = [int(r["waypoint"]) for r in records if r["type"] == "failed"]
    assert sorted(exposed + failed) == sorted(order), (exposed, failed)
    assert records[-1]["type"] == "done"


_STAMP = re.compile(r"^\[t=\s*([0-9.]+) s\] ")


def first_log_time(events: list[str], index: int) -> float:
    """Box time (s) of the first log line that names fault ``index``."""
    for line in events:
        if f"fault #{index} " in line:
            m = _STAMP.match(line)
            assert m, line
            return float(m.group(1))
    raise AssertionError(f"fault #{index} is not in the box log")
