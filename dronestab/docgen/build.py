"""`dronestab docs [--check]`: regenerate docs/architecture.svg and the generated blocks of docs/services/*.md.

Role: the entry point (main thread, no bus). `expected(root)` maps every generated file to the text the code gives
today; `write` writes the ones that differ, `stale` lists them (what `--check` and tests/unit/test_docgen.py use).
"""

from __future__ import annotations

from pathlib import Path
from typing import Final, TextIO

from dronestab.docgen import arch_svg, pages
from dronestab.docgen.wiring import REPO_ROOT, scan

ARCHITECTURE: Final = Path("docs/architecture.svg")
SERVICE_PAGES: Final = Path("docs/services")


def expected(root: Path = REPO_ROOT) -> dict[Path, str]:
    """Every generated file (relative path) → its up-to-date text."""
    wiring = scan(root=root)
    out = {ARCHITECTURE: arch_svg.render(wiring)}
    for page in sorted((root / SERVICE_PAGES).glob("*.md")):
        out[page.relative_to(root)] = pages.update_page(page.read_text(), wiring)
    return out


def stale(root: Path = REPO_ROOT) -> list[Path]:
    """The generated files whose text in the tree is not what the code gives."""
    return [p for p, text in expected(root).items() if not (root / p).is_file() or (root / p).read_text() != text]


def write(root: Path = REPO_ROOT) -> list[Path]:
    """Rewrite the stale files; return them."""
    changed = []
    for p, text in expected(root).items():
        target = root / p
        if not target.is_file() or target.read_text() != text:
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(text)
            changed.append(p)
    return changed


def main(check: bool, out: TextIO) -> int:
    if check:
        old = stale()
        for p in old:
            print(f"docs: {p} is out of date; run `dronestab docs`", file=out)
        return 1 if old else 0
    changed = write()
    print(f"docs: {len(changed)} file(s) rewritten" + "".join(f"\n  {p}" for p in changed), file=out)
    return 0
