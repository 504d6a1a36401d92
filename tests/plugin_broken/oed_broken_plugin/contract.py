"""Model plugins that break the model contract, each in one way (tests/test_hostile_inputs.py and
benchmarks/hostile_inputs.py point an entry point here): the paper's diffusion model whose solutions return
a NaN g, g of the wrong shape, g transposed, a dict instead of FieldValues; and one whose solve raises."""

import numpy as np

from oed import hookimpl
from oed.core.model import FieldValues, Solution
from oed_diffusion.model import Diffusion2D


class Broken(Solution):
    """A diffusion solution whose evaluate breaks the contract as `how` says."""

    def __init__(self, inner, how):
        self.inner, self.how = inner, how
        self.times, self.discretization = inner.times, inner.discretization
        self.theta, self.parameter_names = inner.theta, inner.parameter_names

    def evaluate(self, x, t, gradient=False):
        values = self.inner.evaluate(x, t, gradient)
        if self.how == "nan":
            return FieldValues(values.y, np.full_like(values.g, np.nan), values.dy, values.dg)
        if self.how == "shape":
            return FieldValues(values.y, values.g[:, :-1], values.dy, values.dg)
        if self.how == "transposed":
            return FieldValues(values.y, values.g.T.copy(), values.dy, values.dg)
        return {"y": values.y, "g": values.g}


def broken(how):
    class Model(Diffusion2D):
        name = f"{how}2d"

        def solve(self, theta=None, horizon=1.0, actuators=()):
            if how == "raises":
                raise KeyError("a bug inside the plugin's solve")
            return Broken(super().solve(theta, horizon, actuators), how)

    Model.__name__ = Model.__qualname__ = f"{how.capitalize()}Model"
    return Model


@hookimpl
def oed_models():
    return {f"{how}2d": broken(how) for how in ("nan", "shape", "transposed", "dict", "raises")}
