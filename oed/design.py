"""The optimal sensor-trajectory problem (section 2.3) and its result.

`SensorDesignProblem` states what is to be optimized, independent of any
transcription: the high-fidelity solution the sensitivities come from, the
vehicles, the criterion, the admissible region (eqs. 13-15), the minimum
distance (eq. 16), fixed or free initial positions (eqs. 17-18) and an optional
prior FIM. A transcription plugin turns it into an NLP and returns a `Design`,
which always carries the solver's status and the criterion re-evaluated with
the high-fidelity FIM.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Any

import numpy as np

from oed.errors import InputError
from oed.evaluation import criteria_values
from oed.fim import fisher_information
from oed.fleet import Path, Sensor
from oed.model import Box, Solution
from oed.plugins import accepts, create_plugin, registry
from oed.validate import list_of_tables, matrix, no_unknown_keys, number, vector
from oed.validate import table as validate_table
from oed.vehicles import VehicleDynamics


def check_geometry(starts: np.ndarray, region: Box, min_distance: float, fixed_initial: bool, keep_out=()) -> None:
    """Starts inside the admissible region; a minimum distance (eq. 16) that can be met."""
    inside = region.contains(starts)
    for j in np.flatnonzero(~inside):
        raise InputError(f"sensors[{j}]", f"start {starts[j].tolist()} lies outside the admissible "
                         f"region {region}")
    for k, (centre, radius) in enumerate(keep_out):
        if not (math.isfinite(radius) and radius > 0):
            raise InputError(f"design.keep_out[{k}].radius", f"must be a number > 0, got {radius}")
        if fixed_initial:
            for j, p in enumerate(starts):
                if np.linalg.norm(p - np.asarray(centre)) < radius:
                    raise InputError(f"sensors[{j}]", f"start {p.tolist()} lies inside keep-out disc {k} "
                                     f"(centre {[float(c) for c in centre]}, radius {radius})")
    r = min_distance
    if not (math.isfinite(r) and r >= 0):
        raise InputError("design.min_distance", f"must be a number >= 0, got {r}")
    n = len(starts)
    if r == 0 or n < 2:
        return
    width = np.array(region.upper) - np.array(region.lower)
    # N discs of radius R/2 centred in the region must fit: a necessary area bound.
    area_needed = n * math.pi * (r / 2) ** 2
    area_available = float(np.prod(width + r)) if width.size == 2 else math.inf
    if r > float(np.linalg.norm(width)) or area_needed > area_available:
        raise InputError("design.min_distance", f"{r} is infeasible: {n} vehicles {r} apart do not fit in the region")
    if fixed_initial:
        for i in range(n):
            for j in range(i + 1, n):
                d = float(np.linalg.norm(starts[i] - starts[j]))
                if d < r:
                    raise InputError("design.min_distance", f"{r} is infeasible: the fixed starts of sensors {i} and "
                                     f"{j} are only {d:.4g} apart")


def check_prior(prior, m: int) -> np.ndarray:
    prior = np.asarray(prior, dtype=float)
    if prior.shape != (m, m) or not np.allclose(prior, prior.T) or np.linalg.eigvalsh(prior)[0] < -1e-12:
        raise InputError("design.prior_fim", f"must be a symmetric positive semidefinite {m}x{m} matrix")
    return prior


@dataclass
class SensorDesignProblem:
    solution: Solution
    domain: Box  # the model's spatial domain
    vehicle: VehicleDynamics
    initial_positions: np.ndarray  # (N, d): fixed values, or starting guesses when free
    sigmas: np.ndarray  # (N,)
    criterion: str = "D"
    region: Box | None = None  # admissible region; default: the model's domain
    fixed_initial: bool = True
    min_distance: float = 0.0
    prior_fim: np.ndarray | None = None
    names: tuple[str, ...] = ()
    #: discs (centre, radius) the vehicles must stay out of: b(x) = r^2 - |x - c|^2 <= 0 (eq. 14)
    keep_out: tuple[tuple[tuple[float, float], float], ...] = ()
    pde_seconds: float = 0.0  # wall time of the high-fidelity solve, for the time split

    def __post_init__(self):
        self.initial_positions = np.atleast_2d(np.asarray(self.initial_positions, dtype=float))
        n = len(self.initial_positions)
        self.sigmas = np.broadcast_to(np.asarray(self.sigmas, dtype=float), (n,)).copy()
        self.names = tuple(self.names) or tuple(f"s{j + 1}" for j in range(n))
        if self.region is None:
            self.region = self.domain
        elif not (np.all(np.array(self.region.lower) >= np.array(self.domain.lower))
                  and np.all(np.array(self.region.upper) <= np.array(self.domain.upper))
                  and np.all(np.array(self.region.lower) < np.array(self.region.upper))):
            raise InputError("design.region", f"must be a non-empty box inside the domain "
                             f"{self.domain}")
        if self.criterion not in registry().entries["criteria"]:
            raise InputError("design.criterion", f"unknown criterion '{self.criterion}'; installed: "
                             f"{', '.join(registry().names('criteria'))}")
        for j, sigma in enumerate(self.sigmas):
            if not sigma > 0:
                raise InputError(f"sensors[{j}].sigma", f"must be > 0, got {sigma}")
        check_geometry(self.initial_positions, self.region, self.min_distance, self.fixed_initial, self.keep_out)
        if self.prior_fim is not None:
            self.prior_fim = check_prior(self.prior_fim, len(self.solution.parameter_names))

    @property
    def horizon(self) -> float:
        return float(self.solution.times[-1])

    def sensors_along(self, times: np.ndarray, positions: np.ndarray) -> list[Sensor]:
        """Sensors following sampled positions (N, K, d) at `times`."""
        return [Sensor(Path(times, positions[j]), self.sigmas[j], self.names[j]) for j in range(len(positions))]

    def hifi_fim(self, times: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """The FIM of sampled trajectories from the high-fidelity solution (+ prior)."""
        fim = fisher_information(self.solution, self.sensors_along(times, positions))
        return fim if self.prior_fim is None else fim + self.prior_fim


@dataclass
class Design:
    """An optimized design: trajectories, the solver's word, and both criterion values."""

    criterion: str
    status: str
    optimal: bool
    iterations: int
    times: np.ndarray  # (K,)
    positions: np.ndarray  # (N, K, d)
    controls: np.ndarray  # (N, K, r), piecewise constant per element
    states: np.ndarray  # (N, K, ns)
    fim_nlp: np.ndarray
    fim_hifi: np.ndarray
    criteria_nlp: dict
    criteria_hifi: dict
    names: tuple[str, ...] = ()
    starts: list[dict] = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)  # transcription details: NLP size, surrogate error

    @classmethod
    def from_trajectories(cls, problem: SensorDesignProblem, fim_nlp: np.ndarray, **kw) -> "Design":
        fim_hifi = problem.hifi_fim(kw["times"], kw["positions"])
        return cls(
            criterion=problem.criterion,
            fim_nlp=fim_nlp,
            fim_hifi=fim_hifi,
            criteria_nlp=criteria_values(fim_nlp),
            criteria_hifi=criteria_values(fim_hifi),
            names=problem.names,
            **kw,
        )

    def coinciding(self, tolerance: float = 1e-2) -> list[tuple[str, str, float]]:
        """Pairs of sensors whose trajectories stay within `tolerance` of each other all the time."""
        out = []
        for i in range(len(self.positions)):
            for j in range(i + 1, len(self.positions)):
                gap = float(np.linalg.norm(self.positions[i] - self.positions[j], axis=-1).max())
                if gap <= tolerance:
                    out.append((self.names[i], self.names[j], gap))
        return out

    @property
    def value_hifi(self) -> float:
        v = self.criteria_hifi[self.criterion]
        return math.inf if v is None else v

    def to_dict(self) -> dict:
        return {
            "criterion": self.criterion,
            "status": self.status,
            "optimal": self.optimal,
            "iterations": self.iterations,
            "criteria_hifi": self.criteria_hifi,
            "criteria_nlp": self.criteria_nlp,
            "fim_hifi": self.fim_hifi.tolist(),
            "fim_nlp": self.fim_nlp.tolist(),
            "trajectories": {
                "times": self.times.tolist(),
                "sensors": {name: self.positions[j].tolist() for j, name in enumerate(self.names)},
            },
            "shared_trajectories": [{"sensors": [a, b], "max_gap": gap} for a, b, gap in self.coinciding()],
            "starts": self.starts,
            "timings": {k: round(v, 4) for k, v in self.timings.items()},
            "info": self.info,
        }

    def save(self, folder: str | FilePath, stem: str = "design") -> dict[str, FilePath]:
        folder = FilePath(folder)
        folder.mkdir(parents=True, exist_ok=True)
        paths = {"json": folder / f"{stem}.json", "npz": folder / f"{stem}.npz"}
        paths["json"].write_text(json.dumps(self.to_dict(), indent=1))
        np.savez(paths["npz"], times=self.times, positions=self.positions, controls=self.controls, states=self.states,
                 fim_hifi=self.fim_hifi, fim_nlp=self.fim_nlp, names=np.array(self.names))
        return paths


# -- from a case file -----------------------------------------------------------

DESIGN_KEYS = {"criterion", "initial_positions", "min_distance", "region", "keep_out", "prior_fim", "vehicle",
               "transcription"}


def design_settings(case, geometry: bool = True) -> dict:
    """Everything of a case file's [design] table but the PDE solution, validated (docs/case-files.md).

    `geometry=False` checks the table alone (keys, names, types), not whether the
    case's sensors make a feasible start: `oed evaluate` and `oed plot` do that.
    """
    table = case.design
    no_unknown_keys(table, DESIGN_KEYS, "design")
    if geometry and not case.sensors:
        raise InputError("sensors", "a design needs at least one [[sensors]] entry (its start and sigma)")
    criterion = table.get("criterion", "D")
    if not isinstance(criterion, str) or criterion not in registry().entries["criteria"]:
        raise InputError("design.criterion", f"unknown criterion {criterion!r}; installed: "
                         f"{', '.join(registry().names('criteria'))}")
    starts = table.get("initial_positions", "fixed")
    if starts not in ("fixed", "free"):
        raise InputError("design.initial_positions", f"must be \"fixed\" or \"free\", got {starts!r}")
    vehicle_table = dict(validate_table(table, "vehicle", where="design") or {"name": "single_integrator"})
    vehicle_name = vehicle_table.pop("name", "single_integrator")
    vehicle = create_plugin("vehicles", vehicle_name, "design.vehicle", vehicle_table)
    domain = case.model.domain
    dim = domain.dim
    region = domain
    if "region" in table:
        r = validate_table(table, "region", where="design")
        no_unknown_keys(r, {"lower", "upper"}, "design.region")
        lower, upper = (vector(r.get(k), f"design.region.{k}", dim) for k in ("lower", "upper"))
        if not (np.all(lower >= np.array(domain.lower)) and np.all(upper <= np.array(domain.upper))
                and np.all(lower < upper)):
            raise InputError("design.region", f"must be a non-empty box (lower < upper) inside the domain "
                             f"{domain}, got {lower.tolist()}..{upper.tolist()}")
        region = Box(tuple(lower), tuple(upper))
    min_distance = number(table.get("min_distance", 0.0), "design.min_distance", low=0.0)
    m = len(case.model.parameters)
    prior = None if "prior_fim" not in table else check_prior(matrix(table["prior_fim"], "design.prior_fim", (m, m)), m)
    keep_out = []
    for k, disc in enumerate(list_of_tables(table, "keep_out", where="design")):
        where = f"design.keep_out[{k}]"
        no_unknown_keys(disc, {"centre", "radius"}, where)
        keep_out.append((tuple(vector(disc.get("centre"), f"{where}.centre", dim)),
                         number(disc.get("radius"), f"{where}.radius", low=0.0, low_open=True)))
    starts_xy = np.array([s.path.position([0.0])[0] for s in case.sensors]).reshape(-1, dim)
    if geometry:
        check_geometry(starts_xy, region, min_distance, starts == "fixed", keep_out)
    return dict(
        domain=domain,
        vehicle=vehicle,
        initial_positions=starts_xy,
        sigmas=np.array([s.sigma for s in case.sensors]),
        criterion=criterion,
        region=region,
        fixed_initial=starts == "fixed",
        min_distance=min_distance,
        prior_fim=prior,
        names=tuple(s.name for s in case.sensors),
        keep_out=tuple(keep_out),
    )


def problem_from_case(case, solution: Solution | None = None, progress: bool = False) -> SensorDesignProblem:
    """The sensor-trajectory problem a case file's [design] table describes (docs/case-files.md).

    Everything is validated before the PDE is solved (unless `solution` is given).
    """
    settings = design_settings(case)
    pde_seconds = 0.0
    if solution is None:
        if progress:
            print("[oed] solving the PDE and its sensitivities ...", file=sys.stderr, flush=True)
        clock = time.perf_counter()
        solution = case.solve()
        pde_seconds = time.perf_counter() - clock
    return SensorDesignProblem(solution=solution, pde_seconds=pde_seconds, **settings)


def optimizer_from_case(case, progress: bool = True):
    """The transcription plugin named in [design.transcription] (default pyomo_dae), with its options.

    A transcription that accepts a `progress` flag gets it: messages on stderr while it works.
    """
    options = dict(validate_table(case.design, "transcription", where="design"))
    name = options.pop("name", "pyomo_dae")
    if accepts(registry().get("transcriptions", name, "design.transcription.name").factory, "progress"):
        options.setdefault("progress", progress)
    return create_plugin("transcriptions", name, "design.transcription", options)
