"""ophyd detectors for the tests of the ophyd detector backend (drivers/ophyd_detector.py):
ophyd's own simulated signal (``ophyd.sim.SynSignal``) producing a seeded uint16 image, and
one that stops answering after a number of triggers. Named in a scenario as
``detector.ophyd_device = "tests.ophyd_devices:NAME"``."""

from __future__ import annotations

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
