"""A run's statistics and coverage map, from its plan and journal."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from drivers.config import Scenario
from hil.journal import read_journal
from hil.plan_store import Plan
from hil.report import StatsRow, coverage_map, reachability_table, write_csv


def waypoint_outcomes(plan: Plan, records: list[dict]) -> np.ndarray:
    """Per way-point: "executed" (imaged), "failed" (planned, lost to a reflex),
    "pending" (planned, not yet visited) or "unreachable" (no plan)."""
    out = np.array(["unreachable" if s != "planned" else "pending" for s in plan.status], dtype=object)
    for r in records:
        if r["type"] == "exposure" and r.get("use") and not r.get("homing"):
            out[int(r["waypoint"])] = "executed"
        elif r["type"] == "failed":
            out[int(r["waypoint"])] = "failed"
    return out


def stats_row(scenario: Scenario, plan: Plan, outcomes: "np.ndarray | None") -> StatsRow:
    planned = int(sum(s == "planned" for s in plan.status))
    executed = None if outcomes is None else int(np.sum(outcomes == "executed"))
    return StatsRow(gripper=scenario.holder.gripper, trajectory=scenario.trajectory.kind,
                    variant=scenario.planning.scene, potential=len(plan.status), planned=planned,
                    executed=executed, calibrated=None)


def lon_lat(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.asarray(directions, dtype=float)
    return np.arctan2(d[:, 1], d[:, 0]), np.arcsin(np.clip(d[:, 2], -1.0, 1.0))


def write_run_report(run_dir: Path, scenario: Scenario, plan: Plan) -> str:
    """Write report.txt, stats.csv and coverage.png into ``run_dir``; returns the text."""
    run_dir = Path(run_dir)
    records = read_journal(run_dir / "journal.jsonl")
    outcomes = waypoint_outcomes(plan, records)
    row = stats_row(scenario, plan, outcomes)
    reflexes = sum(1 for r in records if r["type"] == "reflex")
    homing = sum(1 for r in records if r["type"] == "exposure" and r.get("homing"))
    text = reachability_table([row])
    text += (f"\n\nreflexes: {reflexes}, homing exposures (not for use): {homing}, "
             f"pending way-points: {int(np.sum(outcomes == 'pending'))}\n")
    (run_dir / "report.txt").write_text(text)
    write_csv(run_dir / "stats.csv", [row])
    lon, lat = lon_lat(plan.directions)
    status = np.where(outcomes == "pending", "failed", outcomes)  # not imaged (yet): shown like a failure
    coverage_map(run_dir / "coverage.png", lon, lat, status,
                 f"{scenario.holder.gripper} gripper, {scenario.trajectory.kind} ({scenario.planning.scene} scene)")
    return text
