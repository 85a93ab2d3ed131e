"""Fixtures shared by several test files: the pybullet lab (test_lab.py,
test_link_geometry.py; a file may define its own ``lab`` instead), and every test ends with
pytest's thread in the normal scheduling class.

The tests' own pylibfranka clients (``pylibfranka.Robot``) raise the thread that builds them to
SCHED_FIFO 99 when the process may (as root it may). Left there, every later test and every
process it starts (emulators, planning and calibration workers) would run in real time and
could starve the 2-core machine; ``drivers.franka_arm`` restores the class itself, the raw
clients of the emulator tests do not."""

from __future__ import annotations

import pytest

from drivers.config import Scenario
from hil.common.workers import normal_scheduling
from sim.backends import lab_for


@pytest.fixture(autouse=True)
def _normal_scheduling_after_the_test():
    yield
    normal_scheduling()


@pytest.fixture(scope="module")
def lab():
    with lab_for(Scenario(), gui=False) as lab:
        yield lab


@pytest.fixture
def fresh_lab():
    """A lab of its own for a test that changes the obstacles."""
    with lab_for(Scenario(), gui=False) as lab:
        yield lab
