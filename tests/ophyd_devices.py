"""ophyd detectors for the tests of the ophyd detector backend (drivers/ophyd_detector.py):
ophyd's own simulated signal (``ophyd.sim.SynSignal``) producing a seeded uint16 image, and
one that stops answering after a number of triggers. Named in a scenario as
``detector.ophyd_device = "tests.ophyd_devices:NAME"``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from ophyd.sim import SynSignal
from ophyd.status import DeviceStatus

SHAPE = (180, 180)  # the default lab's 2880 x 2880 panel at detector.binning = 16


def _image_source(seed: int):
    rng = np.random.default_rng(seed)

    def image() -> np.ndarray:
        return rng.integers(1000, 20000, size=SHAPE, dtype=np.uint16)
    return image


def image_detector(name: str = "detector") -> SynSignal:
    """ophyd's simulated signal; each trigger computes a new 180 x 180 uint16 image."""
    return SynSignal(func=_image_source(1), name=name)


class StallingDetector(SynSignal):
    """Answers ``answers`` triggers, then returns statuses that never finish (a detector
    that stopped answering)."""

    def __init__(self, answers: int, name: str = "detector"):
        super().__init__(func=_image_source(2), name=name)
        self.answers = int(answers)
        self.triggers = 0

    def trigger(self):
        self.triggers += 1
        if self.triggers > self.answers:
            return DeviceStatus(self)  # never set finished
        return super().trigger()


def stalling(prefix: str, name: str = "detector") -> StallingDetector:
    """``detector.ophyd_prefix`` carries the number of triggers it answers."""
    return StallingDetector(int(prefix), name=name)


def scenario_file(tmp_path: Path, name: str, trajectory: str, detector: str, run: str = "") -> Path:
    """A scenario TOML for a short test run in ``tmp_path``: the given ``[trajectory]``,
    ``[detector]`` and extra ``[run]`` lines, one planning worker, no calibration."""
    cfg = tmp_path / "scenario.toml"
    cfg.write_text(f"""name = "{name}"
seed = 3
[trajectory]
{trajectory}
[planning]
workers = 1
cache_dir = "{tmp_path / 'cache'}"
[run]
output_dir = "{tmp_path / 'runs'}"
exposure_s = 0.05
{run}
[detector]
{detector}
[calibration]
enabled = false
""")
    return cfg
