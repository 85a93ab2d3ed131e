"""Issue 7, items 2 and 3: ``hil compare`` (hil.studies.compare) and the polychromatic source
(sim.spectrum): the metrics on known inputs, the fixed profiles against the phantom's ground
truth, beam hardening, and the command end to end on two tiny runs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drivers.config import load_scenario
from drivers.errors import ConfigurationError
from drivers.registry import ground_truth
from hil.studies import compare as cmp
from sim import phantom
from sim.spectrum import tube_spectrum

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = ROOT / "configs" / "default.toml"


def test_the_fixed_profiles_cross_what_they_are_meant_to():
    mu = ground_truth(load_scenario(DEFAULT, ()))
    per_mm = {m: v / 1000.0 for m, v in phantom.MU_PER_M.items()}
    crossed = []
    for p in cmp.PROFILES:
        _, pts = p.points(0.05)
        values = set(np.round(mu(pts), 4))
        crossed.append({m for m, v in per_mm.items() if round(v, 4) in values})
    assert {"pvc", "abs", "steel"} <= crossed[0]
    assert {"pvc", "abs"} <= crossed[1] and "steel" not in crossed[1]
    assert "abs" in crossed[2] and not crossed[2] & {"pvc", "steel"}


def test_ground_truth_volume_centres_and_partial_volumes():
    # a cube of side 2 mm centred on the origin in a 4^3 grid of 1 mm: the 8 central voxels
    def mu(p):
        return np.all(np.abs(p) <= 1.0, axis=1).astype(float)

    t = cmp.truth_volume(mu, 4, 1.0, supersample=2)
    assert t[1:3, 1:3, 1:3].min() == 1.0 and t.sum() == pytest.approx(8.0)
    shifted = cmp.truth_volume(lambda p: mu(p - np.array([0.5, 0.0, 0.0])), 4, 1.0, supersample=2)
    assert shifted.sum() == pytest.approx(8.0) and shifted[1, 1, 1] == pytest.approx(0.5)  # half in x
    assert shifted[1, 1, 3] == pytest.approx(0.5)


def test_edge_sharpness_ranks_a_sharper_step_higher_and_ignores_contrast():
    s = np.linspace(-5, 5, 401)
    truth = (s > 0).astype(float)
    blurred = 0.5 * (1 + np.tanh(s / 1.0))
    sharp = 0.5 * (1 + np.tanh(s / 0.3))
    eb, es = cmp.edge_gradient(s, blurred, truth, 0.5), cmp.edge_gradient(s, sharp, truth, 0.5)
    assert es > 2.5 * eb
    assert cmp.edge_gradient(s, 10 * sharp, 10 * truth, 0.5) == pytest.approx(es)
    assert np.isnan(cmp.edge_gradient(s, sharp, np.zeros_like(s), 0.5))


def test_ground_truth_needs_the_simulated_detector():
    with pytest.raises(ConfigurationError, match="detector.backend = 'none'"):
        ground_truth(load_scenario(DEFAULT, ("detector.backend='none'",)))


def test_beam_hardening_lowers_the_effective_attenuation_with_thickness():
    spec = tube_spectrum(45.0, 1.0, 2.0)
    assert spec.weights.sum() == pytest.approx(1.0) and spec.energies_kev.max() < 45.0
    assert 20.0 < spec.mean_energy_kev < 35.0
    thick = np.array([0.001, 0.004, 0.016])
    eff = -np.log(spec.transmission({"pvc": thick})) / thick
    assert eff[0] > eff[1] > eff[2]  # the beam hardens
    assert np.all(spec.transmission({"pvc": np.zeros(3)}) == 1.0)  # an empty ray: the flat field
    with pytest.raises(KeyError, match="wood"):
        spec.transmission({"wood": thick})
    with pytest.raises(ValueError, match="kvp"):
        tube_spectrum(5.0)


def test_polychromatic_images_differ_from_monochromatic_only_through_the_object():
    from drivers.robot_model import holder_frames
    from sim.sim_detector import SimDetector, detector_spectrum

    imgs = {}
    for spec in ("mono", "poly"):
        sc = load_scenario(DEFAULT, (f"detector.spectrum='{spec}'", "detector.binning=16", "detector.noise=false"))
        fr = holder_frames(sc.holder, sc.sample)
        pose = np.linalg.inv(np.linalg.inv(fr["cylinder"]) @ fr["sample_centre"])
        d = SimDetector(sc.lab, sc.payload, lambda pose=pose: pose, binning=16, noise=False, spectrum=detector_spectrum(sc.detector), seed=sc.seed)
        imgs[spec] = (d.render(pose).astype(float), d.render_flat().astype(float))
    (mono, flat_m), (poly, flat_p) = imgs["mono"], imgs["poly"]
    assert np.array_equal(flat_m, flat_p)
    assert np.array_equal(mono == flat_m, poly == flat_p)  # the same rays cross the phantom
    assert np.abs(mono - poly).max() > 500  # and see different attenuation


@pytest.fixture(scope="module")
def tiny_comparison(tmp_path_factory):
    from hil.cli import main

    tmp = tmp_path_factory.mktemp("compare")
    rc = main(["compare", "--set", "trajectory.circular_count=60", "--set", "trajectory.n_side=2",
               "--set", "detector.binning=8", "--set", "detector.flats=2", "--set", "detector.spectrum='poly'",
               "--set", "faults=[]", "--set", "planning.workers=1", "--set", "calibration.workers=1",
               "--set", f"run.output_dir='{tmp / 'runs'}'", "--set", f"planning.cache_dir='{tmp / 'cache'}'",
               "--set", "reconstruction.size=32", "--set", "reconstruction.spacing_mm=1.6",
               "--set", "reconstruction.iterations=5", "--set", "reconstruction.threads=2",
               "--views", "25", "--out", str(tmp / "out")])
    assert rc == 0
    return tmp


@pytest.mark.slow  # the default suite's time (CI's 15 minutes); scripts/test.sh --slow runs it
def test_compare_end_to_end_on_two_tiny_runs(tiny_comparison):
    out = tiny_comparison / "out"
    res = json.loads((out / "comparison.json").read_text())
    assert res["views_used"] == 25
    for kind in ("circular", "spherical"):
        s = json.loads((out / kind / "summary.json").read_text())
        assert s["views"] == 25 and s["usable_views"] >= 25 and s["method"] == "cg" and s["iterations"] == 5
        assert s["trajectory"] == kind
    m = res["metrics"]
    for key in ("rmse_per_mm", "rmse_sample_per_mm"):
        assert all(0 < v < 1 for v in m[key].values())
    assert all(np.isfinite(list(p["edge_gradient"].values())).all() for p in m["profiles"])
    table = (out / "comparison.md").read_text()
    assert "spherical vs circular" in table and table.count("profile") == 3
    for f in ("slices.png", "profiles.png"):
        assert (out / f).stat().st_size > 10_000


@pytest.mark.slow  # the default suite's time (CI's 15 minutes); scripts/test.sh --slow runs it
def test_compare_refuses_runs_of_different_phantoms(tiny_comparison, tmp_path):
    from hil.cli import main

    runs = {load_scenario(d / "scenario.toml", ()).trajectory.kind: d for d in (tiny_comparison / "runs").iterdir()}
    circ, sph = runs["circular"], runs["spherical"]
    rc = main(["compare", "--set", "detector.spectrum='mono'", "--runs", str(circ), str(sph),
               "--out", str(tmp_path / "o")])
    assert rc == 2  # the runs were imaged polychromatic: not this scenario's ground truth
    assert not (tmp_path / "o" / "comparison.json").exists()
