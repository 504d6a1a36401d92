"""Design: from a `DesignProblem` to the best `Plan`.

`planner` is the planner interface and its `Plan`; `search` is the global phase (many cheap starts on the
cheap models of `search_models`, over the feasible path knots of `knots`, their optima clustered into the
`Landscape` of `landscape`); `multistart` is the driver
`optimize(problem, planner)` behind ``oed run``, with its `DesignResult`. The driver's names are also
this package's own (`oed.design.optimize`, `oed.design.load_result`, ...), imported on first use.
"""

import importlib

_DRIVER = ("optimize", "DesignResult", "load_result", "StartReport", "Start", "AsFound", "as_found",
           "distinct_optima", "given_paths", "knots_cannot_express", "STACKED", "Stacked")


def __getattr__(name):
    if name in _DRIVER:
        return getattr(importlib.import_module("oed.design.multistart"), name)
    raise AttributeError(f"module 'oed.design' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_DRIVER))
