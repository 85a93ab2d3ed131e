"""Helpers shared by the lab tests (the fixtures are in conftest.py)."""

from __future__ import annotations

import math

import numpy as np

from drivers.config import Scenario
from drivers.robot_model import base_transform


def lab_base(s: Scenario) -> np.ndarray:
    """The scenario's lab-from-base transform."""
    return base_transform(s.lab.robot_base_xyz_m, math.radians(s.lab.robot_base_yaw_deg))
