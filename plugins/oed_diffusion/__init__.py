"""The 2-D diffusion model of the paper (eqs. 46-49, 52-54) as an `oed` plugin."""

from oed import hookimpl
from oed_diffusion.model import Diffusion2D


@hookimpl
def oed_models():
    return {"diffusion2d": Diffusion2D}


__all__ = ["Diffusion2D"]
