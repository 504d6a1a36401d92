"""The documentation's tutorials, the plugin guide and the README run as tests: every python block, in order, in
one namespace. Each page asserts the numbers it shows (against a closed form, a bound or the paper), so a page
whose numbers drift from the code fails here, not only one that raises."""

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"
TUTORIALS = sorted(DOCS.glob("tutorial-*.md")) + [DOCS / "plugins.md", DOCS.parent / "README.md"]


@pytest.mark.parametrize("page", TUTORIALS, ids=[p.stem for p in TUTORIALS])
def test_tutorial_runs(page, capsys, monkeypatch):
    monkeypatch.chdir(DOCS.parent)  # paths in the pages are relative to the repository
    blocks = re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S)
    assert blocks, f"{page.name} has no python blocks"
    assert any(re.search(r"^\s*assert ", b, flags=re.M) for b in blocks), f"{page.name} checks none of its numbers"
    namespace = {"__name__": "tutorial"}
    for i, block in enumerate(blocks):
        exec(compile(block, f"{page.name}[block {i + 1}]", "exec"), namespace)
