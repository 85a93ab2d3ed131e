"""The curved gripper's design search: which leg lengths and bend direction reach the most.

A lab machines a curved (L-shaped) gripper part to reach views the straight one cannot. Its
three design values are the leg along the flange axis (``holder.curved_leg1_m``), the leg
after the 90 degree bend (``holder.curved_leg2_m``) and the direction of that second leg
about the flange axis (``holder.curved_bend_deg``, from the flange's x axis; it matters
because link 7 is not round and the joint-7 limits are not symmetric about the bend).

The search, two stages:

1. **Grid, IK only.** Every design of the grid (by default legs 50 to 150 mm in 25 mm steps,
   bend directions every 45 degrees: 200 designs) is scored by the complete IK search of the
   planner (``hil.planning.planner.ik_for_directions``: the candidate grid, then the completeness
   grid, in the exact planning scene with its paddings) on a coarser sphere (HEALPix
   N_side = 5, 300 views) and circle (90 views): a view counts when it has a valid
   configuration. Paths between views are not planned here; on the full plans they cost
   at most a few views (stage 2 measures it).
2. **Full plans** of the best designs (by the mean of the sphere and circle fractions), of
   the current default and of the straight gripper, at the scenario's own resolution
   (1200 and 900 views by default), paths included, as ``hil plan`` makes them.

Legs shorter than 50 mm are not searched: the POM cylinder (45 mm outer radius) would reach
below the flange face. The holder's mass and the payload are the same for every design (the
box's payload model does not change with the shape).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from drivers.config import Scenario
from hil.common.atomic import atomic_open
from hil.planning.planner import ik_for_directions, plan_acquisition
from hil.common.progress import Progress
from hil.planning.sampling import sample_waypoints
from hil.common.workers import exit_with_parent

#: The default grid: leg lengths (m) for both legs, and bend directions (deg).
LEGS_M = (0.050, 0.075, 0.100, 0.125, 0.150)
BENDS_DEG = (-135.0, -90.0, -45.0, 0.0, 45.0, 90.0, 135.0, 180.0)
#: The coarse trajectories of stage 1: HEALPix N_side of the sphere, views on the circle.
SEARCH_N_SIDE = 5
SEARCH_CIRCLE_COUNT = 90
#: Full plans in stage 2: this many of the best designs.
TOP = 3


def _case(base: Scenario, holder, kind: str, name: str) -> Scenario:
    """``base`` with this holder and trajectory ``kind``, no injected faults, no images."""
    return dataclasses.replace(base, name=f"{base.name}-{name}-{kind}", faults=(), holder=holder,
                               trajectory=dataclasses.replace(base.trajectory, kind=kind),
                               detector=dataclasses.replace(base.detector, backend="none"))


def design_scenario(base: Scenario, leg1_m: float, leg2_m: float, bend_deg: float, kind: str) -> Scenario:
    """``base`` with the curved gripper of these legs (m) and bend (deg), trajectory ``kind``,
    no injected faults, no images."""
    holder = dataclasses.replace(base.holder, gripper="curved", curved_leg1_m=leg1_m, curved_leg2_m=leg2_m,
                                 curved_bend_deg=bend_deg)
    return _case(base, holder, kind, f"curved-{leg1_m * 1000:g}-{leg2_m * 1000:g}-{bend_deg:g}deg")


def search_directions(base: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """The stage-1 view directions (sample frame): the sphere at SEARCH_N_SIDE, the circle at
    SEARCH_CIRCLE_COUNT."""
    tr = base.trajectory
    sphere = sample_waypoints(dataclasses.replace(tr, kind="spherical", n_side=SEARCH_N_SIDE, count=0))
    circle = sample_waypoints(dataclasses.replace(tr, kind="circular", circular_count=SEARCH_CIRCLE_COUNT))
    return (np.array([w.direction for w in sphere]), np.array([w.direction for w in circle]))


def _score(args) -> dict:
    """Stage 1 for one design: views with a valid configuration on the sphere and the circle."""
    base, leg1, leg2, bend, sphere, circle = args
    sc = design_scenario(base, leg1, leg2, bend, "spherical")
    found = ik_for_directions(sc, np.vstack([sphere, circle]))
    ok = np.array([len(c) > 0 for c, _ in found])
    return dict(leg1_mm=round(leg1 * 1000, 3), leg2_mm=round(leg2 * 1000, 3), bend_deg=bend,
                sphere=int(ok[:len(sphere)].sum()), sphere_of=len(sphere),
                circle=int(ok[len(sphere):].sum()), circle_of=len(circle))


def _mean_fraction(r: dict) -> float:
    return 0.5 * (r["sphere"] / r["sphere_of"] + r["circle"] / r["circle_of"])


def grid_search(base: Scenario, legs_m: Sequence[float] = LEGS_M, bends_deg: Sequence[float] = BENDS_DEG,
                progress: bool = True) -> list[dict]:
    """Stage 1 over every (leg1, leg2, bend) of the grid, in ``planning.workers`` processes;
    rows sorted best first (mean of the sphere and circle fractions, then the sphere)."""
    sphere, circle = search_directions(base)
    single = dataclasses.replace(base, planning=dataclasses.replace(base.planning, workers=1))  # one process each
    jobs = [(single, a, b, c, sphere, circle) for a in legs_m for b in legs_m for c in bends_deg]
    rows = []
    with Progress("gripper designs", len(jobs), progress) as bar:
        workers = max(1, base.planning.workers)
        if workers == 1:
            for j in jobs:
                rows.append(_score(j))
                bar.update()
        else:
            with ProcessPoolExecutor(max_workers=workers, initializer=exit_with_parent,
                                     initargs=(os.getpid(),)) as pool:
                for r in pool.map(_score, jobs):
                    rows.append(r)
                    bar.update()
    rows.sort(key=lambda r: (-_mean_fraction(r), -r["sphere"], r["leg1_mm"], r["leg2_mm"], r["bend_deg"]))
    return rows


def full_plans(base: Scenario, designs: Sequence[tuple[float, float, float]], progress: bool = True) -> list[dict]:
    """Stage 2: plan the sphere and the circle at the scenario's resolution for the straight
    gripper and each (leg1 m, leg2 m, bend deg) design; rows with the planned counts."""
    cases: list[tuple[str, Scenario, Scenario]] = []
    straight = dataclasses.replace(base.holder, gripper="straight")
    cases.append(("straight", _case(base, straight, "spherical", "straight"),
                  _case(base, straight, "circular", "straight")))
    for leg1, leg2, bend in designs:
        cases.append((f"curved {leg1 * 1000:g}/{leg2 * 1000:g} mm, bend {bend:g} deg",
                      design_scenario(base, leg1, leg2, bend, "spherical"),
                      design_scenario(base, leg1, leg2, bend, "circular")))
    rows = []
    for k, (label, sph, cir) in enumerate(cases):
        print(f"[{k + 1}/{len(cases)}] full plans: {label}", flush=True)
        row: dict[str, Any] = dict(design=label, leg1_mm=None, leg2_mm=None, bend_deg=None)
        if sph.holder.gripper == "curved":
            row.update(leg1_mm=sph.holder.curved_leg1_m * 1000, leg2_mm=sph.holder.curved_leg2_m * 1000,
                       bend_deg=sph.holder.curved_bend_deg)
        for name, sc in (("sphere", sph), ("circle", cir)):
            plan = plan_acquisition(sc, progress=progress, log=lambda s: print("  " + s)).plan
            row[name] = int(np.sum(plan.planned))
            row[name + "_of"] = len(plan.status)
            row[name + "_motion_s"] = round(plan.motion_time_s, 1)
        rows.append(row)
    return rows


def grid_table(rows: list[dict], top: int = 10) -> str:
    """The best ``top`` designs of stage 1 as a markdown table."""
    lines = ["| leg 1 (mm) | leg 2 (mm) | bend (deg) | sphere | circle | mean |", "|---|---|---|---|---|---|"]
    for r in rows[:top]:
        lines.append(f"| {r['leg1_mm']:g} | {r['leg2_mm']:g} | {r['bend_deg']:g} | {r['sphere']} / {r['sphere_of']} "
                     f"({100 * r['sphere'] / r['sphere_of']:.1f} %) | {r['circle']} / {r['circle_of']} "
                     f"({100 * r['circle'] / r['circle_of']:.1f} %) | {100 * _mean_fraction(r):.1f} % |")
    return "\n".join(lines)


def plans_table(rows: list[dict]) -> str:
    """Stage 2 as a markdown table."""
    lines = ["| gripper | sphere planned | circle planned | motion sphere / circle (s) |", "|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['design']} | {r['sphere']} / {r['sphere_of']} "
                     f"({100 * r['sphere'] / r['sphere_of']:.1f} %) | "
                     f"{r['circle']} / {r['circle_of']} ({100 * r['circle'] / r['circle_of']:.1f} %) | "
                     f"{r['sphere_motion_s']:.0f} / {r['circle_motion_s']:.0f} |")
    return "\n".join(lines)


def _plot(rows: list[dict], path: Path) -> None:
    """Per bend direction, the sphere coverage over (leg 1, leg 2); and the best per bend."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    bends = sorted({r["bend_deg"] for r in rows})
    legs = sorted({r["leg1_mm"] for r in rows} | {r["leg2_mm"] for r in rows})
    cols = min(4, len(bends))
    nrow = math.ceil(len(bends) / cols)
    fig = Figure(figsize=(3.2 * cols, 2.9 * nrow + 0.6), dpi=100)
    FigureCanvasAgg(fig)
    lo = min(100 * r["sphere"] / r["sphere_of"] for r in rows)
    hi = max(100 * r["sphere"] / r["sphere_of"] for r in rows)
    im = None
    for k, bend in enumerate(bends):
        ax = fig.add_subplot(nrow, cols, k + 1)
        grid = np.full((len(legs), len(legs)), np.nan)
        for r in rows:
            if r["bend_deg"] == bend:
                grid[legs.index(r["leg2_mm"]), legs.index(r["leg1_mm"])] = 100 * r["sphere"] / r["sphere_of"]
        im = ax.imshow(grid, origin="lower", vmin=lo, vmax=hi, cmap="viridis")
        ax.set_xticks(range(len(legs)), [f"{v:g}" for v in legs], fontsize=7)
        ax.set_yticks(range(len(legs)), [f"{v:g}" for v in legs], fontsize=7)
        ax.set_title(f"bend {bend:g} deg", fontsize=9)
        ax.set_xlabel("leg 1 (mm)", fontsize=8)
        ax.set_ylabel("leg 2 (mm)", fontsize=8)
        for i in range(len(legs)):
            for j in range(len(legs)):
                if not np.isnan(grid[i, j]):
                    ax.text(j, i, f"{grid[i, j]:.0f}", ha="center", va="center", fontsize=6, color="w")
    fig.subplots_adjust(wspace=0.55, hspace=0.5, right=0.84)
    if im is not None:
        fig.colorbar(im, ax=fig.axes, shrink=0.8, label="sphere views with a valid configuration (%)")
    fig.suptitle(f"curved gripper design search (sphere at N_side {SEARCH_N_SIDE}, IK only)", fontsize=10)
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png")


def gripper_search(base: Scenario, out_dir: Path, legs_m: Sequence[float] = LEGS_M,
                   bends_deg: Sequence[float] = BENDS_DEG, top: int = TOP, progress: bool = True) -> str:
    """Both stages; writes ``gripper-grid.csv``, ``gripper-plans.csv``, ``gripper-search.txt``
    and ``gripper-grid.png`` into ``out_dir``; returns the text."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = grid_search(base, legs_m, bends_deg, progress)
    with atomic_open(out_dir / "gripper-grid.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    _plot(rows, out_dir / "gripper-grid.png")
    h = base.holder
    designs = [(r["leg1_mm"] / 1000, r["leg2_mm"] / 1000, r["bend_deg"]) for r in rows[:top]]
    current = (h.curved_leg1_m, h.curved_leg2_m, h.curved_bend_deg)
    if not any(np.allclose(d, current) for d in designs):
        designs.append(current)
    plans = full_plans(base, designs, progress)
    with atomic_open(out_dir / "gripper-plans.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(plans[0]))
        w.writeheader()
        w.writerows(plans)
    text = (f"Stage 1: {len(rows)} designs (legs {', '.join(f'{v * 1000:g}' for v in legs_m)} mm; bends "
            f"{', '.join(f'{v:g}' for v in bends_deg)} deg), complete IK on a {rows[0]['sphere_of']}-view sphere "
            f"and a {rows[0]['circle_of']}-view circle, best first:\n\n{grid_table(rows)}\n\n"
            f"Stage 2: full plans (paths included) at the scenario's resolution:\n\n{plans_table(plans)}")
    (out_dir / "gripper-search.txt").write_text(text + "\n")
    return text
