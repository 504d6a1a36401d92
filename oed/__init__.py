"""oed: optimal experiment design for PDE systems with mobile sensors and actuators.

The data flow, one module per stage::

    model (PDE) -> Solution (y, g = dy/dtheta) -> fim -> criteria -> design (optimizer) -> estimate

Plugins add models, criteria, vehicles, transcriptions and solvers through the
hooks in `oed.hookspecs`, marked with `oed.hookimpl`.
"""

import pluggy

hookimpl = pluggy.HookimplMarker("oed")

__version__ = "0.1.0"
