"""The paper's reachability study in one command: plan every gripper x trajectory combination
and the two theoretical scene variants, execute each plan through the arm driver (without
injected faults: reflexes come from the box's own checks), and tabulate planned / potential
executed / planned and calibrated / executed way-points (with the configured detector), with
a coverage map per case. The two theoretical variants
(obstacles removed from the planning scene) are planned only: the simulated lab still holds
those obstacles, as the real one would."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path


from drivers.config import Scenario
from hil.planner import plan_acquisition
from hil.report import reachability_table, write_csv
from hil.results import calibrated_count, stats_row, waypoint_outcomes, write_run_report

#: (gripper, trajectory, scene variant, the paper's reachability in %)
CASES = (
    ("straight", "circular", "full", 100.0),
    ("curved", "circular", "full", 92.8),
    ("straight", "spherical", "full", 75.6),
    ("curved", "spherical", "full", 81.6),
    ("curved", "spherical", "table_only", 84.2),
    ("curved", "spherical", "table_only_no_beam", 99.1),
)


def case_scenario(base: Scenario, gripper: str, trajectory: str, variant: str) -> Scenario:
    return dataclasses.replace(
        base, name=f"{base.name}-{gripper}-{trajectory}-{variant}", faults=(),
        holder=dataclasses.replace(base.holder, gripper=gripper),
        trajectory=dataclasses.replace(base.trajectory, kind=trajectory),
        planning=dataclasses.replace(base.planning, scene=variant))


def sweep(base: Scenario, out_dir: Path, progress: bool = True, execute: bool = True) -> str:
    """Plan (cached plans are reused) and, with ``execute``, run all CASES; write table.txt,
    table.csv and a run directory with journal, report and coverage map per case into
    ``out_dir``; returns the table text."""
    from drivers.factory import make_arm
    from hil.acquisition import Acquisition, write_scenario
    from hil.journal import read_journal
    from hil.projections import imaging

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, lines = [], []
    for k, (gripper, trajectory, variant, paper) in enumerate(CASES):
        sc = case_scenario(base, gripper, trajectory, variant)
        print(f"[{k + 1}/{len(CASES)}] {gripper} gripper, {trajectory}, scene {variant}", flush=True)
        plan = plan_acquisition(sc, progress=progress, log=lambda s: print("  " + s)).plan
        run_dir = out_dir / f"{gripper}-{trajectory}-{variant}"
        if run_dir.exists():
            shutil.rmtree(run_dir)
        run_dir.mkdir(parents=True)
        write_scenario(sc, run_dir / "scenario.toml")
        outcomes, calibrated = None, None
        # the theoretical variants plan without obstacles the lab still has: plan only
        if execute and variant == "full":
            log = lambda s: print("  " + s)  # noqa: E731
            with make_arm(sc) as arm, imaging(sc, arm, run_dir, log) as (detector, pool):
                Acquisition(sc, plan, arm, run_dir, log=log, progress=progress, detector=detector,
                            pool=pool).run()
            records = read_journal(run_dir / "journal.jsonl")
            outcomes = waypoint_outcomes(plan, records)
            calibrated = calibrated_count(records)
            write_run_report(run_dir, sc, plan)
        row = stats_row(sc, plan, outcomes, calibrated)
        rows.append(row)
        ex = ((" - | - |" if execute else "") if row.executed is None else
              f" {row.executed} / {row.planned} ({100.0 * row.executed / max(row.planned, 1):.1f} %) |"
              + (" - |" if row.calibrated is None else
                 f" {row.calibrated} / {row.executed} ({100.0 * row.calibrated / max(row.executed, 1):.1f} %) |"))
        lines.append(f"| {gripper} | {trajectory} | {variant} | {row.planned} / {row.potential} "
                     f"({100.0 * row.planned / row.potential:.1f} %) | {paper:.1f} % |{ex}")
    write_csv(out_dir / "table.csv", rows)
    head = "| gripper | trajectory | scene | planned / potential | paper |"
    rule = "|---|---|---|---|---|"
    if execute:
        head, rule = head + " executed / planned | calibrated / executed |", rule + "---|---|"
    text = head + "\n" + rule + "\n" + "\n".join(lines)
    (out_dir / "table.txt").write_text(text + "\n\n" + reachability_table(rows) + "\n")
    return text
