"""Arrows point one way: the import contracts of pyproject.toml ([tool.importlinter]), checked
by import-linter itself over the whole import graph (drivers imports none of sim, safety,
hil; nothing imports hil; hil never imports sim or pybullet; sim and safety are independent;
hil's stages import only the stages before them)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"


def _lint(cwd: Path, *args: str, pythonpath: str = "") -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=pythonpath or str(cwd))
    return subprocess.run([str(LINT_IMPORTS), "--no-cache", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300, env=env)


def test_the_import_contracts_hold():
    res = _lint(ROOT)
    assert res.returncode == 0, f"import-linter found broken contracts:\n{res.stdout[-6000:]}{res.stderr[-2000:]}"
    assert "BROKEN" not in res.stdout and "5 kept, 0 broken" in res.stdout, res.stdout[-3000:]


def test_the_gate_catches_a_broken_contract(tmp_path):
    """The same tool on two packages where one imports the other against a contract: it fails."""
    for name, body in (("low", "import high\n"), ("high", "")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "__init__.py").write_text(body)
    (tmp_path / "pyproject.toml").write_text(textwrap.dedent("""\
        [tool.importlinter]
        root_packages = ["low", "high"]

        [[tool.importlinter.contracts]]
        name = "low never imports high"
        type = "forbidden"
        source_modules = ["low"]
        forbidden_modules = ["high"]
        """))
    res = _lint(tmp_path)
    assert res.returncode != 0 and "BROKEN" in res.stdout and "low -> high" in res.stdout, res.stdout


def test_hil_and_driver_interfaces_do_not_load_pybullet_at_run_time():
    """Beyond the static graph: importing the application and the drivers loads no pybullet."""
    code = ("import sys, hil.cli, hil.wiring, hil.execution.demo, hil.planning.timing, drivers.base, drivers.config, "
            "drivers.errors, drivers.registry, drivers.robot_model, drivers.trajectory\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('pybullet', 'pybullet_data', 'sim')]\n"
            "assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_no_module_of_the_product_is_longer_than_700_lines():
    """A module that outgrows 700 lines gets split by concern (issue 13)."""
    long = []
    for pkg in ("hil", "drivers", "sim", "safety"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            n = len(path.read_text(encoding="utf-8").splitlines())
            if n > 700:
                long.append(f"{path.relative_to(ROOT)}: {n} lines")
    assert not long, "split these by concern:\n" + "\n".join(long)
