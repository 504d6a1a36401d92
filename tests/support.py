"""Shared helpers of the tests: plugins from the installed registry, problems built in one line."""

from __future__ import annotations

import numpy as np

from oed.core.geometry import Path
from oed.core.problem import DesignProblem, Distances, Vehicle
from oed.core.problem import criteria_values as _criteria_values
from oed.design.multistart import optimize
from oed.plugins import default_registry
from oed_diffusion.model import Diffusion2D

REGISTRY = default_registry()
CRITERIA = REGISTRY.criteria()
SECTION_6_2_THETA = (0.1, -0.05, 0.2)  # theta of section 6.2 (the actuator cases)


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



def actuator_problem(model, sensors, n_actuators, starts=None, fixed=False, min_distance=0.0, to_sensors=0.0,
                     keep_out=(), designed_sensors=False, region=None):
    """Given (or designed) sensors and free (or fixed) actuators on `model` (section 6.2's theta)."""
    region = region or model.domain
    starts = starts if starts is not None else [[0.3, 0.3], [0.7, 0.7], [0.3, 0.7]][:n_actuators]
    vehicles = []
    for j, p in enumerate(sensors):
        vehicles.append(Vehicle("sensor", f"s{j + 1}", Path.static(p), vehicle() if designed_sensors else None,
                                True, 1.0, None, region if designed_sensors else None, j))
    for k in range(n_actuators):
        source = model.actuator(Path.static(starts[k]), f"a{k + 1}", {}, f"actuators[{k}]")
        vehicles.append(Vehicle("actuator", f"a{k + 1}", source.path, vehicle(), fixed, 1.0, source, region, k))
    return DesignProblem(model, vehicles, CRITERIA["D"], theta=SECTION_6_2_THETA, criteria=CRITERIA,
                         keep_out=keep_out, distances=Distances(0.0, min_distance, to_sensors))


TABLE1_SETUP3_SENSORS = [[0.1, 0.7], [0.5, 0.2], [0.6, 0.4]]  # Table 1, setup 3: three static sensors


def basins_problem():
    """Table 1's setup 3 on a coarse grid (one actuator, free start): a dense scan (200 starts) finds the best
    basin at Psi_D ~ -26.28 (the actuator ending at the sensor (0.1, 0.7)) with about a quarter of the starts;
    the reduced-space planner from its default start, the actuator at rest at (0.3, 0.3), ends in a basin about
    1.3 worse, and random starts end in one of three others about 0.9 worse."""
    model = Diffusion2D(forcing="none", nominal=(0.1, -0.05, 0.2), nx=9, nt=20)
    return actuator_problem(model, TABLE1_SETUP3_SENSORS, 1, starts=[[0.3, 0.3]])

def planner(name, **options):
    return REGISTRY.create("planners", name, "design.planner", options, REGISTRY)


def run(problem, planner_, **kw):
    """The multi-start driver of `oed run`: the best plan, as a DesignResult."""
    return optimize(problem, planner_, **kw)


def given_actuators_case(case_path, trajectories: dict, out, model: dict | None = None):
    """The case file with its actuators on given paths (`trajectories`: "times" and "actuators" {name: points},
    as design.json holds them), and the sensors named in its "sensors" too, and `model` keys changed, written to
    `out` (for `oed evaluate`)."""
    import sys
    from pathlib import Path

    import tomli_w

    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib

    data = tomllib.loads(Path(case_path).read_text())
    data["model"].update(model or {})
    for entry in data["actuators"]:
        for key in ("static", "waypoints"):
            entry.pop(key, None)
        entry["times"] = list(trajectories["times"])
        entry["points"] = trajectories["actuators"][entry["name"]]
    for entry in data["sensors"]:
        if entry["name"] in trajectories.get("sensors", {}):
            for key in ("static", "waypoints"):
                entry.pop(key, None)
            entry["times"] = list(trajectories["times"])
            entry["points"] = trajectories["sensors"][entry["name"]]
    Path(out).write_text(tomli_w.dumps(data))
    return Path(out)


def modal_g_error(case_path, modes: int) -> float:
    """max over the parameters of max |g_modal - g| / max |g| at the case's sensors over t: the modal model with
    `modes` modes stepped like the full model (Crank-Nicolson, the same nt) against the full PDE solution."""
    from oed.api import load_case

    case = load_case(case_path)
    full = case.solve()
    modal = case.model.modal_model(case.theta, modes)
    t, _, g_modal = modal.simulate(case.actuators, case.horizon, full.times.size - 1)
    error, scale = 0.0, 0.0
    for sensor in case.sensors:
        x = sensor.path.position(t)
        exact = full.evaluate(x, t).g
        approx = np.einsum("kr,kir->ki", modal.mode_values(x), g_modal)
        error = np.maximum(error, np.abs(approx - exact).max(axis=0))
        scale = np.maximum(scale, np.abs(exact).max(axis=0))
    return float((error / scale).max())


#: a coarse online case (Fig. 2a's fleet, the wave forcing; 11 x 11 nodes, 20 steps; the truth on 17 x 17, 60)
ONLINE_TINY = """\
title = "online, coarse"
[model]
name = "diffusion2d"
theta = [0.1, 0.6, 0.8]
forcing = "wave"
[grid]
nx = 11
nt = 20
[horizon]
tf = 1.0
[[sensors]]
name = "s1"
static = [0.1, 0.1]
sigma = 1e-3
[[sensors]]
name = "s2"
static = [0.1, 0.5]
sigma = 1e-3
[[sensors]]
name = "s3"
static = [0.1, 0.9]
sigma = 1e-3
[design]
criterion = "D"
[design.vehicle]
name = "single_integrator"
max_speed = 0.7
[design.planner]
nfe = 6
ncp = 2
[design.search]
starts = 12
segments = 10
converge = 3
hops = 0
[online]
theta_true = [0.15, 0.5, 0.7]
replan_every = 0.25
sample_every = 0.05
latency = 0
seed = 0
strategy = "interlaced"
[online.simulator]
grid = {nx = 17, nt = 60}
"""
