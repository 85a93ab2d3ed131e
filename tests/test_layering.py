"""The application never imports the simulator: hil sees only driver interfaces."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_hil_and_driver_interfaces_do_not_import_pybullet():
    code = ("import sys, hil.cli, hil.execution.demo, hil.planning.timing, drivers.base, drivers.config, drivers.errors, "
            "drivers.factory, drivers.robot_model, drivers.trajectory\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('pybullet', 'pybullet_data', 'sim')]\n"
            "assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
