"""Rewrite the README's config key table from the schema (the table a test compares)."""

import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from drivers.config import key_table_markdown  # noqa: E402

readme = Path(__file__).resolve().parent.parent / "README.md"
text = readme.read_text()
new, n = re.subn(r"(<!-- config-keys:start -->\n).*?(\n<!-- config-keys:end -->)",
                 lambda m: m.group(1) + key_table_markdown() + m.group(2), text, flags=re.S)
if n != 1:
    sys.exit("README.md has no config-keys marker block")
readme.write_text(new)
print("README.md key table updated")
