"""``hil compare``: circular against spherical on one phantom, measured against its ground truth.

The paper's claim: a spherical trajectory reconstructs a sample with a highly absorbing part
(the PVC plate) better than a circular one; its line profiles got steeper by 50, 58 and 80 %.
This command runs both acquisitions of one scenario (``trajectory.kind`` circular and
spherical, everything else equal; or takes two existing run directories), keeps the same
number of usable views in both (an even subset of the larger, as the paper matched 900
circular views to its spherical run), reconstructs both with the same conjugate-gradient
settings, and compares each with the simulated phantom's ground truth
(``drivers.registry.ground_truth``) on the same voxel grid:

* RMSE over the whole volume and over the sample's box (brick and absorber, without the
  steel screw heads), 1/mm;
* three line profiles at positions fixed in advance (``PROFILES``, sample frame, mm, chosen
  from the phantom's layout like the paper's): 1 crosses the absorber, the brick and a screw
  head; 2 the absorber and the brick; 3 only the brick. Each profile's *edge sharpness* is
  the mean, over the ground truth's edges along it, of the largest gradient magnitude of the
  reconstructed profile within one voxel of the edge divided by the truth's jump there
  (1/mm): steeper is sharper, and every edge counts alike whatever its contrast.

Output in ``OUT`` (default ``runs/compare-<time>``): ``comparison.json``, ``comparison.md``
(the table), ``slices.png`` (truth, circular, spherical in the three planes through the
sample centre) and ``profiles.png``. Frames: the sample frame of ``hil.reporting.results``, mm.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import numpy as np

from drivers.config import Scenario
from drivers.errors import ConfigurationError
from drivers.registry import ground_truth
from hil.reconstruction import ReconstructionError, load_run, load_scenario_of, reconstruct_run

Log = Callable[[str], None]


@dataclass(frozen=True)
class Profile:
    """A straight line profile in the sample frame, mm."""

    name: str
    start_mm: tuple[float, float, float]
    end_mm: tuple[float, float, float]

    def points(self, step_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """(s (n,) mm along the line, points (n, 3) mm) every ``step_mm``."""
        a, b = np.asarray(self.start_mm, float), np.asarray(self.end_mm, float)
        length = float(np.linalg.norm(b - a))
        s = np.linspace(0.0, length, max(2, int(round(length / step_mm)) + 1))
        return s, a + (b - a) * (s / length)[:, None]


#: Fixed in advance from the default phantom (sim/phantom.py): brick 31 x 21 x 31 mm centred
#: on the origin; the 4 mm PVC plate on its +y side (y about 14 to 21 mm, tilted 15 deg);
#: the two 4 mm steel screw heads at x = +-8 mm, y = -14.5 mm, z = -13.5 mm (on the plate).
PROFILES: tuple[Profile, ...] = (
    Profile("1: absorber, brick, screw", (-8.0, -20.0, -13.5), (-8.0, 24.5, -13.5)),
    Profile("2: absorber, brick", (4.0, -14.0, 0.0), (4.0, 24.5, 0.0)),
    Profile("3: brick only", (-19.0, 0.0, 0.0), (19.0, 0.0, 0.0)),
)

#: Voxels above this (1/mm; steel is 6.4, aluminium 0.3) and their neighbours are left out of
#: the sample's RMSE.
METAL_PER_MM = 1.0

#: The sample's box (brick and absorber with a margin), sample frame mm: (lo, hi).
SAMPLE_BOX_MM = ((-17.5, -12.5, -16.5), (17.5, 23.5, 16.5))


class CompareError(Exception):
    """The comparison cannot run as asked (the message says what and why)."""


# ---------------------------------------------------------------------------------------
# ground truth and metrics

def _sub_axis_mm(n: int, spacing_mm: float, k: int) -> np.ndarray:
    """(n, k) sample positions (mm) along one axis of the cubic grid centred on the origin:
    k points spread evenly inside each of the n voxels."""
    sub = (np.arange(k) + 0.5) / k - 0.5
    return (np.arange(n) - 0.5 * (n - 1))[:, None] * spacing_mm + sub[None, :] * spacing_mm


def truth_volume(mu_at: Callable[[np.ndarray], np.ndarray], n: int, spacing_mm: float,
                 supersample: int = 2) -> np.ndarray:
    """The ground truth on the grid, [z, y, x] float32 1/mm, each voxel the mean of
    ``supersample``^3 point samples (partial volumes at edges)."""
    k = int(supersample)
    axis = _sub_axis_mm(n, spacing_mm, k)
    flat = axis.ravel()
    out = np.empty((n, n, n), np.float32)
    for iz in range(n):  # one slab of voxels at a time keeps the point arrays small
        z, y, x = np.meshgrid(axis[iz], flat, flat, indexing="ij")
        vals = mu_at(np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)).reshape(k, n, k, n, k)
        out[iz] = vals.mean(axis=(0, 2, 4))
    return out


def sample_profile(volume: np.ndarray, spacing_mm: float, points_mm: np.ndarray) -> np.ndarray:
    """Trilinear samples of a [z, y, x] volume centred on the origin at points (n, 3) mm."""
    from scipy.ndimage import map_coordinates

    n = np.array(volume.shape[::-1], float)  # (nx, ny, nz)
    idx = points_mm / spacing_mm + 0.5 * (n - 1)
    return map_coordinates(volume, idx[:, ::-1].T, order=1, mode="nearest")


def edge_gradient(s_mm: np.ndarray, values: np.ndarray, truth: np.ndarray, window_mm: float) -> float:
    """Edge sharpness of a profile, 1/mm: the mean over the truth's edges (where it changes by
    more than 10 % of its range between neighbouring samples; adjacent samples merged) of the
    largest |d values / ds| within ``window_mm`` of the edge, divided by the truth's jump
    there. Each edge counts alike, whatever its contrast; a perfect step sampled every
    ``ds`` scores about 1 / ds. NaN without edges."""
    g = np.abs(np.gradient(values, s_mm))
    jump = np.abs(np.diff(truth))
    rng = float(np.ptp(truth))
    if rng <= 0:
        return float("nan")
    at = np.flatnonzero(jump > 0.1 * rng)
    if not len(at):
        return float("nan")
    groups = np.split(at, np.flatnonzero(np.diff(at) > 1) + 1)
    scores = []
    for grp in groups:
        centre = 0.5 * (s_mm[grp[0]] + s_mm[grp[-1] + 1])
        near = np.abs(s_mm - centre) <= window_mm
        step = abs(float(truth[grp[-1] + 1] - truth[grp[0]]))
        if step > 0.1 * rng:  # a rise and fall inside one group cancel: no edge
            scores.append(float(g[near].max()) / step)
    return float(np.mean(scores)) if scores else float("nan")


def rmse(a: np.ndarray, b: np.ndarray, mask: Optional[np.ndarray] = None) -> float:
    d = (np.asarray(a, float) - np.asarray(b, float))
    if mask is not None:
        d = d[mask]
    return float(np.sqrt(np.mean(d * d)))


def box_mask(n: int, spacing_mm: float, lo_mm, hi_mm) -> np.ndarray:
    """[z, y, x] bool: voxel centres inside the box [lo, hi] (x, y, z) mm."""
    c = (np.arange(n) - 0.5 * (n - 1)) * spacing_mm
    z, y, x = np.meshgrid(c, c, c, indexing="ij")
    lo, hi = lo_mm, hi_mm
    return ((x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]) & (z >= lo[2]) & (z <= hi[2]))


def metrics(volumes: dict[str, np.ndarray], truth: np.ndarray, spacing_mm: float,
            profiles: Sequence[Profile] = PROFILES) -> dict:
    """RMSE (whole volume, sample box) and per-profile edge gradients of each volume, plus
    the profiles themselves (for the plot)."""
    from scipy.ndimage import binary_dilation

    n = truth.shape[0]
    # the steel screw heads (6.4 /mm, photon-starved) would dominate any RMSE they are in
    metal = binary_dilation(truth > METAL_PER_MM, iterations=1)
    mask = box_mask(n, spacing_mm, *SAMPLE_BOX_MM) & ~metal
    half = 0.5 * (n - 1) * spacing_mm
    out: dict = {"rmse_per_mm": {}, "rmse_sample_per_mm": {}, "profiles": []}
    for name, vol in volumes.items():
        out["rmse_per_mm"][name] = rmse(vol, truth)
        out["rmse_sample_per_mm"][name] = rmse(vol, truth, mask)
    step = spacing_mm / 4
    for p in profiles:
        s, pts = p.points(step)
        if np.any(np.abs(pts) > half + 1e-9):
            raise CompareError(f"profile {p.name!r} leaves the volume ({2 * half:.1f} mm across): use a larger "
                               f"reconstruction.size or spacing_mm")
        t_line = sample_profile(truth, spacing_mm, pts)
        row = {"name": p.name, "start_mm": list(p.start_mm), "end_mm": list(p.end_mm), "s_mm": s.tolist(),
               "truth": t_line.tolist(), "values": {}, "edge_gradient": {}}
        for name, vol in volumes.items():
            v = sample_profile(vol, spacing_mm, pts)
            row["values"][name] = v.tolist()
            row["edge_gradient"][name] = edge_gradient(s, v, t_line, spacing_mm)
        row["edge_gradient"]["truth"] = edge_gradient(s, t_line, t_line, spacing_mm)
        out["profiles"].append(row)
    return out


def change_pct(new: float, old: float) -> float:
    """(new - old) / |old| in %."""
    return 100.0 * (new - old) / abs(old) if old else float("nan")


def table_markdown(result: dict) -> str:
    """The comparison as a Markdown table (spherical against circular)."""
    m = result["metrics"]
    c, s = "circular", "spherical"
    lines = ["| | circular | spherical | spherical vs circular |", "|---|---|---|---|"]
    for key, label in (("rmse_per_mm", "RMSE, whole volume (1/mm)"),
                       ("rmse_sample_per_mm", "RMSE, sample box without the screw heads (1/mm)")):
        a, b = m[key][c], m[key][s]
        lines.append(f"| {label} | {a:.5f} | {b:.5f} | {change_pct(b, a):+.1f} % |")
    for p in m["profiles"]:
        a, b = p["edge_gradient"][c], p["edge_gradient"][s]
        lines.append(f"| edge sharpness, profile {p['name']} (1/mm; truth "
                     f"{p['edge_gradient']['truth']:.3f}) | {a:.3f} | {b:.3f} | {change_pct(b, a):+.1f} % |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------
# figures

def plot_slices(path: Path, volumes: dict[str, np.ndarray], spacing_mm: float, title: str) -> None:
    """Rows: the volumes (truth first); columns: the xy, xz and yz planes through the centre;
    one grey scale for all."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(volumes)
    n = next(iter(volumes.values())).shape[0]
    half = 0.5 * n * spacing_mm
    truth = volumes[names[0]]
    lo, hi = 0.0, float(np.percentile(truth, 99.9)) * 1.2 or 1e-3
    fig, axes = plt.subplots(len(names), 3, figsize=(11, 3.5 * len(names)), dpi=100, squeeze=False)
    for r, name in enumerate(names):
        v = volumes[name]
        planes = (("xy (z = 0)", v[n // 2], "x", "y"), ("xz (y = 0)", v[:, n // 2, :], "x", "z"),
                  ("yz (x = 0)", v[:, :, n // 2], "y", "z"))
        for c, (pn, plane, h, vv) in enumerate(planes):
            ax = axes[r, c]
            im = ax.imshow(plane, cmap="gray", vmin=lo, vmax=hi, origin="lower", interpolation="nearest",
                           extent=(-half, half, -half, half))
            ax.set_title(f"{name}: {pn}", fontsize=9)
            ax.set_xlabel(f"{h} (mm)", fontsize=8)
            ax.set_ylabel(f"{vv} (mm)", fontsize=8)
            if r == 0:
                for p in PROFILES:
                    _draw_profile(ax, p, pn)
    fig.colorbar(im, ax=axes, shrink=0.6, label="attenuation (1/mm)")
    fig.suptitle(title, fontsize=10)
    fig.savefig(path)
    plt.close(fig)


def _draw_profile(ax, p: Profile, plane: str) -> None:
    a, b = np.asarray(p.start_mm), np.asarray(p.end_mm)
    axes = {"xy": (0, 1, 2), "xz": (0, 2, 1), "yz": (1, 2, 0)}[plane[:2]]
    if abs(a[axes[2]]) < 1e-9 and abs(b[axes[2]]) < 1e-9:
        ax.plot([a[axes[0]], b[axes[0]]], [a[axes[1]], b[axes[1]]], "-", lw=0.8, color="tab:orange")
        ax.text(b[axes[0]], b[axes[1]], p.name[0], color="tab:orange", fontsize=8)


def plot_profiles(path: Path, result: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    profs = result["metrics"]["profiles"]
    fig, axes = plt.subplots(len(profs), 1, figsize=(8, 2.8 * len(profs)), dpi=100, squeeze=False)
    colours = {"circular": "tab:blue", "spherical": "tab:red"}
    for ax, p in zip(axes[:, 0], profs, strict=True):
        s = np.asarray(p["s_mm"])
        ax.plot(s, p["truth"], color="0.6", lw=1.2, label="ground truth")
        for name, v in p["values"].items():
            g = p["edge_gradient"][name]
            ax.plot(s, v, color=colours.get(name), lw=1.0, label=f"{name} (edge sharpness {g:.3f} /mm)")
        ax.set_title(f"profile {p['name']}: {tuple(p['start_mm'])} -> {tuple(p['end_mm'])} mm", fontsize=9)
        ax.set_xlabel("position along the profile (mm)", fontsize=8)
        ax.set_ylabel("attenuation (1/mm)", fontsize=8)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ---------------------------------------------------------------------------------------
# the command

def cg_overrides(cfg) -> tuple[str, ...]:
    """``--set`` overrides that reconstruct a run with the settings ``cfg`` (a
    ReconstructionConfig), by CG whatever its method: the same for every run compared."""
    return tuple(f"reconstruction.{k}={toml_value(v)}" for k, v in asdict(cfg).items() if k != "method") + (
        "reconstruction.method='cg'",)


def toml_value(v) -> str:
    """A scalar config value as TOML (strings as literal strings)."""
    return ("true" if v else "false") if isinstance(v, bool) else repr(v)


def _phantom_key(sc: Scenario) -> str:
    """What fixes the images' ground truth: the holder, the sample and the detector."""
    return repr((sc.holder, sc.sample, sc.detector))


def compare_runs(runs: dict[str, Path], scenario: Scenario, out_dir: Path, views: int = 0,
                 log: Log = print, progress: bool = True) -> dict:
    """Reconstruct the runs ``{"circular": dir, "spherical": dir}`` with the same number of
    usable views (``views``, 0: the smaller run's count) and compare them with the ground
    truth of ``scenario``'s phantom; writes the files of the module docstring into
    ``out_dir`` and returns the result dict. The reconstruction settings are ``scenario``'s
    (method cg for both), not the runs' own."""
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        mu_at = ground_truth(scenario)
    except ConfigurationError as exc:
        raise CompareError(str(exc)) from None
    counts = {}
    for kind, d in runs.items():
        try:
            counts[kind] = len(load_run(d, "calibrated").images)
        except ReconstructionError as exc:
            raise CompareError(f"{kind} run {d}: {exc}") from None
    keep = int(views) or min(counts.values())
    if keep > min(counts.values()):
        raise CompareError(f"--views {keep}: the runs have {counts} usable views; at most {min(counts.values())}")
    cfg = scenario.reconstruction
    same = {k: _phantom_key(load_scenario_of(d)) for k, d in runs.items()}
    if len(set(same.values())) != 1:
        raise CompareError(f"the runs {', '.join(str(d) for d in runs.values())} image different phantoms or "
                           f"detectors ([holder], [sample] or [detector] differ): no common ground truth")
    if next(iter(same.values())) != _phantom_key(scenario):
        raise CompareError("the runs' [holder], [sample] or [detector] differ from the comparison's scenario "
                           "(use the config the runs were made with)")
    log(f"comparing with {keep} usable views each (of {counts}); cg, {cfg.iterations} iterations, "
        f"{cfg.size}^3 voxels of {cfg.spacing_mm:g} mm")
    volumes = {}
    recs = {}
    for kind, d in runs.items():
        rec = reconstruct_run(d, out_dir=out_dir / kind, log=log, progress=progress,
                              overrides=cg_overrides(cfg), max_views=keep)
        volumes[kind] = rec.volume
        recs[kind] = rec.summary
    log("ground truth on the grid ...")
    truth = truth_volume(mu_at, cfg.size, cfg.spacing_mm)
    m = metrics(volumes, truth, cfg.spacing_mm)
    result: dict[str, Any] = {"runs": {k: str(v) for k, v in runs.items()}, "usable_views": counts, "views_used": keep,
              "reconstruction": {"method": "cg", "iterations": cfg.iterations, "regularisation": cfg.regularisation,
                                 "size": cfg.size, "spacing_mm": cfg.spacing_mm},
              "detector": {"spectrum": getattr(scenario.detector, "spectrum", "mono")},
              "frame": "sample frame (hil.reporting.results), mm", "metrics": m,
              "reconstruction_summaries": recs}
    (out_dir / "comparison.md").write_text(table_markdown(result))
    title = (f"{keep} views each, cg {cfg.iterations} it., {cfg.size}^3 x {cfg.spacing_mm:g} mm, "
             f"{result['detector']['spectrum']} spectrum")
    plot_slices(out_dir / "slices.png", {"ground truth": truth, **volumes}, cfg.spacing_mm, title)
    plot_profiles(out_dir / "profiles.png", result)
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    (out_dir / "comparison.json").write_text(json.dumps(result, indent=1) + "\n")
    log("\n" + table_markdown(result))
    log(f"wrote {out_dir}/ (comparison.md, comparison.json, slices.png, profiles.png, circular/, spherical/)")
    return result
