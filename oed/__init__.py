"""oed: optimal experiment design for PDE systems with mobile sensors and actuators.

The data flow, one module per stage::

    model (PDE) -> Solution (y, g = dy/dtheta) -> fim -> criteria -> problem -> planner -> plan
                -> (online) measurements -> estimator -> next plan

Plugins add models, criteria, vehicles, planners and solvers through the
hooks in `oed.hookspecs`, marked with `oed.hookimpl`. The Python interface
(`oed.load_case`, `oed.evaluate`, `oed.optimize`, `oed.run`, `oed.load_result`,
`oed.plot_result`, ...) is `oed.api`, imported on first use so that
``import oed`` stays light.
"""

import pluggy

hookimpl = pluggy.HookimplMarker("oed")

__version__ = "0.2.0"

_API = ("load_case", "parse_case", "evaluate", "design_problem", "build_planner", "optimize", "run", "load_result", "plot_case", "plot_result",
        "summary", "online")


def __getattr__(name):
    if name in _API:
        from oed import api

        return getattr(api, name)
    raise AttributeError(f"module 'oed' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_API))
