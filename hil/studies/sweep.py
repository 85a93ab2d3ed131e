"""``hil sweep``: a lab's design space (layouts, grippers, margins, speeds) evaluated point by
point on Ray.

Each point of the space (``hil.studies.sweep_space``) is the base scenario with its
overrides, planned (reachability: planned / potential way-points, motion and scan time) and,
with ``execute``, executed through the sim arm without images (the box's own reflexes,
executed way-points, scan time on the box's clock). Points are evaluated by Ray actors, one
CPU each, that keep pybullet, OMPL and pinocchio loaded between points; Ray schedules them
and retries a point whose worker died (``max_restarts`` / ``max_task_retries``). Local Ray by
default (``ray.init()`` on this machine's cores); ``--address`` or ``RAY_ADDRESS`` joins an
existing cluster. ``--serial`` evaluates in this process, without Ray.

Resumable and exact. A point is keyed by the sha256 of its effective scenario
(``sweep_space.point_key``); the driver journals every finished point as it arrives
(``points.jsonl``, ``hil.common.journal``: fsynced, a cut-off line skipped) and skips, on a
rerun with the same ``--out``, every key already there; a result that arrives twice (a retried
task) is recorded once. Every point plans with ``planning.workers = 1`` (one CPU per actor)
and is seeded by its own scenario, so results do not depend on the number of workers or the
order in which they finish (the wall times, ``plan_wall_s``, are the only fields that do).

Output (``--out``): ``table.csv`` and ``table.parquet`` (one row per point, in point order),
``pareto.png`` (coverage against scan time, the Pareto front marked), ``sensitivity_<key>.png``
per swept key, ``coverage_best_<k>.png`` for the best layouts, ``summary.txt``.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from drivers.config import ConfigError, Scenario, scenario_from_dict
from drivers.errors import ArmError
from drivers.registry import make_arm
from hil.common.atomic import atomic_open, atomic_write_text
from hil.common.journal import Journal, read_journal
from hil.common.workers import normal_scheduling
from hil.execution.acquisition import Acquisition
from hil.planning.planner import plan_acquisition
from hil.reporting.report import coverage_map, directions_to_lonlat
from hil.studies.sweep_space import Space, apply, check_axes, point_key, scenario_dict

Log = Callable[[str], None]

#: Result fields of a point, in table order (after ``index``, ``key`` and the swept keys).
RESULT_FIELDS = ("status", "error", "potential", "planned", "coverage", "motion_s", "scan_s", "executed", "failed",
                 "reflexes", "executed_scan_s", "plan_wall_s")


@dataclass(frozen=True)
class Point:
    """One point: its number in the space, its overrides, its scenario (None: invalid, with
    ``error``), its key."""

    index: int
    overrides: dict[str, Any]
    scenario: Optional[Scenario]
    key: str
    error: str = ""


def make_points(space: Space, base: Scenario, cache_dir: Optional[Path] = None) -> list[Point]:
    """The space's points on ``base``: each validated like any scenario (an invalid one keeps
    its problems as ``error``), planned with one worker, its plan cache at ``cache_dir``
    (absolute, so every Ray worker on this machine shares it), keyed.

    Raises:
        SpaceError: a swept key's own values are refused (``check_axes``).
    """
    check_axes(space, base)
    data = scenario_dict(base)
    data["planning"]["workers"] = 1
    if cache_dir is not None:
        data["planning"]["cache_dir"] = str(Path(cache_dir).resolve())
    out = []
    for k, ov in enumerate(space.points()):
        d = apply(data, ov)
        try:
            sc = scenario_from_dict(d, source=f"point {k}")
        except ConfigError as exc:
            key = hashlib.sha256(json.dumps({"invalid": d, "execute": space.execute}, sort_keys=True).encode()).hexdigest()
            out.append(Point(k, ov, None, key, "; ".join(exc.problems)))
            continue
        out.append(Point(k, ov, sc, point_key(sc, space.execute)))
    return out


def evaluate(scenario: Scenario, execute: bool, use_cache: bool = True) -> dict[str, Any]:
    """One point's results (``RESULT_FIELDS``): its plan's reachability and times and, with
    ``execute``, the execution without images through the sim arm (an in-process box and
    lab). Lengths of time in s; coverage is planned / potential.

    ``scan_s`` is the planned scan time: the plan's motion time plus ``run.exposure_s`` at
    every planned way-point; ``executed_scan_s`` the box clock at the end of the execution.
    """
    quiet: Log = lambda s: None  # noqa: E731
    t0 = time.perf_counter()
    res = plan_acquisition(scenario, use_cache=use_cache, progress=False, log=quiet)
    wall = time.perf_counter() - t0
    plan = res.plan
    planned = int(sum(s == "planned" for s in plan.status))
    potential = len(plan.status)
    motion = float(sum(sum(p.durations_s) for p in plan.pieces))
    out: dict[str, Any] = {
        "status": "ok", "error": "", "potential": potential, "planned": planned,
        "coverage": planned / potential if potential else 0.0, "motion_s": motion,
        "scan_s": motion + planned * scenario.run.exposure_s, "executed": None, "failed": None, "reflexes": None,
        "executed_scan_s": None, "plan_wall_s": wall}
    if execute and planned:
        sc = replace(scenario, driver=replace(scenario.driver, arm="sim"),
                     detector=replace(scenario.detector, backend="none"),
                     cameras=replace(scenario.cameras, backend="none"))
        run_dir = Path(tempfile.mkdtemp(prefix="hil_sweep_"))
        try:
            with make_arm(sc) as arm:
                try:
                    summary = Acquisition(sc, plan, arm, run_dir, log=quiet, progress=False).run()
                    out.update(executed=summary.executed, failed=summary.failed, reflexes=summary.reflexes)
                except ArmError as exc:  # the run stopped (fail closed): a result of this layout
                    out.update(status="stopped", error=f"{type(exc).__name__}: {exc}")
                out["executed_scan_s"] = float(arm.read_state().time_s)
        finally:
            shutil.rmtree(run_dir, ignore_errors=True)
    return out


def _evaluate_point(point: Point, execute: bool, use_cache: bool) -> dict[str, Any]:
    if point.scenario is None:
        return {**{f: None for f in RESULT_FIELDS}, "status": "invalid", "error": point.error}
    try:
        return evaluate(point.scenario, execute, use_cache)
    except Exception as exc:  # a failure of this point, recorded; the sweep goes on
        return {**{f: None for f in RESULT_FIELDS}, "status": "failed", "error": f"{type(exc).__name__}: {exc}"}


class _Worker:
    """A Ray actor's state: the imports (pybullet, OMPL, pinocchio, the planner's per-scenario
    objects) stay loaded between the points it evaluates."""

    def __init__(self) -> None:
        normal_scheduling()
        self.pid = os.getpid()

    def evaluate(self, point: Point, execute: bool, use_cache: bool) -> tuple[int, dict[str, Any]]:
        return point.index, _evaluate_point(point, execute, use_cache)

    def get_pid(self) -> int:
        return self.pid


# ---------------------------------------------------------------------------------------
# the driver: journal, Ray, progress

JOURNAL = "points.jsonl"


def done_points(out_dir: Path) -> dict[str, dict]:
    """The journaled results of ``out_dir`` by point key (the first record of a key wins)."""
    path = Path(out_dir) / JOURNAL
    done: dict[str, dict] = {}
    if path.exists():
        for r in read_journal(path):
            if r.get("type") == "point":
                done.setdefault(r["key"], r)
    return done


class _Tracker:
    """Progress lines: points done, running, failed, rate, time left, best so far."""

    def __init__(self, total: int, already: int, log: Log, every_s: float = 10.0):
        self.total, self.done, self.failed, self.log, self.every_s = total, already, 0, log, every_s
        self.t0 = time.perf_counter()
        self.new = 0
        self.best: Optional[tuple[float, int, dict]] = None
        self._last = -math.inf

    def record(self, point: Point, result: dict, running: int) -> None:
        self.done += 1
        self.new += 1
        if result["status"] not in ("ok", "stopped"):
            self.failed += 1
        cov = result.get("coverage")
        if cov is not None and (self.best is None or cov > self.best[0]):
            self.best = (cov, point.index, point.overrides)
        now = time.perf_counter()
        if now - self._last >= self.every_s or self.done == self.total:
            self._last = now
            el = now - self.t0
            rate = self.new / el * 60 if el > 0 else 0.0
            left = (self.total - self.done) / (self.new / el) if self.new and el > 0 else math.nan
            best = (f"; best coverage {100 * self.best[0]:.1f} % (point {self.best[1]}: "
                    + ", ".join(f"{k}={v}" for k, v in self.best[2].items()) + ")") if self.best else ""
            self.log(f"[sweep] {self.done}/{self.total} done, {running} running, {self.failed} failed, "
                     f"{rate:.1f} points/min, about {_fmt_s(left)} left{best}")


def _fmt_s(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


def start_workers(n: int) -> list[Any]:
    """``n`` worker actors on the connected Ray cluster, started and warm (their imports
    done): one CPU each, restarted by Ray (their point retried) when their process dies."""
    import ray

    actor = ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=-1)(_Worker)
    actors = [actor.remote() for _ in range(n)]  # type: ignore[attr-defined]
    ray.get([a.get_pid.remote() for a in actors])  # type: ignore[attr-defined]
    return actors


def run_points(points: list[Point], out_dir: Path, execute: bool, serial: bool = False, workers: int = 0,
               address: Optional[str] = None, use_cache: bool = True, log: Log = print,
               actors: Optional[list[Any]] = None) -> dict[str, dict]:
    """Evaluate every point not yet journaled in ``out_dir`` and journal each as it finishes;
    returns every result by key (journaled before and now).

    ``serial``: in this process, in point order. Otherwise on Ray: ``address`` (or
    ``RAY_ADDRESS``) joins a running cluster, else a local one is started on this machine;
    ``workers`` actors (0: one per CPU of the cluster), each a Ray actor of one CPU that Ray
    restarts, retrying its point, when its process dies; or ``actors`` from ``start_workers``
    (kept running after the call: a benchmark times warm workers).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    done = done_points(out_dir)
    todo = [p for p in points if p.key not in done]
    seen = set(done)
    tracker = _Tracker(len({p.key for p in points}), len({p.key for p in points} & seen), log)
    log(f"[sweep] {len(points)} point(s): {len(points) - len(todo)} already journaled in {out_dir / JOURNAL}, "
        f"{len(todo)} to evaluate " + ("serially" if serial else "on Ray"))
    with Journal(out_dir / JOURNAL) as journal:
        def record(p: Point, result: dict, running: int) -> None:
            if p.key in seen:  # a retried task's second answer, or a duplicate point
                return
            seen.add(p.key)
            rec = journal.write("point", key=p.key, index=p.index, overrides=p.overrides, **result)
            done[p.key] = rec
            tracker.record(p, result, running)

        if serial or not todo:
            for p in todo:
                if p.key not in seen:
                    record(p, _evaluate_point(p, execute, use_cache), 0)
            return done
        import ray  # local, as the plotting and Parquet libraries below: a serial sweep loads none of them
        from ray.util import ActorPool

        started = False
        if not ray.is_initialized():
            ray.init(address=address or os.environ.get("RAY_ADDRESS") or None, include_dashboard=False,
                     log_to_driver=False, configure_logging=False)
            started = True
        try:
            if actors is None:
                n = min(workers or max(int(ray.cluster_resources().get("CPU", 1)), 1), len(todo))
                actors = start_workers(n)
            n = len(actors)
            pool = ActorPool(actors)
            log(f"[sweep] Ray: {n} worker(s), cluster CPUs {ray.cluster_resources().get('CPU', 0):g}")
            by_key = {}
            unique = []
            for p in todo:
                if p.key not in by_key:
                    by_key[p.key] = p
                    unique.append(p)
            for p in unique:
                pool.submit(lambda a, pt: a.evaluate.remote(pt, execute, use_cache), p)
            index = {p.index: p for p in unique}
            pending = len(unique)
            while pool.has_next():
                try:
                    k, result = pool.get_next_unordered(timeout=30.0)
                except TimeoutError:
                    continue
                pending -= 1
                record(index[k], result, min(pending, n))
        finally:
            if started:
                ray.shutdown()
    return done


# ---------------------------------------------------------------------------------------
# the table, the plots, the summary

def table_rows(points: list[Point], results: dict[str, dict], keys: list[str]) -> list[dict[str, Any]]:
    """One row per point, in point order: index, key, the swept keys' values, ``RESULT_FIELDS``."""
    rows = []
    for p in points:
        r = results.get(p.key)
        if r is None:
            continue
        row: dict[str, Any] = {"index": p.index, "key": p.key[:16]}
        for k in keys:
            v = p.overrides.get(k)
            row[k] = list(v) if isinstance(v, tuple) else v
        for f in RESULT_FIELDS:
            row[f] = r.get(f)
        rows.append(row)
    return rows


def write_table(rows: list[dict[str, Any]], out_dir: Path) -> tuple[Path, Path]:
    """``table.csv`` and ``table.parquet`` (pyarrow), written atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    csv_path, pq_path = out_dir / "table.csv", out_dir / "table.parquet"
    cols = list(rows[0]) if rows else ["index", "key", *RESULT_FIELDS]
    with atomic_open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    table = pa.table({c: pa.array([r.get(c) for r in rows]) for c in cols})
    tmp = pq_path.with_suffix(".parquet.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, pq_path)
    return csv_path, pq_path


def pareto_front(rows: list[dict[str, Any]]) -> list[int]:
    """Indices (into ``rows``) of the points no other point beats on both coverage (higher)
    and scan time (lower), sorted by scan time."""
    ok = [(i, r["coverage"], r["scan_s"]) for i, r in enumerate(rows) if r.get("coverage") is not None]
    front = [i for i, c, t in ok if not any((c2 >= c and t2 <= t) and (c2 > c or t2 < t) for _, c2, t2 in ok)]
    return sorted(front, key=lambda i: rows[i]["scan_s"])


def plot_pareto(rows: list[dict[str, Any]], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if r.get("coverage") is not None]
    front = [rows[i] for i in pareto_front(rows)]
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    ax.scatter([r["scan_s"] / 60 for r in ok], [100 * r["coverage"] for r in ok], s=12, c="0.6", label="points")
    ax.plot([r["scan_s"] / 60 for r in front], [100 * r["coverage"] for r in front], "o-", c="C3", ms=4,
            label="Pareto front")
    ax.set_xlabel("planned scan time (min): motion + exposures")
    ax.set_ylabel("coverage: planned / potential way-points (%)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=130)
    plt.close(fig)
    return path


def plot_sensitivity(rows: list[dict[str, Any]], key: str, path: Path) -> Path:
    """Coverage against one swept key: a scatter (numbers) or a strip per value (others)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if r.get("coverage") is not None]
    fig, ax = plt.subplots(figsize=(5.6, 3.8))
    vals = [r[key] for r in ok]
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
        ax.scatter(vals, [100 * r["coverage"] for r in ok], s=12)
    else:
        cats = sorted({str(v) for v in vals})
        for j, c in enumerate(cats):
            ys = [100 * r["coverage"] for r in ok if str(r[key]) == c]
            ax.scatter([j] * len(ys), ys, s=12)
        ax.set_xticks(range(len(cats)), cats)
    ax.set_xlabel(key)
    ax.set_ylabel("coverage (%)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=130)
    plt.close(fig)
    return path


def sensitivity(rows: list[dict[str, Any]], keys: list[str]) -> list[tuple[str, float]]:
    """How much each swept key matters: the spread (max - min) of the mean coverage over the
    key's values (numbers: over its quartiles), in coverage fraction; largest first."""
    out = []
    ok = [r for r in rows if r.get("coverage") is not None]
    for k in keys:
        vals = [r[k] for r in ok]
        if not vals:
            continue
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals) and len(set(vals)) > 4:
            edges = np.quantile(vals, [0, 0.25, 0.5, 0.75, 1.0])
            groups = np.clip(np.searchsorted(edges[1:-1], vals, side="right"), 0, 3)
        else:
            names = sorted({str(v) for v in vals})
            groups = np.array([names.index(str(v)) for v in vals])
        cov = np.array([r["coverage"] for r in ok])
        means = [cov[groups == g].mean() for g in np.unique(groups)]
        out.append((k, float(max(means) - min(means))))
    return sorted(out, key=lambda t: -t[1])


def best_points(rows: list[dict[str, Any]], n: int) -> list[dict[str, Any]]:
    """The ``n`` rows of highest coverage (ties: shorter scan, then lower index)."""
    ok = [r for r in rows if r.get("coverage") is not None]
    return sorted(ok, key=lambda r: (-r["coverage"], r["scan_s"], r["index"]))[:n]


def write_outputs(points: list[Point], results: dict[str, dict], space: Space, out_dir: Path,
                  log: Log = print) -> str:
    """Table, Pareto and sensitivity plots, coverage maps of the best, ``summary.txt``;
    returns the summary text."""
    keys = [a.key for a in space.axes]
    rows = table_rows(points, results, keys)
    write_table(rows, out_dir)
    plot_pareto(rows, out_dir / "pareto.png")
    for k in keys:
        plot_sensitivity(rows, k, out_dir / f"sensitivity_{_file_part(k)}.png")
    best = best_points(rows, space.best)
    by_index = {p.index: p for p in points}
    for j, r in enumerate(best):
        _coverage_map(by_index[r["index"]], out_dir / f"coverage_best_{j + 1}.png", r)
    lines = [f"sweep of {len(points)} point(s) over {', '.join(keys)}; {len(rows)} evaluated, "
             f"{sum(r['status'] == 'invalid' for r in rows)} invalid, {sum(r['status'] == 'failed' for r in rows)} failed"]
    for j, r in enumerate(best):
        lines.append(f"best {j + 1}: point {r['index']}: coverage {100 * r['coverage']:.1f} % "
                     f"({r['planned']}/{r['potential']}), scan {r['scan_s'] / 60:.1f} min; "
                     + ", ".join(f"{k} = {r[k]}" for k in keys))
    for k, spread in sensitivity(rows, keys):
        lines.append(f"sensitivity: {k}: mean coverage varies by {100 * spread:.1f} points over its values")
    front = pareto_front(rows)
    lines.append(f"Pareto front (coverage against scan time): {len(front)} point(s): "
                 + ", ".join(str(rows[i]["index"]) for i in front))
    text = "\n".join(lines) + "\n"
    atomic_write_text(out_dir / "summary.txt", text)
    log(text.rstrip())
    return text


def _file_part(key: str) -> str:
    return key.replace("[", "_").replace("]", "").replace(".", "_")


def _coverage_map(point: Point, path: Path, row: dict[str, Any]) -> None:
    """The coverage map of a point's plan (the plan cache has it; else it is planned again)."""
    assert point.scenario is not None
    plan = plan_acquisition(point.scenario, progress=False, log=lambda s: None).plan
    lon, lat = directions_to_lonlat(plan.directions)
    status = ["planned" if s == "planned" else "unreachable" for s in plan.status]
    coverage_map(path, lon, lat, status, f"point {point.index}: coverage {100 * row['coverage']:.1f} %")


def sweep(base: Scenario, space: Space, out_dir: Path, serial: bool = False, workers: int = 0,
          address: Optional[str] = None, use_cache: bool = True, log: Log = print) -> str:
    """The whole ``hil sweep``: points, their evaluation (resumed from ``out_dir``), outputs.

    Raises:
        SpaceError: a problem of the space file (named by key).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cache = Path(base.planning.cache_dir)
    points = make_points(space, base, cache if cache.is_absolute() else Path.cwd() / cache)
    invalid = [p for p in points if p.scenario is None]
    if invalid:
        log(f"[sweep] {len(invalid)} of {len(points)} point(s) are invalid scenarios (recorded as such), e.g. "
            f"point {invalid[0].index}: {invalid[0].error}")
    results = run_points(points, out_dir, space.execute, serial=serial, workers=workers, address=address,
                         use_cache=use_cache, log=log)
    return write_outputs(points, results, space, out_dir, log)
