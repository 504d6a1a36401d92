"""The old import paths of the modules that moved into oed's subpackages (as Pyomo's relocated modules).

`MOVED` is the one table of them. `import oed` puts a finder on `sys.meta_path` that answers for exactly these
names, so no file stands at an old path: importing one (``import oed.loop``, ``from oed.fim import ...``) warns
once with a DeprecationWarning naming the new place and gives the new module itself, so every object, private
names included, is the same under both names and a patch through the old name reaches the code.
``python -m OLD`` runs the new module as a script.

A name that moved on from a module still standing (`MOVED_NAMES`) is given by that module's ``__getattr__``
through `moved_name`, with the same kind of warning.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings
from types import ModuleType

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

#: names that left a module for another one, by the module they left (its new path: `oed.loop` is
#: `oed.closedloop.loop`): the basin rule's names went to `oed.closedloop.basin`, the kinds of optima that
#: derive from others to `oed.design.landscape`
MOVED_NAMES = {
    "oed.closedloop.loop": {"BASIN_RULES": "oed.closedloop.basin", "WHERE": "oed.closedloop.basin"},
    "oed.design.search": {"DERIVED": "oed.design.landscape"},
}


def moved_name(module: str, name: str):
    """A module's ``__getattr__`` for the names that left it (`MOVED_NAMES`): the object from its new module,
    with a DeprecationWarning naming that place; any other name is an AttributeError, as without it."""
    new = MOVED_NAMES.get(module, {}).get(name)
    if new is None:
        raise AttributeError(f"module {module!r} has no attribute {name!r}")
    # stacklevel 3: the line that read the name, past this function and the module's __getattr__
    warnings.warn(f"{module}.{name} moved to {new}.{name}; import it from there", DeprecationWarning, stacklevel=3)
    return getattr(importlib.import_module(new), name)


class _Relocated(importlib.abc.MetaPathFinder, importlib.abc.InspectLoader):
    """Finds the old names of `MOVED` and loads each as its new module."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec) -> ModuleType:
        new = MOVED[spec.name]
        # stacklevel 2 names the line that imported the old path: the import system's own frames are skipped
        warnings.warn(f"{spec.name} moved to {new}; import it from there", DeprecationWarning, stacklevel=2)
        return importlib.import_module(new)

    def exec_module(self, module: ModuleType) -> None:
        """The new module ran when it was imported; nothing is left to run."""

    def get_source(self, fullname: str) -> str:
        """For ``python -m OLD``: run the new module as ``__main__``."""
        new = MOVED[fullname]
        return (f"import runpy, warnings\n"
                f"warnings.warn('{fullname} moved to {new}; run python -m {new}', DeprecationWarning, stacklevel=1)\n"
                f"runpy.run_module({new!r}, run_name='__main__', alter_sys=True)\n")


def install() -> None:
    """Put the finder of the old paths on `sys.meta_path` (once)."""
    if not any(isinstance(finder, _Relocated) for finder in sys.meta_path):
        sys.meta_path.append(_Relocated())
