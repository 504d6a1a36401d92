"""The teaching notebooks (docs/notebooks/*.py, jupytext percent format) run as tests.

Each is converted with jupytext and executed by nbclient in a kernel of this
interpreter (a kernelspec written into a temporary folder, so that no
installed "python3" kernel of another environment is picked up). Every
notebook asserts the numbers it teaches, so a notebook that breaks, or whose
numbers drift from their independent values, fails here with the cell's
traceback.
"""

import json
import sys
from pathlib import Path

import pytest

jupytext = pytest.importorskip("jupytext")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

from jupyter_client.kernelspec import KernelSpecManager  # noqa: E402
from jupyter_client.manager import KernelManager  # noqa: E402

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


def test_the_documentation_site_builds_without_warnings(tmp_path):
    """`mkdocs build --strict` (mkdocs.yml): every page, notebook and API page, any warning an error."""
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocs_jupyter")
    pytest.importorskip("mkdocstrings")
    import subprocess

    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                          cwd=root, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    for page in ("index.html", "notebooks/03_mobile_actuators/index.html", "api/model/index.html"):
        assert (tmp_path / "site" / page).is_file(), page
    assert "PDEModel" in (tmp_path / "site" / "api" / "model" / "index.html").read_text()
