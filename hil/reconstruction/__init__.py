"""Reconstruct a run's acquisition with RTK (itk-rtk): FDK for circular runs, conjugate
gradient (Tikhonov-regularised weighted least squares) for any trajectory.

Input: a run directory written by ``hil run`` (``hil.reporting.results`` for the files): the usable
views (``geometry/usable.txt``: way-point exposures, not homing, whose calibration
succeeded), their TIFFs (``projections/exp_NNNNN.tif``, raw uint16 counts), the flat fields
(``projections/flat_NNN.tif``), the detector (``geometry/detector.json``) and the per-view
geometry: ``calibrated`` from ``geometry/rtk_geometry.xml`` (read by RTK's own reader and
checked against ``geometry/projection_matrices.txt``), or ``reported`` from the joint
sensors' poses in ``journal.jsonl`` (the exposure records' ``reported_pose``; uncalibrated,
through the same export functions as the calibrated one).

Frames and units
----------------
The volume is in the SAMPLE frame of ``hil.reporting.results`` (the holder's cylinder frame moved
along its axis to the sample centre; z along the holder axis), millimetres. It is cubic,
``size`` voxels of ``spacing_mm`` along each axis, centred on the origin: voxel (ix, iy, iz)
is centred at ``((ix - (n-1)/2) s, (iy - (n-1)/2) s, (iz - (n-1)/2) s)`` mm, and the numpy
array is indexed ``volume[iz, iy, ix]`` (ITK's order). Values are linear attenuation
coefficients in 1/mm (line integrals are dimensionless, lengths mm).

Counts to line integrals
------------------------
``p = ln(flat) - ln(max(I, 1/2))`` per pixel, ``flat`` the mean of the run's flat fields
(without flats: ``detector.photons`` everywhere, gain 1, and the result says so). Zero
counts are clipped to half a count (about ln(2 flat) at most, no infinities); negative ``p``
from noise in air are kept (clipping them would bias the air). The weights of the weighted
least squares are the transmission ``I / flat`` (the inverse variance of ``p`` under Poisson
noise, up to the flat's counts): photon-starved rays through the steel screws count little.
With ``binning`` n > 1, line integrals and weights are averaged over n x n pixels (and the
detector geometry coarsened to match).

FDK (circular runs)
-------------------
RTK's FDK assumes a circular source orbit about its y axis and filters along detector rows.
A circular run turns the sample about its own z axis, but the planner's free roll about the
beam tilts that axis on the detector (multiples of 30 degrees, changing along the run). So
FDK reconstructs in the frame ``FDK_FRAME`` (sample z -> reconstruction y) and each view's
line integrals are resampled (bilinear, in the detector plane, about the detector centre)
onto a virtual detector with the same plane, centre and pitch whose columns run along the
projected rotation axis: the geometry stays exact, only the pixel grid turns. The volume is
turned back to the sample frame exactly (a permutation of axes). The ramp filter has a Hann
window cut at ``hann_cut`` of Nyquist.

Conjugate gradient (any run)
----------------------------
``rtk.ConjugateGradientConeBeamReconstructionFilter``: minimises
``1/2 ||sqrt(W) (R f - p)||^2 + 1/2 lambda ||f||^2`` with Joseph's forward projector and its
adjoint, ``iterations`` iterations from zero, in the sample frame directly (no resampling).
``lambda = regularisation * views * s^4 / p_iso^2`` (mm^2; s the voxel size, p_iso the
pixel pitch at the isocentre, mm): that scale is about twice the diagonal of ``R^T R``, so
``regularisation`` means the same at any voxel size or view count (0.01, the default, gave
the smallest error of 0, 0.01 and 0.1 on the tests' sphere).

Unlike FDK, CG must explain every ray with the voxels it has: the POM tube (90 mm across)
and the helix outside a sample-sized volume would leak into it as artefacts. So with
``outer_size`` > 0 (and a volume smaller than the holder) a coarse CG pass first covers the
holder's cylinder box (``holder_box_mm``); its voxels outside the volume are forward-projected
(Joseph) into the projections and subtracted, then the fine pass reconstructs the volume.

Output (``reconstruct_run``): ``volume.mha``, three central slices as PNG, ``summary.json``
and the RTK geometry XML used. Errors: ``ReconstructionError``.
"""

from hil.reconstruction.pipeline import (
    Reconstruction,
    Stack,
    even_subset,
    peak_rss_mib,
    prepare,
    reconstruct_cg,
    reconstruct_fdk,
    reconstruct_run,
    resolve_method,
    tikhonov_mm2,
)
from hil.reconstruction.rtk import conjugate_gradient, fdk, forward_project, set_threads
from hil.reconstruction.run import (
    MATRIX_TOL_PX,
    MIN_COUNTS,
    ReconstructionError,
    RunViews,
    auto_binning,
    bin_image,
    binned_geometry,
    flat_field,
    line_integrals,
    load_run,
    load_scenario_of,
    pixel_at_isocentre_mm,
)
from hil.reconstruction.views import (
    FDK_FRAME,
    FDK_MAX_ELEVATION_DEG,
    Grid,
    holder_box_mm,
    resample_to,
    rotate_view,
    to_sample_frame,
    upright_view,
)
from hil.reconstruction.volumes import read_volume, write_slices, write_volume

__all__ = [
    "FDK_FRAME",
    "FDK_MAX_ELEVATION_DEG",
    "Grid",
    "MATRIX_TOL_PX",
    "MIN_COUNTS",
    "Reconstruction",
    "ReconstructionError",
    "RunViews",
    "Stack",
    "auto_binning",
    "bin_image",
    "binned_geometry",
    "conjugate_gradient",
    "even_subset",
    "fdk",
    "flat_field",
    "forward_project",
    "holder_box_mm",
    "line_integrals",
    "load_run",
    "load_scenario_of",
    "peak_rss_mib",
    "pixel_at_isocentre_mm",
    "prepare",
    "read_volume",
    "reconstruct_cg",
    "reconstruct_fdk",
    "reconstruct_run",
    "resample_to",
    "resolve_method",
    "rotate_view",
    "set_threads",
    "tikhonov_mm2",
    "to_sample_frame",
    "upright_view",
    "write_slices",
    "write_volume",
]
