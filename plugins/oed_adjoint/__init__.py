"""The reduced-space planner: every designed vehicle's path knots, Psi and its exact gradient from the PDE.

Registered lazily: discovering plugins imports nothing of it.
"""

from oed import hookimpl
from oed.plugins import lazy


@hookimpl
def oed_planners():
    return {"reduced_space": lazy("oed_adjoint.planner:ReducedSpacePlanner",
                                  "Path knots of sensors and actuators, exact Psi and adjoint gradient of the full PDE, "
                                  "SLSQP or Ipopt; reports the projected-gradient norm")}
