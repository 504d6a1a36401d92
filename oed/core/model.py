"""The abstract PDE model: parameters, inputs, a solve, and a solution field.

Data flow: a `PDEModel` is solved for a parameter vector theta and its inputs
(mobile actuators, each a typed `Actuator` the model itself builds and
validates) into a `Solution`, which evaluates the state y and its parameter
sensitivities g = dy/dtheta at arbitrary points (x, t), with spatial
gradients, and pulls gradients with respect to those values back to the
actuators' paths. Everything downstream (FIM, criteria, optimizers) only uses
this interface.

What a model plugin returns is checked at this seam, in one place: every subclass's `solve` and `evaluate`
are wrapped where the class is defined (`__init_subclass__`), so a result of the wrong type or shape, a NaN,
or an exception inside the plugin is one line naming the plugin (`PluginError`). The module is over 400
lines because those checks belong with the interface they check.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from oed.core.validate import check_memory
from oed.core.capability import not_offered, offered
from oed.core.geometry import Box, Domain, Path, Window
from oed.errors import InputError, OedError, PluginError

__all__ = ["Actuator", "Box", "Discretization", "Domain", "FieldValues", "LinearConstraints", "MemoryEstimate",
           "Parameter", "PDEModel", "Solution", "SourceResponse"]


@dataclass(frozen=True)
class Parameter:
    """One unknown parameter: name, nominal (prior) value and admissible interval."""

    name: str
    nominal: float
    lower: float = -math.inf
    upper: float = math.inf


@dataclass
class FieldValues:
    """State and sensitivities at P points.

    y: (P,), g: (P, m); with gradients, dy: (P, d) and dg: (P, m, d) hold d/dx.
    """

    y: np.ndarray
    g: np.ndarray
    dy: np.ndarray | None = None
    dg: np.ndarray | None = None


@dataclass(frozen=True)
class Discretization:
    """What a solution approximates and how: shown to users next to every result."""

    method: str
    grid: dict
    order_space: int
    order_time: int
    notes: str = ""

    def describe(self, observed: str | None = None) -> str:
        """The method, grid and orders; `observed` (e.g. `oed.core.fim_error.FIMError.describe_orders()`) replaces
        the orders of smooth solutions by the ones measured."""
        grid = ", ".join(f"{k}={v}" for k, v in self.grid.items())
        orders = observed or (f"order {self.order_space} in space for smooth solutions (not measured here), "
                              f"{self.order_time} in time")
        return f"{self.method} ({grid}); {orders}. {self.notes}".strip()


@dataclass(frozen=True)
class MemoryEstimate:
    """The peak memory of one solve, estimated before anything is allocated.

    `options` are the model options that set it, with their values (e.g.
    {"nx": 60, "nt": 120}); `formula` says how it is computed (shown when a
    solve is refused, with the limit of `oed.core.validate.memory_limit`).
    """

    bytes: int
    options: dict
    formula: str = ""


@dataclass(frozen=True)
class LinearConstraints:
    """A set of parameters stated as linear inequalities: matrix @ theta >= lower, one row per constraint.

    `labels` says what each row means (shown when a constraint is active at an estimate).
    """

    matrix: np.ndarray  # (q, m)
    lower: np.ndarray  # (q,)
    labels: tuple[str, ...]

    def slack(self, theta: np.ndarray) -> np.ndarray:
        """matrix @ theta - lower: >= 0 inside the set."""
        return self.matrix @ np.asarray(theta, dtype=float) - self.lower


@dataclass(frozen=True)
class Actuator:
    """A mobile input of a model on a path; models subclass it with their own settings.

    The model builds it (`PDEModel.actuator`) and so validates its settings;
    an optimizer moves it with `moved(path)`, keeping everything else.
    """

    path: Path
    name: str = ""

    def moved(self, path: Path) -> "Actuator":
        return dataclasses.replace(self, path=path)

    def source_shape(self) -> tuple:
        """What the input is apart from its path and name (its type and settings): actuators of one shape
        drive the same source along the same path, so a planner fits a source's map once per shape."""
        return (type(self), *((f.name, getattr(self, f.name)) for f in dataclasses.fields(self)
                              if f.name not in ("path", "name")))


class Solution(ABC):
    """State and sensitivities of one solve, evaluable anywhere in the domain and the window."""

    #: time nodes of the solve; FIM quadrature uses them
    times: np.ndarray
    discretization: Discretization
    theta: np.ndarray
    parameter_names: tuple[str, ...]
    #: the actuators the solve was driven by, in the order `pullback` returns gradients
    actuators: tuple[Actuator, ...] = ()
    #: the solution states bounds on g's second derivatives over pieces of the domain: it implements `field_bounds`
    offers_field_bounds = offered("field_bounds")

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "evaluate" in cls.__dict__:  # every model's own evaluate, checked where the core calls it
            cls.evaluate = _checked_evaluate(cls.__dict__["evaluate"])

    @property
    def window(self) -> Window:
        return Window(self.times[0], self.times[-1])

    @abstractmethod
    def evaluate(self, x: np.ndarray, t: np.ndarray, gradient: bool = False) -> FieldValues:
        """y and g at points x (P, d) and times t (P,), vectorized; gradients if asked."""

    def readout(self, times: np.ndarray) -> "Readout":
        """g and its gradient in x at points that move while `times` stay (`Readout`): the sensor cheap
        model's inner loop. Models may return a faster one; this one calls `evaluate`."""
        return Readout(self, times)

    def field_bounds(self, times: np.ndarray, points1: np.ndarray, points2: np.ndarray):
        """g and dg/dx on the tensor grid points1 x points2 of a 2-d domain at `times`, with bounds on the
        second derivatives of g over the pieces of a partition of the domain's bounding box: an
        `oed.certificate.field.FieldBounds`, what a certificate of a sensor design needs of the field (`oed.certify`).
        The bounds must hold for the field as `evaluate` computes it, everywhere in each piece. Optional: a solution
        that implements it offers it (`offers_field_bounds`)."""
        raise not_offered(self, "field_bounds")

    def pullback(self, x: np.ndarray, t: np.ndarray, g_bar: np.ndarray, y_bar: np.ndarray | None = None) -> list[np.ndarray]:
        """Gradients of J = sum_p g_bar[p] . g(x_p, t_p) + y_bar[p] y(x_p, t_p) with respect to each
        actuator's path points: a list of arrays shaped like `actuator.path.points`.

        This is how a criterion's gradient reaches the inputs (`oed.core.gradients`). Optional: a model whose
        solution types implement it offers it (`PDEModel.offers_pullback`); one may still refuse a solution it
        cannot pull back (NotImplementedError saying why).
        """
        raise not_offered(self, "pullback")

    @staticmethod
    def pullback_cotangent(g_bar, y_bar, points: int, parameters: int) -> np.ndarray:
        """`pullback`'s seeds checked and stacked as one (points, 1 + parameters) array: column 0 y_bar (zero
        when None), the rest g_bar; what a model's adjoint sweep starts from."""
        g_bar = np.asarray(g_bar, dtype=float)
        if g_bar.shape != (points, parameters):
            raise InputError("g_bar", f"must have shape ({points}, {parameters}) (points x parameters), "
                             f"got {g_bar.shape}")
        cotangent = np.zeros((points, parameters + 1))
        cotangent[:, 1:] = g_bar
        if y_bar is not None:
            y_bar = np.asarray(y_bar, dtype=float)
            if y_bar.shape != (points,):
                raise InputError("y_bar", f"must have shape ({points},), got {y_bar.shape}")
            cotangent[:, 0] = y_bar
        return cotangent


class Readout:
    """A solution's g and d g / d x at S points for each of Q fixed times: `readout(x)` with x (S, Q, d) gives
    g (S, Q, m) and dg (S, Q, m, d), what `Solution.evaluate` gives at those points and times (a model's own
    readout equal to it up to roundoff, faster by what it computes once for the times)."""

    def __init__(self, solution: "Solution", times: np.ndarray):
        self.solution, self.times = solution, np.asarray(times, dtype=float)

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s, q, d = x.shape
        values = self.solution.evaluate(x.reshape(-1, d), np.tile(self.times, s), gradient=True)
        return values.g.reshape(s, q, -1), values.dg.reshape(s, q, values.g.shape[-1], d)


class SourceResponse(ABC):
    """The sensitivities g at given sensors as a function of the positions of moving sources: the cheap model
    of actuator designs (`PDEModel.source_response`), exact enough to rank designs and far cheaper than a solve.

    Positions are sampled at `times` (the solve's own times, as the solve samples its sources); observations
    are at `observation_times` (the FIM's quadrature nodes of the window).
    """

    times: np.ndarray  # (T,): where each source's position is given
    observation_times: np.ndarray  # (Q,)
    sigmas: np.ndarray  # (S,): the sensors' noise levels
    #: what it approximates and how well, shown with every result
    error: str

    @abstractmethod
    def sample(self, positions: np.ndarray) -> np.ndarray:
        """g (S, Q, m) at the sensors for the sources at `positions` (n_sources, T, d)."""

    @abstractmethod
    def pullback(self, positions: np.ndarray, g_bar: np.ndarray) -> np.ndarray:
        """d/d positions (n_sources, T, d) of sum g_bar * g, the exact derivative of `sample`."""

    #: it implements `without`
    offers_without = offered("without")

    def without(self, lost: Sequence[int]) -> "SourceResponse":
        """The response of its sources other than `lost` (their indices), the given inputs' part kept: a lost
        actuator's source is off ([design.robust] lose); `sample` then takes the remaining sources' positions.
        Optional (`offers_without`): without it a cheap model asks the model for the remaining sources' response."""
        raise not_offered(self, "without")


class PDEModel(ABC):
    """A PDE whose parameters theta are to be estimated.

    Subclasses set `name`, `parameters` and `domain` and implement `solve`;
    models driven by mobile actuators also implement `actuator`.
    """

    name: str
    parameters: tuple[Parameter, ...]
    domain: Domain
    #: the options that name files (e.g. a mesh): a case file's relative path there is read from the case
    #: file's folder, not the working folder (`oed.cases.case.case_from_dict`)
    path_options: tuple[str, ...] = ()

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "solve" in cls.__dict__:  # every model's own solve, checked where the core calls it
            cls.solve = _checked_solve(cls.__dict__["solve"])

    @property
    def nominal_theta(self) -> np.ndarray:
        return np.array([p.nominal for p in self.parameters], dtype=float)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    def check_theta(self, theta: Sequence[float], field_name: str = "theta") -> np.ndarray:
        """Return theta as an array, or raise InputError naming the bad entry."""
        theta = np.asarray(theta, dtype=float)
        m = len(self.parameters)
        if theta.shape != (m,):
            raise InputError(field_name, f"needs {m} values ({', '.join(self.parameter_names)}), got {theta.size}")
        for i, (value, p) in enumerate(zip(theta, self.parameters)):
            if not np.isfinite(value) or not (p.lower <= value <= p.upper):
                raise InputError(f"{field_name}[{i}]", f"{p.name} must lie in [{p.lower}, {p.upper}], got {value}")
        return theta

    def check_admissible(self, theta: np.ndarray, field_name: str = "theta") -> None:
        """Raise InputError if the PDE is not well posed at theta (e.g. a diffusivity <= 0 somewhere).

        Estimators call it before every solve, so that a least-squares step never
        evaluates the PDE outside its admissible set. Default: `check_theta`.
        """
        self.check_theta(theta, field_name)

    def admissible_constraints(self) -> LinearConstraints | None:
        """The admissible set as linear inequalities in theta, or None if the model cannot state it so.

        Every theta that satisfies them must pass `check_admissible` (a model keeps a margin from where
        the PDE stops being well posed), so that an estimator can solve its constrained least-squares
        problem as such. Default None: estimators learn the set only point by point from `check_admissible`.
        """
        return None

    def actuator(self, path: Path, name: str, options: dict[str, Any], where: str) -> Actuator:
        """A typed actuator input from a case file's [[actuators]] entry (its keys other than the path).

        Raises InputError naming `where`.key for a bad option. Default: the model takes no actuators.
        """
        raise InputError(where, f"model '{self.name}' takes no actuators")

    def actuator_options(self) -> set[str]:
        """The keys `actuator` accepts (for the case loader's unknown-key check)."""
        return set()

    def modal_model(self, theta: Sequence[float], modes: int):
        """A modal reduced model of the (y, g) system at theta (`oed.core.reduced.ModalModel`), for planners whose
        NLP must carry the field's dependence on moving sources. Optional (`offers_modal_model`)."""
        raise not_offered(self, "modal_model")

    #: the model implements `modal_model`
    offers_modal_model = offered("modal_model")
    #: the classes of the solutions `solve` returns: the capabilities of its solutions are theirs
    solution_types: tuple[type[Solution], ...] = ()
    #: its solutions pull gradients back to the actuators' paths: every one of `solution_types` implements
    #: `Solution.pullback`
    offers_pullback = offered("pullback", provided_by="solution_types", interface=Solution)
    #: the model implements `source_response`
    offers_source_response = offered("source_response")
    #: its solutions state bounds on the field's derivatives: every one of `solution_types` implements
    #: `Solution.field_bounds`; certificates of sensor designs need them (`oed.certify`)
    offers_field_bounds = offered("field_bounds", provided_by="solution_types", interface=Solution)

    def source_response(self, theta: Sequence[float], horizon: float, sensors: Sequence, window: Window,
                        given_actuators: Sequence[Actuator], sources: Sequence[Actuator]) -> SourceResponse:
        """The cheap model of an actuator design with given sensors: g at the `sensors` over `window` as a
        function of the positions of `sources` (the designed actuators; their paths are ignored), with the
        `given_actuators` on their paths. Optional (`offers_source_response`); a model that implements it raises
        NotImplementedError saying why for a fleet it does not cover."""
        raise not_offered(self, "source_response")

    #: the model estimates the error of a FIM against its converged value: it implements `fim_error`
    offers_error_estimate = offered("fim_error")

    def fim_error(self, solution: Solution, fim: Callable[[Solution], np.ndarray]):
        """An `oed.core.fim_error.FIMError`: the estimated error of fim(solution) against the FIM of the converged
        model (the same experiment on ever finer discretizations), e.g. by `oed.core.fim_error.richardson_estimate`
        of the same experiment solved on coarser ones. `fim` maps any solution of this model (same theta,
        horizon and actuators as `solution`) to the FIM of the same sensors. Optional (`offers_error_estimate`)."""
        raise not_offered(self, "fim_error")

    def meet_tolerance(self, fim: Callable[[Solution], np.ndarray], theta: Sequence[float] | None = None,
                       horizon: float = 1.0, actuators: Sequence[Actuator] = ()):
        """For a model that chooses its discretization by a tolerance on the FIM's error and has not chosen
        it yet: choose it for fim (the FIM of the experiment it is evaluated for, solved at theta over the
        horizon with the actuators) and return (the last solution, its `oed.core.fim_error.FIMError`). Default,
        and once chosen: None (the caller solves as usual)."""
        return None

    @property
    def spatial_unknowns(self) -> int | None:
        """The number of unknowns of the spatial discretization (reduced models keep fewer modes), or None."""
        return None

    def memory_estimate(self) -> MemoryEstimate | None:
        """The peak memory of one `solve` at the model's options (grid sizes), computed without allocating.

        Default None: unknown, and no limit applies.
        """
        return None

    def check_memory(self, tables: dict[str, str] | None = None) -> None:
        """Raise InputError naming the size options if one solve would need more than the memory limit.

        `tables` says where each option was given (e.g. {"nx": "grid"}), for the field names; the case
        loader calls this before anything is solved, and a model's `solve` should too.
        """
        check_memory(self.memory_estimate(), tables)

    def check_time_step(self, horizon: float, tables: dict[str, str] | None = None) -> None:
        """Raise InputError naming the horizon and the time-grid option if, over [0, horizon], the model's time
        step is far beyond the range its stated accuracy holds for. Default: no bound is known."""

    @abstractmethod
    def solve(self, theta: Sequence[float] | None, horizon: float = 1.0, actuators: Sequence[Actuator] = ()) -> Solution:
        """Solve state and sensitivities on [0, horizon] for theta (nominal if None), driven by the actuators.

        The initial state is the model's own (t = 0); a plan over a later window
        [t0, tf] uses the part of this solution inside it.
        """


# -- the seam between the core and a model plugin: what a plugin returns is checked, and a failure names it ------

def _label(obj) -> str:
    kind = type(obj)
    return f"{kind.__module__}.{kind.__qualname__}"


def model_label(model) -> str:
    """How a message names a model plugin: its name and class."""
    return f"model '{getattr(model, 'name', '?')}' ({_label(model)})"


def _checked_solve(solve):
    """`solve` whose exceptions other than oed's own name the model, and whose result must be a Solution."""
    if getattr(solve, "_oed_checked", False):
        return solve

    @functools.wraps(solve)
    def checked(self, *args, **kwargs):
        try:
            solution = solve(self, *args, **kwargs)
        except (OedError, MemoryError):
            raise
        except Exception as exc:  # a plugin's bug: one line naming it, not a traceback from inside it
            raise PluginError(f"{model_label(self)}: solve raised {type(exc).__name__}: {exc}") from exc
        if not isinstance(solution, Solution):
            raise PluginError(f"{model_label(self)}: solve must return an oed.core.model.Solution, got "
                              f"{type(solution).__name__}")
        try:  # for the checks and messages of its evaluate
            solution._oed_model, solution._oed_dim = model_label(self), self.domain.dim
        except (AttributeError, TypeError):  # a frozen or slotted solution: named by its class
            pass
        return solution

    checked._oed_checked = True
    return checked


def _checked_evaluate(evaluate):
    """`evaluate` whose result must be FieldValues of the shapes of its points, all finite (`check_field`)."""
    if getattr(evaluate, "_oed_checked", False):
        return evaluate

    @functools.wraps(evaluate)
    def checked(self, x, t, gradient=False, *args, **kwargs):
        check_points(x, t, getattr(self, "_oed_dim", None))
        try:
            values = evaluate(self, x, t, gradient, *args, **kwargs)
        except (OedError, MemoryError):
            raise
        except Exception as exc:
            raise PluginError(f"{getattr(self, '_oed_model', _label(self))}: Solution.evaluate raised "
                              f"{type(exc).__name__}: {exc}") from exc
        check_field(self, values, np.shape(x), gradient)
        return values

    checked._oed_checked = True
    return checked


def check_points(x, t, dim: int | None) -> None:
    """InputError naming x or t unless x is (P, dim) and t (P,) (or one time for all points), all finite
    (`Solution.evaluate`'s arguments)."""
    x_shape, t_shape = np.shape(x), np.shape(t)
    if len(x_shape) != 2 or (dim is not None and x_shape[1] != dim):
        raise InputError("x", f"must be an array (P, {dim or 'd'}) of points of the domain, got shape {x_shape}")
    if t_shape not in ((x_shape[0],), ()):
        raise InputError("t", f"must be an array ({x_shape[0]},) of times, one per point of x, got shape {t_shape}")
    for name, value in (("x", x), ("t", t)):
        if not np.all(np.isfinite(value)):
            raise InputError(name, "must be finite (a NaN or inf among them)")


def check_field(solution: Solution, values, x_shape: tuple, gradient: bool) -> None:
    """PluginError naming the model unless `values` are FieldValues with y (P,), g (P, m) (dg (P, m, d) and dy
    (P, d) or None with gradients) for P points of dimension d, m parameters, every entry finite."""
    who = getattr(solution, "_oed_model", _label(solution))
    if not isinstance(values, FieldValues):
        raise PluginError(f"{who}: Solution.evaluate must return oed.core.model.FieldValues, got "
                          f"{type(values).__name__}")
    p = x_shape[0] if len(x_shape) else 0
    d = x_shape[1] if len(x_shape) > 1 else None
    names = getattr(solution, "parameter_names", None)
    m = len(names) if names is not None else np.shape(values.g)[-1] if np.ndim(values.g) == 2 else None
    expected = {"y": (p,), "g": (p, m)}
    if gradient:
        expected.update(dy=(p, d), dg=(p, m, d))
    for key, shape in expected.items():
        value = getattr(values, key)
        if key == "dy" and value is None:  # the state's gradient is not used by the FIM: a model may skip it
            continue
        got = np.shape(value) if value is not None else None
        if got is None or len(got) != len(shape) or any(s is not None and g != s for g, s in zip(got, shape)):
            raise PluginError(f"{who}: Solution.evaluate returned {key} of shape {got}, expected "
                              f"{tuple('?' if s is None else s for s in shape)} for {p} points"
                              f"{f' and {m} parameters' if key != 'y' else ''}")
        if not np.all(np.isfinite(value)):
            bad = int(np.count_nonzero(~np.isfinite(np.reshape(value, (p, -1))).any(axis=1)))
            raise PluginError(f"{who}: Solution.evaluate returned a non-finite {key} (NaN or inf) at {bad} of "
                              f"{p} points")
