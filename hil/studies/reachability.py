"""The paper's reachability study in one command: plan every gripper x trajectory combination
and the two theoretical scene variants, execute each plan through the arm driver (without
injected faults: reflexes come from the box's own checks), and tabulate planned / potential
executed / planned and calibrated / executed way-points (with the configured detector), with
a coverage map per case. The two theoretical variants
(obstacles removed from the planning scene) are planned only: the simulated lab still holds
those obstacles, as the real one would."""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np


from drivers.config import Scenario
from drivers.errors import ArmError
from drivers.registry import make_arm
from drivers.robot_model import forward_kinematics
from hil.common.atomic import atomic_open
from hil.common.journal import read_journal
from hil.execution.acquisition import Acquisition, write_scenario
from hil.planning.analytic_ik import ik_flange_pairs, within_limits
from hil.planning.ik_search import SearchGrid, ViewSearch
from hil.planning.planner import plan_acquisition
from hil.planning.scene import PlanningScene, scene_for
from hil.reporting.report import reachability_table, write_csv
from hil.reporting.results import calibrated_count, stats_row, waypoint_outcomes, write_run_report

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
    # local: hil.wiring loads the collision monitor (open3d), which --why, --paddings,
    # --gripper-search and --plan-only (they import this module too) never use
    from hil.wiring import run_devices

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, lines, stopped = [], [], []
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
            try:
                with run_devices(sc, run_dir, log, monitor=False) as dev:
                    Acquisition(sc, plan, dev.arm, run_dir, log=log, progress=progress, detector=dev.detector,
                                pool=dev.pool).run()
            except ArmError as e:  # the run stopped (fail closed): what it did is journaled, the table goes on
                stopped.append(f"{gripper} {trajectory}: {e}")
                print(f"  run stopped: {e}", flush=True)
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
    if stopped:
        text += "\n\nRuns that stopped early (the rest of their way-points not executed):\n" + "\n".join(
            f"- {s}" for s in stopped)
    (out_dir / "table.txt").write_text(text + "\n\n" + reachability_table(rows) + "\n")
    return text


# ---------------------------------------------------------------------------------------
# the paper's trade-off: planner padding against the box's own reflexes

#: (gripper, trajectory) combinations of the padding sweep, each in the full scene
SWEEP_CASES = (("straight", "circular"), ("curved", "circular"), ("straight", "spherical"), ("curved", "spherical"))


def padding_scenario(base: Scenario, gripper: str, trajectory: str, padding_m: float,
                     box_model: bool = False) -> Scenario:
    """A case of the padding sweep: no injected faults, no images, the planner's padding (the
    paper's "increased link sizes": against lab objects and the beam, and for self-collision)
    set to ``padding_m``; with ``box_model`` the planner also keeps the box's own model
    clear (``planning.box_model_check``, at ``planning.box_model_distance_m``)."""
    sc = case_scenario(base, gripper, trajectory, "full")
    return dataclasses.replace(
        sc, name=f"{sc.name}-pad{round(padding_m * 1000):g}mm" + ("-boxmodel" if box_model else ""),
        planning=dataclasses.replace(sc.planning, link_padding_m=padding_m, self_collision_padding_m=padding_m,
                                     box_model_check=box_model),
        detector=dataclasses.replace(sc.detector, backend="none"))


def padding_sweep(base: Scenario, out_dir: Path, paddings_m: "tuple[float, ...]", progress: bool = True,
                  cases: "tuple[tuple[str, str], ...]" = SWEEP_CASES, box_model: bool = True) -> list[dict]:
    """Plan and execute every case at every planner padding (m), without injected faults, so
    every reflex is the box's own (its self-collision check on Franka's published volumes, its
    limit and contact checks). With ``box_model``, every case once more at the scenario's own
    padding with the box's model kept clear in planning as well (what avoiding its reflexes
    costs). Writes ``padding.csv``, ``padding.txt`` and ``padding.png`` into ``out_dir``;
    returns the rows (dicts: gripper, trajectory, padding_mm, box_model, potential, planned,
    executed, box_reflexes, reflex_losses, self_collision_reflexes, stopped: why the run
    stopped early, or "")."""
    import csv

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    runs = [(p, c, False) for p in paddings_m for c in cases]
    if box_model:
        runs += [(base.planning.link_padding_m, c, True) for c in cases]
    for k, (pad, (gripper, trajectory), with_box) in enumerate(runs):
        sc = padding_scenario(base, gripper, trajectory, pad, with_box)
        print(f"[{k + 1}/{len(runs)}] padding {pad * 1000:g} mm{' + box model' if with_box else ''}: "
              f"{gripper} gripper, {trajectory}", flush=True)
        plan = plan_acquisition(sc, progress=progress, log=lambda s: print("  " + s)).plan
        run_dir = out_dir / "padding" / f"{gripper}-{trajectory}-{pad * 1000:g}mm{'-boxmodel' if with_box else ''}"
        if run_dir.exists():
            shutil.rmtree(run_dir)
        run_dir.mkdir(parents=True)
        stopped = ""
        with make_arm(sc) as arm:
            try:
                Acquisition(sc, plan, arm, run_dir, log=lambda s: print("  " + s), progress=progress).run()
            except ArmError as e:  # the run stopped (fail closed): what it did is journaled, the sweep goes on
                stopped = str(e)
                print(f"  run stopped: {stopped}", flush=True)
        records = read_journal(run_dir / "journal.jsonl")
        outcomes = waypoint_outcomes(plan, records)
        reflexes = [r for r in records if r["type"] == "reflex"]
        planned = int(np.sum(plan.status == "planned"))
        rows.append(dict(gripper=gripper, trajectory=trajectory, padding_mm=round(pad * 1000, 3), box_model=with_box,
                         potential=len(plan.status), planned=planned,
                         executed=int(np.sum(outcomes == "executed")), box_reflexes=len(reflexes),
                         reflex_losses=int(sum(1 for r in records if r["type"] == "failed"
                                               and r.get("reason") == "reflex")),
                         self_collision_reflexes=sum(1 for r in reflexes
                                                     if "self_collision_avoidance_violation" in r["errors"]),
                         stopped=stopped))
    with open(out_dir / "padding.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (out_dir / "padding.txt").write_text(padding_table(rows) + "\n")
    _padding_plot(rows, out_dir / "padding.png")
    return rows


def padding_table(rows: list[dict]) -> str:
    """The sweep as a markdown table: reachability and the way-points the box's reflexes cost."""
    lines = ["| gripper | trajectory | padding (mm) | planner also avoids the box's model | planned / potential | "
             "executed / planned | box reflexes (self-collision) | way-points lost to reflexes |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['gripper']} | {r['trajectory']} | {r['padding_mm']:g} | "
                     f"{'yes' if r.get('box_model') else 'no'} | {r['planned']} / "
                     f"{r['potential']} ({100.0 * r['planned'] / max(r['potential'], 1):.1f} %) | {r['executed']} / "
                     f"{r['planned']} ({100.0 * r['executed'] / max(r['planned'], 1):.1f} %) | {r['box_reflexes']} "
                     f"({r['self_collision_reflexes']}) | {r['reflex_losses']} "
                     f"({100.0 * r['reflex_losses'] / max(r['planned'], 1):.1f} %)"
                     + (" (run stopped: the rest not executed)" if r.get("stopped") else "") + " |")
    return "\n".join(lines)


def _padding_plot(rows: list[dict], path: Path) -> None:
    """Coverage against padding and reflex losses against padding, one line per case."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for gripper, trajectory in dict.fromkeys((r["gripper"], r["trajectory"]) for r in rows):
        sel = sorted((r for r in rows if (r["gripper"], r["trajectory"]) == (gripper, trajectory)
                      and not r.get("box_model")), key=lambda r: r["padding_mm"])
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


# ---------------------------------------------------------------------------------------
# why way-points are unreachable

def blockers(scene, qs) -> list[set[str]]:
    """For each configuration (N, 7) rad: the parts and objects that keep it from being valid
    in ``scene`` (a ``PlanningScene`` on the exact geometry, its paddings): labels such as
    "link 7 / beam", "link 5 / link 7", "holder / table", and "joint limits". Slow (every pair
    is checked): for diagnostics."""
    if scene.hulls is None:
        raise ValueError("blockers needs the exact geometry (planning.link_geometry = 'hulls')")
    qs = np.asarray(qs, dtype=float).reshape(-1, 7)
    frames = np.array([forward_kinematics(q, scene.base) for q in qs])
    n = len(qs)

    def name(link: int) -> str:
        return "holder" if link == 8 else f"link {link}"
    out: list[set[str]] = [set() for _ in range(n)]
    for i in np.flatnonzero(~((qs >= scene.q_min) & (qs <= scene.q_max)).all(axis=1)):
        out[i].add("joint limits")
    for k, o in enumerate(scene.obstacles):
        for link in o.links:
            if link == 0:
                continue
            ok = scene.hulls.clear_of_boxes(frames[:, link], np.full(n, link), np.full(n, k), np.full(n, o.padding_m))
            for i in np.flatnonzero(~ok):
                out[i].add(f"{name(link)} / {o.name}")
    pad = scene.self_collision_padding_m
    for a, b in scene.self_pairs:
        if (a, b) == (5, 7):
            ok = scene.hulls.links57_clear(qs[:, 5], qs[:, 6], frames[:, 5], frames[:, 7], pad)
        else:
            ok = scene.hulls.pairs_clear(frames[:, a], np.full(n, a), frames[:, b], np.full(n, b), pad)
        for i in np.flatnonzero(~ok):
            out[i].add(f"{name(a)} / {name(b)}")
    return out


def unreachable_report(scenario: Scenario, plan, out_dir: Path, sample: int = 400, seed: int = 0) -> list[dict]:
    """For every way-point the plan marks unreachable: what blocks its configurations.

    The complete search's configurations of the way-point (the completeness grid,
    ``planning.ik_roll_step_deg`` x ``planning.ik_q7_step_deg``, every branch, within the
    official limits; up to ``sample`` of them, drawn with ``seed``) are checked pair by pair
    on the exact geometry (``blockers``), once at the scenario's paddings and
    once at zero padding. Per way-point: its latitude about the holder axis (deg), how many
    configurations the grid has within the limits, how many are valid at zero padding (so the
    padding alone blocks them), and the blockers that stop the most configurations, ranked by
    how many configurations they block. Writes ``unreachable.csv`` into ``out_dir``; returns
    the rows."""
    import csv
    from collections import Counter

    pl = scenario.planning
    scene = scene_for(scenario)
    bare = PlanningScene(dataclasses.replace(pl, link_padding_m=0.0, self_collision_padding_m=0.0),
                         scenario.lab, scenario.robot, scenario.payload)
    search = ViewSearch(scenario, SearchGrid(pl.ik_roll_step_deg, pl.ik_q7_step_deg), scene.valid_many)
    rng = np.random.default_rng(seed)
    rows = []
    todo = [i for i, st in enumerate(plan.status) if st != "planned"]
    for n, i in enumerate(todo):
        if n % 20 == 0:
            print(f"  why unreachable: {n + 1}/{len(todo)}", flush=True)
        d = np.asarray(plan.directions[i], dtype=float)
        targets = search.flange_targets(d)
        q7 = search.grid.q7_rad()
        r_cell, m_cell = np.meshgrid(np.arange(len(targets)), np.arange(len(q7)), indexing="ij")
        q, ok = ik_flange_pairs(targets[r_cell.ravel()], q7[m_cell.ravel()])
        cand = q[ok]
        cand = cand[within_limits(cand)]
        row = dict(index=i, status=plan.status[i], latitude_deg=round(math.degrees(math.asin(
            max(-1.0, min(1.0, d[2])))), 2), configurations=len(cand), checked=0, valid=0, valid_at_zero_padding=0,
            blockers="")
        if len(cand):
            pick = cand[rng.choice(len(cand), size=min(sample, len(cand)), replace=False)]
            row["checked"] = len(pick)
            row["valid"] = int(scene.valid_many(pick).sum())
            row["valid_at_zero_padding"] = int(bare.valid_many(pick).sum())
            tally = Counter(b for bs in blockers(scene, pick) for b in bs)
            row["blockers"] = "; ".join(f"{k} {v}" for k, v in tally.most_common(4))
        rows.append(row)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / "unreachable.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["index"])
        w.writeheader()
        w.writerows(rows)
    return rows


def unreachable_summary(rows: list[dict]) -> str:
    """The report in 10 degree latitude bands: how many way-points, how many of them have a
    configuration valid at zero padding, and the most common first blocker."""
    from collections import Counter

    bands: dict[int, list[dict]] = {}
    for r in rows:
        bands.setdefault(int(math.floor(abs(r["latitude_deg"]) / 10.0)) * 10, []).append(r)
    lines = ["| latitude (deg, either hemisphere) | unreachable | of them reachable at zero padding | "
             "what blocks most configurations (configurations blocked, summed) |", "|---|---|---|---|"]
    for lo in sorted(bands):
        rs = bands[lo]
        tally: Counter = Counter()
        for r in rs:
            for part in filter(None, r["blockers"].split("; ")):
                name, _, count = part.rpartition(" ")
                tally[name] += int(count)
        lines.append(f"| {lo} to {lo + 10} | {len(rs)} | {sum(r['valid_at_zero_padding'] > 0 for r in rs)} | "
                     + ", ".join(f"{k} ({v})" for k, v in tally.most_common(3)) + " |")
    return "\n".join(lines)
