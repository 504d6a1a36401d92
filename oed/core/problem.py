"""The design problem: what is to be optimized, independent of how (sections 2.3 and 3.2).

A `DesignProblem` holds the PDE model and the prior estimate theta^0 the
sensitivities are evaluated at (eq. 9), a fleet of `Vehicle`s, each a sensor
or an actuator, either designed (it has dynamics, eq. 11, and a start that is
fixed or free, eqs. 17-18) or following a given path, the criterion object
(eq. 10 or another plugin's), the time window, a prior FIM, the admissible
regions per role (eqs. 13-15), keep-out discs (eq. 14) and minimum distances
(eq. 16). A planner (`oed.design.planner`) turns it into trajectories; the problem
re-checks any trajectories at high fidelity: one PDE solve with the actuators
on their paths, then eq. 8 over the window, then every criterion.

Because actuators move the source, the solution depends on the design: the
problem solves the PDE for the actuator paths it is given (and caches the
last few solves in its `SolveCache`, so sensor-only designs solve once per theta).

The module is over 400 lines because the problem checks its own consistency (regions, starts, distances,
keep-out discs) where it is made, so every copy is checked as the original was.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import KW_ONLY, FrozenInstanceError, dataclass, replace
from typing import Sequence

import numpy as np

from oed.core.validate import choice
from oed.core.validate import sigma as check_sigma
from oed.core.criteria import Criterion
from oed.core.fim import fisher_information
from oed.core.fleet import Sensor
from oed.core.geometry import Box, Domain, Path, Window
from oed.core.model import Actuator, PDEModel, Solution
from oed.core.packing import max_separation
from oed.core.robust import RobustSpec
from oed.core.vehicles import VehicleDynamics
from oed.errors import InputError

ROLES = ("sensor", "actuator")
PLURAL = {"sensor": "sensors", "actuator": "actuators"}


@dataclass(frozen=True)
class Vehicle:
    """One member of the fleet: a sensor or an actuator, designed or on a given path.

    `path` is the given path (for a designed vehicle, where it starts is the
    fixed start, or the first guess of a free one). A designed vehicle has
    `dynamics` and an admissible `region`; a sensor has `sigma`; an actuator
    carries the model's typed input (`actuator`), whose path the design replaces.
    """

    role: str
    name: str
    path: Path
    dynamics: VehicleDynamics | None = None
    fixed_start: bool = True
    sigma: float = 1.0
    actuator: Actuator | None = None
    region: Domain | None = None  # a Box, or any Domain for planners that keep paths in it
    index: int = 0  # position among the case's [[sensors]] or [[actuators]], for error messages

    def __post_init__(self):
        choice(self.role, "role", ROLES)
        if self.role == "sensor":
            check_sigma(self.sigma, f"{self.where}.sigma")
        if self.role == "actuator" and self.actuator is None:
            raise InputError(self.where, "an actuator needs the model's input (model.actuator(...))")

    @property
    def where(self) -> str:
        return f"{PLURAL[self.role]}[{self.index}]"

    @property
    def designed(self) -> bool:
        return self.dynamics is not None

    def start(self, t0: float = 0.0) -> np.ndarray:
        return self.path.position([t0])[0]

    def sensor(self, path: Path | None = None) -> Sensor:
        return Sensor(self.path if path is None else path, self.sigma, self.name)

    def input(self, path: Path | None = None) -> Actuator:
        return self.actuator if path is None else self.actuator.moved(path)


@dataclass(frozen=True)
class Distances:
    """Minimum distances (eq. 16) between designed vehicles: within each role, and actuator-sensor."""

    sensors: float = 0.0
    actuators: float = 0.0
    actuator_sensor: float = 0.0

    def between(self, a: str, b: str) -> float:
        if a == b:
            return self.sensors if a == "sensor" else self.actuators
        return self.actuator_sensor

    def field(self, a: str, b: str) -> str:
        if a == b == "sensor":
            return "design.min_distance"
        if a == b == "actuator":
            return "design.actuators.min_distance"
        return "design.actuators.min_distance_to_sensors"


@dataclass(frozen=True)
class Trajectories:
    """Sampled trajectories of the designed vehicles: positions (N, K, d) at times (K,)."""

    times: np.ndarray
    positions: np.ndarray

    def path(self, j: int) -> Path:
        if self.times.size == 1:
            return Path.static(self.positions[j, 0])
        return Path(self.times, self.positions[j])


@dataclass
class Recheck:
    """The high-fidelity re-check of trajectories: FIM (prior included) and every criterion."""

    fim: np.ndarray
    criteria: dict[str, float | None]
    solution: Solution
    seconds: float


class SolveCache:
    """The last `size` PDE solutions of a problem, keyed by theta and the actuators' paths, and the count and
    seconds of the solves (`stats`). A problem owns one; the problems derived from it for another fleet or
    estimate (`DesignProblem.at`, `with_vehicles`, a `dataclasses.replace` copy) share it, since the key holds
    everything the solution depends on; the per-sample problems of a robust design get their own."""

    def __init__(self, size: int = 4):
        self.size = size
        self.entries: OrderedDict = OrderedDict()
        self.stats = {"pde_solves": 0, "pde_seconds": 0.0}

    def get(self, key) -> Solution | None:
        if key not in self.entries:
            return None
        self.entries.move_to_end(key)
        return self.entries[key]

    def put(self, key, solution: Solution) -> None:
        self.entries[key] = solution
        while len(self.entries) > self.size:
            self.entries.popitem(last=False)

    def clear(self) -> None:
        """Forget the solutions (the counts stay): the next solve at any key is done again."""
        self.entries.clear()

    def count(self, seconds: float) -> None:
        """One PDE solve of `seconds` done."""
        self.stats["pde_solves"] += 1
        self.stats["pde_seconds"] += seconds


class _Found:
    """What a problem works out once about itself: its per-sample problems and the reference values found at
    them (`DesignProblem.robust_reference`)."""

    def __init__(self):
        self.sample_problems = None
        self.robust_reference = None


@dataclass(eq=False, repr=False)
class DesignProblem:
    """What to optimize: model, theta^0, fleet, criterion, window, prior, regions and distances.

    Immutable once made: `dataclasses.replace` (or `at`, `with_vehicles`, `nominal`) makes a changed copy, which
    shares the `cache` of PDE solutions unless given another (`cache=None`: a new one of `cache_size`)."""

    model: PDEModel
    vehicles: Sequence[Vehicle]
    criterion: Criterion
    _: KW_ONLY
    theta: Sequence[float] | None = None
    window: Window | None = None
    criteria: dict[str, Criterion] | None = None
    prior_fim: np.ndarray | None = None
    keep_out: Sequence[tuple[Sequence[float], float]] = ()
    distances: Distances = Distances()
    cache_size: int = 4
    robust: RobustSpec | None = None  # [design.robust]: plan over its samples (oed.design.robust), None: at theta alone
    cache: SolveCache | None = None

    def __post_init__(self):
        model, criterion = self.model, self.criterion
        settle = object.__setattr__.__get__(self)
        settle("theta", model.nominal_theta if self.theta is None else model.check_theta(self.theta, "model.theta"))
        settle("vehicles", tuple(self.vehicles))
        settle("window", Window(0.0, 1.0) if self.window is None else self.window)
        criteria = dict(self.criteria) if self.criteria else {criterion.name: criterion}
        criteria.setdefault(criterion.name, criterion)
        settle("criteria", criteria)
        settle("prior_fim", None if self.prior_fim is None else check_prior(self.prior_fim, len(model.parameters)))
        settle("keep_out", tuple((tuple(float(c) for c in centre), float(radius)) for centre, radius in self.keep_out))
        settle("cache", SolveCache(self.cache_size) if self.cache is None else self.cache)
        settle("_found", _Found())
        self._validate()
        if self.robust is not None and self.robust.lose >= len(self.designed):
            raise InputError("design.robust.lose", f"must be below the {len(self.designed)} designed vehicles, "
                             f"got {self.robust.lose}")
        settle("_sealed", True)

    def __setattr__(self, name, value):
        if name == "robust_reference" or "_sealed" not in self.__dict__:
            object.__setattr__(self, name, value)
            return
        raise FrozenInstanceError(f"cannot assign to field {name!r}: a DesignProblem does not change once made; "
                                  f"dataclasses.replace(problem, {name}=...) makes the changed copy")

    @property
    def stats(self) -> dict:
        """Count and seconds of the PDE solves of this problem and of those sharing its cache."""
        return self.cache.stats

    @property
    def robust_reference(self):
        """Psi*(theta_k) at the planning samples of [design.robust], once found (relative scores); else None."""
        return self._found.robust_reference

    @robust_reference.setter
    def robust_reference(self, value) -> None:
        self._found.robust_reference = value

    def with_vehicles(self, vehicles: Sequence[Vehicle], share_solutions: bool = False) -> "DesignProblem":
        """The same problem (model, theta, criterion, window, prior, constraints) for another fleet;
        `share_solutions`: with this problem's solutions and solve counts (`at`)."""
        return self._derived(vehicles, self.theta, self.window, share_solutions)

    def at(self, theta: Sequence[float], window: Window | None = None) -> "DesignProblem":
        """The same problem for the estimate `theta` (and over `window`, default its own), e.g. an online plan
        for an estimate other than theta^0. It shares this problem's solutions and solve counts: the cache is
        keyed by theta and the given inputs' paths, so a solve of either serves both."""
        return self._derived(self.vehicles, theta, self.window if window is None else window, True)

    def nominal(self) -> "DesignProblem":
        """This problem at theta^0 alone (no [design.robust]), sharing its solutions."""
        return self._derived(self.vehicles, self.theta, self.window, True)

    def sample_problems(self) -> tuple["DesignProblem", ...]:
        """One nominal problem per planning sample theta_k of [design.robust], each with its own solutions (a
        sensor design solves once per sample); made once."""
        if self.robust is None:
            raise InputError("design.robust", "this problem has no [design.robust] table")
        if self._found.sample_problems is None:
            self._found.sample_problems = tuple(self._derived(self.vehicles, theta, self.window, False)
                                                for theta in self.robust.draw().thetas)
        return self._found.sample_problems

    def _derived(self, vehicles, theta, window: Window, share_solutions: bool) -> "DesignProblem":
        """A nominal copy (no [design.robust]) for another fleet, estimate or window."""
        return replace(self, vehicles=vehicles, theta=theta, window=window, robust=None,
                       cache=self.cache if share_solutions else None)

    @classmethod
    def for_sensors(cls, model: PDEModel, starts, criterion: Criterion, vehicle: VehicleDynamics, *,
                    sigmas=1.0, fixed_start: bool = True, region: Box | None = None, min_distance: float = 0.0,
                    actuators: Sequence[Actuator] = (), names: Sequence[str] = (), **kw) -> "DesignProblem":
        """N mobile sensors of one vehicle type from `starts` (N, d), actuators on given paths (section 2)."""
        starts = np.atleast_2d(np.asarray(starts, dtype=float))
        sigmas = np.broadcast_to(np.asarray(sigmas, dtype=float), (len(starts),))
        names = tuple(names) or tuple(f"s{j + 1}" for j in range(len(starts)))
        region = region or model.domain
        vehicles = [Vehicle("sensor", names[j], Path.static(p), vehicle, fixed_start, float(sigmas[j]), None, region, j)
                    for j, p in enumerate(starts)]
        vehicles += [Vehicle("actuator", a.name or f"a{k + 1}", a.path, None, True, 1.0, a, None, k)
                     for k, a in enumerate(actuators)]
        return cls(model, vehicles, criterion, distances=Distances(sensors=min_distance), **kw)

    # -- the fleet -------------------------------------------------------------

    @property
    def designed(self) -> tuple[Vehicle, ...]:
        return tuple(v for v in self.vehicles if v.designed)

    @property
    def names(self) -> tuple[str, ...]:
        """Names of the designed vehicles, in the order of a plan's trajectories."""
        return tuple(v.name for v in self.designed)

    def of_role(self, role: str, designed: bool | None = None) -> tuple[Vehicle, ...]:
        return tuple(v for v in self.vehicles if v.role == role and (designed is None or v.designed == designed))

    @property
    def moves_the_source(self) -> bool:
        """Whether the design changes the PDE solution (designed actuators)."""
        return any(v.designed for v in self.of_role("actuator"))

    @property
    def horizon(self) -> float:
        return self.window.tf

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return self.model.parameter_names

    def starts(self, t0: float | None = None) -> np.ndarray:
        """Start positions (N, d) of the designed vehicles at t0 (default: the window's start)."""
        t0 = self.window.t0 if t0 is None else t0
        return np.array([v.start(t0) for v in self.designed]).reshape(len(self.designed), self.model.domain.dim)

    # -- validation ------------------------------------------------------------

    def _validate(self) -> None:
        domain = self.model.domain
        names = [v.name for v in self.vehicles]
        for v in self.vehicles:
            if names.count(v.name) > 1:
                raise InputError(f"{v.where}.name", f"{v.name!r} names two vehicles; names must be unique")
            if v.designed:
                # a region other than a box (a polygon domain, obstacles) needs a planner that keeps whole paths
                # inside it (`Planner.keeps_paths_in_nonconvex_regions`, checked by `Planner.check_regions`)
                if v.region is None or not v.region.within(domain):
                    raise InputError(_region_field(v.role), f"must be a non-empty region inside the domain {domain}, "
                                     f"got {v.region}")
                start = v.start(self.window.t0)
                if not v.region.contains(start)[0]:
                    raise InputError(v.where, f"start {start.tolist()} lies outside the admissible region {v.region}")
        for k, (centre, radius) in enumerate(self.keep_out):
            if not (math.isfinite(radius) and radius > 0):
                raise InputError(f"design.keep_out[{k}].radius", f"must be a number > 0, got {radius}")
            for v in self.designed:
                p = v.start(self.window.t0)
                if v.fixed_start and np.linalg.norm(p - np.asarray(centre)) < radius:
                    raise InputError(v.where, f"start {p.tolist()} lies inside keep-out disc {k} "
                                     f"(centre {list(centre)}, radius {radius})")
        for role_a, role_b in (("sensor", "sensor"), ("actuator", "actuator"), ("actuator", "sensor")):
            self._check_distance(role_a, role_b)

    def _check_distance(self, role_a: str, role_b: str) -> None:
        r = self.distances.between(role_a, role_b)
        name = self.distances.field(role_a, role_b)
        if not (math.isfinite(r) and r >= 0):
            raise InputError(name, f"must be a number >= 0, got {r}")
        a = self.of_role(role_a, designed=True)
        b = self.of_role(role_b, designed=True)
        if r == 0 or not a or not b or (role_a == role_b and len(a) < 2):
            return
        if role_a == role_b:
            region = a[0].region
            n = len(a)
            fits = max_separation(region.lower, region.upper, n)  # at most this far apart, all of them (oed.core.packing)
            if r > fits * (1 + 1e-9):
                raise InputError(name, f"{r} is infeasible: {n} {PLURAL[role_a]} {r} apart do not fit in the region "
                                 f"{region} (at most {fits:.4g} apart)")
        t0 = self.window.t0
        for i, u in enumerate(a):
            for v in (b[i + 1:] if role_a == role_b else b):
                if u.fixed_start and v.fixed_start:
                    d = float(np.linalg.norm(u.start(t0) - v.start(t0)))
                    if d < r:
                        raise InputError(name, f"{r} is infeasible: the fixed starts of {u.name} and {v.name} are "
                                         f"only {d:.4g} apart")

    # -- high fidelity ---------------------------------------------------------

    def solve(self, theta: Sequence[float] | None = None, actuators: Sequence[Actuator] | None = None) -> Solution:
        """The PDE solution at theta (default theta^0) driven by `actuators` (default: as given).

        The last few solves are cached: a sensor-only design solves once per theta.
        """
        theta = self.theta if theta is None else np.asarray(theta, dtype=float)
        actuators = tuple(v.input() for v in self.of_role("actuator")) if actuators is None else tuple(actuators)
        key = (theta.tobytes(), tuple((a.path.times.tobytes(), a.path.points.tobytes()) for a in actuators))
        cached = self.cache.get(key)
        if cached is not None:
            return cached
        clock = time.perf_counter()
        solution = self.model.solve(theta, self.horizon, actuators)
        self.cache.count(time.perf_counter() - clock)
        self.remember(solution, actuators)
        return solution

    def remember(self, solution: Solution, actuators: Sequence[Actuator] | None = None) -> None:
        """Put a solution solved elsewhere (e.g. by an estimator at theta_hat) into the cache."""
        actuators = tuple(v.input() for v in self.of_role("actuator")) if actuators is None else tuple(actuators)
        key = (np.asarray(solution.theta, float).tobytes(),
               tuple((a.path.times.tobytes(), a.path.points.tobytes()) for a in actuators))
        self.cache.put(key, solution)

    def fleet_along(self, trajectories: Trajectories | None) -> tuple[list[Sensor], list[Actuator]]:
        """Sensors and actuator inputs of the whole fleet: designed ones on `trajectories`, others as given."""
        designed = {v.name: j for j, v in enumerate(self.designed)}
        sensors, actuators = [], []
        for v in self.vehicles:
            path = None
            if v.designed and trajectories is not None:
                path = trajectories.path(designed[v.name])
            if v.role == "sensor":
                sensors.append(v.sensor(path))
            else:
                actuators.append(v.input(path))
        return sensors, actuators

    def separations(self) -> list[tuple[int, "int | Vehicle", float, str]]:
        """Every minimum distance asked (eq. 16): (i, j or a given Vehicle, R, its field), i and j indices in
        `designed`, each designed pair once (i < j)."""
        designed = self.designed
        index = {v.name: j for j, v in enumerate(designed)}
        out = []
        for i, u in enumerate(designed):
            for w in self.vehicles:
                radius = self.distances.between(u.role, w.role)
                if w.name == u.name or radius <= 0:
                    continue
                if not w.designed:  # a given vehicle: the designed one keeps its distance from it
                    out.append((i, w, radius, self.distances.field(u.role, w.role)))
                elif index[w.name] > i:
                    out.append((i, index[w.name], radius, self.distances.field(u.role, w.role)))
        return out

    def criteria_values(self, fim: np.ndarray) -> dict[str, float | None]:
        return criteria_values(fim, self.criteria)

    def recheck(self, trajectories: Trajectories, theta: Sequence[float] | None = None, window: Window | None = None,
                prior_fim: np.ndarray | None = None) -> Recheck:
        """FIM and criteria of trajectories at high fidelity: PDE solve, eq. 8 over the window, + prior."""
        clock = time.perf_counter()
        sensors, actuators = self.fleet_along(trajectories)
        solution = self.solve(theta, actuators)
        fim = fisher_information(solution, sensors, window or self.window)
        prior = self.prior_fim if prior_fim is None else prior_fim
        if prior is not None:
            fim = fim + prior
        return Recheck(fim, self.criteria_values(fim), solution, time.perf_counter() - clock)


def criteria_values(fim: np.ndarray, criteria: dict[str, Criterion]) -> dict[str, float | None]:
    """Every given criterion of M; None where M is singular (or non-finite) for it."""
    out = {}
    for name, criterion in criteria.items():
        try:
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # non-finite is None, below
                value = float(criterion.value(fim))
        except (np.linalg.LinAlgError, ValueError, FloatingPointError, OverflowError):
            value = None
        out[name] = value if value is not None and np.isfinite(value) else None
    return out


def check_prior(prior, m: int, where: str = "design.prior_fim") -> np.ndarray:
    prior = np.asarray(prior, dtype=float)
    if (prior.shape != (m, m) or not np.all(np.isfinite(prior)) or not np.allclose(prior, prior.T)
            or np.linalg.eigvalsh(prior)[0] < -1e-12 * max(1.0, float(np.abs(prior).max()))):
        raise InputError(where, f"must be a symmetric positive semidefinite {m}x{m} matrix")
    return (prior + prior.T) / 2


def _region_field(role: str) -> str:
    return "design.region" if role == "sensor" else "design.actuators.region"
