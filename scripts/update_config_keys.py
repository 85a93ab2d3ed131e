"""Rewrite the config key table of docs/config-keys.md from the schema (the table a test compares)."""

import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from drivers.config import key_table_markdown  # noqa: E402

doc = Path(__file__).resolve().parent.parent / "docs" / "config-keys.md"
text = doc.read_text()
new, n = re.subn(r"(<!-- config-keys:start -->\n).*?(\n<!-- config-keys:end -->)",
                 lambda m: m.group(1) + key_table_markdown() + m.group(2), text, flags=re.S)
if n != 1:
    sys.exit("docs/config-keys.md has no config-keys marker block")
doc.write_text(new)
print("docs/config-keys.md key table updated")
