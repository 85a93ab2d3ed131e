"""``hil study views``: which views matter, measured against the phantom's ground truth.

For each view count K (default 50, 100, 200, 400) three acquisitions of the same scenario:

* ``circular-K``: a circle of K views about the sample axis (``trajectory.kind = circular``);
* ``even-K``: K of the reachable HEALPix way-points spread evenly over the sphere
  (``kind = selected``, ``selection.method = even``);
* ``selected-K``: the K the completeness score chooses (``kind = selected``,
  ``selection.method = completeness``, ``hil.planning.selection``);

and ``full``: every reachable way-point of the sphere (``kind = spherical``). Each one is
planned, executed through the configured arm (the simulated lab by default) with an image
at every way-point, calibrated, and reconstructed by CG with the same ``[reconstruction]``
settings (the scenario's, method cg), then compared with the ground truth of the phantom on
the same grid (``hil.studies.compare.metrics``: RMSE of the whole volume and of the sample's
box without the screw heads, and the three fixed edge-sharpness profiles). The scan time of
each is the planned one: the plan's motion time plus ``run.exposure_s`` at every planned
way-point (as ``hil sweep``).

The study finds the smallest K at which the selected set's sample RMSE is at most the full
sphere's times ``1 + match_pct / 100`` (``k_equal_rmse``), and how many fewer views that is.

Resumable: every finished case is journaled in ``OUT/cases.jsonl`` and skipped when the study
is run again into the same ``OUT``; a case's run directory is ``OUT/runs/<case>`` (resumed if
it was cut off), its reconstruction ``OUT/recon/<case>``. Output: ``views.md`` (the table),
``views.json``, ``rmse.png`` (sample RMSE against K). Frames: the sample frame, mm.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from drivers.config import Scenario, load_scenario
from drivers.errors import ConfigurationError
from drivers.registry import ground_truth
from hil.common.journal import Journal, read_journal
from hil.execution.acquisition import write_scenario
from hil.planning.completeness import coverage_for
from hil.planning.plan_store import load_plan_file
from hil.reconstruction import ReconstructionError, reconstruct_run
from hil.studies.compare import cg_overrides, metrics, truth_volume
from hil.wiring import execute_run

Log = Callable[[str], None]

VARIANTS = ("circular", "even", "selected")
DEFAULT_KS = (50, 100, 200, 400)
JOURNAL = "cases.jsonl"


class StudyError(Exception):
    """The study cannot go on (the message says which case and why)."""


@dataclass(frozen=True)
class Case:
    """One acquisition of the study: ``variant`` (circular, even, selected or full) at K views
    (``k``; 0 for full)."""

    variant: str
    k: int

    @property
    def name(self) -> str:
        return "full" if self.variant == "full" else f"{self.variant}-{self.k}"

    def overrides(self) -> tuple[str, ...]:
        """The scenario keys that make this case, as ``--set`` overrides."""
        if self.variant == "circular":
            return ("trajectory.kind='circular'", f"trajectory.circular_count={self.k}")
        if self.variant in ("even", "selected"):
            method = "even" if self.variant == "even" else "completeness"
            return ("trajectory.kind='selected'", f"selection.method='{method}'",
                    f"trajectory.select_count={self.k}", "trajectory.select_target=0.0")
        return ("trajectory.kind='spherical'", "trajectory.count=0")


def cases(ks: Sequence[int]) -> list[Case]:
    """Every case of the study: each variant at each K, then the full sphere."""
    return [Case(v, int(k)) for k in ks for v in VARIANTS] + [Case("full", 0)]


def _done(out_dir: Path) -> dict[str, dict]:
    path = out_dir / JOURNAL
    out: dict[str, dict] = {}
    if path.exists():
        for r in read_journal(path):
            if r.get("type") == "case":
                out.setdefault(r["case"], r)
    return out


def _evaluate(case: Case, config: Path, overrides: Sequence[str], base: Scenario, truth: np.ndarray,
              out_dir: Path, log: Log, progress: bool) -> dict:
    """Run, reconstruct and measure one case; its record."""
    try:
        sc = load_scenario(config, tuple(overrides) + case.overrides())
    except ConfigurationError as exc:
        raise StudyError(f"case {case.name}: {exc}") from None
    run_dir = out_dir / "runs" / case.name
    resume = (run_dir / "scenario.toml").exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    if not resume:
        write_scenario(sc, run_dir / "scenario.toml")
    log(f"\n=== {case.name}: {'resuming' if resume else 'acquisition'} in {run_dir} ===")
    t0 = time.perf_counter()
    summary = execute_run(sc, run_dir, resume)
    if summary is None or not summary.complete:
        raise StudyError(f"case {case.name}: the acquisition in {run_dir} did not complete (its report.txt says "
                         f"why); run the study again to resume it")
    run_s = time.perf_counter() - t0
    plan = load_plan_file(run_dir / "plan.json", None, None)
    planned = int(np.sum(plan.status == "planned"))
    visited = plan.directions[np.asarray(plan.order, dtype=int)]
    completeness = coverage_for(base.selection, base.lab, visited).best() if len(visited) else 0.0
    cfg = base.reconstruction
    t1 = time.perf_counter()
    try:
        rec = reconstruct_run(run_dir, out_dir=out_dir / "recon" / case.name, log=log, progress=progress,
                              overrides=cg_overrides(cfg))
    except ReconstructionError as exc:
        raise StudyError(f"case {case.name}: {exc}") from None
    m = metrics({case.name: rec.volume}, truth, cfg.spacing_mm)
    return {"case": case.name, "variant": case.variant, "k": case.k, "planned": planned,
            "views": int(rec.summary.get("views", planned)),
            "completeness": completeness, "motion_s": plan.motion_time_s,
            "scan_s": plan.motion_time_s + planned * sc.run.exposure_s,
            "rmse_per_mm": m["rmse_per_mm"][case.name], "rmse_sample_per_mm": m["rmse_sample_per_mm"][case.name],
            "edge_gradient": [p["edge_gradient"][case.name] for p in m["profiles"]],
            "edge_truth": [p["edge_gradient"]["truth"] for p in m["profiles"]],
            "run_s": run_s, "reconstruct_s": time.perf_counter() - t1, "run_dir": str(run_dir)}


def study_views(config: "str | Path", overrides: Sequence[str], out_dir: "str | Path",
                ks: Sequence[int] = DEFAULT_KS, match_pct: float = 1.0, log: Log = print,
                progress: bool = True) -> dict:
    """Run the study (module docstring) into ``out_dir``; returns its result dict."""
    t0 = time.perf_counter()
    config, out_dir = Path(config), Path(out_dir)
    ks = sorted({int(k) for k in ks})
    if not ks or ks[0] < 2:
        raise StudyError(f"view counts {ks}: give at least one count, each >= 2")
    try:
        base = load_scenario(config, tuple(overrides))
        mu_at = ground_truth(base)
    except ConfigurationError as exc:
        raise StudyError(str(exc)) from None
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = base.reconstruction
    log(f"[views] ground truth on {cfg.size}^3 voxels of {cfg.spacing_mm:g} mm ...")
    truth = truth_volume(mu_at, cfg.size, cfg.spacing_mm)
    todo = cases(ks)
    done = _done(out_dir)
    log(f"[views] {len(todo)} cases ({', '.join(c.name for c in todo)}); {sum(c.name in done for c in todo)} "
        f"already done in {out_dir / JOURNAL}")
    with Journal(out_dir / JOURNAL) as journal:
        for n, case in enumerate(todo, 1):
            if case.name in done:
                continue
            rec = _evaluate(case, config, overrides, base, truth, out_dir, log, progress)
            journal.write("case", **rec)
            done[case.name] = rec
            log(f"[views] {n}/{len(todo)} {case.name}: {rec['views']} views, completeness "
                f"{rec['completeness']:.4f}, sample RMSE {rec['rmse_sample_per_mm']:.5f} /mm, scan "
                f"{rec['scan_s'] / 60:.1f} min ({(time.perf_counter() - t0) / 60:.1f} min so far)")
    rows = [done[c.name] for c in todo]
    result = summarise(rows, match_pct)
    result.update({"ks": ks, "reconstruction": {"method": "cg", **asdict(cfg)}, "config": str(config),
                   "overrides": list(overrides), "frame": "sample frame, mm", "rows": rows,
                   "wall_s": round(time.perf_counter() - t0, 1)})
    (out_dir / "views.json").write_text(json.dumps(result, indent=1) + "\n")
    (out_dir / "views.md").write_text(table_markdown(result))
    plot_rmse(out_dir / "rmse.png", result)
    log("\n" + table_markdown(result))
    log(f"wrote {out_dir}/ (views.md, views.json, rmse.png, runs/, recon/)")
    return result


def summarise(rows: Sequence[dict], match_pct: float) -> dict:
    """The headline numbers: the full sphere's views and RMSE, the smallest K whose selected
    set's sample RMSE is within ``match_pct`` % of it (None: none tested), and how many fewer
    views that is (%)."""
    full = next(r for r in rows if r["variant"] == "full")
    limit = full["rmse_sample_per_mm"] * (1.0 + match_pct / 100.0)
    equal = [r for r in rows if r["variant"] == "selected" and r["rmse_sample_per_mm"] <= limit]
    k_eq: Optional[int] = min((r["views"] for r in equal), default=None)
    return {"views_full": full["views"], "rmse_full": full["rmse_sample_per_mm"], "match_pct": match_pct,
            "k_equal_rmse": k_eq,
            "fewer_pct": (100.0 * (1.0 - k_eq / full["views"]) if k_eq is not None else None)}


def table_markdown(result: dict) -> str:
    lines = ["| case | views | completeness | scan (min) | RMSE sample (1/mm) | RMSE whole (1/mm) | "
             "edge 1 / 2 / 3 (1/mm) |", "|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        edges = " / ".join("nan" if not math.isfinite(g) else f"{g:.3f}" for g in r["edge_gradient"])
        lines.append(f"| {r['case']} | {r['views']} | {r['completeness']:.4f} | {r['scan_s'] / 60:.1f} | "
                     f"{r['rmse_sample_per_mm']:.5f} | {r['rmse_per_mm']:.5f} | {edges} |")
    k = result["k_equal_rmse"]
    lines.append("")
    lines.append(f"full reachable sphere: {result['views_full']} views, sample RMSE {result['rmse_full']:.5f} /mm; "
                 + (f"the selected set is within {result['match_pct']:g} % of it from {k} views "
                    f"({result['fewer_pct']:.1f} % fewer)" if k is not None else
                    f"no selected set tested is within {result['match_pct']:g} % of it"))
    return "\n".join(lines) + "\n"


def plot_rmse(path: Path, result: dict) -> None:
    """Sample RMSE against the number of views, one line per variant, the full sphere a line."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    rows = result["rows"]
    for v, colour in zip(VARIANTS, ("tab:blue", "tab:green", "tab:red"), strict=True):
        sel = sorted((r["views"], r["rmse_sample_per_mm"]) for r in rows if r["variant"] == v)
        if sel:
            ax.plot(*zip(*sel, strict=True), "o-", color=colour, label=v)
    ax.axhline(result["rmse_full"], color="0.3", ls="--", lw=1)
    ax.plot([result["views_full"]], [result["rmse_full"]], "*", color="0.2", ms=10,
            label=f"full reachable sphere ({result['views_full']} views)")
    values = [r["rmse_sample_per_mm"] for r in rows]
    ax.set_ylim(0.9 * min(values), 1.05 * max(values))
    ax.set_xscale("log")
    ax.set_xlabel("views")
    ax.set_ylabel("RMSE of the sample box (1/mm)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
