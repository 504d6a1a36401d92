"""The sizes the layout promises (docs/architecture.md): no module of oed/ or plugins/ over 500 lines, one over
400 says why in its opening lines, at most three functions of oed/ over 60 lines and none anywhere over 100."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = [ROOT / "oed", ROOT / "plugins"]
EVERYWHERE = PACKAGES + [ROOT / "benchmarks", ROOT / "tests", ROOT / "docs"]


def lengths(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text())
    return [(node.end_lineno - node.lineno + 1, f"{path.relative_to(ROOT)}:{node.lineno} {node.name}")
            for node in ast.walk(tree) if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))]


def sources(folders):
    return [path for folder in folders for path in sorted(folder.rglob("*.py"))]


def test_no_module_of_the_packages_is_over_500_lines_and_one_over_400_says_why():
    for path in sources(PACKAGES):
        lines = path.read_text().splitlines()
        assert len(lines) <= 500, path
        if len(lines) > 400:
            opening = " ".join((ast.get_docstring(ast.parse(path.read_text())) or "").split()).lower()
            assert "over 400 lines" in opening, f"{path}: {len(lines)} lines and its docstring does not say why"


def test_no_function_anywhere_is_over_100_lines_and_at_most_three_of_oed_over_60():
    everywhere = [entry for path in sources(EVERYWHERE) for entry in lengths(path)]
    assert [name for length, name in everywhere if length > 100] == []
    in_oed = [name for path in sources([ROOT / "oed"]) for length, name in lengths(path) if length > 60]
    assert len(in_oed) <= 3, in_oed
