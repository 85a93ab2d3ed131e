"""The paper's statistics tables and reachability (coverage) maps, from plain numbers and arrays.

Independent of the planner: counts in, text / CSV / PNG out.

Tables (Pekel et al., "Trajectory poses statistics"): for each experiment (gripper,
trajectory, variant) three ratios, printed as ``"909 / 1200 (75.8 %)"``:

- reachability = planned / potential (way-points with a successful motion plan),
- execution    = executed / planned (reached without a reflex),
- calibration  = calibrated / executed (images calibrated successfully).

Percentages have one decimal, rounded half up from the exact integer ratio (so 909 / 1200 =
75.75 % prints 75.8 %; the paper prints 100 % without a decimal, here it is 100.0 %). A ratio
with a zero denominator prints ``n/a``.

Coverage map: a Mollweide projection of the way-point view directions, as the paper's Fig.
"Reachability": reached way-points as black crosses, planned-but-failed-in-execution in red,
unreachable ones as a faint light-grey dot (so the sampling grid stays visible where the arm
cannot go; in the paper these spots are simply empty), way-points planned but not (yet)
executed (a planning-only run) as dark-grey plus signs. No colour but the failed markers is
red, so a map has red pixels exactly when some way-point failed.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional, Sequence

import numpy as np

from hil.common.atomic import atomic_open

__all__ = ["StatsRow", "PAPER_ROWS", "format_ratio", "percent_tenths", "reachability_table", "write_csv",
           "coverage_map", "directions_to_lonlat", "MAP_STATUSES"]


# ---------------------------------------------------------------------------------------
# tables

def percent_tenths(num: int, den: int) -> Optional[int]:
    """100 num / den in tenths of a percent, rounded half up exactly (None if den == 0)."""
    if den == 0:
        return None
    return (2000 * num + den) // (2 * den)


def format_ratio(num: Optional[int], den: Optional[int]) -> str:
    """``"909 / 1200 (75.8 %)"``; ``"0 / 0 (n/a)"`` for a zero denominator, ``"n/a"`` if unknown."""
    if num is None or den is None:
        return "n/a"
    t = percent_tenths(num, den)
    pct = "n/a" if t is None else f"{t // 10}.{t % 10} %"
    return f"{num} / {den} ({pct})"


@dataclass(frozen=True)
class StatsRow:
    """The way-point counts of one experiment.

    Attributes:
        gripper: gripper part ("straight", "curved").
        trajectory: trajectory kind ("circular", "spherical").
        variant: scene variant or other distinction ("" for the plain experiment, e.g.
            "table_only" for the paper's theoretical maps).
        potential: way-points sampled.
        planned: way-points with a successful motion plan.
        executed: way-points reached without a reflex (None: not executed).
        calibrated: images calibrated successfully (None: not calibrated).
    """

    gripper: str
    trajectory: str
    variant: str
    potential: int
    planned: int
    executed: Optional[int] = None
    calibrated: Optional[int] = None

    def __post_init__(self) -> None:
        chain = [("potential", self.potential), ("planned", self.planned), ("executed", self.executed),
                 ("calibrated", self.calibrated)]
        for name, v in chain:
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0):
                raise ValueError(f"StatsRow.{name} = {v!r}: expected a non-negative integer")
        if self.executed is None and self.calibrated is not None:
            raise ValueError("StatsRow: calibrated is given but executed is not")
        known = [(n, v) for n, v in chain if v is not None]
        for (n0, v0), (n1, v1) in zip(known, known[1:], strict=False):  # consecutive pairs
            if v1 > v0:
                raise ValueError(f"StatsRow: {n1} = {v1} exceeds {n0} = {v0}")

    @property
    def reachability(self) -> str:
        return format_ratio(self.planned, self.potential)

    @property
    def execution(self) -> str:
        return format_ratio(self.executed, None if self.executed is None else self.planned)

    @property
    def calibration(self) -> str:
        return format_ratio(self.calibrated, None if self.calibrated is None else self.executed)


#: The paper's "Trajectory poses statistics" (Pekel et al., the table of the same name):
#: straight / curved gripper, circular (900 way-points) / spherical (1200) trajectory.
PAPER_ROWS: tuple[StatsRow, ...] = (
    StatsRow("straight", "circular", "paper", 900, 900, 900, 896),
    StatsRow("straight", "spherical", "paper", 1200, 909, 867, 860),
    StatsRow("curved", "circular", "paper", 900, 835, 835, 833),
    StatsRow("curved", "spherical", "paper", 1200, 979, 965, 946),
)

_SECTIONS = (
    ("Reachability statistics", "way-points with successful motion planning / potential way-points",
     "reachability", "potential"),
    ("Trajectory execution statistics", "successful execution by the arm / way-points with successful "
     "motion planning", "execution", "executed"),
    ("Calibration statistics", "successful calibration / successful execution by the arm",
     "calibration", "calibrated"),
)


def _column(row: StatsRow) -> str:
    return row.trajectory + (f" ({row.variant})" if row.variant else "")


def reachability_table(rows: Sequence[StatsRow]) -> str:
    """The paper's "Trajectory poses statistics" as markdown tables.

    One table per statistic (reachability; execution and calibration only when some row has
    them), grippers as rows and trajectories (with the variant in brackets) as columns, in
    the order of first appearance; a missing cell is "-". Raises ValueError on two rows for
    the same (gripper, trajectory, variant).
    """
    rows = list(rows)
    cells: dict[tuple[str, str], StatsRow] = {}
    grippers: list[str] = []
    columns: list[str] = []
    for r in rows:
        key = (r.gripper, _column(r))
        if key in cells:
            raise ValueError(f"two rows for gripper {r.gripper!r}, trajectory {_column(r)!r}")
        cells[key] = r
        if r.gripper not in grippers:
            grippers.append(r.gripper)
        if _column(r) not in columns:
            columns.append(_column(r))
    out: list[str] = []
    for title, caption, attr, needs in _SECTIONS:
        if needs != "potential" and all(getattr(r, needs) is None for r in rows):
            continue
        table = [[""] + columns]
        for g in grippers:
            table.append([g] + [getattr(cells[(g, c)], attr) if (g, c) in cells else "-" for c in columns])
        widths = [max(len(line[i]) for line in table) for i in range(len(columns) + 1)]
        fmt = lambda line, widths=widths: "| " + " | ".join(  # noqa: E731
            s.ljust(w) for s, w in zip(line, widths, strict=True)) + " |"
        out.append(f"**{title}**: {caption}.\n")
        out.append(fmt(table[0]))
        out.append("|" + "|".join("-" * (w + 2) for w in widths) + "|")
        out.extend(fmt(line) for line in table[1:])
        out.append("")
    return "\n".join(out).rstrip("\n") + "\n"


_CSV_HEADER = ("gripper", "trajectory", "variant", "potential", "planned", "executed", "calibrated",
               "reachability_pct", "execution_pct", "calibration_pct",
               "reachability", "execution", "calibration")


def _pct(num: Optional[int], den: Optional[int]) -> str:
    t = None if num is None or den is None else percent_tenths(num, den)
    return "" if t is None else f"{t // 10}.{t % 10}"


def write_csv(path: "str | Path", rows: Iterable[StatsRow]) -> Path:
    """The statistics as CSV, one line per experiment: the counts (empty when not known), the
    percentages (one decimal, empty when not defined) and the formatted ratios. Atomic write."""
    path = Path(path)
    lines = [_CSV_HEADER]
    for r in rows:
        lines.append((r.gripper, r.trajectory, r.variant, str(r.potential), str(r.planned),
                      "" if r.executed is None else str(r.executed),
                      "" if r.calibrated is None else str(r.calibrated),
                      _pct(r.planned, r.potential), _pct(r.executed, r.planned),
                      _pct(r.calibrated, r.executed),
                      r.reachability, r.execution, r.calibration))
    with atomic_open(path, "w", newline="", encoding="utf-8") as fh:
        csv.writer(fh).writerows(lines)
    return path


# ---------------------------------------------------------------------------------------
# coverage map

#: Statuses coverage_map understands, in legend order.
MAP_STATUSES = ("executed", "failed", "planned", "not_selected", "unreachable")

_STYLE = {  # status: (label, marker, colour, size factor, line width)
    "executed": ("reached", "x", "black", 1.0, 1.0),
    "failed": ("planned, failed in execution", "o", "#e00000", 0.8, 0.0),
    "planned": ("planned, not executed", "+", "#404040", 1.0, 1.0),
    "not_selected": ("reachable, not selected", "o", "#6fa8dc", 0.35, 0.0),
    "unreachable": ("unreachable", ".", "#c4c4c4", 0.3, 0.0),
}


def directions_to_lonlat(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Longitude atan2(y, x) in [-pi, pi] and latitude asin(z) in [-pi/2, pi/2], rad, of (N, 3)
    unit directions (normalised first)."""
    d = np.asarray(directions, dtype=float)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    return np.arctan2(d[:, 1], d[:, 0]), np.arcsin(np.clip(d[:, 2], -1.0, 1.0))


def coverage_map(path: "str | Path", lon_rad: np.ndarray, lat_rad: np.ndarray, status: "Sequence[str] | np.ndarray",
                 title: str, dpi: int = 150) -> Path:
    """Write a Mollweide coverage map of the way-points as a PNG and return its path.

    Args:
        path: output PNG file (parents created).
        lon_rad: (N,) longitudes, rad (wrapped into [-pi, pi)).
        lat_rad: (N,) latitudes, rad, in [-pi/2, pi/2].
        status: (N,) one of MAP_STATUSES per way-point: "executed" (black cross), "failed"
            (red dot: planned but failed in execution), "planned" (dark-grey plus: planned,
            not executed), "not_selected" (small blue dot: reachable, not chosen by view
            selection), "unreachable" (faint grey dot).
        title: the map's title.
        dpi: resolution; the figure is 10 x 5.6 in.

    Uses matplotlib's object API with the Agg canvas (no pyplot), so it never opens a window
    whatever the backend. Written atomically (``hil.common.atomic``). The legend lists every status
    present with its count.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    lon = np.asarray(lon_rad, dtype=float).ravel()
    lat = np.asarray(lat_rad, dtype=float).ravel()
    st = np.asarray(status, dtype=str).ravel()
    if not (lon.shape == lat.shape == st.shape):
        raise ValueError(f"lon_rad, lat_rad and status must have the same length, got "
                         f"{lon.shape[0]}, {lat.shape[0]}, {st.shape[0]}")
    if not (np.all(np.isfinite(lon)) and np.all(np.isfinite(lat))):
        raise ValueError("lon_rad and lat_rad must be finite")
    if lat.size and np.max(np.abs(lat)) > math.pi / 2 + 1e-12:
        raise ValueError("lat_rad must lie in [-pi/2, pi/2]")
    unknown = sorted(set(st.tolist()) - set(MAP_STATUSES))
    if unknown:
        raise ValueError(f"unknown status value(s) {unknown}, allowed {list(MAP_STATUSES)}")
    lon = (lon + math.pi) % (2 * math.pi) - math.pi
    lat = np.clip(lat, -math.pi / 2, math.pi / 2)

    fig = Figure(figsize=(10.0, 5.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="mollweide")
    ax.grid(True, color="#b0b0b0", linewidth=0.5)
    ax.tick_params(labelsize=8, colors="#606060")
    size = float(np.clip(24000.0 / max(lon.size, 1), 3.0, 40.0))  # marker area, pt^2
    for s in reversed(MAP_STATUSES):  # unreachable underneath, failed on top
        m = st == s
        n = int(m.sum())
        if not n:
            continue
        label, marker, colour, factor, lw = _STYLE[s]
        ax.scatter(lon[m], lat[m], s=size * factor, marker=marker, c=colour,
                   label=f"{label}: {n}", zorder=3 if s == "failed" else 2,
                   linewidths=lw if marker in "x+" else 0.0)
    ax.set_title(title, pad=14)
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        order = sorted(range(len(labels)), key=lambda i: [_STYLE[s][0] for s in MAP_STATUSES].index(
            labels[i].rsplit(":", 1)[0]))
        ax.legend([handles[i] for i in order], [labels[i] for i in order], loc="upper center",
                  bbox_to_anchor=(0.5, -0.06), ncol=len(handles), fontsize=9, frameon=False,
                  markerscale=max(1.0, 20.0 / size) ** 0.5)
    path = Path(path)
    with atomic_open(path, "wb") as fh:  # a full disk never leaves half a PNG under the name
        fig.savefig(fh, dpi=dpi, format="png", bbox_inches="tight", facecolor="white")
    return path
