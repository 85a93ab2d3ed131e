"""The calls into RTK (itk-rtk): ITK images of numpy arrays, FDK, conjugate gradient and
Joseph forward projection, each on an RTK geometry XML file."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import numpy as np

from drivers.detector import ConeBeamGeometry
from hil.common.progress import Progress
from hil.imaging.geometry_export import rtk_projection_image_info, rtk_projection_stack
from hil.reconstruction.run import ReconstructionError, read_rtk_xml
from hil.reconstruction.views import Grid

Log = Callable[[str], None]


# RTK

def _itk_image(array: np.ndarray, spacing, origin):
    import itk

    img = itk.image_view_from_array(array)
    img.SetSpacing([float(s) for s in spacing])
    img.SetOrigin([float(o) for o in origin])
    return img


def _projection_image(stack: np.ndarray, view: ConeBeamGeometry):
    """(ITK image, the flipped array it views) of (views, rows, cols) data laid out for RTK."""
    info = rtk_projection_image_info(view)
    arr = rtk_projection_stack(stack.astype(np.float32, copy=False))
    return _itk_image(arr, info["spacing_mm"], info["origin_mm"]), arr


def _volume_source(grid: Grid):
    import itk
    from itk import RTK as rtk

    image_type = itk.Image[itk.F, 3]
    src = rtk.ConstantImageSource[image_type].New()
    src.SetOrigin([float(o) for o in grid.origin_mm])
    src.SetSpacing([grid.spacing_mm] * 3)
    src.SetSize([int(n) for n in grid.size])
    src.SetConstant(0.0)
    return src


def _run_filter(flt, what: str) -> None:
    try:
        flt.Update()
    except RuntimeError as exc:
        lines = [s for s in str(exc).strip().splitlines() if s.strip()]
        raise ReconstructionError(f"RTK's {what} failed: {lines[-1] if lines else exc}", exit_code=1) from None
    except MemoryError:
        raise ReconstructionError(f"RTK's {what} ran out of memory; use a smaller reconstruction.size or a larger "
                                  f"reconstruction.binning", exit_code=1) from None


def set_threads(threads: int) -> int:
    """Set ITK's default thread count (0: every CPU); returns the count set."""
    import itk

    n = int(threads) if threads and threads > 0 else (os.cpu_count() or 1)
    itk.MultiThreaderBase.SetGlobalDefaultNumberOfThreads(n)
    return n


def fdk(projections: np.ndarray, geometry_xml: Path, view: ConeBeamGeometry, grid: Grid, hann_cut: float,
        progress: bool = True) -> np.ndarray:
    """FDK volume ``[z, y, x]`` (1/mm) on ``grid``, in the frame of ``geometry_xml`` (its orbit
    about y).

    Args:
        projections: (views, rows, cols) line integrals, our row order (flipped here).
        geometry_xml: RTK geometry of the views (read by RTK's reader).
        view: any view (pixel pitch and size of the projection images).
        grid: the volume's voxels.
        hann_cut: Hann window cut frequency of the ramp filter, fraction of Nyquist (0: none).
    """
    import itk
    from itk import RTK as rtk

    image_type = itk.Image[itk.F, 3]
    geo = read_rtk_xml(geometry_xml)
    proj, keep = _projection_image(projections, view)
    vol = _volume_source(grid)
    flt = rtk.FDKConeBeamReconstructionFilter[image_type].New()
    flt.SetInput(0, vol.GetOutput())
    flt.SetInput(1, proj)
    flt.SetGeometry(geo)
    flt.GetRampFilter().SetHannCutFrequency(float(hann_cut))
    flt.SetProjectionSubsetSize(min(32, len(projections)))
    with Progress("fdk", 100, progress) as bar:
        def on_progress() -> None:
            step = int(100 * flt.GetProgress()) - bar.done
            if step > 0:
                bar.update(step)

        flt.AddObserver(itk.ProgressEvent(), on_progress)
        _run_filter(flt, "FDK reconstruction")
    out = itk.array_from_image(flt.GetOutput())
    del keep
    return out


def conjugate_gradient(projections: np.ndarray, weights: np.ndarray, geometry_xml: Path, view: ConeBeamGeometry,
                       grid: Grid, iterations: int, tikhonov_mm2: float, progress: bool = True,
                       label: str = "cg") -> np.ndarray:
    """Conjugate-gradient volume ``[z, y, x]`` (1/mm) on ``grid``, frame of ``geometry_xml``.

    Minimises ``1/2 ||sqrt(W) (R f - p)||^2 + 1/2 tikhonov_mm2 ||f||^2`` (RTK's
    ConjugateGradientConeBeamReconstructionFilter, Joseph forward projector and its adjoint,
    ``iterations`` iterations from zero); ``projections`` and ``weights`` (views, rows,
    cols) in our row order. Progress per iteration (ITK IterationEvent).
    """
    import itk
    from itk import RTK as rtk

    image_type = itk.Image[itk.F, 3]
    geo = read_rtk_xml(geometry_xml)
    proj, keep_p = _projection_image(projections, view)
    wimg, keep_w = _projection_image(weights, view)
    vol = _volume_source(grid)
    flt = rtk.ConjugateGradientConeBeamReconstructionFilter[image_type].New()
    flt.SetInputVolume(vol.GetOutput())
    flt.SetInputProjectionStack(proj)
    flt.SetInputWeights(wimg)
    flt.SetGeometry(geo)
    flt.SetNumberOfIterations(int(iterations))
    flt.SetTikhonov(float(tikhonov_mm2))
    flt.SetGamma(0.0)
    flt.SetDisableDisplacedDetectorFilter(True)  # a centred detector: nothing to compensate
    flt.SetForwardProjectionFilter(flt.ForwardProjectionType_FP_JOSEPH)
    flt.SetBackProjectionFilter(flt.BackProjectionType_BP_JOSEPH)  # the adjoint: CG needs R^T W R symmetric
    with Progress(label, int(iterations), progress) as bar:
        flt.AddObserver(itk.IterationEvent(), lambda: bar.update())
        _run_filter(flt, "conjugate-gradient reconstruction")
    out = itk.array_from_image(flt.GetOutput())
    del keep_p, keep_w
    return out


def forward_project(volume: np.ndarray, grid: Grid, geometry_xml: Path, view: ConeBeamGeometry,
                    views: int) -> np.ndarray:
    """(views, rows, cols) line integrals (our row order) of a ``[z, y, x]`` volume (1/mm) on
    ``grid``, by RTK's Joseph forward projector through ``geometry_xml``."""
    import itk
    from itk import RTK as rtk

    image_type = itk.Image[itk.F, 3]
    geo = read_rtk_xml(geometry_xml)
    empty, keep_e = _projection_image(np.zeros((views, view.rows, view.cols), np.float32), view)
    arr = np.ascontiguousarray(volume, dtype=np.float32)
    vol = _itk_image(arr, [grid.spacing_mm] * 3, grid.origin_mm)
    flt = rtk.JosephForwardProjectionImageFilter[image_type, image_type].New()
    flt.SetInput(0, empty)
    flt.SetInput(1, vol)
    flt.SetGeometry(geo)
    _run_filter(flt, "forward projection")
    out = rtk_projection_stack(itk.array_from_image(flt.GetOutput()))  # unflip: our rows
    del keep_e, arr
    return out


