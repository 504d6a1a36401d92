"""The teaching notebooks (docs/notebooks/*.py, jupytext percent format) run as tests.

Each is converted with jupytext and executed by nbclient in a kernel of this
interpreter (a kernelspec written into a temporary folder, so that no
installed "python3" kernel of another environment is picked up). Every
notebook asserts the numbers it teaches, so a notebook that breaks, or whose
numbers drift from their independent values, fails here with the cell's
traceback.
"""

import html
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import jupytext  # the dev extra (README's install): missing, this file fails rather than skips
import nbclient
import pytest
from jupyter_client.kernelspec import KernelSpecManager
from jupyter_client.manager import KernelManager

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "docs" / "notebooks").glob("[0-9]*.py"))
TIMEOUT = 240  # seconds per cell: far above the 10-30 s a notebook takes, for a busy machine


def test_there_are_five_notebooks():
    assert len(NOTEBOOKS) >= 5, [p.name for p in NOTEBOOKS]


@pytest.fixture(scope="module")
def kernel_dir(tmp_path_factory):
    """A kernelspec running this interpreter's ipykernel."""
    folder = tmp_path_factory.mktemp("kernels")
    spec = folder / "oed-tests"
    spec.mkdir()
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "oed tests", "language": "python"}))
    return folder


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_and_its_checks_hold(path, kernel_dir, tmp_path):
    notebook = jupytext.read(path)
    specs = KernelSpecManager(kernel_dirs=[str(kernel_dir)])
    manager = KernelManager(kernel_name="oed-tests", kernel_spec_manager=specs)
    client = nbclient.NotebookClient(notebook, km=manager, timeout=TIMEOUT,
                                     resources={"metadata": {"path": str(tmp_path)}})
    try:
        client.execute()  # raises CellExecutionError, with the cell and its traceback, on any failure
    finally:
        if manager.has_kernel:  # a kernel manager passed in is not shut down by the client
            manager.shutdown_kernel(now=True)
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]


def test_the_building_blocks_oed_exports_are_those_of_their_modules():
    """`oed.Criterion` etc. (what the notebooks and plugins use) are the very objects of their defining modules."""
    import importlib

    import oed

    for name, module in oed._EXPORTS.items():
        assert getattr(oed, name) is getattr(importlib.import_module(module), name), name
        assert name in dir(oed)


def _docs_tools_or_skip():
    """The docs extra's build tools; where CI runs (CI set, as .ci/run does, which installs the extra) a missing
    one fails the test, elsewhere (the dev extra alone) it is skipped with the install that brings it."""
    tools = ("mkdocs", "mkdocs_jupyter", "mkdocstrings", "material")
    missing = [m for m in tools if importlib.util.find_spec(m) is None]
    if missing and os.environ.get("CI"):
        pytest.fail(f"CI without the docs extra ({', '.join(missing)} missing): pip install -e '.[docs]'")
    if missing:
        pytest.skip(f"the docs extra is not installed ({', '.join(missing)}): pip install -e '.[docs]'")


def test_the_documentation_site_builds_without_warnings(tmp_path):
    """`mkdocs build --strict` (mkdocs.yml): every page and API page, any warning an error, no page of docs/ left
    out of the nav, every notebook a page. The notebooks are rendered as stored here (OED_DOCS_EXECUTE=false):
    the test above executes them, and .ci/run builds the site with them executed and checks their plots."""
    _docs_tools_or_skip()
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "OED_DOCS_EXECUTE": "false"}
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                          cwd=root, capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    site = tmp_path / "site"
    for path in NOTEBOOKS:  # every notebook is a page of the site, its markdown cells on it
        page = site / "notebooks" / path.stem / "index.html"
        title = next(line for line in path.read_text().splitlines() if line.startswith("# # "))[4:]
        assert page.is_file() and html.escape(title, quote=False) in page.read_text(), path.name
    # mkdocs.yml makes a page of docs/ left out of the nav a warning, which --strict turns into the failure above
    assert "not included in the \"nav\"" not in done.stderr
    # the API reference is generated from the docstrings: the model interface's own docstring is on its page
    from oed.core.model import PDEModel

    first_line = PDEModel.__doc__.strip().splitlines()[0]
    api = (site / "api" / "model" / "index.html").read_text()
    assert "PDEModel" in api and html.escape(first_line, quote=False) in api, first_line
