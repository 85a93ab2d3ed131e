"""README.md stays true: its config key table is the generated one, and it shows the set-up
commands CI actually runs."""

from __future__ import annotations

import difflib
from pathlib import Path

from drivers.config import key_table_markdown

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
START, END = "<!-- config-keys:start -->", "<!-- config-keys:end -->"
REGENERATE = (f"regenerate it: replace everything between {START} and {END} in README.md with the output of "
              "`.venv/bin/hil config keys` (or `.venv/bin/python -m hil.cli config keys`)")


def _readme() -> str:
    assert README.is_file(), "README.md is missing"
    return README.read_text(encoding="utf-8")


def test_readme_key_table_is_the_generated_one():
    text = _readme()
    assert text.count(START) == 1 and text.count(END) == 1, \
        f"README.md needs exactly one {START} ... {END} block; {REGENERATE}"
    start, end = text.index(START) + len(START), text.index(END)
    assert start <= end, f"{END} comes before {START} in README.md"
    have, want = text[start:end].strip(), key_table_markdown().strip()
    if have != want:
        diff = "\n".join(list(difflib.unified_diff(have.splitlines(), want.splitlines(), "README.md", "generated",
                                                   lineterm="", n=0))[:20])
        raise AssertionError(f"the config key table in README.md is out of date; {REGENERATE}\n{diff}")


def test_readme_shows_the_set_up_commands():
    text = _readme()
    for command in ("bash scripts/run.sh", "bash scripts/test.sh"):
        assert command in text, f"README.md must show the set-up command `{command}`"
        assert (ROOT / command.split()[1]).is_file(), f"{command.split()[1]} is missing"


def test_ci_runs_the_readme_test_command():
    ci = ROOT / ".ci" / "run"
    assert ci.is_file(), ".ci/run is missing"
    code = [line.split("#", 1)[0] for line in ci.read_text(encoding="utf-8").splitlines()]
    assert any("scripts/test.sh" in line for line in code), ".ci/run must call scripts/test.sh (not in a comment)"
