"""Splice the generated fragments into README.md between their markers.

    python tools/update_readme.py          # after examples/make_gallery.py (or any generator)

Each fragment ``docs/<name>.md`` replaces the text between ``<!-- <name>:start -->`` and
``<!-- <name>:end -->`` in README.md, so the README's tables stay what the scripts produced.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FRAGMENTS = ("studio", "shipped_data", "gallery")


def splice(readme: str, name: str, fragment: str) -> str:
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.S)
    if not pattern.search(readme):
        raise SystemExit(f"README.md has no {start} ... {end} markers")
    body = "\n".join(
        line for line in fragment.strip().splitlines() if not line.startswith("<!-- generated")
    )
    body = body.replace("](images/", "](docs/images/")  # docs/*.md link relative to docs/
    return pattern.sub(lambda _m: f"{start}\n{body}\n{end}", readme)


def main() -> int:
    path = ROOT / "README.md"
    text = path.read_text()
    for name in FRAGMENTS:
        text = splice(text, name, (ROOT / "docs" / f"{name}.md").read_text())
    path.write_text(text)
    sys.stdout.write(f"README.md: spliced {', '.join(FRAGMENTS)}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
