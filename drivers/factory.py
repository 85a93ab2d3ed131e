"""Build the arm driver named in the scenario (``driver.arm``)."""

from __future__ import annotations

from drivers.base import ArmDriver
from drivers.config import ARM_DRIVERS, Scenario
from drivers.errors import ConfigurationError


def make_arm(scenario: Scenario, **kwargs) -> ArmDriver:
    """The arm driver of ``scenario.driver.arm``: "sim" (in-process emulated box) or
    "franka" (pylibfranka). Extra keyword arguments go to the driver's constructor."""
    name = scenario.driver.arm
    if name == "sim":
        from drivers.sim_arm import SimArmDriver
        return SimArmDriver(scenario, **kwargs)
    if name == "franka":
        raise ConfigurationError(
            "driver.arm = 'franka': the pylibfranka driver is not part of this build yet; use 'sim'")
    raise ConfigurationError(f"driver.arm = {name!r}: unknown arm driver, allowed: {', '.join(ARM_DRIVERS)}")
