"""The README and docs/ stay true: the README is short and shows the set-up commands CI actually
runs, every relative link in them leads to a file, and docs/config-keys.md holds the generated
config key table."""

from __future__ import annotations

import difflib
import re
from pathlib import Path

from drivers.config import key_table_markdown

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
DOCS = ROOT / "docs"
KEYS = DOCS / "config-keys.md"
README_MAX_LINES = 200
START, END = "<!-- config-keys:start -->", "<!-- config-keys:end -->"
REGENERATE = (f"regenerate it: replace everything between {START} and {END} in docs/config-keys.md with the "
              "output of `.venv/bin/hil config keys` (or `.venv/bin/python -m hil.cli config keys`)")

_FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.S | re.M)
_CODE_SPAN = re.compile(r"(`+)(?:(?!\1).)+?\1", re.S)
_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*(?:<([^>]*)>|([^)\s]*))(?:\s+\"[^\"]*\")?\s*\)")


def _readme() -> str:
    assert README.is_file(), "README.md is missing"
    return README.read_text(encoding="utf-8")


def _markdown_files() -> list[Path]:
    return [README] + sorted(DOCS.glob("*.md"))


def _relative_links(text: str) -> list[str]:
    """The targets of the inline links and images of a markdown text, outside code, that point
    into the repository (no URL scheme, not a pure #anchor), without their #fragment."""
    text = _CODE_SPAN.sub("", _FENCE.sub("", text))
    targets = []
    for bracketed, bare in _LINK.findall(text):
        target = bracketed or bare
        if not target or target.startswith("#") or re.match(r"[a-zA-Z][a-zA-Z0-9+.-]*:", target):
            continue
        targets.append(target.split("#", 1)[0])
    return targets


def test_readme_is_short():
    lines = len(_readme().splitlines())
    assert lines <= README_MAX_LINES, \
        f"README.md has {lines} lines, at most {README_MAX_LINES}: move the detail to a file in docs/ and link it"


def test_relative_links_point_to_files():
    broken = []
    for md in _markdown_files():
        for target in _relative_links(md.read_text(encoding="utf-8")):
            if not (md.parent / target).exists():
                broken.append(f"{md.relative_to(ROOT)}: ({target})")
    assert not broken, "links to files that do not exist:\n  " + "\n  ".join(broken)


def test_readme_links_every_doc():
    linked = {(README.parent / t).resolve() for t in _relative_links(_readme())}
    missing = [str(p.relative_to(ROOT)) for p in sorted(DOCS.glob("*.md")) if p.resolve() not in linked]
    assert not missing, f"README.md must link every page of docs/; not linked: {', '.join(missing)}"


def test_docs_key_table_is_the_generated_one():
    assert KEYS.is_file(), f"docs/config-keys.md is missing; {REGENERATE}"
    text = KEYS.read_text(encoding="utf-8")
    assert text.count(START) == 1 and text.count(END) == 1, \
        f"docs/config-keys.md needs exactly one {START} ... {END} block; {REGENERATE}"
    start, end = text.index(START) + len(START), text.index(END)
    assert start <= end, f"{END} comes before {START} in docs/config-keys.md"
    have, want = text[start:end].strip(), key_table_markdown().strip()
    if have != want:
        diff = "\n".join(list(difflib.unified_diff(have.splitlines(), want.splitlines(), "docs/config-keys.md",
                                                   "generated", lineterm="", n=0))[:20])
        raise AssertionError(f"the config key table in docs/config-keys.md is out of date; {REGENERATE}\n{diff}")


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
