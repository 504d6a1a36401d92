"""oed: optimal experiment design for PDE systems with mobile sensors and actuators.

The data flow, one subpackage per stage::

    core:       model (PDE) -> Solution (y, g = dy/dtheta) -> fim -> criteria -> problem
    design:     planner, global search, the multi-start driver -> plan
    closedloop: (online) simulator -> measurements -> estimator -> next plan
    cases (case files in), io (files, run folders, cache out), study (sweeps of cases)

Plugins add models, criteria, vehicles, planners and solvers through the
hooks in `oed.hookspecs`, marked with `oed.hookimpl`. The Python interface
(`oed.load_case`, `oed.evaluate`, `oed.optimize`, `oed.run`, `oed.certify`,
`oed.load_result`, `oed.plot_result`, ...) is `oed.api`, imported on first use so that
``import oed`` stays light.

The building blocks a plugin or a notebook needs are exported here too, each
from the one module that defines it (`_EXPORTS`): the interfaces a plugin
implements (`oed.Criterion`, `oed.PDEModel`, `oed.Solution`, `oed.Parameter`,
`oed.FieldValues`, `oed.Discretization`), the geometry (`oed.Box`,
`oed.Window`, `oed.Path`), a sensor (`oed.Sensor`), eq. 8 itself
(`oed.fisher_information`), the plugin registry (`oed.discover`,
`oed.default_registry`, `oed.lazy`) and the error of a bad input
(`oed.InputError`).
"""

import importlib

import pluggy

from oed._version import __version__  # noqa: F401  (the package's version, read by pyproject.toml too)
from oed import _moved

_moved.install()  # the modules' old paths (`oed._moved.MOVED`) still import, with a warning

hookimpl = pluggy.HookimplMarker("oed")

_API = ("load_case", "parse_case", "evaluate", "design_problem", "build_planner", "optimize", "run", "load_result", "plot_case", "plot_result",
        "summary", "online", "certify", "robust_score")

_EXPORTS = {  # name -> the module that defines it, imported on first use
    "Criterion": "oed.core.criteria",
    "PDEModel": "oed.core.model", "Solution": "oed.core.model", "Parameter": "oed.core.model", "FieldValues": "oed.core.model",
    "Discretization": "oed.core.model",
    "Box": "oed.core.geometry", "Window": "oed.core.geometry", "Path": "oed.core.geometry",
    "Sensor": "oed.core.fleet",
    "fisher_information": "oed.core.fim",
    "discover": "oed.plugins", "default_registry": "oed.plugins", "lazy": "oed.plugins",
    "InputError": "oed.errors",
}


def __getattr__(name):
    if name in _API:
        from oed import api  # deferred: the interface imports the whole core, and `import oed` stays light

        return getattr(api, name)
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'oed' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_API) + list(_EXPORTS))
