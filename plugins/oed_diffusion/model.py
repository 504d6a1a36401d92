"""2-D diffusion dy/dt = div(kappa grad y) + F on (0,1)^2, y = 0 on the boundary and at t = 0.

kappa(x) = sum_i theta_i phi_i(x) (eq. 47 with phi = 1, x1, x2). F is the moving
wave 20 exp(-50 (x1 - t)^2) (eq. 48), and/or Gaussian actuators
1000 exp(-50 |x - x_a(t)|^2) (eq. 54), or any callable F(x1, x2, t).

Discretization: conservative 5-point finite differences on a uniform grid of
n x n interior nodes (kappa at face midpoints), Crank-Nicolson in time; both
second order. Because kappa is linear in theta, the operator is
A(theta) = sum_i theta_i A_i and the sensitivities g_i = dy/dtheta_i solve the
exactly differentiated scheme (eq. 49 discretized the same way):

    (I - dt/2 A) g_i^{k+1} = (I + dt/2 A) g_i^k + dt/2 A_i (y^k + y^{k+1}),

sharing the one LU factorization of I - dt/2 A with the state. Between nodes the
fields are evaluated by cubic B-splines in space (error O(h^4)) and linearly in
time (error O(dt^2)).
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from dataclasses import dataclass

from oed import spline
from oed.errors import InputError, SolverError
from oed.geometry import Box, Path
from oed.model import Actuator, Discretization, FieldValues, Parameter, PDEModel, Solution

Basis = Sequence[Callable[[np.ndarray, np.ndarray], np.ndarray]]

BASES: dict[str, tuple[Basis, tuple[float, ...]]] = {
    # eq. 47; nominal values of section 6.1
    "linear": ((lambda x1, x2: np.ones_like(x1), lambda x1, x2: x1, lambda x1, x2: x2), (0.1, 0.6, 0.8)),
    "constant": ((lambda x1, x2: np.ones_like(x1),), (0.5,)),
}
FORCINGS = ("wave", "none")
THETA_BOUND = 1e6
# The grid that puts every FIM entry of the paper's cases within 0.5% of the
# converged value (docs/convergence.md).
DEFAULT_NX = 60
DEFAULT_NT = 120


@dataclass(frozen=True)
class GaussianSource(Actuator):
    """A mobile source amplitude * exp(-width |x - x_a(t)|^2) (eq. 54)."""

    amplitude: float = 1000.0
    width: float = 50.0

    def __post_init__(self):
        where = self.name or "actuator"
        if not (np.isfinite(self.amplitude) and self.amplitude > 0):
            raise InputError(f"{where}.amplitude", f"must be a number > 0, got {self.amplitude}")
        if not (np.isfinite(self.width) and self.width > 0):
            raise InputError(f"{where}.width", f"must be a number > 0, got {self.width}")

    def forcing(self, t: float, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
        a1, a2 = self.path.position(t)[0]
        return self.amplitude * np.exp(-self.width * ((x1 - a1) ** 2 + (x2 - a2) ** 2))


class Diffusion2D(PDEModel):
    """The paper's diffusion model, with exact forward sensitivities."""

    name = "diffusion2d"
    domain = Box((0.0, 0.0), (1.0, 1.0))

    def __init__(
        self,
        basis: str | Basis = "linear",
        forcing: str | Callable = "wave",
        nominal: Sequence[float] | None = None,
        nx: int = DEFAULT_NX,
        nt: int = DEFAULT_NT,
        wave_amplitude: float = 20.0,
        wave_width: float = 50.0,
        actuator_amplitude: float = 1000.0,
        actuator_width: float = 50.0,
    ):
        if isinstance(basis, str):
            if basis not in BASES:
                raise InputError("model.basis", f"must be one of {', '.join(BASES)} (or callables in Python), got '{basis}'")
            basis, default_nominal = BASES[basis]
        else:
            default_nominal = (1.0,) + (0.0,) * (len(basis) - 1)
        self.basis = tuple(basis)
        nominal = tuple(default_nominal if nominal is None else nominal)
        if len(nominal) != len(self.basis):
            raise InputError("model.nominal", f"needs {len(self.basis)} values, got {len(nominal)}")
        # |theta_i| <= THETA_BOUND: beyond, dt * kappa / h^2 makes any practical grid meaningless
        self.parameters = tuple(Parameter(f"theta{i + 1}", float(v), -THETA_BOUND, THETA_BOUND)
                                for i, v in enumerate(nominal))
        self.check_theta(self.nominal_theta, "model.nominal")
        if not callable(forcing) and forcing not in FORCINGS:
            raise InputError("model.forcing", f"must be one of {', '.join(FORCINGS)} (or a callable in Python), got '{forcing}'")
        self.forcing = forcing
        for field_name, value, low in (("model.nx", nx, 4), ("model.nt", nt, 2)):
            if not isinstance(value, (int, np.integer)) or value < low:
                raise InputError(field_name, f"must be an integer >= {low}, got {value!r}")
        for field_name, value in (("model.wave_width", wave_width), ("model.actuator_width", actuator_width),
                                  ("model.actuator_amplitude", actuator_amplitude)):
            if not value > 0:
                raise InputError(field_name, f"must be > 0, got {value}")
        self.nx, self.nt = int(nx), int(nt)
        self.wave = (float(wave_amplitude), float(wave_width))
        self.source_defaults = (float(actuator_amplitude), float(actuator_width))
        self._operators = None

    # -- inputs ------------------------------------------------------------

    def actuator_options(self) -> set[str]:
        return {"amplitude", "width"}

    def actuator(self, path: Path, name: str, options: dict, where: str) -> GaussianSource:
        """A Gaussian source (eq. 54); `amplitude` and `width` default to the model's."""
        for key in options:
            if key not in self.actuator_options():
                raise InputError(f"{where}.{key}", f"unknown option of a {self.name} actuator; allowed: amplitude, width")
        values = {}
        for key, default in (("amplitude", self.source_defaults[0]), ("width", self.source_defaults[1])):
            value = options.get(key, default)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
                raise InputError(f"{where}.{key}", f"must be a number > 0, got {value!r}")
            values[key] = float(value)
        path.check_inside(self.domain, where, "the domain")
        return GaussianSource(path, name, **values)

    # -- grid and operators ------------------------------------------------

    @property
    def h(self) -> float:
        return 1.0 / (self.nx + 1)

    @property
    def nodes(self) -> np.ndarray:
        """All grid coordinates along one axis, boundary included."""
        return np.linspace(0.0, 1.0, self.nx + 2)

    def operators(self) -> list[sp.csc_matrix]:
        """A_i = div(phi_i grad .) on interior nodes with zero Dirichlet data."""
        if self._operators is None:
            n, h = self.nx, self.h
            x = self.nodes
            mid = (x[:-1] + x[1:]) / 2
            d = (sp.eye(n + 1, n, k=0) - sp.eye(n + 1, n, k=-1)) / h  # node -> face differences
            eye = sp.identity(n)
            d1, d2 = sp.kron(d, eye), sp.kron(eye, d)
            face1 = np.meshgrid(mid, x[1:-1], indexing="ij")  # faces normal to x1
            face2 = np.meshgrid(x[1:-1], mid, indexing="ij")
            self._operators = [
                (-(d1.T @ sp.diags(phi(*face1).ravel()) @ d1) - (d2.T @ sp.diags(phi(*face2).ravel()) @ d2)).tocsc()
                for phi in self.basis
            ]
        return self._operators

    def kappa(self, theta: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
        return sum(t * phi(x1, x2) for t, phi in zip(theta, self.basis))

    def _check_kappa(self, theta: np.ndarray, field_name: str = "model.theta") -> None:
        # Nodes and face midpoints of the full grid; for a linear kappa this
        # includes the corners, where its minimum lies, so the check is exact.
        fine = np.linspace(0.0, 1.0, 2 * self.nx + 3)
        x1, x2 = np.meshgrid(fine, fine, indexing="ij")
        k = self.kappa(theta, x1, x2)
        i = int(np.argmin(k))
        if not np.all(np.isfinite(k)):
            raise InputError(field_name, f"kappa = theta . phi overflows for theta = {theta.tolist()}")
        if not k.flat[i] > 0:
            raise InputError(
                field_name,
                f"kappa = theta . phi must be > 0 everywhere in the domain; it is {k.flat[i]:.4g} "
                f"at x = ({x1.flat[i]:.3g}, {x2.flat[i]:.3g}) for theta = {theta.tolist()}",
            )

    def _source(self, t: float, actuators: Sequence[Actuator], x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
        f = np.zeros_like(x1)
        if callable(self.forcing):
            f += self.forcing(x1, x2, t)
        elif self.forcing == "wave":
            amplitude, width = self.wave
            f += amplitude * np.exp(-width * (x1 - t) ** 2)
        for actuator in actuators:
            f += actuator.forcing(t, x1, x2)
        return f

    # -- the solve -----------------------------------------------------------

    def check_admissible(self, theta, field_name: str = "model.theta") -> None:
        self._check_kappa(self.check_theta(theta, field_name), field_name)

    def solve(self, theta=None, horizon: float = 1.0, actuators: Sequence[Actuator] = ()) -> "DiffusionSolution":
        theta = self.nominal_theta if theta is None else self.check_theta(theta, "model.theta")
        self._check_kappa(theta)
        actuators = tuple(actuators)
        for k, actuator in enumerate(actuators):
            if not isinstance(actuator, GaussianSource):
                raise InputError(f"actuators[{k}]", f"{self.name} is driven by Gaussian sources (eq. 54), "
                                 f"got {type(actuator).__name__}; build them with model.actuator(...)")
        if not horizon > 0:
            raise InputError("horizon.tf", f"must be > 0, got {horizon}")
        n, nt = self.nx, self.nt
        dt = horizon / nt
        ops = self.operators()
        a = sum(t * op for t, op in zip(theta, ops))
        eye = sp.identity(n * n, format="csc")
        try:
            lu = splu((eye - dt / 2 * a).tocsc())
        except RuntimeError as exc:  # e.g. an exactly singular matrix
            raise SolverError(f"the Crank-Nicolson matrix I - dt/2 A(theta) cannot be factorized for theta = "
                              f"{theta.tolist()} ({exc})") from None
        explicit = (eye + dt / 2 * a).tocsr()
        x1, x2 = np.meshgrid(self.nodes[1:-1], self.nodes[1:-1], indexing="ij")
        x1, x2 = x1.ravel(), x2.ravel()
        times = np.linspace(0.0, horizon, nt + 1)

        m = len(theta)
        fields = np.zeros((nt + 1, m + 1, n * n))  # [y, g_1..g_m] at interior nodes
        f_old = self._source(0.0, actuators, x1, x2)
        for k in range(nt):
            f_new = self._source(times[k + 1], actuators, x1, x2)
            y_old, g_old = fields[k, 0], fields[k, 1:]
            y_new = lu.solve(explicit @ y_old + dt / 2 * (f_old + f_new))
            y_sum = y_old + y_new
            rhs = (explicit @ g_old.T) + dt / 2 * np.column_stack([op @ y_sum for op in ops])
            fields[k + 1, 0] = y_new
            fields[k + 1, 1:] = lu.solve(rhs).T
            f_old = f_new

        if not np.all(np.isfinite(fields[-1])):  # non-finite values persist to the last step
            raise SolverError(f"the solution overflowed (theta = {theta.tolist()}, horizon {horizon}, "
                              f"nx = {n}, nt = {nt}): the inputs are far outside the model's useful range")
        full = np.zeros((nt + 1, m + 1, n + 2, n + 2))
        full[:, :, 1:-1, 1:-1] = fields.reshape(nt + 1, m + 1, n, n)
        discretization = Discretization(
            method="finite differences (5-point, conservative) + Crank-Nicolson; cubic-spline evaluation",
            grid={"nx": n, "nt": nt, "h": round(self.h, 6), "dt": round(dt, 6)},
            order_space=2,
            order_time=2,
            notes="sensitivities: exact derivative of the discrete scheme",
        )
        return DiffusionSolution(times, full, theta, self.parameter_names, discretization, actuators)


class DiffusionSolution(Solution):
    """Fields on the grid at every time step, evaluated by cubic splines in space."""

    def __init__(self, times, node_fields, theta, parameter_names, discretization, actuators=()):
        self.times = times
        self.actuators = tuple(actuators)
        self.node_fields = node_fields  # (nt+1, m+1, n+2, n+2), boundary included
        self.theta = theta
        self.parameter_names = tuple(parameter_names)
        self.discretization = discretization
        self.n_intervals = node_fields.shape[-1] - 1
        # coefficients laid out (time, c1, c2, field) so one gather takes a 4x4 block of all fields
        self._coef = np.ascontiguousarray(np.moveaxis(spline.fit_coefficients(node_fields, (2, 3)), 1, 3))

    def evaluate(self, x, t, gradient=False) -> FieldValues:
        x = np.atleast_2d(np.asarray(x, dtype=float))
        t = np.broadcast_to(np.asarray(t, dtype=float), (x.shape[0],))
        if np.any((x < -1e-9) | (x > 1 + 1e-9)):
            bad = x[np.any((x < -1e-9) | (x > 1 + 1e-9), axis=1)][0]
            raise InputError("x", f"point {bad.tolist()} lies outside the domain [0, 1]^2")
        tf, nt = self.times[-1], self.times.size - 1
        if np.any((t < -1e-12) | (t > tf * (1 + 1e-12))):
            raise InputError("t", f"times must lie in [0, {tf}]")
        k, w = spline.locate(t / tf * nt, nt)
        n = self.n_intervals
        i1, u1 = spline.locate(x[:, 0] * n, n)
        i2, u2 = spline.locate(x[:, 1] * n, n)
        b1, db1 = spline.basis(u1)
        b2, db2 = spline.basis(u2)
        r = np.arange(4)
        idx1, idx2 = (i1[:, None] + r)[:, :, None], (i2[:, None] + r)[:, None, :]
        block = (1 - w)[:, None, None, None] * self._coef[k[:, None, None], idx1, idx2]
        block += w[:, None, None, None] * self._coef[(k + 1)[:, None, None], idx1, idx2]
        values = np.einsum("pa,pb,pabf->pf", b1, b2, block)
        # Dirichlet data: y = g = 0 on the boundary exactly, not up to the spline's roundoff
        # (which would make a boundary sensor's FIM 1e-33 instead of singular)
        values[np.any((x <= 0.0) | (x >= 1.0), axis=1)] = 0.0
        out = FieldValues(y=values[:, 0], g=values[:, 1:])
        if gradient:
            d1 = np.einsum("pa,pb,pabf->pf", db1, b2, block) * n
            d2 = np.einsum("pa,pb,pabf->pf", b1, db2, block) * n
            out.dy = np.stack([d1[:, 0], d2[:, 0]], axis=-1)
            out.dg = np.stack([d1[:, 1:], d2[:, 1:]], axis=-1)
        return out
