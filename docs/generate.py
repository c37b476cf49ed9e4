"""Write the generated reference pages (``make docs`` runs this before building the site):
``docs/reference/config.md`` from the settings declarations, ``docs/reference/schema.md`` from
``dataset/schema.py``. ``--check`` writes nothing and fails when a page differs from the code."""

from __future__ import annotations

import sys
from pathlib import Path

from stereourban.reference import config_reference, schema_reference

PAGES = {"reference/config.md": config_reference, "reference/schema.md": schema_reference}


def main(check: bool) -> int:
    docs = Path(__file__).parent
    stale = []
    for name, make in PAGES.items():
        path, text = docs / name, make()
        if path.is_file() and path.read_text() == text:
            continue
        if check:
            stale.append(name)
        else:
            path.write_text(text)
            print(f"wrote {path}")
    if stale:
        print(f"out of date with the code: {', '.join(stale)}; run `make docs`", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main("--check" in sys.argv[1:]))
