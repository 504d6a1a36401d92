"""Advection-diffusion-reaction on triangular finite elements (scikit-fem) as an `oed` plugin.

Registered through the entry-point group `oed` like any third party's plugin;
the model module (and scikit-fem) is imported only when a case uses it.
"""

from oed import hookimpl
from oed.plugins import lazy


@hookimpl
def oed_models():
    return {"fem": lazy("oed_fem.model:FEMModel",
                        "Advection-diffusion-reaction on P1/P2 triangles (scikit-fem), exact forward sensitivities "
                        "and discrete adjoint")}
