"""A simulated flat-panel detector: exact cone-beam path lengths through the phantom of
``sim.phantom`` placed with the TRUE holder pose, Beer-Lambert, a flat-field gain map and
Poisson noise (``sim.xray``). Monochromatic: no beam hardening, scatter or blur.
"""

from __future__ import annotations

from typing import Callable, Mapping, Optional, Sequence

import numpy as np

from drivers.config import DetectorConfig, LabConfig, Payload
from drivers.detector import Detector, Exposure
from sim import phantom
from sim.spectrum import Spectrum, tube_spectrum
from sim.xray import (ConeBeamGeometry, beer_lambert, box_path_length, counts_to_image, cylinder_path_length,
                      pixel_window, sphere_chords_window)


def gain_map(rows: int, cols: int, seed: int, amplitude: float = 0.02, terms: int = 6) -> np.ndarray:
    """A smooth seeded flat-field gain map with values in [1 - amplitude, 1 + amplitude]
    (the extremes are reached): a sum of a few low-frequency (<= 3 cycles per image)
    cosines with random directions and phases, scaled to the amplitude."""
    rng = np.random.default_rng([int(seed), 0x6A1])
    y, x = np.mgrid[0:rows, 0:cols].astype(float)
    x /= max(cols, 1)
    y /= max(rows, 1)
    f = np.zeros((rows, cols))
    for _ in range(terms):
        kx, ky = rng.uniform(-3.0, 3.0, size=2)
        f += rng.uniform(0.5, 1.0) * np.cos(2 * np.pi * (kx * x + ky * y) + rng.uniform(0, 2 * np.pi))
    f -= f.mean()
    peak = np.max(np.abs(f))
    return 1.0 + (amplitude * f / peak if peak > 0 else f)


def _crop(geometry: ConeBeamGeometry, rs: slice, cs: slice) -> ConeBeamGeometry:
    first = geometry.first_pixel_m + cs.start * geometry.u_m + rs.start * geometry.v_m
    cols, rows = cs.stop - cs.start, rs.stop - rs.start
    centre = first + 0.5 * (cols - 1) * geometry.u_m + 0.5 * (rows - 1) * geometry.v_m
    return ConeBeamGeometry(geometry.source_m, centre, geometry.u_m, geometry.v_m, cols, rows)


def solid_path_window(geometry: ConeBeamGeometry, solid: phantom.Solid):
    """(row slice, col slice, path lengths (m, unsigned)) of one solid given in the LAB frame,
    over the window of pixels its bounding box projects to; None if it misses the detector."""
    q = solid.params
    if solid.kind == "sphere":
        return sphere_chords_window(geometry, q["centre"], float(q["radius"]))
    win = pixel_window(geometry, solid.bounding_points())
    if win is None:
        return None
    rs, cs = win
    sub = _crop(geometry, rs, cs)
    if solid.kind == "cylinder":
        return rs, cs, cylinder_path_length(sub, q["base"], q["axis"], float(q["radius"]), float(q["height"]))
    return rs, cs, box_path_length(sub, q["centre"], q["rotation"], q["half_extents"])


def solid_path_length(geometry: ConeBeamGeometry, solid: phantom.Solid) -> np.ndarray:
    """(rows, cols) path length (m, unsigned) through one solid given in the LAB frame."""
    out = np.zeros((geometry.rows, geometry.cols))
    hit = solid_path_window(geometry, solid)
    if hit is not None:
        rs, cs, values = hit
        out[rs, cs] = values
    return out


def path_lengths(geometry: ConeBeamGeometry, solids_lab: Sequence[phantom.Solid]) -> dict[str, np.ndarray]:
    """Signed sums of the path lengths per material (m), clipped at 0 against round-off."""
    by: dict[str, np.ndarray] = {}
    for s in solids_lab:
        acc = by.setdefault(s.material, np.zeros((geometry.rows, geometry.cols)))
        hit = solid_path_window(geometry, s)
        if hit is not None:
            rs, cs, values = hit
            acc[rs, cs] += s.sign * values
    for acc in by.values():
        np.maximum(acc, 0.0, out=acc)
    return by


def detector_spectrum(d: DetectorConfig) -> Optional[Spectrum]:
    """The source spectrum of the ``[detector]`` section (None: monochromatic)."""
    if d.spectrum == "mono":
        return None
    return tube_spectrum(d.kvp, d.filter_al_mm, d.energy_bin_kev)


def attenuation_coefficients(d: DetectorConfig) -> dict[str, float]:
    """Ground-truth attenuation per material (1/m): monochromatic, the detector's own
    (``phantom.MU_PER_M``); polychromatic, each material's at the spectrum's signal-weighted
    mean energy (the beam before it hardens)."""
    spec = detector_spectrum(d)
    return dict(phantom.MU_PER_M) if spec is None else spec.effective_mu_per_m()


#: Second seed word of the flat fields' noise (``default_rng([seed, FLAT_STREAM, index])``).
FLAT_STREAM = 0xF1A7


class SimDetector(Detector):
    """The simulated detector.

    Args:
        lab: the ``[lab]`` section (source, detector and their distances).
        payload: the holder and sample (the phantom).
        true_pose_source: called at each exposure; returns the TRUE 4x4 lab-from-cylinder
            pose of the holder (the caller, e.g. the sim arm, knows it; it differs from the
            reported pose by joint offsets, compliance, ...).
        binning: n x n binning of the 2880 x 2880 panel (default 4: the lab's 720 x 720).
        photons: expected unattenuated counts per binned pixel at gain 1.
        gain_amplitude: flat-field gain map range 1 +- this (smooth, seeded).
        seed: seed of the gain map and of the noise (the scenario's seed). The noise of
            exposure ``index`` is drawn from ``default_rng([seed, index])``, that of flat field
            ``index`` from ``default_rng([seed, FLAT_STREAM, index])``: reproducible.
        noise: False gives noise-free images (expected counts rounded).
        solids: phantom solids in the cylinder frame (default ``phantom.solids``).
        mu_per_m: attenuation coefficients (default ``phantom.MU_PER_M``), monochromatic.
        spectrum: a polychromatic source (``sim.spectrum.tube_spectrum``): every image is then
            the sum over its energy bins (beam hardening), and ``mu_per_m`` is not used.

    ``Exposure.metadata`` holds, SIMULATION ONLY (a real detector has none of these):
    ``true_pose`` (4x4 lab-from-cylinder used for the image), ``photons``, ``seed``,
    ``noise``.
    """

    def __init__(self, lab: LabConfig, payload: Payload, true_pose_source: Callable[[], np.ndarray], binning: int = 4,
                 photons: float = 20000.0, gain_amplitude: float = 0.02, seed: int = 0,
                 noise: bool = True, solids: Optional[Sequence[phantom.Solid]] = None,
                 mu_per_m: Optional[Mapping[str, float]] = None, spectrum: Optional[Spectrum] = None):
        if not photons > 0:
            raise ValueError(f"photons must be > 0, got {photons}")
        self._geometry = ConeBeamGeometry.from_lab(lab, binning)
        self.binning = int(binning)
        self.photons = float(photons)
        self.seed = int(seed)
        self.noise = bool(noise)
        self.true_pose_source = true_pose_source
        self.solids = list(phantom.solids(payload.holder, payload.sample) if solids is None else solids)
        self.mu_per_m = dict(phantom.MU_PER_M if mu_per_m is None else mu_per_m)
        self.spectrum = spectrum
        missing = {s.material for s in self.solids} - set(self.mu_per_m if spectrum is None else spectrum.mu_per_m)
        if missing:
            raise KeyError(f"no attenuation coefficient for {sorted(missing)}")
        self.gain = gain_map(self._geometry.rows, self._geometry.cols, self.seed, gain_amplitude)
        self._index = 0
        self._closed = False

    @property
    def geometry(self) -> ConeBeamGeometry:
        return self._geometry

    def render(self, true_pose: np.ndarray, index: int = 0) -> np.ndarray:
        """The uint16 image of the phantom at ``true_pose`` with the noise of ``index``."""
        pose = np.asarray(true_pose, dtype=float)
        if pose.shape != (4, 4):
            raise ValueError(f"true pose must be 4x4, got shape {pose.shape}")
        lengths = path_lengths(self._geometry, [s.transformed(pose) for s in self.solids])
        if not lengths:
            lengths = {"pom": np.zeros((self._geometry.rows, self._geometry.cols))}
        rng = np.random.default_rng([self.seed, int(index)]) if self.noise else None
        if self.spectrum is not None:
            return counts_to_image(self.photons * self.gain * self.spectrum.transmission(lengths), rng)
        return beer_lambert(lengths, self.mu_per_m, self.photons, self.gain, rng)

    def render_flat(self, index: int = 0) -> np.ndarray:
        """The uint16 flat-field image (nothing in the beam: photons x gain map) with the noise
        of flat ``index``, drawn from ``default_rng([seed, FLAT_STREAM, index])``: a stream of its
        own, so flats never repeat an exposure's noise."""
        empty = {"pom": np.zeros((self._geometry.rows, self._geometry.cols))}
        rng = np.random.default_rng([self.seed, FLAT_STREAM, int(index)]) if self.noise else None
        return beer_lambert(empty, self.mu_per_m, self.photons, self.gain, rng)

    def expose(self, time_s: float, reported_pose: np.ndarray, exposure_s: float,
               index: Optional[int] = None) -> Exposure:
        if self._closed:
            raise RuntimeError("SimDetector is closed")
        true_pose = np.array(self.true_pose_source(), dtype=float)
        index = self._index if index is None else int(index)
        image = self.render(true_pose, index)
        self._index = index + 1
        return Exposure(image=image, time_s=float(time_s), binning=self.binning, exposure_s=float(exposure_s),
                        reported_pose=np.array(reported_pose, dtype=float), index=index,
                        metadata={"true_pose": true_pose, "photons": self.photons, "seed": self.seed,
                                  "noise": self.noise})

    def expose_flat(self, time_s: float, exposure_s: float, index: int = 0) -> Exposure:
        """A flat field: the same gain map and photons, no object, Poisson noise seeded by
        (seed, FLAT_STREAM, index); see ``render_flat``. Does not advance the exposure index."""
        if self._closed:
            raise RuntimeError("SimDetector is closed")
        return Exposure(image=self.render_flat(index), time_s=float(time_s), binning=self.binning,
                        exposure_s=float(exposure_s), reported_pose=np.full((4, 4), np.nan), index=int(index),
                        metadata={"flat": True, "photons": self.photons, "seed": self.seed, "noise": self.noise})

    def close(self) -> None:
        self._closed = True
