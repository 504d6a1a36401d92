"""A third-party `oed` plugin for the tests: a criterion, a PDE model and a planner.

- criterion "G": G(M) = lambda_max(M^-1) = 1 / lambda_min(M), the longest axis of
  the confidence ellipsoid, squared. Minimized, like every `oed` criterion.
- model "decay2d": an analytic field y = theta1 phi(x) (1 - exp(-theta2 t)) with
  phi = sin(pi x1) sin(pi x2), so that its sensitivities and FIM are known in
  closed form (the tests integrate them independently).
- planner "stay_put": keeps every designed sensor at its start; the smallest
  planner the contract allows.
- planner "needs_missing": lazily registered, needs a package that is not installed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oed import hookimpl
from oed.core.criteria import Criterion
from oed.core.geometry import Box, Window
from oed.core.model import Discretization, FieldValues, Parameter, PDEModel, Solution
from oed.core.problem import Trajectories
from oed.design.planner import Plan, Planner
from oed.plugins import NoOptions, lazy


class GLike(Criterion):
    """G-like: lambda_max(M^-1) = 1/lambda_min(M)."""

    name = "G"
    description = "lambda_max(M^-1) = 1/lambda_min(M)"

    def value(self, fim):
        lam = float(np.linalg.eigvalsh(fim)[0])
        return 1.0 / lam if lam > 0 else np.inf

    def gradient(self, fim):
        # d(1/lambda) = -dlambda / lambda^2 and dlambda = v^T dM v for a
        # simple smallest eigenvalue with unit eigenvector v.
        values, vectors = np.linalg.eigh(fim)
        v = vectors[:, 0]
        return -np.outer(v, v) / values[0] ** 2


class DecaySolution(Solution):
    def __init__(self, theta, horizon, steps):
        self.theta = np.asarray(theta, dtype=float)
        self.times = np.linspace(0.0, horizon, steps + 1)
        self.parameter_names = ("amplitude", "rate")
        self.discretization = Discretization("closed form", {"steps": steps}, 99, 99, "exact field; trapezoid FIM")

    def evaluate(self, x, t, gradient=False):
        x = np.atleast_2d(x)
        t = np.broadcast_to(np.asarray(t, dtype=float), (x.shape[0],))
        a, k = self.theta
        phi = np.sin(np.pi * x[:, 0]) * np.sin(np.pi * x[:, 1])
        grow, slope = 1 - np.exp(-k * t), a * t * np.exp(-k * t)
        out = FieldValues(y=a * phi * grow, g=np.column_stack([phi * grow, phi * slope]))
        if gradient:
            dphi = np.pi * np.column_stack([np.cos(np.pi * x[:, 0]) * np.sin(np.pi * x[:, 1]),
                                            np.sin(np.pi * x[:, 0]) * np.cos(np.pi * x[:, 1])])
            out.dy = (a * grow)[:, None] * dphi
            out.dg = np.stack([grow[:, None] * dphi, slope[:, None] * dphi], axis=1)
        return out


@dataclass(frozen=True)
class DecayOptions:
    steps: int = 400


class Decay2D(PDEModel):
    """An analytic field y = theta1 sin(pi x1) sin(pi x2) (1 - exp(-theta2 t)) with exact sensitivities."""

    name = "decay2d"
    Options = DecayOptions
    domain = Box((0.0, 0.0), (1.0, 1.0))

    def __init__(self, steps: int = 400):
        self.steps = int(steps)
        self.parameters = (Parameter("amplitude", 1.0, 1e-6, 1e6), Parameter("rate", 2.0, 1e-6, 1e6))

    def solve(self, theta=None, horizon=1.0, actuators=()):
        theta = self.nominal_theta if theta is None else self.check_theta(theta, "model.theta")
        return DecaySolution(theta, horizon, self.steps)


class StayPut(Planner):
    """Keeps every designed sensor at its start: the smallest planner the contract allows."""

    Options = NoOptions

    def __init__(self, registry):
        self.problem = None

    def setup(self, problem):
        self.problem = problem

    def make_step(self, theta, window: Window, start_state=None, prior_fim=None, warm=None) -> Plan:
        problem = self.problem
        times = np.array([window.t0, window.tf])
        positions = np.repeat(problem.starts(window.t0)[:, None, :], 2, axis=1)
        check = problem.recheck(Trajectories(times, positions), theta, window, prior_fim)
        n = len(problem.designed)
        return Plan(window=window, times=times, names=problem.names, roles=("sensor",) * n,
                    states=tuple(positions), controls=tuple(np.zeros((2, 0)) for _ in range(n)),
                    positions=positions, theta=np.asarray(theta, float), criterion=problem.criterion.name,
                    status="not optimized", optimal=True, iterations=0, fim_model=check.fim, fim_hifi=check.fim,
                    criteria_model=check.criteria, criteria_hifi=check.criteria)


@hookimpl
def oed_criteria():
    return {"G": GLike}


@hookimpl
def oed_models():
    return {"decay2d": Decay2D}


@hookimpl
def oed_planners():
    return {"stay_put": StayPut,
            "needs_missing": lazy("oed_demo_plugin.missing:Planner", "a planner whose dependency is not installed")}
