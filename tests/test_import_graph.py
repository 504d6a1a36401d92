"""The import graph of `oed`, read from the code's import statements (those inside functions too): no module
imports itself through others, the rooms (oed/core, oed/design, ...) import each other without a circle, and
the core imports nothing of oed but the errors (docs/architecture.md, "Which way the imports go")."""

import ast
from collections import defaultdict
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "oed"


def module_name(path: Path) -> str:
    parts = ["oed", *path.relative_to(PACKAGE).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(path): path for path in PACKAGE.rglob("*.py")}


def imported(module: str) -> set[str]:
    """The modules of oed that `module` imports (a name imported from a package counts as its submodule)."""
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            names = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in MODULES else base for alias in node.names]
        else:
            continue
        for name in names:
            while name and name not in MODULES:
                name = name.rpartition(".")[0]
            if name.startswith("oed") and name != module:
                found.add(name)
    return found


IMPORTS = {module: imported(module) for module in MODULES}


def room(module: str) -> str:
    """A subpackage of oed is a room; each module at the front (api, cli, errors, ...) is its own."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and (PACKAGE / parts[1]).is_dir() else module


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    state, path, found = {}, [], []

    def visit(node):
        state[node] = "open"
        path.append(node)
        for other in sorted(graph.get(node, ())):
            if state.get(other) == "open":
                found.append(path[path.index(other):] + [other])
            elif other not in state:
                visit(other)
        path.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node)
    return found


def test_the_reader_finds_the_known_imports():
    """The reader is not blind: it sees imports at the top, inside functions and relative ones."""
    assert "oed.core.geometry" in IMPORTS["oed.core.fim"]
    assert "oed.api" in IMPORTS["oed"]  # deferred into the package face's __getattr__
    assert "oed.core.validate" in IMPORTS["oed.plugins"]


def test_no_module_imports_itself_through_others():
    assert circles(IMPORTS) == []


def test_the_rooms_import_each_other_without_a_circle():
    rooms = defaultdict(set)
    for module, others in IMPORTS.items():
        rooms[room(module)] |= {room(other) for other in others if room(other) != room(module)}
    assert {"core", "design", "closedloop", "cases", "io", "study", "certificate"} <= set(rooms)
    assert circles(rooms) == []


def test_the_core_imports_nothing_of_oed_but_the_errors():
    outside = {other for module, others in IMPORTS.items() if room(module) == "core"
               for other in others if room(other) != "core"}
    assert outside == {"oed.errors"}


def plugin_imports(plugin: Path) -> set[str]:
    """What a plugin imports of oed and of the other plugins (by module), the hook marker aside."""
    found = set()
    for path in plugin.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                if node.module == "oed":
                    found |= {f"oed.{alias.name}" for alias in node.names}
                elif node.module.startswith(("oed.", "oed_")):
                    found |= {f"{node.module}.{alias.name}" if f"{node.module}.{alias.name}" in MODULES
                              else node.module for alias in node.names}
            elif isinstance(node, ast.Import):
                found |= {alias.name for alias in node.names if alias.name.startswith("oed")}
    return {name for name in found if not name.startswith(plugin.name) and name != "oed.hookimpl"}


def documented_imports(cell: str) -> set[str]:
    """'core (model, fim), design.planner, plugins' -> {'oed.core.model', 'oed.core.fim', ...}."""
    names, depth, word = [], 0, ""
    for char in cell + ",":
        depth += (char == "(") - (char == ")")
        if char == "," and depth == 0:
            names.append(word.strip())
            word = ""
        else:
            word += char
    found = set()
    for name in names:
        head, _, inner = name.partition(" (")
        prefix = "" if head.startswith("oed_") else "oed."
        if inner and not inner.startswith("the "):
            found |= {f"{prefix}{head}.{part.strip(' )')}" for part in inner.split(",")}
        else:
            found.add(prefix + head)
    return found


def test_the_architecture_page_names_what_each_plugin_imports():
    page = (PACKAGE.parent / "docs" / "architecture.md").read_text()
    rows = {line.split("`")[1]: line.rstrip(" |").rpartition(" | ")[2]
            for line in page.splitlines() if line.startswith("| `oed_")}
    plugins = sorted((PACKAGE.parent / "plugins").glob("oed_*"))
    assert sorted(rows) == [plugin.name for plugin in plugins]
    for plugin in plugins:
        assert documented_imports(rows[plugin.name]) == plugin_imports(plugin), plugin.name


def test_the_architecture_page_names_every_module_of_the_rooms_it_tabulates():
    page = (PACKAGE.parent / "docs" / "architecture.md").read_text()
    for room_name in ("core", "design", "closedloop", "cases", "io"):
        for path in sorted((PACKAGE / room_name).glob("*.py")):
            if path.name != "__init__.py":
                assert f"`{path.name}`" in page, f"oed/{room_name}/{path.name}"
