"""The true system of an online experiment (section 5.2, step 2): the PDE at theta_true, sampled with noise.

`PDESimulator` solves the model once, at `theta_true` on its own grid, and
then samples each sensor's actual path on a global clock t_k = k * dt
(dt = `sample_every`, k = 1, 2, ...): a step over (t_start, t_end] takes the
samples with t_start < t_k <= t_end, so successive steps neither repeat nor
skip one. Each sample is z = y(x_j(t_k), t_k) + sigma_j * e[j, k] with e[j, k]
the k-th standard normal of a generator seeded by (seed, j): the noise of a
sample depends on the seed, the sensor's index j and the clock index k only,
never on how the horizon is cut into steps.

What it approximates: the paper's measurements of the real field (eq. 4 at
discrete times, white Gaussian noise). The "real field" is the model on a grid
finer than the design's, so that an estimator on the design grid meets a model
error as it would in practice. Default grid: nx = 90, nt = 180 (h = 1/91,
dt = 1/180), 1.5x the design's default 60 x 120 in each direction: with the
scheme's second order, its error in y is (60/90)^2 = 0.44 of the design grid's,
and one solve takes about a second. The online cases give the truth a
discretization of its own instead: 89 x 89 nodes and 1200 Crank-Nicolson steps,
Richardson-extrapolated, every 6th step kept (`store_every`), against a design
model on 61 x 61 nodes and 400 steps with a Rannacher start; sharing the
model's time grid, as they did before (200 steps each), let the model's early
time error (1e-3 at t <= 0.05) cancel in the residuals. The truth is within
2e-5 of two converged references, 6e-6 from t = 0.02 on
(`python benchmarks/truth_online.py`, docs/online.md). Between grid nodes the field is evaluated
as the model's `Solution` does (diffusion: cubic splines in space, O(h^4);
linear in time, O(dt^2)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from oed.core.validate import integer, number
from oed.core.validate import sigma as check_sigma
from oed.closedloop.measurements import Measurements
from oed.closedloop.simulator import Simulator
from oed.core.fleet import Sensor
from oed.core.model import Actuator, PDEModel, Solution
from oed.errors import InputError

__all__ = ["PDESimulator", "SimulatorSettings", "TRUTH_GRID"]

# The default grid of the true system (see the module docstring).
TRUTH_GRID = {"nx": 90, "nt": 180}
# Clock ticks within this fraction of dt of a step's end belong to that step:
# t_end = 0.3 with dt = 0.1 must take the sample at 3 * 0.1 = 0.30000000000000004.
CLOCK_TOLERANCE = 1e-9


@dataclass(frozen=True)
class SimulatorSettings:
    """The true system's settings, checked when built."""

    # no defaults: the simulator builds it from its PDESimulatorOptions, where they are declared
    theta_true: tuple[float, ...]
    sample_every: float
    seed: int
    horizon: float
    noise: bool
    grid: dict

    def __post_init__(self):
        number(self.sample_every, "simulator.sample_every", low=0.0, low_open=True, note="the sampling interval")
        number(self.horizon, "simulator.horizon", low=0.0, low_open=True)
        if self.sample_every > self.horizon:
            raise InputError("simulator.sample_every",
                             f"must be <= the horizon {self.horizon}, got {self.sample_every}")
        integer(self.seed, "simulator.seed", low=0)
        if not isinstance(self.noise, bool):
            raise InputError("simulator.noise", f"must be true or false, got {self.noise!r}")
        if not isinstance(self.grid, dict):
            raise InputError("simulator.grid", f"must be a table of the model's grid options, got {self.grid!r}")


@dataclass
class PDESimulatorOptions:
    """What `PDESimulator` takes after model_factory and theta_true: its [online.simulator] table (`noise`,
    `grid`) and what the loop sets itself (`sample_every`, `seed`, `horizon`, `actuators`: never offered as
    options of the table). The fields' order is the order in which they may also be given positionally."""

    sample_every: float = 0.01
    seed: int = 0
    horizon: float = 1.0
    actuators: Sequence[Actuator] = ()
    noise: bool = True
    grid: dict | None = None


class PDESimulator(Simulator):
    """The true system: `setup()` solves the PDE at theta_true once; `make_step` samples it.

    model_factory(**grid) builds the model of the truth: the design's model
    class or plugin factory with its options bound (e.g. `Diffusion2D`, or
    ``functools.partial(factory, **case_model_options)``); `grid` (default
    `TRUTH_GRID`) is passed to it. theta_true must be admissible for the model
    (diffusion: kappa > 0 in the whole domain). Samples every `sample_every`
    on the global clock, with noise of each sensor's sigma from `seed`
    (`noise=False`: exact samples, to check an estimator).
    """

    Options = PDESimulatorOptions  # after the two positional arguments, model_factory and theta_true

    def __init__(self, model_factory: Callable[..., PDEModel], theta_true: Sequence[float], *positional, **options):
        opts = PDESimulatorOptions(*positional, **options)
        if not callable(model_factory):
            raise InputError("simulator.model_factory", "must build the model: a model class or factory")
        try:
            theta = tuple(float(v) for v in np.atleast_1d(np.asarray(theta_true, dtype=float)))
        except (TypeError, ValueError):
            raise InputError("simulator.theta_true", f"must be an array of numbers, got {theta_true!r}") from None
        self.settings = SimulatorSettings(theta, opts.sample_every, opts.seed, opts.horizon, opts.noise,
                                          dict(TRUTH_GRID) if opts.grid is None else opts.grid)
        self.model: PDEModel = model_factory(**self.settings.grid)
        self.model.check_admissible(np.asarray(self.settings.theta_true), "simulator.theta_true")
        self.actuators = tuple(opts.actuators)
        self.solution: Solution | None = None
        self.now = 0.0  # the end of the last step: where the next one starts
        self._streams: dict[int, np.ndarray] = {}
        self._ticks = int(math.floor(self.settings.horizon / self.settings.sample_every + CLOCK_TOLERANCE))

    @property
    def dt(self) -> float:
        return float(self.settings.sample_every)

    def setup(self) -> "PDESimulator":
        """Solve the truth on [0, horizon] (the one PDE solve of the simulator)."""
        self.solution = self.model.solve(np.asarray(self.settings.theta_true), self.settings.horizon, self.actuators)
        return self

    def resume_at(self, t: float) -> None:
        """Continue at t as if the steps up to t had been taken (the noise is a function of the clock)."""
        if self.solution is None:
            raise RuntimeError("PDESimulator.resume_at: call setup() first")
        if not (isinstance(t, (int, float)) and 0 <= t <= self.settings.horizon):
            raise InputError("t", f"must lie in [0, {self.settings.horizon:g}], got {t!r}")
        self.now = float(t)

    def clock(self, t_start: float, t_end: float) -> np.ndarray:
        """The clock indices k >= 1 with t_start < k dt <= t_end (up to CLOCK_TOLERANCE dt)."""
        first = math.floor(t_start / self.dt + CLOCK_TOLERANCE) + 1
        last = math.floor(t_end / self.dt + CLOCK_TOLERANCE)
        return np.arange(max(first, 1), last + 1)

    def noise(self, sensor_index: int, ticks: np.ndarray) -> np.ndarray:
        """Standard normal e[j, k] for sensor j at clock indices k: a function of (seed, j, k) alone."""
        stream = self._streams.get(sensor_index)
        if stream is None:
            rng = np.random.default_rng(np.random.SeedSequence(self.settings.seed, spawn_key=(sensor_index,)))
            stream = self._streams[sensor_index] = rng.standard_normal(self._ticks)
        return stream[ticks - 1]

    def make_step(self, t_start: float, t_end: float, sensors: Sequence[Sensor]) -> Measurements:
        """Samples of each sensor along its path on (t_start, t_end], ordered by time, then sensor.

        t_start must be where the last step ended (0 for the first); sensors are
        indexed by their position in `sensors`, so pass the fleet in the same
        order at every step.
        """
        if self.solution is None:
            raise RuntimeError("PDESimulator.make_step: call setup() first")
        t_start, t_end = self._check_step(t_start, t_end)
        sensors = list(sensors)
        for j, sensor in enumerate(sensors):
            check_sigma(getattr(sensor, "sigma", None), f"sensors[{j}].sigma")
        ticks = self.clock(t_start, t_end)
        self.now = t_end
        if not sensors or ticks.size == 0:
            return Measurements.empty(self.model.domain.dim)
        times = ticks * self.dt
        n, count = len(sensors), ticks.size
        positions = np.stack([s.path.position(times) for s in sensors], axis=1)  # (count, n, d)
        for j, sensor in enumerate(sensors):
            outside = ~self.model.domain.contains(positions[:, j])
            if np.any(outside):
                k = int(np.argmax(outside))
                raise InputError(f"sensors[{j}].path", f"is at {positions[k, j].tolist()} at t = {times[k]:g}, "
                                 f"outside the domain {self.model.domain}")
        index = np.tile(np.arange(n), count)
        t_all = np.repeat(times, n)
        x_all = positions.reshape(count * n, -1)
        values = self.solution.evaluate(x_all, t_all).y
        sigma = np.array([float(s.sigma) for s in sensors])[index]
        if self.settings.noise:
            noise = np.stack([self.noise(j, ticks) for j in range(n)], axis=1).reshape(-1)
            values = values + sigma * noise
        return Measurements(t_all, index, x_all, values, sigma)

    def _check_step(self, t_start: Any, t_end: Any) -> tuple[float, float]:
        # number() takes int and float (float64 is one); a numpy float32 is a time here too
        t_start, t_end = (number(float(value) if isinstance(value, np.floating) else value, name)
                          for name, value in (("t_start", t_start), ("t_end", t_end)))
        tolerance = CLOCK_TOLERANCE * self.dt
        if abs(t_start - self.now) > tolerance:
            raise InputError("t_start", f"must be where the last step ended, t = {self.now:g} (the true system "
                             f"runs forward without gaps), got {t_start:g}")
        if not t_end > t_start:
            raise InputError("t_end", f"must be > t_start = {t_start:g}, got {t_end:g}")
        if t_end > self.settings.horizon + tolerance:
            raise InputError("t_end", f"must be <= the horizon {self.settings.horizon:g}, got {t_end:g}")
        return t_start, t_end
