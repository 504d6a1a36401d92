"""Pyomo.dae planners of the optimal-measurement problem (eqs. 35-43) and NLP solvers.

Everything is registered lazily: discovering plugins does not import Pyomo.
"""

from oed import hookimpl
from oed.plugins import lazy


@hookimpl
def oed_planners():
    return {"pyomo_dae": lazy("oed_pyomo.planner:PyomoDaePlanner",
                              "Sensor trajectories by pyomo.dae collocation of eqs. 35-43 (Ipopt), NLP built once per run"),
            "pyomo_modal": lazy("oed_pyomo.modal:PyomoModalPlanner",
                                "Actuators and joint designs by pyomo.dae collocation of a modal reduced model of the "
                                "actuated (y, g) system (Ipopt), polished at full fidelity")}


@hookimpl
def oed_solvers():
    return {"casadi-ipopt": lazy("oed_pyomo.nlsolve:CasadiIpopt", "Ipopt bundled with CasADi, via Pyomo's NL writer")}
