"""The old import paths of the modules that moved into oed's subpackages still work: each warns once,
naming the new place, and gives the very objects of the new module."""

import importlib
import inspect
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

MOVED = {
    "oed.model": "oed.core.model", "oed.geometry": "oed.core.geometry", "oed.fleet": "oed.core.fleet",
    "oed.fim": "oed.core.fim", "oed.criteria": "oed.core.criteria", "oed.gradients": "oed.core.gradients",
    "oed.problem": "oed.core.problem", "oed.reduced": "oed.core.reduced", "oed.spline": "oed.core.spline",
    "oed.packing": "oed.core.packing", "oed.vehicles": "oed.core.vehicles", "oed.evaluation": "oed.core.evaluation",
    "oed.planner": "oed.design.planner", "oed.search": "oed.design.search",
    "oed.search_models": "oed.design.search_models",
    "oed.simulator": "oed.closedloop.simulator", "oed.measurements": "oed.closedloop.measurements",
    "oed.estimator": "oed.closedloop.estimator", "oed.strategy": "oed.closedloop.strategy",
    "oed.loop": "oed.closedloop.loop", "oed.experiment": "oed.closedloop.experiment",
    "oed.online_run": "oed.closedloop.online_run",
    "oed.case": "oed.cases.case", "oed.validate": "oed.core.validate",
    "oed.cases.validate": "oed.core.validate",
    "oed.storage": "oed.io.storage", "oed.runs": "oed.io.runs", "oed.cache": "oed.io.cache",
    "oed.interrupt": "oed.io.interrupt", "oed.progress": "oed.io.progress",
    "oed.montecarlo": "oed.study.montecarlo",
}


def _import_fresh(old: str):
    """Import `old` as if for the first time, returning the module and the warnings it raised."""
    sys.modules.pop(old, None)
    parent, _, child = old.rpartition(".")
    vars(sys.modules[parent]).pop(child, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        __import__(old)  # an import statement's own call, so that the warning names this file
    return sys.modules[old], [w for w in caught if issubclass(w.category, DeprecationWarning)]


@pytest.mark.parametrize("old, new", sorted(MOVED.items()))
def test_an_old_path_warns_where_it_went_and_gives_the_same_objects(old, new):
    target = importlib.import_module(new)
    module, caught = _import_fresh(old)
    assert [str(w.message) for w in caught] == [f"{old} moved to {new}; import it from there"]
    assert caught[0].filename == __file__  # the importer is named, not the shim or the import system
    assert module is target
    defined = [name for name, value in vars(target).items()
               if not name.startswith("_") and getattr(value, "__module__", None) == new]
    assert defined  # each moved module defines something public
    for name in defined:
        assert getattr(importlib.import_module(old), name) is getattr(target, name)
    namespace: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        exec(f"from {old} import {defined[0]} as found", namespace)
    assert namespace["found"] is getattr(target, defined[0])


def test_the_top_floor_holds_the_front_only_and_every_old_path_is_in_the_table():
    """No file stands at an old path: oed's top level is the front (and the two private helpers), and each
    module of a subpackage that used to sit at the top answers to its old name through `oed._moved.MOVED`."""
    from oed._moved import MOVED as table

    assert table == MOVED
    # robust_commands and plot_commands: the command line's robust-design options and `oed plot`, apart so that
    # cli.py stays under 500 lines
    front = {"__init__", "__main__", "_moved", "_version", "api", "cli", "errors", "hookspecs", "plot_commands", "plotting",
             "plugins", "robust_commands"}
    assert {p.stem for p in (ROOT / "oed").glob("*.py")} == front
    for old, new in MOVED.items():
        assert (ROOT / (new.replace(".", "/") + ".py")).is_file(), new
        assert not (ROOT / (old.replace(".", "/") + ".py")).exists(), old


def test_the_design_package_still_offers_the_drivers_names_without_a_warning():
    """`oed.design` was the module of the multi-start driver; it is the design package now, whose face
    gives the driver's names (`oed.design.optimize`, ...) from `oed.design.multistart`."""
    import oed.design.multistart as multistart

    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        import oed.design

        for name in oed.design._DRIVER:
            assert getattr(oed.design, name) is getattr(multistart, name)
        from oed.design import load_result, optimize

    assert optimize is multistart.optimize and load_result is multistart.load_result
    assert set(oed.design._DRIVER) <= set(dir(oed.design))
    public = {name for name, value in vars(multistart).items() if not name.startswith("_")
              and (inspect.isfunction(value) or inspect.isclass(value)) and value.__module__ == multistart.__name__}
    assert public <= set(oed.design._DRIVER)
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        oed.design.nothing  # noqa: B018


def test_python_m_oed_montecarlo_still_runs_the_table_and_says_where_it_went():
    result = subprocess.run([sys.executable, "-W", "default", "-m", "oed.montecarlo"], capture_output=True,
                            text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 2, result.stderr
    assert "oed.montecarlo moved to oed.study.montecarlo" in result.stderr
    assert "usage: python -m oed.study.montecarlo STUDY_FOLDER" in result.stderr


#: names that left their module after it moved (the old path and name -> the module they live in now)
MOVED_NAMES = {("oed.loop", "BASIN_RULES"): "oed.closedloop.basin", ("oed.loop", "WHERE"): "oed.closedloop.basin",
               ("oed.search", "DERIVED"): "oed.design.landscape"}


@pytest.mark.parametrize("old, name", sorted(MOVED_NAMES))
def test_a_name_that_moved_on_is_read_through_its_old_path_with_a_warning_naming_its_place(old, name):
    new = MOVED_NAMES[old, name]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        module = importlib.import_module(old)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        found = getattr(module, name)
    assert found is getattr(importlib.import_module(new), name)
    assert len(caught) == 1 and issubclass(caught[0].category, DeprecationWarning)
    assert f"moved to {new}.{name}" in str(caught[0].message) and caught[0].filename == __file__
    namespace: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        exec(f"from {old} import {name} as found", namespace)
    assert namespace["found"] is found
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        module.nothing  # noqa: B018
