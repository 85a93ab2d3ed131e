"""The type gate: mypy, clean over the product's code, next to the lint gate (tests/test_lint.py).
The configuration lives in pyproject.toml ([tool.mypy]: the packages, Python 3.11, the untyped
third-party modules); this test runs the real mypy."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("hil", "drivers", "sim", "safety")
CONFIG = ROOT / "pyproject.toml"


def _mypy(*targets: str, cache_dir: Path, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mypy", "--config-file", str(CONFIG), "--cache-dir", str(cache_dir),
                           "--no-color-output", "--no-error-summary", "--show-error-codes", *targets],
                          cwd=cwd, capture_output=True, text=True, timeout=300)


def test_mypy_is_clean():
    # the cache inside the repository (gitignored by mypy itself): a second run takes seconds
    res = _mypy(*PACKAGES, cache_dir=ROOT / ".mypy_cache")
    assert res.returncode == 0, f"mypy found problems:\n{res.stdout}{res.stderr}"


def test_the_gate_catches_a_defect(tmp_path):
    """The same call flags a wrong assignment, so a clean result means something."""
    bad = tmp_path / "bad_types.py"
    bad.write_text('x: int = "a"\n')
    res = _mypy(str(bad), cache_dir=tmp_path / "mypy_cache", cwd=tmp_path)
    assert res.returncode == 1 and "bad_types.py:1: error" in res.stdout and "[assignment]" in res.stdout, \
        res.stdout + res.stderr
