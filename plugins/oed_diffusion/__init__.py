"""The 2-D diffusion model of the paper (eqs. 46-49, 52-54) as an `oed` plugin (imported when first used)."""

from oed import hookimpl
from oed.plugins import lazy


@hookimpl
def oed_models():
    return {"diffusion2d": lazy("oed_diffusion.model:Diffusion2D",
                                "The paper's diffusion model (eqs. 46-49, 52-54), with exact forward sensitivities")}
