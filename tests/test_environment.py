"""The set-up installed the field's stack, system libraries included (open3d needs libusb-1.0)."""

import importlib

import pytest


@pytest.mark.parametrize("module", ["pybullet", "ruckig", "pinocchio", "fcl", "ompl", "healpy", "open3d", "cv2",
                                    "scipy", "tifffile", "matplotlib"])
def test_stack_imports(module):
    importlib.import_module(module)
