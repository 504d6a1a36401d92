"""The planner lifecycle and its product, the plan (in the style of do-mpc's components).

A `Planner` is configured by its options, then::

    planner.setup(problem)                       # builds once (e.g. the NLP)
    plan = planner.make_step(theta, window, start_state, prior_fim, warm)

and `make_step` may be called again and again: with a new estimate theta, the
rest of the horizon as window, the vehicles' current states as start and the
information already gathered as prior (the interlaced scheme, section 5). A
`Plan` is frozen: the trajectories of the designed vehicles on the window,
the solver's status and iterations, and the criterion both in the planner's
own model and re-checked at high fidelity (`DesignProblem.recheck`).

`initial_guesses()` lists the starting points of a multi-start (each passed to
`make_step` as `warm`); `oed.design.optimize` runs them and keeps the best.

(Over 400 lines: the interface, the `Plan` it returns with its one serializer, and the default guesses every
planner shares are one contract, read together.)
"""

from __future__ import annotations

import functools
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from oed.core.geometry import Path, Window
from oed.core.problem import DesignProblem, Trajectories
from oed.errors import InputError


@dataclass(frozen=True)
class Guess:
    """A starting point for a planner: states and controls of each designed vehicle at `times`."""

    times: np.ndarray  # (K,)
    states: tuple[np.ndarray, ...]  # per vehicle (K, ns)
    controls: tuple[np.ndarray, ...]  # per vehicle (K, nu), the control acting on (t_{k-1}, t_k]
    #: a feasible design to descend from at full fidelity (e.g. `stacked_guess`): a planner that polishes its own
    #: plans at full fidelity polishes this start as it is, too, and keeps the better
    exact: bool = False
    #: a local optimum already, of a model within a stated small error of the full one (the global phase's on
    #: response kernels, `oed.design.search`): a planner that polishes at full fidelity polishes it as it is, without
    #: first solving its own coarser model from it (which could only move it by that model's error)
    polish_only: bool = False


#: where a stored plan's record says `Plan.as_found` (in its info, as design.json and checkpoints always have),
#: and what it says there
AS_FOUND = "as_found"
AS_FOUND_NOTE = "the global phase's optimum (SLSQP on the knots of the exact cheap model), not re-planned"


@dataclass(frozen=True)
class PlanSeconds:
    """A plan's wall time by the stages every planner shares (seconds; 0 where a planner has no such stage).

    `Plan.timings` holds each planner's own finer split under its own names; `PlanSeconds.of` reads it into
    these fields, the one place that knows those names: `pde` the PDE solves for the plan (0 when cached),
    `model_fit` the planner's model of the solution refitted (a surrogate's `surrogate_fit`), `solver` the
    NLP solver (`ipopt`, or a planner's `solver`), `model_update` the NLP built or its parameters updated
    (`model_build` + `parameter_update`), `hifi_check` the high-fidelity re-check of the plan."""

    pde: float = 0.0
    model_fit: float = 0.0
    solver: float = 0.0
    model_update: float = 0.0
    hifi_check: float = 0.0

    @classmethod
    def of(cls, timings: dict) -> "PlanSeconds":
        def sum_of(*keys: str) -> float:
            return sum(float(timings.get(key, 0.0)) for key in keys)

        return cls(sum_of("pde"), sum_of("surrogate_fit"), sum_of("ipopt", "solver"),
                   sum_of("model_build", "parameter_update"), sum_of("hifi_check"))


@dataclass(frozen=True)
class PlanDetails:
    """What a planner says of how it made a plan, for the command line: lines it formats itself (its model of the
    solution, its discretization, the NLP's size, ...) and the entries of `Plan.info` those lines tell (which are
    not shown again as tables)."""

    lines: tuple[str, ...] = ()
    told: frozenset[str] = frozenset()


@dataclass(frozen=True)
class Plan:
    """Trajectories of the designed vehicles on a window, with the solver's word and the criterion."""

    window: Window
    times: np.ndarray  # (K,)
    names: tuple[str, ...]
    roles: tuple[str, ...]
    states: tuple[np.ndarray, ...]  # per vehicle (K, ns)
    controls: tuple[np.ndarray, ...]  # per vehicle (K, nu)
    positions: np.ndarray  # (N, K, d)
    theta: np.ndarray  # the estimate the plan was made for
    criterion: str
    status: str
    optimal: bool
    iterations: int
    fim_model: np.ndarray  # the planner's own FIM (prior included)
    fim_hifi: np.ndarray  # re-checked at high fidelity (prior included)
    criteria_model: dict
    criteria_hifi: dict
    timings: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    #: a global-phase optimum taken as it is and re-checked (`oed.design.multistart.as_found`), not planned by the
    #: planner; a stored plan says so under `info[AS_FOUND]` (`stored_info`)
    as_found: bool = False
    details: PlanDetails = PlanDetails()  # the planner's own lines on the plan (not stored)

    def __post_init__(self):
        for name in ("times", "positions", "theta", "fim_model", "fim_hifi"):
            value = np.array(getattr(self, name), dtype=float)
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    def stored_info(self) -> dict:
        """`info` as a stored plan keeps it: `as_found` said under `AS_FOUND`, where the files have always held it."""
        return {AS_FOUND: AS_FOUND_NOTE, **self.info} if self.as_found else dict(self.info)

    @staticmethod
    def read_info(info: dict) -> tuple[dict, bool]:
        """(info, as_found) of a stored plan's info (`stored_info`)."""
        info = dict(info)
        return info, info.pop(AS_FOUND, None) is not None

    @property
    def value_hifi(self) -> float:
        v = self.criteria_hifi.get(self.criterion)
        return math.inf if v is None else v

    @property
    def value_model(self) -> float:
        v = self.criteria_model.get(self.criterion)
        return math.inf if v is None else v

    @property
    def seconds(self) -> PlanSeconds:
        """The wall time by the stages every planner shares (`PlanSeconds`)."""
        return PlanSeconds.of(self.timings)

    @property
    def trajectories(self) -> Trajectories:
        return Trajectories(self.times, self.positions)

    def path(self, name: str) -> Path:
        j = self.names.index(name)
        return self.trajectories.path(j)

    def state_at(self, t: float) -> tuple[np.ndarray, ...]:
        """Each vehicle's state at time t (linear between the plan's times)."""
        return tuple(np.array([np.interp(t, self.times, s[:, q]) for q in range(s.shape[1])]) for s in self.states)

    # -- the one serializer of a plan (a design's files, an online run's checkpoint) ----------------

    ARRAYS = ("times", "positions", "theta", "fim_model", "fim_hifi")

    def to_record(self, prefix: str = "") -> tuple[dict, dict[str, np.ndarray]]:
        """(plain JSON values, arrays) that `from_record` turns back into this plan; array keys start
        with `prefix` (several plans in one file)."""
        meta = {"window": [self.window.t0, self.window.tf], "names": list(self.names), "roles": list(self.roles),
                "criterion": self.criterion, "status": self.status, "optimal": self.optimal,
                "iterations": self.iterations, "criteria_model": self.criteria_model,
                "criteria_hifi": self.criteria_hifi, "timings": self.timings, "info": self.stored_info()}
        arrays = {f"{prefix}{name}": getattr(self, name) for name in self.ARRAYS}
        for j in range(len(self.names)):
            arrays[f"{prefix}states_{j}"] = self.states[j]
            arrays[f"{prefix}controls_{j}"] = self.controls[j]
        return meta, arrays

    @classmethod
    def from_record(cls, meta: dict, arrays, prefix: str = "") -> "Plan":
        """The plan `to_record` wrote (`timings` and `info` may be missing: empty)."""
        n = len(meta["names"])
        info, as_found = cls.read_info(meta.get("info", {}))
        return cls(window=Window(*meta["window"]), times=arrays[f"{prefix}times"], names=tuple(meta["names"]),
                   roles=tuple(meta["roles"]),
                   states=tuple(np.asarray(arrays[f"{prefix}states_{j}"]) for j in range(n)),
                   controls=tuple(np.asarray(arrays[f"{prefix}controls_{j}"]) for j in range(n)),
                   positions=arrays[f"{prefix}positions"], theta=arrays[f"{prefix}theta"],
                   criterion=meta["criterion"], status=meta["status"], optimal=meta["optimal"],
                   iterations=meta["iterations"], fim_model=arrays[f"{prefix}fim_model"],
                   fim_hifi=arrays[f"{prefix}fim_hifi"], criteria_model=meta["criteria_model"],
                   criteria_hifi=meta["criteria_hifi"], timings=dict(meta.get("timings", {})),
                   info=info, as_found=as_found)

    def coinciding(self, tolerance: float = 1e-2) -> list[tuple[str, str, float]]:
        """Pairs of same-role vehicles whose trajectories stay within `tolerance` of each other all the time."""
        out = []
        for i in range(len(self.names)):
            for j in range(i + 1, len(self.names)):
                if self.roles[i] != self.roles[j]:
                    continue
                gap = float(np.linalg.norm(self.positions[i] - self.positions[j], axis=-1).max())
                if gap <= tolerance:
                    out.append((self.names[i], self.names[j], gap))
        return out


class Planner(ABC):
    """Plans trajectories for a `DesignProblem`: `setup` once, then `make_step` per plan."""

    #: the problem given to `setup`
    problem: DesignProblem
    #: seconds spent by `setup`, by stage (e.g. nl_write, casadi_build)
    setup_timings: dict = {}

    #: whether the planner keeps whole paths (knots and the segments between them) inside a region that is not
    #: an axis-aligned box: a polygon domain, obstacles cut out of a region. A planner that bounds only its knots
    #: by a box leaves it False and `check_regions` refuses such problems.
    keeps_paths_in_nonconvex_regions: bool = False
    #: whether the planner descends from the start it is given (`make_step(warm=...)`), so that a global phase
    #: ahead of it (`oed.design.search`) can choose its starts; one that solves its own problem from no start (a convex
    #: relaxation of stationary positions) leaves it False and the global phase is skipped for it
    descends_from_starts: bool = True
    #: whether the planner minimizes the aggregate of [design.robust] over its samples (`oed.design.robust`)
    #: when the problem has one; a planner without it is refused for robust designs it would have to polish
    plans_robust: bool = False

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "make_step" in cls.__dict__:  # every planner's own make_step: its start_state checked first
            make_step = cls.__dict__["make_step"]

            @functools.wraps(make_step)
            def checked(self, theta, window, start_state=None, *args, **kwargs):
                check_start_state(getattr(self, "problem", None), start_state)
                return make_step(self, theta, window, start_state, *args, **kwargs)

            cls.make_step = checked

    def check_regions(self, problem: DesignProblem) -> None:
        """InputError naming the region field if the problem's regions need a capability this planner lacks."""
        if self.keeps_paths_in_nonconvex_regions:
            return
        for v in problem.designed:
            if not v.region.is_convex_box():
                field = "design.region" if v.role == "sensor" else "design.actuators.region"
                raise InputError(field, f"the region of {v.name} is {v.region}, not a box (a polygon domain or "
                                 f"obstacles); planner {type(self).__name__} keeps vehicles in a box only (it lacks "
                                 "the capability keeps_paths_in_nonconvex_regions): use the reduced_space planner, "
                                 "or give a box region {lower = [...], upper = [...]} without obstacles")

    def unavailable_reason(self) -> str | None:
        """Why this planner cannot run on this machine (None if it can); asked before any work."""
        return None

    def require_available(self, where: str = "design.planner") -> None:
        """InputError naming `where` if the planner cannot run here: the one check of `unavailable_reason`,
        asked once per planner (the first caller, which knows the case's table, names the field)."""
        if getattr(self, "_available", False):
            return
        reason = self.unavailable_reason()
        if reason:
            raise InputError(where, reason)
        self._available = True

    @abstractmethod
    def setup(self, problem: DesignProblem) -> None:
        """Check the problem against what the planner can do (InputError naming the field) and build."""

    @abstractmethod
    def make_step(self, theta: Sequence[float], window: Window, start_state: Sequence[np.ndarray] | None = None,
                  prior_fim: np.ndarray | None = None, warm: Any = None) -> Plan:
        """Plan over `window` for `theta`.

        `start_state`: each designed vehicle's state at window.t0 (fixed); None
        uses the problem's starts, fixed or free as the problem says. `prior_fim`
        is added to the planned FIM (None: the problem's). `warm`: a `Guess` or a
        previous `Plan` to start from (None: the planner's own first guess).
        Raises `oed.errors.SolverError` only when no plan can be formed at all;
        a solver that stops without proving optimality returns a plan with
        `optimal = False` and its status.
        """

    def sibling(self) -> "Planner | None":
        """A new planner with the same options, not set up, for a sub-problem: the driver plans
        `one_actuator_problem` with it and starts once more from that plan stacked (`stacked_guess`).
        Default None: the planner offers none, and the driver skips that start."""
        return None

    def initial_guesses(self) -> list:
        """Starting points of a multi-start, each passed to `make_step` as `warm` (default: one, the planner's)."""
        return [None]

    def warm_state(self) -> dict[str, np.ndarray] | None:
        """What a warm start from the last plan uses beyond the plan (e.g. the solver's multipliers), as arrays
        for a checkpoint; None: nothing (the default)."""
        return None

    def restore_warm_state(self, plan: Plan, state: dict[str, np.ndarray] | None) -> None:
        """After `setup`, continue as if `plan` were the last plan made, with `state` from `warm_state()` then:
        `make_step(..., warm=plan)` starts as it would have in the run that made it (a resumed run)."""


def check_start_state(problem: DesignProblem | None, start_state) -> None:
    """InputError naming start_state unless it is None or one finite state per designed vehicle, each with as
    many entries as the vehicle's dynamics has states."""
    if start_state is None or problem is None:
        return
    vehicles = problem.designed
    if len(start_state) != len(vehicles):
        raise InputError("start_state", f"must give one state per designed vehicle ({len(vehicles)}: "
                         f"{', '.join(v.name for v in vehicles)}), got {len(start_state)}")
    for j, (state, v) in enumerate(zip(start_state, vehicles)):
        names = v.dynamics.state_names
        shape = np.shape(state)
        if shape != (len(names),) or not np.all(np.isfinite(np.asarray(state, dtype=float))):
            raise InputError(f"start_state[{j}]", f"the state of {v.name} must be {len(names)} finite numbers "
                             f"({', '.join(names)}), got shape {shape}")


# -- starting points -------------------------------------------------------------

def default_guesses(problem: DesignProblem, count: int, seed: int = 0, window: Window | None = None,
                    starts: Sequence[np.ndarray] | None = None, samples: int = 101) -> list[Guess]:
    """Start 0: every vehicle from its start with its dynamics' first-guess control (at rest for integrators);
    then random constant controls at 20-80% of a bound, each sign equally likely (and uniformly random
    starts in the region where starts are free).

    `starts` (each designed vehicle's state at window.t0) fixes the starts, e.g. for a re-plan.
    Trajectories are simulated by the vehicles' own dynamics on `samples` times over the window and
    clipped into the admissible region (a guess only).
    """
    rng = np.random.default_rng(seed)
    window = window or problem.window
    times = np.linspace(window.t0, window.tf, samples)
    vehicles = problem.designed
    n = len(vehicles)
    d = problem.model.domain.dim
    nu = max(len(v.dynamics.control_names) for v in vehicles)
    lo = np.array([v.region.lower for v in vehicles])
    hi = np.array([v.region.upper for v in vehicles])
    free = np.array([not v.fixed_start and starts is None for v in vehicles])
    given = [None] * n if starts is None else [np.asarray(s, dtype=float) for s in starts]
    low_u = np.array([np.pad(v.dynamics.control_bounds.lower, (0, nu - len(v.dynamics.control_names))) for v in vehicles])
    up_u = np.array([np.pad(v.dynamics.control_bounds.upper, (0, nu - len(v.dynamics.control_names))) for v in vehicles])
    guesses = []
    for k in range(count):
        positions = np.array([v.start(window.t0) for v in vehicles]).reshape(n, d)
        if k == 0:
            controls = [v.dynamics.first_guess_control() for v in vehicles]
        else:
            if free.any():  # one draw for the whole fleet, as the first version of this planner did
                positions = np.where(free[:, None], rng.uniform(lo, hi, size=(n, d)), positions)
            side = np.where(rng.random((n, nu)) < 0.5, low_u, up_u)
            u = rng.uniform(0.2, 0.8, size=(n, nu)) * side
            controls = [u[j, :len(v.dynamics.control_names)] for j, v in enumerate(vehicles)]
        states, per_vehicle = [], []
        for j, v in enumerate(vehicles):
            dynamics = v.dynamics
            s0 = given[j] if given[j] is not None else dynamics.initial_state(positions[j])
            per_time = np.tile(controls[j], (times.size, 1))
            s = dynamics.simulate(s0, times, per_time)
            pos = list(dynamics.position_indices)
            s[:, pos] = np.clip(s[:, pos], lo[j], hi[j])
            states.append(s)
            per_vehicle.append(per_time)
        guesses.append(Guess(times, tuple(states), tuple(per_vehicle)))
    return guesses


def stackable_actuators(problem: DesignProblem) -> list[int]:
    """Indices (in `problem.designed`) of the free designed actuators that may share one path: two or more of
    one kind of vehicle and region, and no minimum distance between actuators (which forbids sharing)."""
    vehicles = problem.designed
    stack = [j for j, v in enumerate(vehicles) if v.role == "actuator" and not v.fixed_start]
    if len(stack) < 2 or problem.distances.actuators > 0:
        return []
    if len({(vehicles[j].dynamics.state_names, vehicles[j].region) for j in stack}) > 1:
        return []
    return stack


def with_stacked_actuators(problem: DesignProblem, guesses: list[Guess]) -> list[Guess]:
    """The last guess with every free designed actuator on the first one's path (when there are two or more).

    The field is linear in the source, so k actuators on one path act as one of k times the amplitude:
    M = k^2 M_1 and Psi_D = Psi_D(1 actuator) - 3 log k^2 (section 6.2's setting). A multi-start that
    begins once from such a stacked point keeps that option in reach. Not with a minimum distance between
    actuators, which forbids it.
    """
    stack = stackable_actuators(problem)
    if not stack or len(guesses) < 2:
        return guesses
    last = guesses[-1]
    states, controls = list(last.states), list(last.controls)
    for j in stack[1:]:
        states[j], controls[j] = states[stack[0]].copy(), controls[stack[0]].copy()
    return guesses[:-1] + [Guess(last.times, tuple(states), tuple(controls))]


def one_actuator_problem(problem: DesignProblem) -> DesignProblem | None:
    """`problem` with its stackable actuators reduced to the first (None if it has fewer than two).

    Its optimum, with every stackable actuator on that one path, is a feasible design of `problem` with
    M = k^2 M_1: for Psi_D, Psi_D(1) - 6 log k (`stacked_guess`), a bound the design of `problem` should meet.
    """
    stack = stackable_actuators(problem)
    if not stack:
        return None
    dropped = {problem.designed[j].name for j in stack[1:]}
    return problem.with_vehicles([v for v in problem.vehicles if v.name not in dropped])


def stacked_guess(problem: DesignProblem, plan: Plan) -> Guess:
    """A start for `problem` from a plan of `one_actuator_problem(problem)`: each designed vehicle where the plan
    has it, every stackable actuator on the plan's one actuator."""
    stack = stackable_actuators(problem)
    lead = problem.designed[stack[0]].name
    states, controls = [], []
    for v in problem.designed:
        j = plan.names.index(lead if v.role == "actuator" and v.name not in plan.names else v.name)
        states.append(np.array(plan.states[j], dtype=float))
        controls.append(np.array(plan.controls[j], dtype=float))
    return Guess(np.array(plan.times, dtype=float), tuple(states), tuple(controls), exact=True)


def resample(guess, times: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """A guess's (or plan's) states and controls at other times: states linear, controls from the interval
    that contains each time (held constant beyond the guess's span)."""
    states, controls = [], []
    later = np.clip(np.searchsorted(guess.times, times, side="left"), 0, guess.times.size - 1)
    for s, u in zip(guess.states, guess.controls):
        states.append(np.column_stack([np.interp(times, guess.times, s[:, q]) for q in range(s.shape[1])]))
        controls.append(np.asarray(u)[later])
    return states, controls
