"""The code of docs/environment.md's examples runs as written (a renamed function or a wrong
import in the docs fails here, not in a user's first minute)."""

import re
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[2] / "docs" / "environment.md"


def section_code(heading: str) -> str:
    """The first ```python block after the ``heading`` line of docs/environment.md."""
    text = DOC.read_text()
    start = text.index(f"\n{heading}\n")
    block = re.search(r"```python\n(.*?)```", text[start:], re.S)
    assert block is not None, f"no python block under {heading!r}"
    return block.group(1)


@pytest.mark.parametrize("heading", ["## Quick start", "## Gymnasium vector env (batched)"])
def test_environment_doc_example_runs(heading):
    namespace: dict = {}
    exec(compile(section_code(heading), f"{DOC.name}: {heading}", "exec"), namespace)
    assert "obs" in namespace and ("env" in namespace or "venv" in namespace)
