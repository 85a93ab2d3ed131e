"""The padding sweep of ``hil reachability --paddings`` (issue 12, item 4): per planner padding
and case, coverage and the way-points the box's own reflexes cost, as a table, CSV and plot."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow  # the default suite's time (CI's 15 minutes); scripts/test.sh --slow runs it
def test_padding_sweep_writes_table_csv_and_plot(tmp_path):
    cmd = [sys.executable, "-m", "hil.cli", "reachability", "--paddings", "0,20", "--out", str(tmp_path / "out"),
           "--set", "trajectory.n_side=1", "--set", "trajectory.circular_count=6",
           "--set", f"planning.cache_dir='{tmp_path / 'cache'}'", "--set", f"run.output_dir='{tmp_path / 'runs'}'",
           "--set", "run.exposure_s=0.1", "--set", "planning.workers=1"]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    rows = list(csv.DictReader(open(tmp_path / "out" / "padding.csv")))
    assert len(rows) == 12  # 2 paddings x 4 cases, and the 4 cases planned against the box's model too
    for r in rows:
        assert int(r["planned"]) <= int(r["potential"]) and int(r["executed"]) <= int(r["planned"])
        assert int(r["executed"]) + int(r["reflex_losses"]) <= int(r["planned"])
    by = {(r["gripper"], r["trajectory"], float(r["padding_mm"])): int(r["planned"]) for r in rows
          if r["box_model"] == "False"}
    boxed = [r for r in rows if r["box_model"] == "True"]
    assert len(boxed) == 4 and all(float(r["padding_mm"]) == 10.0 for r in boxed)
    for g, t in {(r["gripper"], r["trajectory"]) for r in rows}:
        assert by[(g, t, 20.0)] <= by[(g, t, 0.0)]  # more padding never reaches more
    assert (tmp_path / "out" / "padding.png").stat().st_size > 10_000
    assert "| padding (mm) |" in res.stdout


def test_bad_paddings_are_a_clear_error(tmp_path):
    res = subprocess.run([sys.executable, "-m", "hil.cli", "reachability", "--paddings", "5,x"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "--paddings '5,x'" in res.stderr and "millimetres" in res.stderr
    res = subprocess.run([sys.executable, "-m", "hil.cli", "reachability", "--paddings", "500"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "[0, 200] mm" in res.stderr
