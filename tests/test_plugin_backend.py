"""A backend from a separate package, registered by an entry point alone: a tiny distribution
(a detector that returns a constant image) is built and installed with pip into a directory
of its own, and ``hil run`` chooses it by name (``detector.backend = "constant"``) and runs a
short acquisition with it. Nothing of this project is edited or mocked."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import tifffile

from drivers import registry

ROOT = Path(__file__).resolve().parent.parent
VALUE = 1234  # every pixel of the plugin's images

PLUGIN = '''
"""A lab's own detector, outside the robotic-ct-hil code: every image is the same constant."""
import numpy as np

from drivers.detector import ConeBeamGeometry, Detector, Exposure


class ConstantDetector(Detector):
    def __init__(self, lab, binning):
        self._geometry = ConeBeamGeometry.from_lab(lab, binning)
        self._next = 0

    @property
    def geometry(self):
        return self._geometry

    def expose(self, time_s, reported_pose, exposure_s, index=None):
        index = self._next if index is None else int(index)
        self._next = index + 1
        image = np.full((self._geometry.rows, self._geometry.cols), VALUE, dtype=np.uint16)
        return Exposure(image, time_s, 1, exposure_s, reported_pose, index, {"plugin": "constant"})

    def close(self):
        pass


def make(scenario, arm):
    return ConstantDetector(scenario.lab, scenario.detector.binning)
'''.replace("VALUE", str(VALUE))


def _install_plugin(tmp: Path) -> Path:
    src = tmp / "src"
    (src / "constdet").mkdir(parents=True)
    (src / "constdet" / "__init__.py").write_text(PLUGIN)
    (src / "pyproject.toml").write_text(textwrap.dedent("""\
        [build-system]
        requires = ["setuptools>=68"]
        build-backend = "setuptools.build_meta"

        [project]
        name = "constdet"
        version = "0.1"

        [project.entry-points."robotic_ct_hil.detector"]
        constant = "constdet:make"

        [tool.setuptools]
        packages = ["constdet"]
        """))
    site = tmp / "site"
    res = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                          "--target", str(site), str(src)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    return site


def test_a_detector_from_another_package_runs_an_acquisition_by_name(tmp_path):
    site = _install_plugin(tmp_path)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), str(ROOT)]))
    # the registry of that environment sees the plugin next to our own backends
    res = subprocess.run([sys.executable, "-c", "from drivers import registry; print(registry.available('detector'))"],
                         env=env, capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert res.returncode == 0 and "'constant'" in res.stdout and "'sim'" in res.stdout, res.stdout + res.stderr
    assert "constant" not in registry.available("detector")  # not installed in this (the test's) environment

    out = tmp_path / "runs"
    overrides = ['detector.backend="constant"', "detector.flats=0", "calibration.enabled=false", "faults=[]",
                 'trajectory.kind="circular"', "trajectory.circular_count=4", "planning.workers=1",
                 f'planning.cache_dir="{tmp_path / "cache"}"', f'run.output_dir="{out}"', "run.exposure_s=0.1"]
    args = [sys.executable, "-m", "hil.cli", "run", "--config", str(ROOT / "configs" / "default.toml")]
    for o in overrides:
        args += ["--set", o]
    res = subprocess.run(args, env=env, capture_output=True, text=True, cwd=tmp_path, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "X-ray detector: constant" in res.stdout, res.stdout[-3000:]
    (run_dir,) = [d for d in out.iterdir() if d.is_dir()]
    records = [json.loads(line) for line in (run_dir / "journal.jsonl").read_text().splitlines()]
    images = [r for r in records if r["type"] == "exposure" and "image" in r]
    assert len(images) >= 4, images  # every way-point imaged (plus any homing exposures)
    for r in images:
        img = tifffile.imread(run_dir / r["image"])
        assert img.dtype == np.uint16 and img.min() == img.max() == VALUE, (r["image"], img.min(), img.max())


def test_an_unknown_backend_name_is_a_clear_config_error():
    """The name is checked on loading, against the installed entry points."""
    res = subprocess.run([sys.executable, "-m", "hil.cli", "config", "check", "--set", 'detector.backend="nope"'],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, res.stdout + res.stderr
    assert "detector.backend" in res.stderr and "'nope'" in res.stderr and "allowed: none, ophyd, sim" in res.stderr, \
        res.stderr
