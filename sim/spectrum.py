"""A polychromatic X-ray source for the simulated detector: beam hardening.

The paper's scans ran a tungsten tube at 45 kV. Low energies are absorbed first, so the
mean energy of the beam rises with the material it has crossed. A monochromatic projector
(``sim.xray.MU_PER_M``, one effective energy) has none of that; the PVC absorber plate of
the sample was chosen to cause it.

* The spectrum is SpekPy's (``spekpy.Spek``: tungsten anode, ``kvp``, anode angle, the
  inherent filtration of a 1 mm beryllium window plus ``filter_al_mm`` of aluminium), in
  bins of ``bin_kev``.
* The attenuation of every phantom material at every bin energy is xraydb's
  (``xraydb.material_mu``: Elam/XCOM photo-absorption plus coherent and incoherent
  scattering), from the formulas and densities in ``MATERIALS``.
* The detector integrates energy (a scintillator flat panel): a photon of energy E adds
  signal proportional to E. The weights are fluence x E, normalised to 1, so an empty beam
  gives ``photons`` counts as in the monochromatic model and the flat field is unchanged.
  Noise stays Poisson on that signal (the compound-Poisson spread of an integrating detector
  is left out).

Units: keV for energies, 1/m for attenuation, m for path lengths.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Mapping

import numpy as np

#: Phantom materials: (chemical formula of the repeat unit, density g/cm^3).
#: ABS is taken as acrylonitrile + butadiene + styrene in equal moles (C15H17N).
MATERIALS: dict[str, tuple[str, float]] = {
    "aluminium": ("Al", 2.70),
    "pom": ("CH2O", 1.41),
    "pvc": ("C2H3Cl", 1.38),
    "abs": ("C15H17N", 1.05),
    "steel": ("Fe", 7.87),
}


@dataclass(frozen=True)
class Spectrum:
    """Energy bins of the detected signal.

    Attributes:
        energies_kev: (n,) bin centres, keV.
        weights: (n,) fraction of the unattenuated detector signal in each bin (sums to 1).
        mu_per_m: material -> (n,) linear attenuation coefficient at each bin, 1/m.
        kvp: tube voltage, kV.
        filter_al_mm: added aluminium filtration, mm.
    """

    energies_kev: np.ndarray
    weights: np.ndarray
    mu_per_m: Mapping[str, np.ndarray]
    kvp: float
    filter_al_mm: float

    @property
    def mean_energy_kev(self) -> float:
        """Signal-weighted mean energy of the unattenuated beam, keV."""
        return float(np.sum(self.weights * self.energies_kev))

    def effective_mu_per_m(self) -> dict[str, float]:
        """Each material's attenuation at the signal-weighted mean energy (a monochromatic
        stand-in for ground truth), 1/m."""
        e = self.mean_energy_kev
        return {m: float(np.interp(e, self.energies_kev, mu)) for m, mu in self.mu_per_m.items()}

    def transmission(self, path_lengths_by_material: Mapping[str, np.ndarray]) -> np.ndarray:
        """Detected signal fraction sum_k w_k exp(-sum_m mu_m(E_k) L_m) for path lengths (m)."""
        shape = np.shape(next(iter(path_lengths_by_material.values())))
        for m in path_lengths_by_material:
            if m not in self.mu_per_m:
                raise KeyError(f"no attenuation spectrum for material {m!r}; known: {sorted(self.mu_per_m)}")
        hit = np.zeros(shape, dtype=bool)
        for length in path_lengths_by_material.values():
            hit |= np.asarray(length) > 0
        lengths = [(self.mu_per_m[m], np.asarray(length, dtype=float)[hit])
                   for m, length in path_lengths_by_material.items()]
        t = np.zeros(int(hit.sum()))
        for k, w in enumerate(self.weights):  # only the rays that cross something
            expo = np.zeros_like(t)
            for mu, length in lengths:
                expo += mu[k] * length
            t += w * np.exp(-expo)
        out = np.ones(shape)
        out[hit] = t
        return out


@functools.lru_cache(maxsize=8)
def tube_spectrum(kvp: float = 45.0, filter_al_mm: float = 1.0, bin_kev: float = 2.0,
                  anode_angle_deg: float = 12.0) -> Spectrum:
    """The detected spectrum of a tungsten tube at ``kvp`` behind 1 mm Be and
    ``filter_al_mm`` Al, in bins of ``bin_kev`` (keV), with the phantom's attenuations."""
    import spekpy
    import xraydb

    if not 10.0 <= kvp <= 300.0:
        raise ValueError(f"kvp = {kvp}: must be in [10, 300] kV")
    if not 0.0 <= filter_al_mm <= 50.0:
        raise ValueError(f"filter_al_mm = {filter_al_mm}: must be in [0, 50] mm")
    if not 0.1 <= bin_kev <= 20.0:
        raise ValueError(f"bin_kev = {bin_kev}: must be in [0.1, 20] keV")
    s = spekpy.Spek(kvp=float(kvp), th=float(anode_angle_deg), dk=0.5)
    s.filter("Be", 1.0)
    if filter_al_mm > 0:
        s.filter("Al", float(filter_al_mm))
    k, fluence = s.get_spectrum()
    signal = np.asarray(fluence, dtype=float) * np.asarray(k, dtype=float)  # energy-integrating
    edges = np.arange(0.0, float(kvp) + bin_kev, bin_kev)
    idx = np.clip(np.digitize(k, edges) - 1, 0, len(edges) - 2)
    w = np.bincount(idx, weights=signal, minlength=len(edges) - 1)
    e_sum = np.bincount(idx, weights=signal * k, minlength=len(edges) - 1)
    keep = w > 1e-4 * w.sum()  # bins carrying a negligible share add exp() work, not signal
    energies = e_sum[keep] / w[keep]
    weights = w[keep] / w[keep].sum()
    mu = {m: np.array([xraydb.material_mu(f, e * 1e3, density=rho) for e in energies]) * 100.0
          for m, (f, rho) in MATERIALS.items()}
    return Spectrum(energies, weights, mu, float(kvp), float(filter_al_mm))
