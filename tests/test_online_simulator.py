"""Tests of the online experiment's true system and of the FIM of samples (plugins/oed_online).

Truths: the grid values of an independently solved model (a static sensor on a
grid node sampled at the time nodes), the paths' closed-form positions, the
clock's integer arithmetic (every tick once, whatever the cut), the moments of
the standard normal, and for the FIM of samples, eq. 8 integrated on a fine
time grid with the Euler-Maclaurin end term of the right Riemann sum.
"""

from __future__ import annotations

import numpy as np
import pytest

from oed.core.fim import fisher_information, information_rate
from oed.core.fleet import Path, Sensor
from oed.errors import InputError
from oed.plugins import default_registry
from oed_diffusion.model import Diffusion2D
from oed_online import Measurements, PDESimulator, sample_information

THETA_TRUE = (0.15, 0.5, 0.7)  # kappa >= 0.15 in the domain; theta^0 of section 6.1 is (0.1, 0.6, 0.8)
GRID = {"nx": 20, "nt": 40}  # coarse: each solve takes ~10 ms


def fleet(sigmas=(1e-3, 1e-3, 1e-3)) -> list[Sensor]:
    """Three sensors from Fig. 2a's starts along bent paths across the domain."""
    paths = [Path.waypoints([[0.1, 0.1], [0.5, 0.3], [0.9, 0.2]], 0.0, 1.0),
             Path.waypoints([[0.1, 0.5], [0.6, 0.5], [0.8, 0.6]], 0.0, 1.0),
             Path.waypoints([[0.1, 0.9], [0.4, 0.7], [0.9, 0.8]], 0.0, 1.0)]
    return [Sensor(p, s, f"s{j + 1}") for j, (p, s) in enumerate(zip(paths, sigmas))]


def simulator(**options) -> PDESimulator:
    settings = {"sample_every": 0.02, "grid": GRID, **options}
    return PDESimulator(Diffusion2D, THETA_TRUE, **settings).setup()


# -- what is sampled ------------------------------------------------------------

def test_noise_free_samples_are_the_grid_values_of_the_truth():
    model = Diffusion2D(**GRID)
    i, j = 7, 12  # a grid node: the spline reproduces node values
    node = [model.nodes[i], model.nodes[j]]
    sim = simulator(noise=False, sample_every=1.0 / GRID["nt"])  # the clock hits every time node
    data = sim.make_step(0.0, 1.0, [Sensor(Path.static(node), 0.1)])
    truth = model.solve(THETA_TRUE)  # solved again, independently of the simulator
    assert len(data) == GRID["nt"]
    np.testing.assert_allclose(data.times, truth.times[1:], rtol=0, atol=1e-15)
    np.testing.assert_allclose(data.values, truth.node_fields[1:, 0, i, j], rtol=1e-12, atol=1e-14)
    assert np.all(data.sigma == 0.1) and np.all(data.sensor == 0)


def test_samples_follow_each_sensors_actual_path():
    sim = simulator(noise=False, sample_every=0.05)
    diagonal = Sensor(Path(np.array([0.0, 1.0]), np.array([[0.1, 0.1], [0.9, 0.7]])), 1e-3)
    data = sim.make_step(0.0, 1.0, fleet() + [diagonal])
    t = 0.05 * np.arange(1, 21)
    mine = data.of_sensor(3)
    np.testing.assert_allclose(mine.times, t, rtol=0, atol=1e-15)
    np.testing.assert_allclose(mine.positions, np.column_stack([0.1 + 0.8 * t, 0.1 + 0.6 * t]), atol=1e-15)
    # ordered by time, then sensor; four sensors per tick
    assert np.all(np.diff(data.times) >= 0) and data.sensor.tolist()[:8] == [0, 1, 2, 3, 0, 1, 2, 3]


def test_default_truth_grid_is_finer_than_the_design_grid():
    sim = PDESimulator(Diffusion2D, THETA_TRUE)  # no setup: no solve
    design = Diffusion2D()
    assert (sim.model.nx, sim.model.nt) == (90, 180)
    assert sim.model.nx > design.nx and sim.model.nt > design.nt


# -- the clock and the noise --------------------------------------------------------

CUTS = ([0.0, 0.1 + 0.2, 0.35, 0.7, 1.0],  # 0.1 + 0.2 = 0.30000000000000004 > 3 * 0.1 in floating point
        [0.0, 0.01, 0.3, 0.30000000000000004, 0.61, 0.99, 1.0],
        list(np.linspace(0.0, 1.0, 8)))


@pytest.mark.parametrize("cut", CUTS)
def test_segments_never_repeat_or_skip_and_noise_ignores_the_cut(cut):
    sensors = fleet((1e-3, 2e-3, 5e-3))
    whole = simulator(sample_every=0.01, seed=7).make_step(0.0, 1.0, sensors)
    sim = simulator(sample_every=0.01, seed=7)
    parts = Measurements.concatenate([sim.make_step(a, b, sensors) for a, b in zip(cut[:-1], cut[1:])])
    assert len(whole) == 100 * 3
    ticks = np.round(parts.times / 0.01).astype(int)
    assert sorted(zip(ticks, parts.sensor)) == [(k, j) for k in range(1, 101) for j in range(3)]  # each once
    for name in ("times", "sensor", "positions", "values", "sigma"):
        np.testing.assert_array_equal(getattr(parts, name), getattr(whole, name), err_msg=name)


def test_noise_is_standard_normal_times_sigma_and_depends_on_the_seed():
    sigmas = (1e-3, 1e-2, 0.1)
    exact = simulator(sample_every=1e-3, noise=False).make_step(0.0, 1.0, fleet(sigmas))
    noisy = simulator(sample_every=1e-3, seed=3).make_step(0.0, 1.0, fleet(sigmas))
    other = simulator(sample_every=1e-3, seed=4).make_step(0.0, 1.0, fleet(sigmas))
    again = simulator(sample_every=1e-3, seed=3).make_step(0.0, 1.0, fleet(sigmas))
    np.testing.assert_array_equal(noisy.values, again.values)
    e = (noisy.values - exact.values) / noisy.sigma
    n = e.size // 3
    for j in range(3):  # per sensor: mean 0 and variance 1, within 4 standard errors of n = 1000 samples
        ej = e[noisy.sensor == j]
        assert abs(ej.mean()) < 4 / np.sqrt(n)
        assert abs(ej.var() - 1) < 4 * np.sqrt(2 / n)
    assert abs(np.corrcoef(e[noisy.sensor == 0], e[noisy.sensor == 1])[0, 1]) < 4 / np.sqrt(n)  # independent sensors
    assert abs(np.corrcoef(e[:-3], e[3:])[0, 1]) < 4 / np.sqrt(e.size)  # white in time
    assert not np.any(other.values == noisy.values)


# -- bad input ---------------------------------------------------------------------

@pytest.mark.parametrize("options, field", [
    ({"theta_true": (-0.1, 0.05, 0.05)}, "simulator.theta_true"),  # kappa(0, 0) = -0.1
    ({"theta_true": (0.1, -0.6, 0.2)}, "simulator.theta_true"),  # kappa(1, 0) = -0.5
    ({"theta_true": (0.1, 0.6)}, "simulator.theta_true"),
    ({"sample_every": 0.0}, "simulator.sample_every"),
    ({"sample_every": -0.01}, "simulator.sample_every"),
    ({"sample_every": float("nan")}, "simulator.sample_every"),
    ({"sample_every": 2.0}, "simulator.sample_every"),
    ({"seed": -1}, "simulator.seed"),
    ({"seed": 1.5}, "simulator.seed"),
    ({"horizon": 0.0}, "simulator.horizon"),
    ({"grid": {"nx": 2}}, "model.nx"),
])
def test_bad_settings_name_their_field(options, field):
    settings = {"theta_true": THETA_TRUE, "sample_every": 0.02, "grid": GRID, **options}
    theta = settings.pop("theta_true")
    with pytest.raises(InputError) as err:
        PDESimulator(Diffusion2D, theta, **settings)
    assert err.value.field == field


def test_sigma_must_be_positive():
    with pytest.raises(InputError) as err:
        Sensor(Path.static([0.5, 0.5]), sigma=0.0, name="s1")
    assert err.value.field == "s1.sigma"

    class Raw:  # not an oed Sensor: the simulator checks sigma itself
        path, sigma = Path.static([0.5, 0.5]), -1e-3

    with pytest.raises(InputError) as err:
        simulator().make_step(0.0, 0.1, [fleet()[0], Raw()])
    assert err.value.field == "sensors[1].sigma"
    with pytest.raises(InputError) as err:
        Measurements([0.1], [0], [[0.5, 0.5]], [1.0], [0.0])
    assert err.value.field == "measurements.sigma"


def test_steps_must_follow_each_other_inside_the_horizon():
    sim = simulator()
    with pytest.raises(InputError) as err:
        sim.make_step(0.1, 0.2, fleet())  # the first step starts at 0
    assert err.value.field == "t_start"
    sim.make_step(0.0, 0.5, fleet())
    for t_start, t_end, field in ((0.4, 0.6, "t_start"), (0.5, 0.5, "t_end"), (0.5, 1.5, "t_end")):
        with pytest.raises(InputError) as err:
            sim.make_step(t_start, t_end, fleet())
        assert err.value.field == field
    outside = Sensor(Path(np.array([0.5, 1.0]), np.array([[0.5, 0.5], [1.5, 0.5]])), 1e-3)
    with pytest.raises(InputError) as err:
        sim.make_step(0.5, 1.0, [fleet()[0], outside])
    assert err.value.field == "sensors[1].path"


def test_plugins_are_registered_and_built_from_a_table():
    reg = default_registry()
    assert reg.get("simulators", "pde", "name").factory is PDESimulator
    sim = default_registry().create("simulators", "pde", "online.simulator",
                                    {"sample_every": 0.05, "seed": 1, "grid": GRID}, Diffusion2D, list(THETA_TRUE))
    assert sim.settings.sample_every == 0.05 and sim.model.nx == GRID["nx"]
    with pytest.raises(InputError) as err:
        default_registry().create("simulators", "pde", "online.simulator", {"sample_evry": 0.05},
                                  Diffusion2D, list(THETA_TRUE))
    assert err.value.field == "online.simulator.sample_evry"


# -- the FIM of samples and eq. 8 -------------------------------------------------------

@pytest.fixture(scope="module")
def design_solution():
    return Diffusion2D(**GRID).solve(THETA_TRUE)


def test_sample_fim_is_the_sum_of_outer_products(design_solution):
    data = simulator(sample_every=0.1).make_step(0.0, 1.0, fleet((1e-3, 2e-3, 4e-3)))
    by_hand = np.zeros((3, 3))
    for t, x, s in zip(data.times, data.positions, data.sigma):
        g = design_solution.evaluate(x[None, :], np.array([t])).g[0]
        by_hand += np.outer(g, g) / s**2
    np.testing.assert_allclose(sample_information(design_solution, data), by_hand, rtol=1e-13)
    assert np.all(sample_information(design_solution, Measurements.empty()) == 0)


def test_sample_fim_on_the_time_nodes_is_eq8_plus_the_end_term(design_solution):
    """With samples on the solution's time nodes, dt * sum = trapezoid (eq. 8 as oed.core.fim computes it)
    + dt/2 rate(1) - dt/2 rate(0), exactly (rate(0) = 0: zero initial state)."""
    sensors = fleet((1e-3, 2e-3, 4e-3))
    dt = 1.0 / GRID["nt"]
    data = simulator(sample_every=dt, noise=False).make_step(0.0, 1.0, sensors)
    end = information_rate(design_solution, sensors, np.array([1.0]))[0]
    np.testing.assert_allclose(dt * sample_information(design_solution, data) - dt / 2 * end,
                               fisher_information(design_solution, sensors), rtol=1e-10)


def test_sample_fim_tends_to_eq8_over_dt(design_solution):
    """dt * M_samples / M_eq8 -> 1 at first order, second order with the end term (module docstring)."""
    sensors = fleet((1e-3, 2e-3, 4e-3))
    fine = np.linspace(0.0, 1.0, GRID["nt"] * 64 + 1)  # eq. 8 of the solution's interpolant, nearly exact
    eq8 = np.trapezoid(information_rate(design_solution, sensors, fine), fine, axis=0)
    end = information_rate(design_solution, sensors, np.array([1.0]))[0]
    plain, corrected, ratios = [], [], []
    for n in (80, 160, 320, 640):  # coarser sampling is not yet asymptotic (the wave moves across the domain)
        dt = 1.0 / n
        data = simulator(sample_every=dt, noise=False).make_step(0.0, 1.0, sensors)
        scaled = dt * sample_information(design_solution, data)
        plain.append(np.abs(scaled - eq8).max() / np.abs(eq8).max())
        corrected.append(np.abs(scaled - dt / 2 * end - eq8).max() / np.abs(eq8).max())
        ratios.append(np.diag(scaled) / np.diag(eq8))
    order_plain = np.log2(np.array(plain[:-1]) / plain[1:])
    order_corrected = np.log2(np.array(corrected[:-1]) / corrected[1:])
    assert np.all(order_plain > 0.9), order_plain  # measured 1.54, 1.38, 1.24 -> 1
    assert np.all(np.abs(order_corrected - 2) < 0.2), order_corrected  # measured 2.00, 2.02, 2.07
    # |ratio - 1| measured 2.0e-3, 8.4e-4, 3.8e-4, 1.8e-4
    assert np.all(np.abs(np.array(ratios) - 1) < 3e-3) and np.all(np.abs(ratios[-1] - 1) < 3e-4)


def test_truth_driven_by_actuators_with_the_case_options_bound():
    """The case route: the model factory with its [model] options bound, the case's actuators passed on."""
    import functools

    from oed_diffusion.model import GaussianSource

    source = GaussianSource(Path.waypoints([[0.2, 0.2], [0.8, 0.8]], 0.0, 1.0), "a1")
    factory = functools.partial(Diffusion2D, forcing="none")
    sim = PDESimulator(factory, THETA_TRUE, sample_every=1.0 / GRID["nt"], noise=False, grid=GRID,
                       actuators=[source]).setup()
    model = Diffusion2D(forcing="none", **GRID)
    i, j = 10, 10
    data = sim.make_step(0.0, 1.0, [Sensor(Path.static([model.nodes[i], model.nodes[j]]), 1e-3)])
    truth = model.solve(THETA_TRUE, 1.0, [source])
    np.testing.assert_allclose(data.values, truth.node_fields[1:, 0, i, j], rtol=1e-12, atol=1e-14)
    assert data.values.max() > 1.0  # the source drives the field (no wave: forcing 'none')
