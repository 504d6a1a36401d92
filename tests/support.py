"""Shared helpers of the tests: plugins from the installed registry, problems built in one line."""

from __future__ import annotations

import numpy as np

from oed.design import optimize
from oed.plugins import default_registry
from oed.problem import DesignProblem
from oed.problem import criteria_values as _criteria_values

REGISTRY = default_registry()
CRITERIA = REGISTRY.criteria()


def criteria_values(fim, names=None) -> dict:
    """Every installed criterion of `fim` (or those named)."""
    return _criteria_values(fim, {n: CRITERIA[n] for n in (names or CRITERIA)})


def vehicle(name="single_integrator", **options):
    return REGISTRY.create("vehicles", name, "design.vehicle", options)


def sensor_problem(model, starts, criterion="D", vehicle_name="single_integrator", vehicle_options=None,
                   solution=None, theta=(0.1, 0.6, 0.8), **kw) -> DesignProblem:
    """N mobile sensors on `model` (its `solution` at theta put into the problem's cache when given)."""
    problem = DesignProblem.for_sensors(model, starts, CRITERIA[criterion],
                                        vehicle(vehicle_name, **(vehicle_options or {})), theta=theta,
                                        criteria=CRITERIA, **kw)
    if solution is not None:
        assert np.array_equal(solution.theta, problem.theta)
        problem.remember(solution)
    return problem


def planner(name, **options):
    return REGISTRY.create("planners", name, "design.planner", options, REGISTRY)


def run(problem, planner_, **kw):
    """The multi-start driver of `oed run`: the best plan, as a DesignResult."""
    return optimize(problem, planner_, **kw)
