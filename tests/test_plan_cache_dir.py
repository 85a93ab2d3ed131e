"""A plan cache file that cannot be written because a directory stands at its path (issue 11):
the error names the cache file (not the temporary file beside it) and says what to do."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil.planning.plan_store import plan_path, save_plan
from test_plan_store import _plan  # noqa: E402  (tests/test_plan_store.py: a small consistent plan)

ROOT = Path(__file__).resolve().parent.parent


def test_directory_at_the_cache_file_path_names_it_and_says_what_to_do(tmp_path: Path):
    plan = _plan()
    cache = tmp_path / "cache"
    blocked = plan_path(cache, plan.env_id, plan.request_id)
    blocked.mkdir(parents=True)
    with pytest.raises(OSError) as exc:
        save_plan(plan, cache)
    text = str(exc.value)
    assert str(blocked) in text and "is a directory" in text, text
    assert "remove" in text and "planning.cache_dir" in text, text
    assert ".tmp" not in text, text
    assert sorted(p.name for p in cache.iterdir()) == [blocked.name]  # no temporary file left behind
    assert blocked.is_dir() and not any(blocked.iterdir())  # and nothing removed or written into it


def test_cli_plan_with_a_directory_at_the_cache_file_path(tmp_path: Path):
    from drivers.config import load_scenario
    from hil.planning.identifiers import environment_id, request_id
    from hil.planning.scene import scene_for

    sets = ("trajectory.n_side=1", "planning.workers=1", f"planning.cache_dir='{tmp_path / 'cache'}'")
    sc = load_scenario(ROOT / "configs" / "default.toml", sets)
    blocked = plan_path(tmp_path / "cache", environment_id(scene_for(sc).describe(), sc), request_id(sc))
    blocked.mkdir(parents=True)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    argv = [sys.executable, "-m", "hil.cli", "plan", "--config", str(ROOT / "configs" / "default.toml")]
    for s in sets:
        argv += ["--set", s]
    proc = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1, (proc.stdout[-2000:], proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr
    assert str(blocked) in proc.stderr and "planning.cache_dir" in proc.stderr, proc.stderr[-2000:]
    assert ".tmp" not in proc.stderr, proc.stderr[-2000:]
