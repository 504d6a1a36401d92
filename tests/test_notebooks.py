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
    client.execute()  # raises CellExecutionError, with the cell and its traceback, on any failure
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
