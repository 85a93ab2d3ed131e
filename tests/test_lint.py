"""The lint gate: ruff's pyflakes (F) and bugbear (B) rules, clean over the product's code.
The rule set lives in pyproject.toml ([tool.ruff.lint]); this test runs the real ruff."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("hil", "drivers", "sim", "safety", "benchmarks")


def test_ruff_f_and_b_rules_are_clean():
    res = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "--select", "F,B",
                          "--output-format", "concise", *PACKAGES], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, f"ruff found problems:\n{res.stdout}{res.stderr}"


def test_the_gate_catches_a_defect(tmp_path):
    """The same call flags an unused name and a mutable default, so a clean result means something."""
    bad = tmp_path / "bad.py"
    bad.write_text("import os\n\n\ndef f(x=[]):\n    return x\n")
    res = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "--select", "F,B",
                          "--output-format", "concise", str(bad)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 1 and "F401" in res.stdout and "B006" in res.stdout, res.stdout
