"""The online experiment of section 5: its interfaces, the data they exchange, and the case's [online] table.

Section 5.2's interlaced scheme is a loop over segments [t_k, t_k+1] of the
horizon, of three components, each with one lifecycle (configure, ``setup()``,
then ``make_step(...)`` once per segment)::

    planner    oed.planner.Planner  trajectories for an estimate of theta over the rest [t_k, tf]
    simulator  Simulator            the true system, measured along the vehicles' actual paths (eq. 4, sampled)
    estimator  Estimator            theta re-estimated from all data so far (eqs. 44-45)

A `Strategy` (a plugin: ``interlaced``, ``open_loop``, ``oracle``) drives them,
one segment per ``make_step()``: measure along the active plan, estimate,
re-plan. This module holds what the core knows of it: the interfaces, the data
they exchange (`Measurements`, `Estimate`, the `Segment` record), the case
file's ``[online]`` table (`OnlineSettings`) and the assembly of an
`Experiment` from a case, every field checked before any solve. The run
itself (run folder, checkpoints, resume, Ctrl-C, results) is `oed.online_run`.

One scale for past and planned information. The estimator's data are samples
every dt = ``sample_every`` with noise sigma each; their Fisher information is
`sample_information` (a sum over samples). Eq. 8 integrates over time, so a
sensor of sigma has (1/dt) times less information per unit time there than its
samples carry. The experiment therefore plans with sensors of sigma sqrt(dt)
(`Experiment.problem`): eq. 8 of the remaining window then counts the samples
the plan will take (to first order in dt, `oed_online.measurements`), and the
prior, the information of the data so far at theta_hat, is added in the same
unit.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from oed.errors import InputError
from oed.model import Solution
from oed.validate import SIGMA_RANGE, sigmas as check_sigmas

__all__ = ["Estimate", "Estimator", "Experiment", "Measurements", "OnlineSettings", "Segment", "Simulator",
           "Strategy", "build_experiment", "online_settings", "sample_information"]

# -- the data ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Measurements:
    """P samples: times (P,), sensor index (P,), positions (P, d), values (P,), sigma (P,).

    `sensor[p]` is the index of the sensor in the fleet the simulator was
    given; `sigma[p]` > 0 is the standard deviation of that sample's noise.
    """

    times: np.ndarray
    sensor: np.ndarray
    positions: np.ndarray
    values: np.ndarray
    sigma: np.ndarray

    def __post_init__(self):
        times = np.atleast_1d(np.asarray(self.times, dtype=float))
        count = times.size
        sensor = np.atleast_1d(np.asarray(self.sensor))
        positions = np.asarray(self.positions, dtype=float)
        if positions.ndim == 1 and count == 0:
            positions = positions.reshape(0, max(positions.size, 1))
        positions = np.atleast_2d(positions)
        values = np.atleast_1d(np.asarray(self.values, dtype=float))
        sigma = np.atleast_1d(np.asarray(self.sigma, dtype=float))
        for name, array in (("sensor", sensor), ("positions", positions), ("values", values), ("sigma", sigma)):
            if array.shape[0] != count:
                raise InputError(f"measurements.{name}", f"needs {count} entries (one per time), got {array.shape[0]}")
        if sensor.size and (not np.issubdtype(sensor.dtype, np.integer) or sensor.min() < 0):
            raise InputError("measurements.sensor", "must be sensor indices, integers >= 0")
        for name, array in (("times", times), ("positions", positions), ("values", values)):
            if not np.all(np.isfinite(array)):
                raise InputError(f"measurements.{name}", "must be finite numbers")
        check_sigmas(sigma, "measurements.sigma")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "sensor", sensor.astype(int))
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "sigma", sigma)

    @classmethod
    def empty(cls, dim: int = 2) -> "Measurements":
        return cls(np.zeros(0), np.zeros(0, dtype=int), np.zeros((0, dim)), np.zeros(0), np.zeros(0))

    @classmethod
    def concatenate(cls, parts: Sequence["Measurements"]) -> "Measurements":
        """All samples of `parts`, in order (an experiment's segments joined)."""
        parts = list(parts)
        if not parts:
            return cls.empty()
        dims = {p.dim for p in parts if len(p)}
        if len(dims) > 1:
            raise InputError("measurements.positions", f"parts have positions of different dimensions {sorted(dims)}")
        dim = dims.pop() if dims else parts[0].dim
        return cls(np.concatenate([p.times for p in parts]),
                   np.concatenate([p.sensor for p in parts]),
                   np.concatenate([p.positions.reshape(-1, dim) for p in parts]),
                   np.concatenate([p.values for p in parts]),
                   np.concatenate([p.sigma for p in parts]))

    def __add__(self, other: "Measurements") -> "Measurements":
        return Measurements.concatenate([self, other])

    def __len__(self) -> int:
        return self.times.size

    @property
    def dim(self) -> int:
        return self.positions.shape[1]

    def of_sensor(self, index: int) -> "Measurements":
        """The samples taken by sensor `index`."""
        keep = self.sensor == index
        return Measurements(self.times[keep], self.sensor[keep], self.positions[keep], self.values[keep],
                            self.sigma[keep])

    def first(self, count: int) -> "Measurements":
        """The first `count` samples (those of the first segments, in the order they were taken)."""
        return Measurements(self.times[:count], self.sensor[:count], self.positions[:count], self.values[:count],
                            self.sigma[:count])

    def after(self, count: int) -> "Measurements":
        """The samples after the first `count` (those not yet given to an estimator, say)."""
        return Measurements(self.times[count:], self.sensor[count:], self.positions[count:], self.values[count:],
                            self.sigma[count:])

    def arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        return {f"{prefix}{name}": getattr(self, name) for name in ("times", "sensor", "positions", "values", "sigma")}

    @classmethod
    def from_arrays(cls, arrays, prefix: str = "") -> "Measurements":
        return cls(*(np.asarray(arrays[f"{prefix}{name}"]) for name in ("times", "sensor", "positions", "values",
                                                                         "sigma")))


def sample_information(solution: Solution, measurements: Measurements) -> np.ndarray:
    """M = sum_p g(x_p, t_p) g(x_p, t_p)^T / sigma_p^2 at the solution's theta: the FIM of the samples.

    Only positions, times and sigma are used, not the values. Relation to eq. 8:
    dt * M ~ M_eq8 at first order in the sampling interval dt (see
    `oed_online.measurements`).
    """
    m = len(solution.parameter_names)
    if len(measurements) == 0:
        return np.zeros((m, m))
    g = solution.evaluate(measurements.positions, measurements.times).g / measurements.sigma[:, None]
    return g.T @ g


@dataclass(frozen=True)
class Estimate:
    """One re-estimation of theta.

    On success, theta_hat is the estimate, covariance its approximate
    covariance (for least squares (J^T J)^-1 there) and solution the model's
    `Solution` at theta_hat (reuse it: it is the fit's own solve). On failure
    (success False, status names why), theta_hat, covariance and solution are
    those of the previous estimate, kept, and `attempted` is where the failed
    fit stopped.

    residual_norm is ||r|| of the standardized residuals at theta_hat over all
    n_data samples; iterations counts accepted steps, evaluations the residual
    evaluations, solves the PDE solves among them (pde_seconds their time),
    rejected the trial points outside the admissible set or where the solver
    failed (no solve).
    """

    theta_hat: np.ndarray
    covariance: np.ndarray | None
    success: bool
    status: str
    message: str
    residual_norm: float
    n_data: int
    iterations: int
    evaluations: int
    solves: int
    rejected: int
    seconds: float
    solution: Solution | None
    attempted: np.ndarray | None = None
    pde_seconds: float = 0.0

    @property
    def standard_errors(self) -> np.ndarray | None:
        return None if self.covariance is None else np.sqrt(np.diag(self.covariance))

    @property
    def reduced_chi2(self) -> float:
        """||r||^2 / (n - m): about 1 when the model fits and the sigmas are right."""
        dof = self.n_data - self.theta_hat.size
        return self.residual_norm**2 / dof if dof > 0 else math.nan

    def summary(self) -> str:
        errors = self.standard_errors
        if errors is None:
            theta = ", ".join(f"{v:.6g}" for v in self.theta_hat)
        else:
            theta = ", ".join(f"{v:.6g} +- {e:.2g}" for v, e in zip(self.theta_hat, errors))
        state = "ok" if self.success else "FAILED, previous estimate kept"
        return (f"theta = ({theta}) [{state}: {self.status}] |r| = {self.residual_norm:.4g} "
                f"over {self.n_data} samples, "
                f"{self.iterations} iterations, {self.solves} solves, {self.rejected} rejected, {self.seconds:.2f} s")

    def to_dict(self) -> dict:
        """Everything but the solution, as plain JSON values (a checkpoint's record)."""
        return {"theta_hat": self.theta_hat.tolist(),
                "covariance": None if self.covariance is None else np.asarray(self.covariance).tolist(),
                "success": self.success, "status": self.status, "message": self.message,
                "residual_norm": self.residual_norm, "n_data": self.n_data, "iterations": self.iterations,
                "evaluations": self.evaluations, "solves": self.solves, "rejected": self.rejected,
                "seconds": self.seconds, "pde_seconds": self.pde_seconds,
                "attempted": None if self.attempted is None else np.asarray(self.attempted).tolist()}

    @classmethod
    def from_dict(cls, data: dict, solution: Solution | None = None) -> "Estimate":
        return cls(np.array(data["theta_hat"], dtype=float),
                   None if data["covariance"] is None else np.array(data["covariance"], dtype=float),
                   bool(data["success"]), data["status"], data["message"],
                   math.nan if data["residual_norm"] is None else float(data["residual_norm"]), int(data["n_data"]),
                   int(data["iterations"]), int(data["evaluations"]), int(data["solves"]), int(data["rejected"]),
                   float(data["seconds"]), solution,
                   None if data.get("attempted") is None else np.array(data["attempted"], dtype=float),
                   float(data.get("pde_seconds", 0.0)))


@dataclass
class Segment:
    """What happened in one segment (t0, t] of an online experiment: the record a run keeps and prints.

    `estimate` and `plan` are None when the strategy did not estimate or re-plan
    at t. `seconds` splits the compute time at t by stage (pde, least_squares,
    refit, ipopt, ...; `total` is estimate + re-plan, `measure` the true system's
    sampling, which is the world's time, not ours). `notes` say what went wrong
    and what was kept instead (a failed estimate, a failed re-plan).
    """

    index: int
    t0: float
    t: float
    samples: int
    samples_total: int
    theta_hat: list[float]
    covariance: list | None
    estimate: dict | None = None
    plan: dict | None = None
    seconds: dict = field(default_factory=dict)
    pde_solves: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "Segment":
        return cls(**data)


# -- the components ------------------------------------------------------------------------------


class Simulator(ABC):
    """The true system (section 5.2, step 2): ``setup()`` once, ``make_step(t0, t1, sensors)`` per segment."""

    @abstractmethod
    def setup(self) -> "Simulator":
        """Prepare the truth (e.g. one PDE solve at theta_true)."""

    @abstractmethod
    def make_step(self, t_start: float, t_end: float, sensors: Sequence) -> Measurements:
        """The samples each `oed.fleet.Sensor` takes along its path on (t_start, t_end], with noise of its sigma.

        A step starts where the last one ended; steps never repeat or skip a sample.
        """

    @abstractmethod
    def resume_at(self, t: float) -> None:
        """After `setup`, continue as if steps up to t had been taken (the noise depends on time, not on steps)."""


class Estimator(ABC):
    """Re-estimation of theta from all data so far (section 5.1): ``setup()``, ``make_step(new data)`` per segment.

    `data` holds every sample given so far; `estimate` is the last successful
    `Estimate` (None before one), from which the next step starts.
    """

    data: Measurements
    estimate: Estimate | None

    @property
    @abstractmethod
    def theta(self) -> np.ndarray:
        """The current estimate: theta0 until a step succeeds."""

    @abstractmethod
    def setup(self) -> "Estimator":
        """Forget all data."""

    @abstractmethod
    def make_step(self, measurements: Measurements) -> Estimate:
        """Add the new measurements and re-estimate; a failed fit returns success False and keeps the previous one."""

    @abstractmethod
    def restore(self, data: Measurements, estimate: Estimate | None) -> None:
        """After `setup`, continue from `data` and the last successful `estimate` (a checkpoint's)."""


class Strategy(ABC):
    """Drives an online experiment segment by segment: ``setup(experiment)``, then ``make_step()`` until `done`.

    ``setup`` prepares the components and makes the first plan; each
    ``make_step()`` runs one segment (measure along the active plan, and as the
    strategy decides, estimate and re-plan) and returns its `Segment`.
    `checkpoint()` is everything needed to continue (plain JSON values and numpy
    arrays), `restore(experiment, state, arrays)` continues from it as if never
    stopped, and `result()` is the run's summary and arrays.
    """

    name: str = ""

    @abstractmethod
    def setup(self, experiment: "Experiment") -> None:
        """Set the components up and make the first plan (before the experiment starts)."""

    @abstractmethod
    def make_step(self) -> Segment:
        """One segment: measure, estimate, re-plan (as the strategy decides)."""

    @property
    @abstractmethod
    def done(self) -> bool:
        """Whether the horizon is over."""

    @property
    @abstractmethod
    def segments(self) -> list[Segment]:
        """The segments so far."""

    @abstractmethod
    def checkpoint(self) -> tuple[dict, dict[str, np.ndarray]]:
        """(JSON-able state, arrays): all that `restore` needs."""

    @abstractmethod
    def restore(self, experiment: "Experiment", state: dict, arrays: dict[str, np.ndarray]) -> None:
        """Instead of `setup`: continue from a checkpoint."""

    @abstractmethod
    def result(self) -> tuple[dict, dict[str, np.ndarray]]:
        """(summary, arrays) of the run so far: see `oed.online_run` for the keys `oed online --json` promises."""


# -- the [online] table -----------------------------------------------------------------------------

ONLINE_KEYS = {"theta_true", "replan_every", "replan_times", "sample_every", "latency", "seed", "strategy",
               "simulator", "estimator"}
DEFAULT_SIMULATOR = "pde"
DEFAULT_ESTIMATOR = "least_squares"
DEFAULT_STRATEGY = "interlaced"
DEFAULT_REPLAN_EVERY = 0.1  # fraction of the horizon (section 6.3 does not say; our choice)
DEFAULT_SAMPLE_EVERY = 0.01  # fraction of the horizon (not stated in the paper; our choice)
#: bounds on the work of one run, checked before any solve: every segment re-plans and re-estimates (about
#: a second each), and each sensor's samples are held in memory and fitted together
MAX_SEGMENTS = 1000
MAX_SAMPLES_PER_SENSOR = 100_000
# keys the loop passes to the simulator and estimator itself; a plugin table must not repeat them
_GIVEN = {"simulator": {"theta_true", "sample_every", "seed", "horizon", "actuators", "model_factory"},
          "estimator": {"model", "theta0", "horizon", "actuators"}}


@dataclass(frozen=True)
class OnlineSettings:
    """The case's [online] table, checked (docs/case-files.md).

    `boundaries` are the segment ends 0 = t_0 < t_1 < ... < t_K = tf: the
    re-plan times plus the two ends of the horizon. `latency` is in segments:
    0, a plan made from data up to t_k acts at t_k (the paper); 1, it acts at
    t_k+1 and the vehicles follow the previous plan meanwhile.
    """

    theta_true: np.ndarray
    boundaries: tuple[float, ...]
    sample_every: float
    latency: int
    seed: int
    strategy: str
    simulator: tuple[str, dict]
    estimator: tuple[str, dict]

    @property
    def replan_times(self) -> tuple[float, ...]:
        return self.boundaries[1:-1]


def online_settings(case, registry, seed: int | None = None) -> OnlineSettings:
    """The [online] table of a case, every field checked; `seed` (e.g. --seed) replaces online.seed."""
    from oed.validate import no_unknown_keys, number, table, text, vector

    if not case.online:
        raise InputError("online", "required: the [online] table (theta_true, replan_every, sample_every, ...; "
                         "docs/case-files.md)")
    data = case.online
    no_unknown_keys(data, ONLINE_KEYS, "online")
    tf = case.horizon
    if "theta_true" not in data:
        raise InputError("online.theta_true", "required: the parameters of the true system")
    theta_true = case.model.check_theta(vector(data["theta_true"], "online.theta_true"), "online.theta_true")
    case.model.check_admissible(theta_true, "online.theta_true")
    if "replan_every" in data and "replan_times" in data:
        raise InputError("online.replan_times", "give either replan_every or replan_times, not both")
    if "replan_times" in data:
        times = vector(data["replan_times"], "online.replan_times") if data["replan_times"] else np.zeros(0)
        if np.any(times <= 0) or np.any(times >= tf) or np.any(np.diff(times) <= 0):
            raise InputError("online.replan_times", f"must increase strictly inside the horizon (0, {tf:g}), "
                             f"got {times.tolist()}")
        if times.size >= MAX_SEGMENTS:
            raise InputError("online.replan_times", f"may hold at most {MAX_SEGMENTS - 1} times (at most "
                             f"{MAX_SEGMENTS} segments), got {times.size}")
        inner = [float(t) for t in times]
    else:
        every = number(data.get("replan_every", DEFAULT_REPLAN_EVERY * tf), "online.replan_every", low=0.0,
                       low_open=True)
        if not tf / MAX_SEGMENTS <= every <= tf:
            raise InputError("online.replan_every", f"must lie in [{tf / MAX_SEGMENTS:g}, {tf:g}] (the horizon / "
                             f"{MAX_SEGMENTS}, at most {MAX_SEGMENTS} segments, to the horizon), got {every:g}")
        count = int(math.floor(tf / every * (1 + 1e-12)))
        inner = [float(f"{k * every:.12g}") for k in range(1, count + 1)]
        inner = [t for t in inner if t < tf * (1 - 1e-12)]
    sample_every = number(data.get("sample_every", DEFAULT_SAMPLE_EVERY * tf), "online.sample_every", low=0.0,
                          low_open=True)
    if not tf / MAX_SAMPLES_PER_SENSOR <= sample_every <= tf:
        raise InputError("online.sample_every", f"must lie in [{tf / MAX_SAMPLES_PER_SENSOR:g}, {tf:g}] (the "
                         f"horizon / {MAX_SAMPLES_PER_SENSOR}, at most {MAX_SAMPLES_PER_SENSOR} samples per "
                         f"sensor, to the horizon), got {sample_every:g}")
    latency = data.get("latency", 0)
    if isinstance(latency, bool) or latency not in (0, 1):
        raise InputError("online.latency", f"must be 0 (a plan acts at once, as in the paper) or 1 (one segment "
                         f"later), got {latency!r}")
    chosen = data.get("seed", 0) if seed is None else seed
    field_name = "--seed" if seed is not None else "online.seed"
    if isinstance(chosen, bool) or not isinstance(chosen, int) or chosen < 0:
        raise InputError(field_name, f"must be an integer >= 0, got {chosen!r}")
    strategy = text(data.get("strategy", DEFAULT_STRATEGY), "online.strategy")
    registry.get("strategies", strategy, "online.strategy")
    parts = {}
    for kind, default in (("simulator", DEFAULT_SIMULATOR), ("estimator", DEFAULT_ESTIMATOR)):
        options = dict(table(data, kind, where="online"))
        name = options.pop("name", default)
        registry.get(f"{kind}s", name, f"online.{kind}.name")
        for key in options:
            if key in _GIVEN[kind]:
                raise InputError(f"online.{kind}.{key}", "is set by the experiment (from [online], [model] and "
                                 "[horizon]); give it there")
        parts[kind] = (name, options)
    return OnlineSettings(theta_true, (0.0, *inner, float(tf)), float(sample_every), int(latency), int(chosen),
                          strategy, parts["simulator"], parts["estimator"])


# -- the experiment ----------------------------------------------------------------------------------


@dataclass
class Experiment:
    """Everything an online run needs, built from a case and checked, nothing solved yet.

    `problem` is the case's design problem with each sensor's sigma scaled by
    sqrt(sample_every), so that eq. 8 counts samples (module docstring);
    `sigmas` are the sensors' own, for the samples.
    """

    case: Any
    settings: OnlineSettings
    problem: Any  # oed.problem.DesignProblem
    planner: Any  # oed.planner.Planner, not yet set up
    simulator: Simulator
    estimator: Estimator
    strategy: Strategy
    sigmas: tuple[float, ...]

    @property
    def horizon(self) -> float:
        return self.settings.boundaries[-1]


def build_experiment(case, registry, seed: int | None = None) -> Experiment:
    """The experiment a case describes ([online] and [design]), every field checked before any solve."""
    from oed.case import design_spec, planner_from_case, planner_table
    from oed.problem import DesignProblem

    settings = online_settings(case, registry, seed)
    spec = design_spec(case, registry)
    scale = math.sqrt(settings.sample_every)
    low, high = SIGMA_RANGE
    for v in spec["vehicles"]:
        if v.role == "sensor" and not low <= v.sigma * scale <= high:
            raise InputError(f"{v.where}.sigma, online.sample_every", f"the plans' sigma sqrt(sample_every) = "
                             f"{v.sigma:g} sqrt({settings.sample_every:g}) = {v.sigma * scale:.3g} must lie in "
                             f"[{low:g}, {high:g}], as every sigma (the FIM scales with 1/sigma^2)")
    spec["vehicles"] = [dataclasses.replace(v, sigma=v.sigma * scale) if v.role == "sensor" else v
                        for v in spec["vehicles"]]
    if not any(v.designed for v in spec["vehicles"]):
        raise InputError("sensors", "an online experiment needs at least one designed [[sensors]] entry")
    problem = DesignProblem(spec.pop("model"), spec.pop("vehicles"), spec.pop("criterion"), **spec)
    planner = planner_from_case(case, registry)
    planner.require_available(f"{planner_table(case)[0]}.solver")

    def truth_model(**grid):  # the case's model on the simulator's grid, its memory checked before any solve
        try:
            model = registry.create("models", case.model_name, "online.simulator.grid",
                                    {**case.model_options, **grid})
            model.check_memory({key: "online.simulator.grid" if key in grid else "grid" for key in
                                {**case.model_options, **grid}})
            model.check_time_step(case.horizon, {key: "online.simulator.grid" if key in grid else "grid"
                                                 for key in {**case.model_options, **grid}})
            return model
        except InputError as exc:
            if exc.field.startswith("model.") and exc.field[len("model."):].split(".")[0] in grid:
                raise InputError("online.simulator.grid." + exc.field[len("model."):], exc.message) from None
            raise

    name, options = settings.simulator
    simulator = _renamed(lambda: registry.create(
        "simulators", name, "online.simulator", options, truth_model, tuple(settings.theta_true),
        given={"sample_every": settings.sample_every, "seed": settings.seed, "horizon": case.horizon,
               "actuators": tuple(case.actuators)}))
    name, options = settings.estimator
    estimator = _renamed(lambda: registry.create(
        "estimators", name, "online.estimator", options, case.model,
        given={"theta0": tuple(case.theta), "horizon": case.horizon, "actuators": tuple(case.actuators)}))
    strategy = registry.get("strategies", settings.strategy, "online.strategy").factory()
    sigmas = tuple(float(s.sigma) for s in case.sensors)
    return Experiment(case, settings, problem, planner, simulator, estimator, strategy, sigmas)


def _renamed(build):
    """A component's own field names (simulator.sample_every) said as the case file says them (online.*)."""
    try:
        return build()
    except InputError as exc:
        head, _, rest = exc.field.partition(".")
        if head in ("simulator", "estimator") and rest:
            key = rest.split(".")[0].split("[")[0]
            if key == "theta0":  # the first estimate is the case's theta^0
                raise InputError("model.theta" + rest[len(key):], exc.message) from None
            where = "online" if key in ("theta_true", "sample_every", "seed") else f"online.{head}"
            raise InputError(f"{where}.{rest}", exc.message) from None
        raise
