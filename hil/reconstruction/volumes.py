"""A reconstruction's output files: the volume (``.mha``), its three central slices as PNG,
and reading a volume back."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

Log = Callable[[str], None]


# output

def write_volume(out_dir: "str | Path", volume: np.ndarray, spacing_mm: float, title: str = "") -> list[Path]:
    """Write ``volume.mha`` (MetaImage, float32 1/mm, spacing and origin in mm, sample frame,
    identity direction) and the central slices ``slice_xy.png`` (z = 0), ``slice_xz.png``
    (y = 0) and ``slice_yz.png`` (x = 0) into ``out_dir``; returns the paths."""
    import itk

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = volume.shape[0]
    origin = -0.5 * (n - 1) * spacing_mm
    img = itk.image_from_array(np.ascontiguousarray(volume, dtype=np.float32))
    img.SetSpacing([float(spacing_mm)] * 3)
    img.SetOrigin([origin] * 3)
    path = out / "volume.mha"
    itk.imwrite(img, str(path), compression=True)
    return [path] + write_slices(out, volume, spacing_mm, title)


def write_slices(out_dir: Path, volume: np.ndarray, spacing_mm: float, title: str = "") -> list[Path]:
    """PNGs of the three central planes of a ``[z, y, x]`` volume (sample frame, mm axes,
    one grey scale for all three: the volume's 0.5 to 99.95 percentiles)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nz, ny, nx = volume.shape
    half = lambda m: 0.5 * m * spacing_mm  # noqa: E731
    lo, hi = (float(v) for v in np.percentile(volume, [0.5, 99.95]))
    hi = hi if hi > lo else lo + 1e-6
    pos = lambda m: (m // 2 - 0.5 * (m - 1)) * spacing_mm  # noqa: E731  coordinate of the central index
    planes = (("xy", volume[nz // 2], ("x", nx), ("y", ny), f"z = {pos(nz):+.2f} mm"),
              ("xz", volume[:, ny // 2, :], ("x", nx), ("z", nz), f"y = {pos(ny):+.2f} mm"),
              ("yz", volume[:, :, nx // 2], ("y", ny), ("z", nz), f"x = {pos(nx):+.2f} mm"))
    paths = []
    for name, plane, (h, nh), (v, nv), where in planes:
        fig, ax = plt.subplots(figsize=(5.2, 4.4), dpi=110)
        im = ax.imshow(plane, cmap="gray", vmin=lo, vmax=hi, origin="lower", interpolation="nearest",
                       extent=(-half(nh), half(nh), -half(nv), half(nv)))
        ax.set_xlabel(f"{h} (mm)")
        ax.set_ylabel(f"{v} (mm)")
        ax.set_title(f"{name} plane at {where}" + (f"\n{title}" if title else ""), fontsize=9)
        fig.colorbar(im, ax=ax, label="attenuation (1/mm)")
        fig.tight_layout()
        path = Path(out_dir) / f"slice_{name}.png"
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


def read_volume(path: "str | Path") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(volume [z, y, x], spacing (x, y, z) mm, origin (x, y, z) mm) of a ``volume.mha``."""
    import itk

    img = itk.imread(str(path))
    return (itk.array_from_image(img), np.array(img.GetSpacing(), dtype=float),
            np.array(img.GetOrigin(), dtype=float))
