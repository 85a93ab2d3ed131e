"""Fixtures shared by several test files: the pybullet lab (test_lab.py,
test_link_geometry.py; a file may define its own ``lab`` instead)."""

from __future__ import annotations

import pytest

from drivers.config import Scenario
from sim.lab import Lab


@pytest.fixture(scope="module")
def lab():
    with Lab(Scenario(), gui=False) as lab:
        yield lab


@pytest.fixture
def fresh_lab():
    """A lab of its own for a test that changes the obstacles."""
    with Lab(Scenario(), gui=False) as lab:
        yield lab
