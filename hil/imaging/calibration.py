"""Per-image geometric calibration from the holder's helix of aluminium spheres.

The joint sensors do not place the sample accurately enough for reconstruction (Pekel et
al.). Every X-ray image shows the 50 spheres of the holder's helix; from the image and the
pose the sensors report, this module finds where the holder truly was:

1. **Segment** (OpenCV), in the window around the helix projected with the reported pose
   (padded by ``search_margin_px``): attenuation ``log(I0 / I)``; a morphological top-hat with a disc a
   little wider than a projected sphere removes everything broad (the tube, the sample's
   body, the flat-field gain); local maxima of the Gaussian-smoothed top-hat above
   ``min_contrast`` are candidates (two overlapping spheres keep two maxima while their
   centres are about a radius apart); each centre is refined to sub-pixel precision by the
   intensity centroid of the top-hat in a disc around it, iterated.
2. **Reject false positives** (the paper's rule): project the helix with the reported pose;
   a candidate farther than ``match_threshold_px`` from every projected sphere is dropped
   (screw heads, the edges of the sample).
3. **Match**: each remaining candidate to its nearest projected sphere, one candidate per
   sphere (the nearest); spheres projecting closer than ``min_separation_px`` to another
   sphere are left out (overlapping shadows bias the centroids).
4. **Refine** the 6-DoF pose with scipy's Levenberg-Marquardt (``least_squares(method='lm')``)
   on explicit correspondences, with a soft-L1 robust loss applied to the residuals, then
   re-match and refit under shrinking gates (``gates_px``).
5. **Judge**: success needs at least ``min_spheres`` matched spheres, an RMS reprojection
   residual at most ``max_rms_px``, a predicted reprojection error of the sample volume (the
   fit's covariance propagated to the sample's points) at most ``max_predicted_px``, and a
   correction no larger than ``max_correction_m`` / ``max_correction_rad`` (a sanity bound). Poses with the helix edge-on to the beam, where
   the spheres overlap in the image, can fail: the result says so and why.

With ``reject_false_positives = False`` step 2 is skipped and every candidate is matched to
its nearest sphere (the naive pipeline, for comparison: the paper reports 912 instead of 946
calibrated images without the rejection).

Frames and units: lab frame of ``drivers.config`` (m); poses are 4x4 lab-from-cylinder
(``drivers.robot_model.holder_frames(...)['cylinder']``); image coordinates are (col, row) of
the binned image with pixel centres at integers (``drivers.detector.ConeBeamGeometry``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Optional

import cv2
import numpy as np
from scipy.optimize import OptimizeResult, least_squares

from drivers.config import CalibrationConfig, Scenario
from drivers.detector import ConeBeamGeometry
from drivers.robot_model import helix_points


class ImageError(ValueError):
    """An image the calibration cannot use (wrong type, size or content)."""


# ---------------------------------------------------------------------------------------
# small geometry helpers

def rotation_vector_matrix(w: np.ndarray) -> np.ndarray:
    """3x3 rotation of the rotation vector ``w`` (axis times angle, rad)."""
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        return np.eye(3) + k
    a = np.asarray(w) / theta
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(theta) * k + (1 - math.cos(theta)) * (k @ k)


def corrected_pose(reported: np.ndarray, x: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """``reported`` moved by the correction ``x`` = (rotation vector (rad), translation (m)),
    the rotation about the lab point ``pivot`` (m): T = Tr(pivot + t) R Tr(-pivot) reported."""
    r = rotation_vector_matrix(x[:3])
    out = np.array(reported, dtype=float)
    out[:3, :3] = r @ out[:3, :3]
    out[:3, 3] = r @ (out[:3, 3] - pivot) + pivot + x[3:]
    return out


def project(p_matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 2) (col, row) of lab points (N, 3) through a 3x4 projection matrix."""
    h = points @ p_matrix[:, :3].T + p_matrix[:, 3]
    return h[:, :2] / h[:, 2:3]


def to_lab(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, 3) of the pose's local frame in the lab."""
    return points @ pose[:3, :3].T + pose[:3, 3]


# ---------------------------------------------------------------------------------------
# results

@dataclass(frozen=True)
class Candidates:
    """Segmented circle candidates of one image: ``centres`` (N, 2) (col, row), sub-pixel;
    ``peaks`` (N,) top-hat attenuation at the maxima (contrast)."""

    centres: np.ndarray
    peaks: np.ndarray


@dataclass(frozen=True)
class CalibrationResult:
    """The calibration of one image.

    Attributes:
        ok: the success criterion held.
        reason: why not (empty when ok).
        pose: calibrated 4x4 lab-from-cylinder (the reported pose where the fit did not run).
        reported_pose: what the sensors reported (4x4).
        detected: circle candidates segmented.
        rejected: candidates dropped as false positives (farther than the gate from every
            projected sphere with the reported pose).
        matched: spheres used in the final fit.
        rms_px: RMS reprojection residual of the final fit over the matched spheres
            (binned px; nan without a fit).
        predicted_px: the fit's own estimate of its error where it matters: the largest
            standard deviation (px) of the reprojection of the sample-volume points, from
            the fit's covariance (residual variance x (J^T J)^-1); nan without a fit.
        times_ms: wall time of "segment", "match" and "optimise", ms.
        matches: (M, 2) int pairs (candidate index, sphere index) of the final fit.
        centres: (N, 2) the candidates' sub-pixel centres (col, row).
    """

    ok: bool
    reason: str
    pose: np.ndarray
    reported_pose: np.ndarray
    detected: int
    rejected: int
    matched: int
    rms_px: float
    predicted_px: float = float("nan")
    times_ms: dict = field(default_factory=dict)
    matches: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), int))
    centres: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))


# ---------------------------------------------------------------------------------------
# the calibrator

class HelixCalibrator:
    """Calibrates images of one detector geometry and one holder.

    Args:
        geometry: the detector's static cone-beam geometry (``Detector.geometry``).
        helix_m: (n, 3) sphere centres in the cylinder frame, m.
        sphere_radius_m: radius of the spheres, m.
        settings: the ``calibration`` config section.
        volume_points_m: (k, 3) points of the sample volume (cylinder frame, m) at which the
            fit's predicted error is evaluated (default: the cylinder frame's origin).
    """

    def __init__(self, geometry: ConeBeamGeometry, helix_m: np.ndarray, sphere_radius_m: float,
                 settings: CalibrationConfig, volume_points_m: Optional[np.ndarray] = None):
        self.geometry = geometry
        self.volume = (np.zeros((1, 3)) if volume_points_m is None
                       else np.asarray(volume_points_m, dtype=float).reshape(-1, 3))
        self.p = np.asarray(geometry.projection_matrix(), dtype=float)
        self.helix = np.asarray(helix_m, dtype=float)
        self.settings = settings
        self.shape = (int(geometry.rows), int(geometry.cols))
        # projected sphere radius at the isocentre, px
        src = np.asarray(geometry.source_m, float)
        det = np.asarray(geometry.detector_centre_m, float)
        pitch = float(np.linalg.norm(geometry.u_m))
        mag = np.linalg.norm(det - src) / np.linalg.norm(src)
        self.radius_px = sphere_radius_m * mag / pitch
        k = 2 * int(math.ceil(2.0 * self.radius_px)) + 1  # disc wider than a sphere's shadow
        self._tophat_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
        self._sigma = max(0.5, 0.5 * float(self.radius_px))
        self._centroid_r = self.radius_px + 1.0
        self._helix_centre_local = self.helix.mean(axis=0)

    @classmethod
    def from_scenario(cls, scenario: Scenario, geometry: ConeBeamGeometry) -> "HelixCalibrator":
        return cls(geometry, helix_points(scenario.holder), scenario.holder.sphere_diameter_m / 2,
                   scenario.calibration, sample_volume_points(scenario))

    # -------------------------------------------------------------- input checks
    def check_image(self, image: np.ndarray) -> np.ndarray:
        """The image as a 2-D uint16 array of the geometry's size, or ImageError naming what
        is wrong."""
        if not isinstance(image, np.ndarray):
            raise ImageError(f"image: expected a numpy array of uint16 detector counts, got {type(image).__name__}")
        if image.dtype != np.uint16:
            raise ImageError(f"image: dtype {image.dtype}, expected uint16 detector counts")
        if image.shape != self.shape:
            raise ImageError(f"image: shape {image.shape}, expected {self.shape} (rows, cols) of the detector "
                             f"geometry")
        if not image.any():
            raise ImageError("image: all pixels are zero (no beam, or the detector returned an empty frame)")
        return image

    # -------------------------------------------------------------- segmentation
    def segment(self, image: np.ndarray, roi: Optional[tuple[slice, slice]] = None) -> Candidates:
        """Circle candidates of a uint16 image (see the module docstring, step 1), searched in
        the window ``roi`` = (row slice, col slice) (default: the whole image)."""
        img = self.check_image(image)
        i0 = float(np.percentile(img[::4, ::4], 99.5))
        if i0 <= 1.0:
            raise ImageError(f"image: no unattenuated area (99.5th percentile {i0:.0f} counts)")
        rs, cs = roi if roi is not None else (slice(0, self.shape[0]), slice(0, self.shape[1]))
        sub = img[rs, cs].astype(np.float32)
        att = np.float32(math.log(i0)) - np.log(np.maximum(sub, np.float32(1.0)))
        top = cv2.morphologyEx(att, cv2.MORPH_TOPHAT, self._tophat_kernel)
        smooth = cv2.GaussianBlur(top, (0, 0), self._sigma)
        peak_r = max(1, int(round(0.8 * self.radius_px)))
        dil = cv2.dilate(smooth, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * peak_r + 1, 2 * peak_r + 1)))
        s = self.settings
        mask = (smooth >= dil) & (smooth >= s.min_contrast * self._smoothed_peak_fraction())
        rows, cols = np.nonzero(mask)
        if len(rows) > s.max_candidates:
            order = np.argsort(-smooth[rows, cols])[: s.max_candidates]
            rows, cols = rows[order], cols[order]
        centres = self._refine(top, np.stack([cols, rows], axis=1).astype(float))
        centres += np.array([cs.start, rs.start], dtype=float)
        return Candidates(centres, top[rows, cols].astype(float))

    def search_window(self, expected: np.ndarray) -> tuple[slice, slice]:
        """(row slice, col slice) around the projected spheres ``expected`` (col, row), padded
        by ``search_margin_px`` plus a sphere's radius: only there can a calibration sphere be."""
        pad = self.settings.search_margin_px + 2 * self.radius_px
        finite = expected[np.all(np.isfinite(expected), axis=1)]
        if len(finite) == 0:
            return slice(0, self.shape[0]), slice(0, self.shape[1])
        c0 = int(np.clip(np.floor(finite[:, 0].min() - pad), 0, self.shape[1]))
        c1 = int(np.clip(np.ceil(finite[:, 0].max() + pad) + 1, 0, self.shape[1]))
        r0 = int(np.clip(np.floor(finite[:, 1].min() - pad), 0, self.shape[0]))
        r1 = int(np.clip(np.ceil(finite[:, 1].max() + pad) + 1, 0, self.shape[0]))
        if c1 - c0 < 8 or r1 - r0 < 8:  # the helix projects off the detector
            return slice(0, self.shape[0]), slice(0, self.shape[1])
        return slice(r0, r1), slice(c0, c1)

    def _smoothed_peak_fraction(self) -> float:
        """How much of a sphere's peak contrast survives the Gaussian smoothing (so that
        ``min_contrast`` is in top-hat attenuation units, not smoothed ones)."""
        if not hasattr(self, "_peak_frac"):
            n = 4 * int(math.ceil(self.radius_px)) + 9
            y, x = np.mgrid[0:n, 0:n] - n // 2
            rr = self.radius_px
            disc = np.sqrt(np.maximum(rr * rr - (x * x + y * y), 0.0)) / rr
            self._peak_frac = float(cv2.GaussianBlur(disc.astype(np.float32), (0, 0), self._sigma)[n // 2, n // 2])
        return self._peak_frac

    def _refine(self, top: np.ndarray, centres: np.ndarray, iterations: int = 3) -> np.ndarray:
        """Sub-pixel centres: the top-hat's intensity centroid in a disc of radius
        ``radius_px + 1`` around each centre, re-centred ``iterations`` times."""
        if len(centres) == 0:
            return centres
        r = self._centroid_r
        h = int(math.ceil(r)) + 1
        off = np.arange(-h, h + 1, dtype=float)
        rows_img, cols_img = top.shape
        out = centres.copy()
        for _ in range(iterations):
            base = np.rint(out).astype(int)
            cx = base[:, 0:1, None] + off[None, None, :].astype(int)  # (N, 1, W)
            cy = base[:, 1:2, None] + off[None, :, None].astype(int)  # (N, W, 1)
            cxc = np.clip(cx, 0, cols_img - 1)
            cyc = np.clip(cy, 0, rows_img - 1)
            vals = top[cyc, cxc].astype(float)  # (N, W, W)
            dx = cx - out[:, 0:1, None]
            dy = cy - out[:, 1:2, None]
            w = np.where(dx * dx + dy * dy <= r * r, np.maximum(vals, 0.0), 0.0)
            total = w.sum(axis=(1, 2))
            ok = total > 0
            mx = (w * cx).sum(axis=(1, 2))
            my = (w * cy).sum(axis=(1, 2))
            out[ok, 0] = mx[ok] / total[ok]
            out[ok, 1] = my[ok] / total[ok]
        return out

    # -------------------------------------------------------------- matching and fitting
    def expected(self, pose: np.ndarray) -> np.ndarray:
        """(n, 2) projected sphere centres (col, row) with the holder at ``pose``."""
        return project(self.p, to_lab(pose, self.helix))

    @staticmethod
    def match(centres: np.ndarray, expected: np.ndarray, gate_px: Optional[float]) -> np.ndarray:
        """(M, 2) pairs (candidate, sphere): each candidate to its nearest expected sphere if
        nearer than ``gate_px`` (None: no gate), then one candidate per sphere, the nearest."""
        if len(centres) == 0:
            return np.zeros((0, 2), int)
        d = np.linalg.norm(centres[:, None, :] - expected[None, :, :], axis=2)
        nearest = np.argmin(d, axis=1)
        dist = d[np.arange(len(centres)), nearest]
        keep = np.ones(len(centres), bool) if gate_px is None else dist <= gate_px
        best: dict[int, int] = {}
        for c in np.nonzero(keep)[0]:
            s = int(nearest[c])
            if s not in best or dist[c] < dist[best[s]]:
                best[s] = int(c)
        return np.array(sorted((c, s) for s, c in best.items()), dtype=int).reshape(-1, 2)

    def _fit(self, reported: np.ndarray, x0: np.ndarray, pivot: np.ndarray, obs: np.ndarray,
             pts: np.ndarray) -> OptimizeResult:
        """LM fit of the correction x (6,) so that the spheres ``pts`` (cylinder frame) project
        onto ``obs`` (col, row), with soft-L1 applied to each point's residual norm."""
        scale = float(self.settings.robust_scale_px)
        r0 = reported[:3, :3]
        t0 = reported[:3, 3]
        p33, p3 = self.p[:, :3], self.p[:, 3]
        local = pts

        def residuals(x: np.ndarray) -> np.ndarray:
            r = rotation_vector_matrix(x[:3])
            lab = (local @ r0.T + t0 - pivot) @ r.T + pivot + x[3:]
            h = lab @ p33.T + p3
            e = h[:, :2] / h[:, 2:3] - obs
            n2 = np.einsum("ij,ij->i", e, e)
            # soft-L1: cost rho(n^2) = 2 s^2 (sqrt(1 + n^2 / s^2) - 1); residual e * sqrt(rho) / n
            rho = 2.0 * scale * scale * (np.sqrt(1.0 + n2 / (scale * scale)) - 1.0)
            f = np.sqrt(np.where(n2 > 1e-24, rho / np.maximum(n2, 1e-24), 1.0))
            return (e * f[:, None]).ravel()

        return least_squares(residuals, x0, method="lm", x_scale=np.array([1e-3] * 3 + [1e-3] * 3))

    def _predicted_error(self, reported: np.ndarray, x: np.ndarray, pivot: np.ndarray, jac: np.ndarray,
                         rms: float, matched: int) -> float:
        """The largest standard deviation (px) of the sample-volume points' reprojection
        under the fit's covariance s^2 (J^T J)^-1, s^2 the residual variance per coordinate
        with 6 degrees of freedom removed."""
        dof = 2 * matched - 6
        if dof <= 0 or not np.isfinite(rms):
            return float("inf")
        s2 = rms * rms * (2 * matched) / (2 * dof)  # per coordinate
        try:
            cov = s2 * np.linalg.inv(jac.T @ jac)
        except np.linalg.LinAlgError:
            return float("inf")

        def proj(xx: np.ndarray) -> np.ndarray:
            return project(self.p, to_lab(corrected_pose(reported, xx, pivot), self.volume)).ravel()

        h = 1e-7
        base = proj(x)
        g = np.stack([(proj(x + h * e) - base) / h for e in np.eye(6)], axis=1)  # (2k, 6)
        var = np.einsum("ij,jk,ik->i", g, cov, g).reshape(-1, 2).sum(axis=1)
        return float(np.sqrt(np.max(var)))

    def _separated(self, pairs: np.ndarray, expected: np.ndarray) -> np.ndarray:
        """The pairs whose sphere projects at least ``min_separation_px`` from every other
        sphere: where shadows overlap, a centroid is pulled towards the neighbour (the
        edge-on views of the paper), so such spheres are not used."""
        if len(pairs) == 0:
            return pairs
        d = np.linalg.norm(expected[:, None, :] - expected[None, :, :], axis=2)
        np.fill_diagonal(d, np.inf)
        alone = d.min(axis=1) >= self.settings.min_separation_px
        return pairs[alone[pairs[:, 1]]]

    def _too_few(self, matched: int, expected: np.ndarray) -> str:
        """The reason for a failure with fewer than ``min_spheres`` matches."""
        r = self.radius_px
        inside = int(np.sum((expected[:, 0] >= r) & (expected[:, 0] <= self.shape[1] - 1 - r)
                            & (expected[:, 1] >= r) & (expected[:, 1] <= self.shape[0] - 1 - r)))
        why = ("the helix projects off the detector with the reported pose ("
               f"{inside} of {len(expected)} spheres inside)" if inside < self.settings.min_spheres else
               "spheres overlapping (helix edge-on to the beam) or hidden")
        return f"{matched} spheres matched, fewer than calibration.min_spheres = {self.settings.min_spheres}: {why}"

    def calibrate(self, image: np.ndarray, reported_pose: np.ndarray) -> CalibrationResult:
        """Calibrate one image taken with the sensors reporting ``reported_pose`` (4x4
        lab-from-cylinder). Raises ImageError for an unusable image (wrong dtype, size, all
        zeros); returns a result with ``ok = False`` and a reason when the helix cannot be
        fitted reliably."""
        reported = np.asarray(reported_pose, dtype=float)
        if reported.shape != (4, 4) or not np.all(np.isfinite(reported)):
            raise ImageError(f"reported_pose: expected a finite 4x4 transform, got shape {reported.shape}")
        s = self.settings
        t0 = time.perf_counter()
        expected0 = self.expected(reported)
        cand = self.segment(image, self.search_window(expected0))
        t1 = time.perf_counter()
        centres = cand.centres
        if s.reject_false_positives:
            first = self._separated(self.match(centres, expected0, s.match_threshold_px), expected0)
            d = np.linalg.norm(centres[:, None, :] - expected0[None, :, :], axis=2) if len(centres) else None
            rejected = int(np.sum(d.min(axis=1) > s.match_threshold_px)) if d is not None else 0
        else:
            first = self._separated(self.match(centres, expected0, None), expected0)
            rejected = 0
        t2 = time.perf_counter()
        pivot = to_lab(reported, self._helix_centre_local[None])[0]
        x = np.zeros(6)
        pairs = first
        times = {"segment": (t1 - t0) * 1e3, "match": (t2 - t1) * 1e3}
        if len(pairs) < max(s.min_spheres, 4):
            times["optimise"] = 0.0
            return CalibrationResult(False, self._too_few(len(pairs), expected0), reported, reported,
                                     len(centres), rejected, len(pairs), float("nan"), float("nan"), times, pairs,
                                     centres)
        sol = self._fit(reported, x, pivot, centres[pairs[:, 0]], self.helix[pairs[:, 1]])
        x = sol.x
        for gate in s.gates_px:  # re-match with the refined pose under shrinking gates, refit
            now = self.expected(corrected_pose(reported, x, pivot))
            pairs = self._separated(self.match(centres, now, gate if s.reject_false_positives else None), now)
            if len(pairs) < 4:
                break
            sol = self._fit(reported, x, pivot, centres[pairs[:, 0]], self.helix[pairs[:, 1]])
            x = sol.x
        t3 = time.perf_counter()
        times["optimise"] = (t3 - t2) * 1e3
        pose = corrected_pose(reported, x, pivot)
        if len(pairs):
            e = self.expected(pose)[pairs[:, 1]] - centres[pairs[:, 0]]
            rms = float(np.sqrt(np.mean(np.sum(e * e, axis=1))))
        else:
            rms = float("nan")
        predicted = self._predicted_error(reported, x, pivot, sol.jac, rms, len(pairs))
        shift = float(np.linalg.norm(pose[:3, 3] - reported[:3, 3]))
        angle = float(np.linalg.norm(x[:3]))
        reason = ""
        if len(pairs) < s.min_spheres:
            reason = self._too_few(len(pairs), expected0)
        elif not rms <= s.max_rms_px:
            reason = f"RMS residual {rms:.3f} px above calibration.max_rms_px = {s.max_rms_px}"
        elif not predicted <= s.max_predicted_px:
            reason = (f"predicted reprojection error {predicted:.3f} px above calibration.max_predicted_px = "
                      f"{s.max_predicted_px} (spheres too few, too noisy or badly spread)")
        elif shift > s.max_correction_m or angle > s.max_correction_rad:
            reason = (f"correction {shift * 1e3:.2f} mm / {math.degrees(angle):.3f} deg beyond "
                      f"calibration.max_correction_m / max_correction_rad")
        return CalibrationResult(not reason, reason, pose, reported, len(centres), rejected, len(pairs), rms,
                                 predicted, times, pairs, centres)


def failure_kind(reason: str) -> str:
    """A failure reason without its numbers, to count failures by kind."""
    if "min_spheres" in reason:
        return reason.split(": ", 1)[-1].split(" (")[0]
    for key, text in (("max_rms_px", "RMS residual above calibration.max_rms_px"),
                      ("max_predicted_px", "predicted reprojection error above calibration.max_predicted_px"),
                      ("max_correction", "correction beyond calibration.max_correction_m / max_correction_rad")):
        if key in reason:
            return text
    return reason.split(":")[0] if reason.startswith(("bad image", "calibration worker")) else reason


# ---------------------------------------------------------------------------------------
# evaluation against a known truth (simulation, tests, benchmarks)

def pose_error(estimate: np.ndarray, truth: np.ndarray, source_m: np.ndarray, point_local: np.ndarray) -> dict:
    """The error of an estimated pose at ``point_local`` (cylinder frame, m, e.g. the helix
    centre), split into the part across the beam and the part along the beam (the ray from
    the source through the true point), and the rotation angle.

    Returns: {"across_m", "along_m" (signed), "rotation_rad"}.
    """
    p_est = to_lab(estimate, point_local[None])[0]
    p_true = to_lab(truth, point_local[None])[0]
    beam = p_true - np.asarray(source_m, float)
    beam /= np.linalg.norm(beam)
    d = p_est - p_true
    along = float(d @ beam)
    across = float(np.linalg.norm(d - along * beam))
    r = estimate[:3, :3] @ truth[:3, :3].T
    angle = math.acos(float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)))
    return {"across_m": across, "along_m": along, "rotation_rad": angle}


def reprojection_error_px(p_matrix: np.ndarray, estimate: np.ndarray, truth: np.ndarray,
                          points_local: np.ndarray) -> np.ndarray:
    """(N,) distances (px) between where the estimated and the true pose project the points
    ``points_local`` (cylinder frame, m)."""
    a = project(p_matrix, to_lab(estimate, points_local))
    b = project(p_matrix, to_lab(truth, points_local))
    return np.linalg.norm(a - b, axis=1)


def sample_volume_points(scenario: Scenario, per_axis: int = 3) -> np.ndarray:
    """(per_axis^3, 3) grid points filling the sample's box in the cylinder frame, m."""
    sx, sy, sz = (float(v) for v in scenario.sample.size_m)
    z0 = scenario.sample.plate_height_m
    axes = [np.linspace(-sx / 2, sx / 2, per_axis), np.linspace(-sy / 2, sy / 2, per_axis),
            np.linspace(z0, z0 + sz, per_axis)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    return g.reshape(-1, 3)
