"""2-D diffusion dy/dt = div(kappa grad y) + F on (0,1)^2, y = 0 on the boundary and at t = 0.

kappa(x) = sum_i theta_i phi_i(x) (eq. 47 with phi = 1, x1, x2). F is the moving
wave 20 exp(-50 (x1 - t)^2) (eq. 48), and/or Gaussian actuators
1000 exp(-50 |x - x_a(t)|^2) (eq. 54), or any callable F(x1, x2, t).

Discretization: conservative 5-point finite differences on a uniform grid of
n x n interior nodes (kappa at face midpoints), Crank-Nicolson in time; both
second order. Because kappa is linear in theta, the operator is
A(theta) = sum_i theta_i A_i and the sensitivities g_i = dy/dtheta_i solve the
exactly differentiated scheme (eq. 49 discretized the same way):

    (I - dt/2 A) y^{k+1}   = (I + dt/2 A) y^k   + dt/2 (F^k + F^{k+1}),
    (I - dt/2 A) g_i^{k+1} = (I + dt/2 A) g_i^k + dt/2 A_i (y^k + y^{k+1}),

sharing the one LU factorization of I - dt/2 A with the state. The stepping
writes I + dt/2 A = 2 I - (I - dt/2 A), so a step is u^{k+1} = LU^-1(2 u^k + r) - u^k
(no matrix-vector product with I + dt/2 A), and the sensitivities run one step
behind the state: step k solves [y^{k+1}, g^k] as one 4-column right-hand side.

Crank-Nicolson damps the stiff modes only weakly (amplification -> -1), and the
wave forcing is switched on at t = 0 where it does not vanish on the boundary
(y = 0 there), so the first steps carry an error that decays slowly: 2.6e-3
in y at t = 0.01 with 200 steps (61 x 61, extrapolated), 2.2e-4 up to t = 0.2,
6e-6 after (`python benchmarks/truth_online.py`, docs/online.md).
`startup_steps = S` (Rannacher's start, default 0: plain Crank-Nicolson)
replaces the first S steps by 2S backward-Euler steps of dt/2, which damp those
modes; backward Euler with dt/2 has the very matrix I - dt/2 A, so they reuse
the one LU. The sensitivities are the exact derivative of this scheme too:

    (I - dt/2 A) y^{k+1/2}   = y^k   + dt/2 F^{k+1/2},
    (I - dt/2 A) g_i^{k+1/2} = g_i^k + dt/2 A_i y^{k+1/2}   (and likewise to k+1).

`store_every = k` keeps the fields of every k-th step only (the memory of nt/k
steps; linear in time between kept steps), for reference solutions with many
steps that are sampled at few times.

Between nodes the fields are evaluated by cubic B-splines in space (error
O(h^4)) and linearly in time (error O(dt^2)). `DiffusionSolution.pullback` is
the discrete adjoint of exactly this chain (forcing -> Crank-Nicolson (y, g) ->
spline evaluation), so input gradients are exact derivatives of the computed
values, at the cost of about one more solve.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from dataclasses import dataclass

from oed.core import spline
from oed.core.geometry import Box, Path
from oed.errors import InputError, SolverError
from oed.core.model import (Actuator, Discretization, FieldValues, LinearConstraints, MemoryEstimate, Parameter, PDEModel,
                            Readout, Solution)
from oed_diffusion.modal import DiffusionModal
from oed_diffusion.response import GaussianResponse
from oed_diffusion.richardson import extrapolated_solve

Basis = Sequence[Callable[[np.ndarray, np.ndarray], np.ndarray]]

BASES: dict[str, tuple[Basis, tuple[float, ...]]] = {
    # eq. 47; nominal values of section 6.1
    "linear": ((lambda x1, x2: np.ones_like(x1), lambda x1, x2: x1, lambda x1, x2: x2), (0.1, 0.6, 0.8)),
    "constant": ((lambda x1, x2: np.ones_like(x1),), (0.5,)),
}
FORCINGS = ("wave", "none")
THETA_BOUND = 1e6
# The admissible set an estimator is given (`Diffusion2D.admissible_constraints`): kappa >= KAPPA_MIN, a margin
# inside the well-posed kappa > 0 that `check_admissible` demands, so that a point on the set's boundary solves.
KAPPA_MIN = 1e-6
# The grid that puts every FIM entry of the paper's cases within 0.5% of the
# converged value (docs/convergence.md).
DEFAULT_NX = 60
DEFAULT_NT = 120
# the largest time step accepted (check_time_step): beyond, the FIM's time error exceeds a few percent
MAX_TIME_STEP = 0.25
# Fill-reducing column ordering of the LU of I - dt/2 A (see Diffusion2D.solve)
PERMC_SPEC = "MMD_AT_PLUS_A"
# Memory of a solve beside the fields (the operators, the LU of I - dt/2 A, the kappa check): measured
# 1.6-1.7 kB per interior node where the LU dominates (nx = 300-800, nt = 2-4; tests/test_reliability.py
# measures the whole estimate)
BYTES_PER_NODE = 1700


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

    def forcing_pullback(self, times: np.ndarray, nodes: np.ndarray, f_bar: np.ndarray) -> np.ndarray:
        """Gradient of sum_k sum_ij f_bar[k, i, j] forcing(times[k], nodes[i], nodes[j]) w.r.t. path.points.

        f_bar (K_t, n, n) is a cotangent of the source on the tensor grid nodes x nodes.
        With e = exp(-width |x - a|^2), d forcing / d a = amplitude e 2 width (x - a); the
        Gaussian factors in x1 and x2 separately, so each time costs O(n^2).
        """
        a = self.path.position(times)  # (K_t, 2)
        e1 = np.exp(-self.width * (nodes[None, :] - a[:, :1]) ** 2)  # (K_t, n) along x1
        e2 = np.exp(-self.width * (nodes[None, :] - a[:, 1:]) ** 2)  # along x2
        h = np.einsum("kij,kj->ki", f_bar, e2)  # sum over x2 of f_bar e2
        h2 = np.einsum("kij,kj->ki", f_bar, e2 * nodes)  # ... times x2
        s0 = np.einsum("ki,ki->k", h, e1)
        s1 = np.einsum("ki,ki->k", h, e1 * nodes)
        s2 = np.einsum("ki,ki->k", h2, e1)
        d_position = 2 * self.width * self.amplitude * np.column_stack([s1 - a[:, 0] * s0, s2 - a[:, 1] * s0])
        return self.path.interpolation_weights(times).T @ d_position


@dataclass(frozen=True)
class Diffusion2DOptions:
    """The options of `Diffusion2D`, as a case file's [model] table sets them (ranges checked by the model)."""

    basis: str | Basis = "linear"
    forcing: str | Callable = "wave"
    nominal: Sequence[float] | None = None
    nx: int = DEFAULT_NX
    nt: int = DEFAULT_NT
    wave_amplitude: float = 20.0
    wave_width: float = 50.0
    actuator_amplitude: float = 1000.0
    actuator_width: float = 50.0
    richardson: bool = False
    startup_steps: int = 0
    store_every: int = 1


class Diffusion2D(PDEModel):
    """The paper's diffusion model, with exact forward sensitivities."""

    name = "diffusion2d"
    Options = Diffusion2DOptions  # the options a case file may set (the constructor's keywords)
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
        richardson: bool = False,
        startup_steps: int = 0,
        store_every: int = 1,
    ):
        if isinstance(basis, str):
            if basis not in BASES:
                raise InputError("model.basis", f"must be one of {', '.join(BASES)} (or callables in Python), got '{basis}'")
            self._basis_name = basis
            basis, default_nominal = BASES[basis]
        else:
            self._basis_name = None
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
        if not isinstance(richardson, bool):
            raise InputError("model.richardson", f"must be true or false, got {richardson!r}")
        if richardson and ((self.nx + 1) % 2 or self.nt % 2 or (self.nx + 1) // 2 - 1 < 4):
            raise InputError("model.richardson", f"needs a grid that halves: nx + 1 and nt even, nx >= 9 (e.g. "
                             f"nx = 61, nt = 122), got nx = {self.nx}, nt = {self.nt}")
        self.richardson = richardson  # solve twice (h and 2h) and extrapolate: oed_diffusion.richardson
        limit = self.nt // 2 if richardson else self.nt  # the coarse grid of the extrapolation starts the same way
        if isinstance(startup_steps, bool) or not isinstance(startup_steps, (int, np.integer)) \
                or not 0 <= startup_steps <= limit:
            raise InputError("model.startup_steps", f"must be an integer in [0, {limit}] (Crank-Nicolson steps "
                             f"started by two backward-Euler half steps each), got {startup_steps!r}")
        self.startup_steps = int(startup_steps)
        # keep the fields of every store_every-th step only: a reference solution with many steps needs its
        # values at the sample times, not the memory of every step
        # (the extrapolation's coarse grid keeps every store_every / 2-th of its steps: the same times)
        if isinstance(store_every, bool) or not isinstance(store_every, (int, np.integer)) or store_every < 1 \
                or self.nt % store_every or (richardson and store_every > 1 and store_every % 2):
            raise InputError("model.store_every", f"must be an integer >= 1 that divides nt = {self.nt}"
                             + (", and 1 or even with richardson" if richardson else "") + f", got {store_every!r}")
        self.store_every = int(store_every)
        self.wave = (float(wave_amplitude), float(wave_width))
        self.source_defaults = (float(actuator_amplitude), float(actuator_width))
        self._operators = None
        self._stacked = None

    # -- the cheap model of actuator designs ----------------------------------------

    offers_pullback = True  # DiffusionSolution.pullback: the discrete adjoint (and its Richardson combination)
    offers_source_response = True
    offers_field_bounds = True  # DiffusionSolution.field_bounds: the spline's own (oed_diffusion.bounds)

    def source_response(self, theta, horizon, sensors, window, given_actuators, sources):
        """Response kernels of static sensors to moving Gaussian sources (`oed_diffusion.response`)."""
        moving = [s for s in sensors if np.ptp(s.path.points, axis=0).max() > 0]
        if moving:
            raise NotImplementedError(f"response kernels need static sensors; {len(moving)} of the given sensors move")
        if self.richardson:
            raise NotImplementedError("response kernels are of one grid; model.richardson extrapolates two")
        if not all(isinstance(a, GaussianSource) for a in sources):
            raise NotImplementedError("response kernels are of Gaussian sources (eq. 54)")
        return GaussianResponse(self, self.check_theta(theta), horizon, sensors, window, given_actuators, sources)

    # -- the error of a FIM ---------------------------------------------------

    offers_error_estimate = True

    def fim_error(self, solution, fim):
        """Richardson from three coarser grids with the space order observed (`oed_diffusion.error`)."""
        from oed_diffusion.error import fim_error

        return fim_error(self, solution, fim)

    # -- size ------------------------------------------------------------

    @property
    def spatial_unknowns(self) -> int:
        return self.nx * self.nx  # the interior nodes of the nx x nx grid

    def memory_estimate(self) -> MemoryEstimate:
        """Peak bytes of one solve: the fields y, g_1..g_m at every node and time step, held together with
        the spline coefficients built from them and the intermediate of that fit (three arrays of
        8 (m+1)(nt+1) bytes per (nx+2)^2, (nx+2)(nx+4) and (nx+4)^2 nodes), plus 1.7 kB per interior node for
        the operators and the LU. At the default grid: 14.5 kB per node, 52 MB (measured: 15.0 kB, 54 MB)."""
        n, nt, m = self.nx, self.nt // self.store_every, len(self.parameters)
        fields = 8 * (m + 1) * (nt + 1) * ((n + 2) ** 2 + (n + 2) * (n + 4) + (n + 4) ** 2)
        return MemoryEstimate(fields + BYTES_PER_NODE * n * n, {"nx": n, "nt": nt},
                              f"8 (m+1)(nt+1)((nx+2)^2 + (nx+2)(nx+4) + (nx+4)^2) + {BYTES_PER_NODE} nx^2 bytes, "
                              f"m = {m}")

    def check_time_step(self, horizon: float, tables: dict[str, str] | None = None) -> None:
        """dt = horizon / nt must be <= MAX_TIME_STEP: Crank-Nicolson is second order in dt, and at the
        paper's theta^0 on a 12 x 12 grid the largest relative error of a FIM entry is 2.3% at dt = 0.25
        (0.55% at 0.125), but 35% at dt = 0.5 (benchmarks/time_step_error.py, docs/case-files.md)."""
        dt = horizon / self.nt
        if dt > MAX_TIME_STEP:
            nt_field = f"{(tables or {}).get('nt', 'grid')}.nt"
            raise InputError(f"horizon.tf, {nt_field}", f"the time step tf / nt = {horizon:g} / {self.nt} = {dt:.3g} "
                             f"is beyond {MAX_TIME_STEP:g}, the largest for which the FIM's time error stays within "
                             f"a few percent (Crank-Nicolson, second order in dt); use nt >= "
                             f"{math.ceil(horizon / MAX_TIME_STEP)} or a shorter horizon")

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

    def _stacked_operators(self) -> tuple[sp.csr_matrix, sp.csr_matrix, bool]:
        """[A_1; ...; A_m] (m N x N), its transpose, and whether every A_i is exactly symmetric."""
        if self._stacked is None:
            ops = self.operators()
            stack = sp.vstack(ops, format="csr")
            self._stacked = (stack, stack.T.tocsr(), all((op != op.T).nnz == 0 for op in ops))
        return self._stacked

    def kappa(self, theta: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
        return sum(t * phi(x1, x2) for t, phi in zip(theta, self.basis))

    def _check_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Where kappa is checked: the nodes and face midpoints of the full grid (x1, x2 as 2-D arrays)."""
        fine = np.linspace(0.0, 1.0, 2 * self.nx + 3)
        return np.meshgrid(fine, fine, indexing="ij")

    def admissible_constraints(self) -> LinearConstraints:
        """kappa(x) = sum_i theta_i phi_i(x) >= KAPPA_MIN, linear in theta: at the domain's four corners for the
        named bases (a linear or constant kappa has its minimum there), at every point `check_admissible`
        checks for a basis of callables."""
        if self._basis_name is not None:
            points = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
        else:
            x1, x2 = self._check_points()
            points = np.column_stack([x1.ravel(), x2.ravel()])
        matrix = np.column_stack([phi(points[:, 0], points[:, 1]) for phi in self.basis]).astype(float)
        labels = tuple(f"kappa({a:.3g}, {b:.3g}) >= {KAPPA_MIN:g}" for a, b in points)
        return LinearConstraints(matrix, np.full(len(points), KAPPA_MIN), labels)

    def _check_kappa(self, theta: np.ndarray, field_name: str = "model.theta") -> None:
        # Nodes and face midpoints of the full grid; for a linear kappa this
        # includes the corners, where its minimum lies, so the check is exact.
        x1, x2 = self._check_points()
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

    def modal_model(self, theta, modes: int):
        """The projection on the `modes` slowest eigenvectors of A(theta) (`oed_diffusion.modal`)."""
        theta = self.check_theta(theta, "model.theta")
        self._check_kappa(theta)
        return DiffusionModal(self, theta, modes, solution_type=DiffusionSolution, source_type=GaussianSource)

    # -- the solve -----------------------------------------------------------

    def check_admissible(self, theta, field_name: str = "model.theta") -> None:
        self._check_kappa(self.check_theta(theta, field_name), field_name)

    def solve(self, theta=None, horizon: float = 1.0, actuators: Sequence[Actuator] = ()) -> Solution:
        self.check_memory({"nx": "model", "nt": "model"})  # before anything of the grid's size is allocated
        try:
            with np.errstate(over="raise", invalid="raise"):  # an overflow is an error here, not a warning
                if self.richardson:
                    return extrapolated_solve(self, theta, horizon, actuators)
                return self.solve_on_grid(theta, horizon, actuators)
        except FloatingPointError as exc:
            raise SolverError(f"the solve overflowed double precision ({exc}; horizon.tf = {horizon:g}, theta = "
                              f"{np.asarray(theta if theta is not None else self.nominal_theta).tolist()}, "
                              f"nx = {self.nx}, nt = {self.nt}): the horizon or an amplitude is orders of magnitude "
                              f"outside the model's useful range") from None

    def solve_on_grid(self, theta=None, horizon: float = 1.0, actuators: Sequence[Actuator] = ()) -> "DiffusionSolution":
        """One solve on this grid (what `solve` does without Richardson extrapolation)."""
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
        half = dt / 2
        ops = self.operators()
        a = sum(t * op for t, op in zip(theta, ops))
        try:
            # Minimum degree on A + A^T: 40% fewer LU nonzeros than the default COLAMD on this
            # 5-point matrix (measured by benchmarks/bench_sensitivities.py), and so faster solves.
            matrix = (sp.identity(n * n, format="csc") - half * a).tocsc()
            lu = splu(matrix, permc_spec=PERMC_SPEC)
        except RuntimeError as exc:  # e.g. an exactly singular matrix
            raise SolverError(f"the Crank-Nicolson matrix I - dt/2 A(theta) cannot be factorized for theta = "
                              f"{theta.tolist()} ({exc})") from None
        stack, stack_t, symmetric = self._stacked_operators()
        # I - dt/2 A is symmetric with the A_i (-D^T diag(phi) D), and then its LU solves the adjoint's
        # transposed systems as they are: SuperLU's transposed solve handles one column at a time
        stepping = Stepping(matrix, lu, "N" if symmetric else "T", stack, stack_t, dt, self.nodes[1:-1],
                            min(self.startup_steps, nt - 1), self.store_every)
        x1, x2 = np.meshgrid(self.nodes[1:-1], self.nodes[1:-1], indexing="ij")
        x1, x2 = x1.ravel(), x2.ravel()
        every = self.store_every
        steps = np.linspace(0.0, horizon, nt + 1)
        times = steps[::every]  # the stored steps

        m = len(theta)
        # (time, x1, x2, field) with field = y, g_1..g_m; the boundary stays 0 (Dirichlet data)
        fields = np.zeros((nt // every + 1, n + 2, n + 2, m + 1))
        grid = fields[:, 1:-1, 1:-1, :]  # a view: the interior nodes
        # column-major right-hand sides, as SuperLU takes and returns them: no copies between steps
        rhs = np.empty((n * n, m + 1), order="F")
        y_old = np.zeros(n * n)  # y^{k-1}
        g_old = np.zeros((n * n, m), order="F")  # g^{k-1}

        def store(k, field, values):
            if k % every == 0:
                grid[k // every, :, :, field] = values.reshape(n, n)

        startup = min(self.startup_steps, nt - 1)  # the last step is Crank-Nicolson's: it closes the lag below
        y = np.zeros(n * n)  # y^k
        for k in range(startup):  # Rannacher's start: two backward-Euler steps of dt/2 per step
            for t_new in (steps[k] + half, steps[k + 1]):
                y = lu.solve(y + half * self._source(t_new, actuators, x1, x2))
                g_old = lu.solve(np.asfortranarray(g_old + half * stepping.apply_operators(y)))
            y_old = y
            store(k + 1, 0, y)
            for i in range(m):
                store(k + 1, 1 + i, g_old[:, i])
        # g_old = g^startup, y_old = y = y^startup: one Crank-Nicolson step of the state alone, then the lagged loop
        f_old = self._source(steps[startup], actuators, x1, x2)
        f_new = self._source(steps[startup + 1], actuators, x1, x2)
        if startup == 0:
            y = lu.solve(half * (f_old + f_new))  # y^1 (y^0 = 0)
        else:
            y = lu.solve(2 * y + half * (f_old + f_new)) - y
        store(startup + 1, 0, y)
        for k in range(startup + 1, nt):  # solve [y^{k+1}, g^k] at once
            f_old, f_new = f_new, self._source(steps[k + 1], actuators, x1, x2)
            np.multiply(y, 2, out=rhs[:, 0])
            rhs[:, 0] += half * (f_old + f_new)
            np.multiply(g_old, 2, out=rhs[:, 1:])
            rhs[:, 1:] += half * stepping.apply_operators(y_old + y)
            x = lu.solve(rhs)
            y_old, y = y, x[:, 0] - y
            g_old = x[:, 1:] - g_old
            store(k + 1, 0, y)
            for i in range(m):
                store(k, 1 + i, g_old[:, i])
        g = lu.solve(2 * g_old + half * stepping.apply_operators(y_old + y)) - g_old
        for i in range(m):
            store(nt, 1 + i, g[:, i])

        if not np.all(np.isfinite(fields[-1])):  # non-finite values persist to the last step
            raise SolverError(f"the solution overflowed (theta = {theta.tolist()}, horizon {horizon}, "
                              f"nx = {n}, nt = {nt}): the inputs are far outside the model's useful range")
        discretization = Discretization(
            method="finite differences (5-point, conservative) + Crank-Nicolson; cubic-spline evaluation",
            grid={"nx": n, "nt": nt, "h": round(self.h, 6), "dt": round(dt, 6)},
            order_space=2,
            order_time=2,
            notes="sensitivities: exact derivative of the discrete scheme"
                  + (f"; Rannacher start: the first {startup} steps as {2 * startup} backward-Euler half steps"
                     if startup else "")
                  + (f"; fields kept every {every} steps (linear in time between them)" if every > 1 else ""),
        )
        return DiffusionSolution(times, np.moveaxis(fields, 3, 1), theta, self.parameter_names, discretization,
                                 actuators, stepping)


class Stepping:
    """What the adjoint sweep reuses of a forward solve: the LU of M = I - dt/2 A, the A_i, dt, the nodes.

    A pickled copy leaves the LU (a SuperLU object) behind and factorizes M again when needed.
    """

    def __init__(self, matrix: sp.csc_matrix, lu, transposed: str, operators: sp.csr_matrix,
                 operators_t: sp.csr_matrix, dt: float, nodes: np.ndarray, startup: int = 0, every: int = 1):
        self.matrix = matrix  # M
        self._lu = lu  # scipy.sparse.linalg.SuperLU of M
        self.transposed = transposed  # the `trans` that solves M^T x = b with it: "N" when M is symmetric
        self.operators = operators  # [A_1; ...; A_m] stacked, (m N, N)
        self.operators_t = operators_t  # its transpose
        self.dt = dt
        self.nodes = nodes  # interior node coordinates along one axis
        self.startup = startup  # Crank-Nicolson steps replaced by backward-Euler half steps (Rannacher)
        self.every = every  # the solution keeps every `every`-th step

    @property
    def lu(self):
        if self._lu is None:
            self._lu = splu(self.matrix, permc_spec=PERMC_SPEC)
        return self._lu

    def __getstate__(self):
        return {**self.__dict__, "_lu": None}

    def apply_operators(self, v: np.ndarray) -> np.ndarray:
        """[A_1 v, ..., A_m v] as columns (N, m)."""
        return (self.operators @ v).reshape(-1, v.size).T

    def apply_operators_transposed(self, w: np.ndarray) -> np.ndarray:
        """sum_i A_i^T w_i for w (m, N): the transpose of `apply_operators`."""
        return self.operators_t @ w.ravel()

    def solve_transposed(self, b: np.ndarray) -> np.ndarray:
        return self.lu.solve(b, trans=self.transposed)


@dataclass(frozen=True)
class _Location:
    """Where evaluation points fall: time interval and weight, spline cells and bases, boundary mask."""

    k: np.ndarray  # time interval [t_k, t_k+1]
    w: np.ndarray  # weight of t_k+1
    i1: np.ndarray
    i2: np.ndarray
    b1: np.ndarray  # (P, 4) B-spline weights along x1
    b2: np.ndarray
    db1: np.ndarray  # d/du
    db2: np.ndarray
    on_boundary: np.ndarray  # (P,) bool: y = g = 0 there exactly


class DiffusionSolution(Solution):
    """Fields on the grid at every time step, evaluated by cubic splines in space.

    `node_fields` is (nt+1, m+1, n+2, n+2): [y, g_1..g_m] at all nodes, boundary included.
    Solutions from `Diffusion2D.solve` carry its `Stepping`, which `pullback` needs.
    """

    def __init__(self, times, node_fields, theta, parameter_names, discretization, actuators=(), stepping=None):
        self.times = times
        self.actuators = tuple(actuators)
        self.node_fields = node_fields
        self.theta = theta
        self.parameter_names = tuple(parameter_names)
        self.discretization = discretization
        self.n_intervals = node_fields.shape[-1] - 1
        self._stepping = stepping
        self._fit = spline.coefficient_matrix(node_fields.shape[-1])  # (n+4, n+2): node values -> coefficients
        # coefficients laid out (time, c1, c2, field) so one gather takes a 4x4 block of all fields;
        # c = B V B^T per time and field, as two batched matrix products (solve's fields are already in
        # this layout, so the moveaxis below copies nothing)
        values = np.ascontiguousarray(np.moveaxis(node_fields, 1, 3))
        nt1, n2, _, f = values.shape
        c = np.matmul(self._fit, values.reshape(nt1, n2, n2 * f)).reshape(nt1 * (n2 + 2), n2, f)
        self._coef = np.matmul(self._fit, c).reshape(nt1, n2 + 2, n2 + 2, f)

    @staticmethod
    def _check_points(x: np.ndarray) -> None:
        """Points (..., 2) inside the unit square, to roundoff; the first outside named."""
        outside = np.any((x < -1e-9) | (x > 1 + 1e-9), axis=-1)
        if np.any(outside):
            raise InputError("x", f"point {x[outside][0].tolist()} lies outside the domain [0, 1]^2")

    def _time_location(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The step k and weight w of times t inside the solve's span (linear in time between its steps)."""
        tf, nt = self.times[-1], self.times.size - 1
        if np.any((t < -1e-12) | (t > tf * (1 + 1e-12))):
            raise InputError("t", f"times must lie in [0, {tf}]")
        return spline.locate(t / tf * nt, nt)

    def _locate(self, x, t) -> _Location:
        x = np.atleast_2d(np.asarray(x, dtype=float))
        t = np.broadcast_to(np.asarray(t, dtype=float), (x.shape[0],))
        self._check_points(x)
        k, w = self._time_location(t)
        n = self.n_intervals
        i1, u1 = spline.locate(x[:, 0] * n, n)
        i2, u2 = spline.locate(x[:, 1] * n, n)
        b1, db1 = spline.basis(u1)
        b2, db2 = spline.basis(u2)
        return _Location(k, w, i1, i2, b1, b2, db1, db2, np.any((x <= 0.0) | (x >= 1.0), axis=1))

    def readout(self, times) -> "DiffusionReadout":
        return DiffusionReadout(self, times)

    offers_field_bounds = True

    def field_bounds(self, times, points1, points2):
        """g, dg/dx on a tensor grid and the spline's second-derivative bounds (`oed_diffusion.bounds`)."""
        from oed_diffusion.bounds import field_bounds

        return field_bounds(self, times, points1, points2)

    def evaluate(self, x, t, gradient=False) -> FieldValues:
        at = self._locate(x, t)
        n, w = self.n_intervals, at.w
        # the 4 x 4 coefficient block of every point at t_k and t_k+1, gathered by flat index (one take each)
        _, c1, c2, fields = self._coef.shape
        flat = self._coef.reshape(-1, fields)
        block_offsets = (np.arange(4)[:, None] * c2 + np.arange(4)).ravel()  # (16,)
        first = ((at.k * c1 + at.i1) * c2 + at.i2)[:, None] + block_offsets  # (P, 16)
        block = (1 - w)[:, None, None] * flat[first]
        block += w[:, None, None] * flat[first + c1 * c2]
        # the values summed as they always were (fits such as the estimator's follow their roundoff)
        values = np.einsum("pa,pb,pabf->pf", at.b1, at.b2, block.reshape(w.size, 4, 4, fields))
        # Dirichlet data: y = g = 0 on the boundary exactly, not up to the spline's roundoff
        # (which would make a boundary sensor's FIM 1e-33 instead of singular)
        values[at.on_boundary] = 0.0
        out = FieldValues(y=values[:, 0], g=values[:, 1:])
        if gradient:  # the tensor-product bases of d/dx1 and d/dx2 as rows: one batched product gives both
            rows = np.stack([at.db1[:, :, None] * at.b2[:, None, :], at.b1[:, :, None] * at.db2[:, None, :]], axis=1)
            both = n * np.matmul(rows.reshape(w.size, 2, 16), block)  # (P, 2, F)
            out.dy = both[:, :, 0]
            out.dg = both[:, :, 1:].transpose(0, 2, 1)
        return out

    def pullback(self, x, t, g_bar, y_bar=None) -> list[np.ndarray]:
        """Gradients of J = sum_p g_bar[p] . g(x_p, t_p) + y_bar[p] y(x_p, t_p) w.r.t. each actuator's points.

        The discrete adjoint of exactly what `evaluate` and `Diffusion2D.solve` compute, in
        reverse order: (1) the evaluation transposed (time weights, spline bases, the
        coefficient fit B V B^T, the Dirichlet zeros) gives cotangents c^k of the fields at
        the interior nodes; (2) one backward sweep of the adjoint Crank-Nicolson system with
        the forward LU (M = I - dt/2 A, E = I + dt/2 A, mu^{nt+1} = lambda^{nt+1} = 0):

            M^T mu^k     = c_g^k + E^T mu^{k+1}
            M^T lambda^k = c_y^k + E^T lambda^{k+1} + dt/2 sum_i A_i^T (mu_i^k + mu_i^{k+1}),

        lagged like the forward sweep; (3) dJ/dF^k = dt/2 (lambda^k + lambda^{k+1}) is taken
        through each Gaussian source to its position at t_k and through the path's
        interpolation weights to its points. Cost: about one forward solve.
        """
        at = self._locate(x, t)
        p, m = at.k.size, len(self.parameter_names)
        g_bar = np.asarray(g_bar, dtype=float)
        if g_bar.shape != (p, m):
            raise InputError("g_bar", f"must have shape ({p}, {m}) (points x parameters), got {g_bar.shape}")
        cotangent = np.zeros((p, m + 1))
        cotangent[:, 1:] = g_bar
        if y_bar is not None:
            y_bar = np.asarray(y_bar, dtype=float)
            if y_bar.shape != (p,):
                raise InputError("y_bar", f"must have shape ({p},), got {y_bar.shape}")
            cotangent[:, 0] = y_bar
        cotangent[at.on_boundary] = 0.0  # the values there are constants (the Dirichlet zeros)
        if not self.actuators:
            return []
        if self._stepping is None:
            raise NotImplementedError("this solution does not carry the forward factorization: solve it with "
                                      "Diffusion2D.solve to pull gradients back")
        if self._stepping.startup or self._stepping.every > 1:
            raise NotImplementedError("the discrete adjoint is that of Crank-Nicolson steps, all kept: actuator "
                                      "gradients need model.startup_steps = 0 and model.store_every = 1")
        f_bar = self._adjoint_sweep(self._node_cotangents(at, cotangent))
        n = self.n_intervals - 1
        f_bar = f_bar.reshape(-1, n, n)
        return [actuator.forcing_pullback(self.times, self._stepping.nodes, f_bar) for actuator in self.actuators]

    def _node_cotangents(self, at: _Location, cotangent: np.ndarray) -> np.ndarray:
        """Transpose of evaluate's values: cotangents (nt+1, m+1, N) of the fields at the interior nodes.

        A point's value is sum_ab b1_a b2_b C[k, i1+a, i2+b] with C = B V B^T (time-weighted), so
        its cotangent reaches the nodal values V as the rank-one (B_rows^T b1)(B_rows^T b2)^T.
        """
        n = self.n_intervals - 1
        interior_fit = self._fit[:, 1:-1]  # boundary values are the Dirichlet data, not unknowns
        r = np.arange(4)
        u1 = np.einsum("pa,pac->pc", at.b1, interior_fit[at.i1[:, None] + r])  # (P, n)
        u2 = np.einsum("pa,pac->pc", at.b2, interior_fit[at.i2[:, None] + r])
        nodes = np.concatenate([at.k, at.k + 1])  # each point reaches two time nodes
        weights = np.concatenate([1 - at.w, at.w])
        point = np.concatenate([np.arange(at.k.size)] * 2)
        keep = weights != 0
        nodes, weights, point = nodes[keep], weights[keep], point[keep]
        order = np.argsort(nodes, kind="stable")
        nodes, weights, point = nodes[order], weights[order], point[order]
        out = np.zeros((self.times.size, cotangent.shape[1], n, n))
        starts = np.flatnonzero(np.r_[True, nodes[1:] != nodes[:-1]])
        for start, stop in zip(starts, np.r_[starts[1:], nodes.size]):
            q = point[start:stop]
            scaled = (weights[start:stop, None] * cotangent[q]).T[:, :, None] * u1[q][None]  # (F, Q, n)
            out[nodes[start]] = np.matmul(scaled.transpose(0, 2, 1), u2[q])
        return out.reshape(self.times.size, cotangent.shape[1], n * n)

    def _adjoint_sweep(self, c: np.ndarray) -> np.ndarray:
        """dJ/dF^k (nt+1, N) from field cotangents c (nt+1, m+1, N), by the transposed scheme."""
        st = self._stepping
        half, nt = st.dt / 2, self.times.size - 1
        c_y, c_g = c[:, 0], c[:, 1:]
        f_bar = np.zeros(c_y.shape)
        # right-hand sides [lambda | mu_1..mu_m] column-major, as SuperLU takes them; mu^T (m, N) views
        rhs = np.empty(c.shape[1:][::-1], order="F")
        # E^T v + r = 2 v + r - M^T v: each step is u^k = M^-T (2 u^{k+1} + r) - u^{k+1}
        lam_next = np.zeros(c.shape[2])  # lambda^{k+2}
        mu_after = np.zeros(c_g.shape[1:])  # mu^{k+2}
        mu_next = st.solve_transposed(c_g[nt].T).T  # mu^{nt}
        for k in range(nt - 1, 0, -1):  # solve [lambda^{k+1}, mu^k] at once
            np.multiply(lam_next, 2, out=rhs[:, 0])
            rhs[:, 0] += c_y[k + 1] + half * st.apply_operators_transposed(mu_next + mu_after)
            np.multiply(mu_next.T, 2, out=rhs[:, 1:])
            rhs[:, 1:] += c_g[k].T
            x = st.solve_transposed(rhs)
            lam = x[:, 0] - lam_next  # lambda^{k+1}
            f_bar[k + 1] = half * (lam + lam_next)
            lam_next, mu_after, mu_next = lam, mu_next, x[:, 1:].T - mu_next
        lam = st.solve_transposed(c_y[1] + 2 * lam_next
                                  + half * st.apply_operators_transposed(mu_next + mu_after)) - lam_next  # lambda^1
        f_bar[1] = half * (lam + lam_next)
        f_bar[0] = half * lam
        return f_bar


class DiffusionReadout(Readout):
    """g and its gradient at points that move, at fixed times: `DiffusionSolution.evaluate` with the work that
    depends only on the times done once. The sensitivities' spline coefficients are blended in time for each
    of the Q times (the solution's linear interpolation between its steps) into one slab, viewed as every
    4 x 4 block of coefficients a point can need; a call gathers each point's block (one fancy index) and
    contracts it with the bases [b, b'] along x2, then along x1 (two batched products). Equal to `evaluate` up to
    roundoff (its sums are ordered differently); the Dirichlet zeros on the boundary as there."""

    def __init__(self, solution: DiffusionSolution, times):
        super().__init__(solution, times)
        k, w = solution._time_location(self.times)
        coef = solution._coef[..., 1:]  # (nt+1, c1, c2, m): g only
        slab = (1 - w)[:, None, None, None] * coef[k]
        slab += w[:, None, None, None] * coef[k + 1]
        # (Q, c1 - 3, c2 - 3, m, 4, 4): the block whose corner is each coefficient, a view (nothing copied)
        self._blocks = np.lib.stride_tricks.sliding_window_view(slab, (4, 4), axis=(1, 2))
        self._time_index = np.arange(self.times.size)
        self._n = solution.n_intervals

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.solution._check_points(x)
        n = self._n
        scaled = x * n
        cell = np.clip(np.floor(scaled).astype(np.intp), 0, n - 1)
        block = self._blocks[self._time_index, cell[..., 0], cell[..., 1]]  # (S, Q, m, 4, 4)
        b, db = spline.basis(scaled - cell)  # (S, Q, 2, 4)
        along_x2 = np.stack([b[..., 1, :], n * db[..., 1, :]], axis=-1)[:, :, None]  # (S, Q, 1, 4, 2)
        along_x1 = np.stack([b[..., 0, :], n * db[..., 0, :]], axis=-2)[:, :, None]  # (S, Q, 1, 2, 4)
        both = np.matmul(along_x1, np.matmul(block, along_x2))  # (S, Q, m, 2, 2): [[g, dg/dx2], [dg/dx1, .]]
        g = both[..., 0, 0]
        g[np.any((x <= 0.0) | (x >= 1.0), axis=-1)] = 0.0
        return g, np.stack([both[..., 1, 0], both[..., 0, 1]], axis=-1)
