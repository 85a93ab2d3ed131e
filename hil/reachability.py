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

import numpy as np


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


# ---------------------------------------------------------------------------------------
# the paper's trade-off: planner padding against the box's own reflexes

#: (gripper, trajectory) combinations of the padding sweep, each in the full scene
SWEEP_CASES = (("straight", "circular"), ("curved", "circular"), ("straight", "spherical"), ("curved", "spherical"))


def padding_scenario(base: Scenario, gripper: str, trajectory: str, padding_m: float) -> Scenario:
    """A case of the padding sweep: no injected faults, no images, the planner's padding (the
    paper's "increased link sizes": against lab objects and the beam, and for self-collision)
    set to ``padding_m``."""
    sc = case_scenario(base, gripper, trajectory, "full")
    return dataclasses.replace(
        sc, name=f"{sc.name}-pad{round(padding_m * 1000):g}mm",
        planning=dataclasses.replace(sc.planning, link_padding_m=padding_m, self_collision_padding_m=padding_m),
        detector=dataclasses.replace(sc.detector, backend="none"))


def padding_sweep(base: Scenario, out_dir: Path, paddings_m: "tuple[float, ...]", progress: bool = True,
                  cases: "tuple[tuple[str, str], ...]" = SWEEP_CASES) -> list[dict]:
    """Plan and execute every case at every planner padding (m), without injected faults, so
    every reflex is the box's own (its self-collision check on Franka's published volumes, its
    limit and contact checks). Writes ``padding.csv``, ``padding.txt`` and ``padding.png``
    into ``out_dir``; returns the rows (dicts: gripper, trajectory, padding_mm, potential,
    planned, executed, box_reflexes, reflex_losses)."""
    import csv

    from drivers.factory import make_arm
    from hil.acquisition import Acquisition
    from hil.journal import read_journal

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    total = len(cases) * len(paddings_m)
    for k, (pad, (gripper, trajectory)) in enumerate((p, c) for p in paddings_m for c in cases):
        sc = padding_scenario(base, gripper, trajectory, pad)
        print(f"[{k + 1}/{total}] padding {pad * 1000:g} mm: {gripper} gripper, {trajectory}", flush=True)
        plan = plan_acquisition(sc, progress=progress, log=lambda s: print("  " + s)).plan
        run_dir = out_dir / "padding" / f"{gripper}-{trajectory}-{pad * 1000:g}mm"
        if run_dir.exists():
            shutil.rmtree(run_dir)
        run_dir.mkdir(parents=True)
        with make_arm(sc) as arm:
            Acquisition(sc, plan, arm, run_dir, log=lambda s: print("  " + s), progress=progress).run()
        records = read_journal(run_dir / "journal.jsonl")
        outcomes = waypoint_outcomes(plan, records)
        reflexes = [r for r in records if r["type"] == "reflex"]
        planned = int(np.sum(plan.status == "planned"))
        rows.append(dict(gripper=gripper, trajectory=trajectory, padding_mm=round(pad * 1000, 3),
                         potential=len(plan.status), planned=planned,
                         executed=int(np.sum(outcomes == "executed")), box_reflexes=len(reflexes),
                         reflex_losses=int(sum(1 for r in records if r["type"] == "failed"
                                               and r.get("reason") == "reflex")),
                         self_collision_reflexes=sum(1 for r in reflexes
                                                     if "self_collision_avoidance_violation" in r["errors"])))
    with open(out_dir / "padding.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (out_dir / "padding.txt").write_text(padding_table(rows) + "\n")
    _padding_plot(rows, out_dir / "padding.png")
    return rows


def padding_table(rows: list[dict]) -> str:
    """The sweep as a markdown table: reachability and the way-points the box's reflexes cost."""
    lines = ["| gripper | trajectory | padding (mm) | planned / potential | executed / planned | "
             "box reflexes (self-collision) | way-points lost to reflexes |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['gripper']} | {r['trajectory']} | {r['padding_mm']:g} | {r['planned']} / "
                     f"{r['potential']} ({100.0 * r['planned'] / max(r['potential'], 1):.1f} %) | {r['executed']} / "
                     f"{r['planned']} ({100.0 * r['executed'] / max(r['planned'], 1):.1f} %) | {r['box_reflexes']} "
                     f"({r['self_collision_reflexes']}) | {r['reflex_losses']} "
                     f"({100.0 * r['reflex_losses'] / max(r['planned'], 1):.1f} %) |")
    return "\n".join(lines)


def _padding_plot(rows: list[dict], path: Path) -> None:
    """Coverage against padding and reflex losses against padding, one line per case."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from hil.atomic import atomic_open

    fig = Figure(figsize=(10, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for gripper, trajectory in dict.fromkeys((r["gripper"], r["trajectory"]) for r in rows):
        sel = sorted((r for r in rows if (r["gripper"], r["trajectory"]) == (gripper, trajectory)),
                     key=lambda r: r["padding_mm"])
        pad = [r["padding_mm"] for r in sel]
        label = f"{gripper}, {trajectory}"
        ax1.plot(pad, [100.0 * r["planned"] / max(r["potential"], 1) for r in sel], "o-", label=label)
        ax2.plot(pad, [100.0 * r["reflex_losses"] / max(r["planned"], 1) for r in sel], "o-", label=label)
    ax1.set(xlabel="planner padding (mm)", ylabel="planned / potential way-points (%)", title="coverage")
    ax2.set(xlabel="planner padding (mm)", ylabel="way-points lost to the box's reflexes (% of planned)",
            title="execution losses")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png")
