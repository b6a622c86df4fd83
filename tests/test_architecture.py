"""docs/architecture.md is checked against the code, so it cannot drift: its layer table is
the import contract's layers (pyproject.toml, enforced by lint-imports), and every file its
"one concept, one place" table names exists."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "architecture.md"
SRC = ROOT / "src" / "shoal"


def _section(text: str, title: str) -> str:
    start = text.index(f"## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start : end if end != -1 else None]


def _table_rows(section: str) -> list[list[str]]:
    rows = [ln for ln in section.splitlines() if ln.startswith("|")]
    return [[c.strip() for c in r.strip("|").split("|")] for r in rows[2:]]  # past the header


def _modules(cell: str) -> set[str]:
    """`train/` (runner, ...), `bench` -> {"train", "bench"}: the backticked names only."""
    return {m.rstrip("/") for m in re.findall(r"`([^`]+)`", cell)}


def test_the_layer_table_is_the_import_contract():
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    layers = next(c for c in contracts["contracts"] if c["type"] == "layers")["layers"]
    code = [{m.strip().removeprefix("shoal.") for m in layer.split(":")} for layer in layers]
    doc = [_modules(row[1]) for row in _table_rows(_section(DOC.read_text(), "Layers"))]
    assert doc == code, (
        "docs/architecture.md's layer table differs from pyproject.toml's layers contract:\n"
        f"doc:  {doc}\ncode: {code}"
    )


PATH = re.compile(r"^[\w*./-]+(\.py|\.yaml|/)$")


def test_every_file_the_concept_table_names_exists():
    rows = _table_rows(_section(DOC.read_text(), "One concept, one place"))
    named = {m for row in rows for m in re.findall(r"`([^`]+)`", row[1]) if PATH.match(m)}
    assert len(named) > 30
    missing = [p for p in sorted(named) if not _exists(p)]
    assert not missing, f"docs/architecture.md names files that do not exist: {missing}"


def _exists(path: str) -> bool:
    """A file of the concept table: under src/shoal (``algos/base.py``, ``viz/``), in the
    repository (``configs/p*.yaml``: the shipped ones are src/shoal/configs), or a bare file
    name of a package named in the same cell (``trajectory.py`` of ``viz/``)."""
    if any(SRC.glob(path.rstrip("/"))) or any(ROOT.glob(path.rstrip("/"))):
        return True
    return "/" not in path and any(SRC.rglob(path))
