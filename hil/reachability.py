"""The paper's reachability study in one command: plan every gripper x trajectory combination
and the two theoretical scene variants, and tabulate planned / potential way-points."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from drivers.config import Scenario
from hil.planner import plan_acquisition
from hil.report import coverage_map, reachability_table, write_csv
from hil.results import lon_lat, stats_row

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
        base, name=f"{base.name}-{gripper}-{trajectory}-{variant}",
        holder=dataclasses.replace(base.holder, gripper=gripper),
        trajectory=dataclasses.replace(base.trajectory, kind=trajectory),
        planning=dataclasses.replace(base.planning, scene=variant))


def sweep(base: Scenario, out_dir: Path, progress: bool = True) -> str:
    """Plan all CASES (cached plans are reused), write table.txt, table.csv and one coverage
    map per case into ``out_dir``; returns the table text."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, lines = [], []
    for k, (gripper, trajectory, variant, paper) in enumerate(CASES):
        sc = case_scenario(base, gripper, trajectory, variant)
        print(f"[{k + 1}/{len(CASES)}] {gripper} gripper, {trajectory}, scene {variant}", flush=True)
        res = plan_acquisition(sc, progress=progress, log=lambda s: print("  " + s))
        plan = res.plan
        row = stats_row(sc, plan, None)
        rows.append(row)
        lines.append(f"| {gripper} | {trajectory} | {variant} | {row.planned} / {row.potential} "
                     f"({100.0 * row.planned / row.potential:.1f} %) | {paper:.1f} % |")
        lon, lat = lon_lat(plan.directions)
        status = np.array(["planned" if s == "planned" else "unreachable" for s in plan.status])
        coverage_map(out_dir / f"coverage-{gripper}-{trajectory}-{variant}.png", lon, lat, status,
                     f"planned: {gripper} gripper, {trajectory}, {variant} scene")
    write_csv(out_dir / "table.csv", rows)
    text = ("| gripper | trajectory | scene | planned / potential | paper |\n|---|---|---|---|---|\n"
            + "\n".join(lines))
    (out_dir / "table.txt").write_text(text + "\n\n" + reachability_table(rows) + "\n")
    return text
