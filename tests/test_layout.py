"""The package's layering as docs/CONTRIBUTING.md states it: a module imports only from its own
row of the folder -> job table and the rows before it (no import runs up the layers)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _rows() -> list[list[str]]:
    """Per table row, the modules / packages its first cell names, dotted: ``insconv/x/`` or
    ``insconv/x.py``, or a folder followed by its files in parentheses (only those files)."""
    text = (ROOT / "docs" / "CONTRIBUTING.md").read_text()
    table = text.split("## Layout: folder -> job", 1)[1]
    rows = []
    for line in table.splitlines():
        if not line.startswith("| `insconv"):
            continue
        names, folder = [], None
        for token in re.findall(r"`([\w/.]+)`", line.split("|")[1]):
            if token.startswith("insconv/"):
                folder = token.rstrip("/")
                names.append(folder)
            else:  # a file of the folder before it: the row holds the files, not the folder
                if folder in names:
                    names.remove(folder)
                names.append(f"{folder}/{token}")
        rows.append([n.removesuffix(".py").replace("/", ".") for n in names])
    return rows


def _rank(module: str, ranks: dict[str, int]) -> int | None:
    """Rank of the longest table entry that is ``module`` or a package holding it."""
    holders = [name for name in ranks if module == name or module.startswith(name + ".")]
    return ranks[max(holders, key=len)] if holders else None


def _imports(path: Path) -> list[str]:
    mods = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            mods.append(node.module)
        elif isinstance(node, ast.Import):
            mods += [a.name for a in node.names]
    return [m for m in mods if m.startswith("insconv.")]


def _ranks() -> dict[str, int]:
    return {name: i for i, row in enumerate(_rows()) for name in row}


def test_the_layout_table_covers_every_module():
    ranks = _ranks()
    assert len(ranks) >= 15
    missing = [str(p.relative_to(ROOT)) for p in (ROOT / "insconv").rglob("*.py")
               if p.name != "__init__.py" and _rank(_module(p), ranks) is None]
    assert not missing, f"modules in no row of docs/CONTRIBUTING.md's layout table: {missing}"


def _module(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts)


def test_no_import_runs_up_the_layers():
    ranks = _ranks()
    upward = []
    for path in (ROOT / "insconv").rglob("*.py"):
        own = _rank(_module(path), ranks)
        for mod in _imports(path):
            r = _rank(mod, ranks)
            if own is not None and r is not None and r > own:
                upward.append(f"{_module(path)} imports {mod}")
    assert not upward, upward
