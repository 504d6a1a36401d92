"""A non-editable `pip install .` ships only the packages pyproject.toml lists: every package folder is listed."""

from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_folder_is_declared_in_pyproject():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    declared = set(setuptools["packages"])
    folders = setuptools["package-dir"]
    on_disk = set()
    for top, folder in folders.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            if "__pycache__" in init.parts:
                continue
            relative = init.parent.relative_to(ROOT / folder).parts
            on_disk.add(".".join((top, *relative)))
    assert on_disk - declared == set(), "package folders that a wheel would leave out"
    assert declared - on_disk == set(), "declared packages with no folder"
