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

from dataclasses import dataclass

from oed.core.geometry import Box, Path
from oed.core.validate import choice, integer
from oed.errors import InputError, SolverError
from oed.core.model import Actuator, LinearConstraints, MemoryEstimate, Parameter, PDEModel, Solution
from oed_diffusion.error import fim_error as estimate_fim_error
from oed_diffusion.modal import DiffusionModal
from oed_diffusion.response import GaussianResponse
from oed_diffusion.richardson import RichardsonSolution, extrapolated_solve
from oed_diffusion.solution import DiffusionSolution
from oed_diffusion.source import GaussianSource
from oed_diffusion.stepping import crank_nicolson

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
# Memory of a solve beside the fields (the operators, the LU of I - dt/2 A, the kappa check): measured
# 1.6-1.7 kB per interior node where the LU dominates (nx = 300-800, nt = 2-4; tests/test_reliability.py
# measures the whole estimate)
BYTES_PER_NODE = 1700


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
    Options = Diffusion2DOptions  # a case file's options: the constructor's keywords, declared there once
    domain = Box((0.0, 0.0), (1.0, 1.0))

    def __init__(self, **options):
        opts = Diffusion2DOptions(**options)
        basis = opts.basis
        if isinstance(basis, str):
            choice(basis, "model.basis", BASES, note="or callables in Python")
            self._basis_name = basis
            basis, default_nominal = BASES[basis]
        else:
            self._basis_name = None
            default_nominal = (1.0,) + (0.0,) * (len(basis) - 1)
        self.basis = tuple(basis)
        nominal = tuple(default_nominal if opts.nominal is None else opts.nominal)
        if len(nominal) != len(self.basis):
            raise InputError("model.nominal", f"needs {len(self.basis)} values, got {len(nominal)}")
        # |theta_i| <= THETA_BOUND: beyond, dt * kappa / h^2 makes any practical grid meaningless
        self.parameters = tuple(Parameter(f"theta{i + 1}", float(v), -THETA_BOUND, THETA_BOUND)
                                for i, v in enumerate(nominal))
        self.check_theta(self.nominal_theta, "model.nominal")
        if not callable(opts.forcing):
            choice(opts.forcing, "model.forcing", FORCINGS, note="or a callable in Python")
        self.forcing = opts.forcing
        for field_name, value, low in (("model.nx", opts.nx, 4), ("model.nt", opts.nt, 2)):
            integer(value, field_name, low=low)
        for field_name in ("wave_width", "actuator_width", "actuator_amplitude"):
            value = getattr(opts, field_name)
            if not value > 0:
                raise InputError(f"model.{field_name}", f"must be > 0, got {value}")
        self.nx, self.nt = int(opts.nx), int(opts.nt)
        richardson = opts.richardson
        if not isinstance(richardson, bool):
            raise InputError("model.richardson", f"must be true or false, got {richardson!r}")
        if richardson and ((self.nx + 1) % 2 or self.nt % 2 or (self.nx + 1) // 2 - 1 < 4):
            raise InputError("model.richardson", f"needs a grid that halves: nx + 1 and nt even, nx >= 9 (e.g. "
                             f"nx = 61, nt = 122), got nx = {self.nx}, nt = {self.nt}")
        self.richardson = richardson  # solve twice (h and 2h) and extrapolate: oed_diffusion.richardson
        limit = self.nt // 2 if richardson else self.nt  # the coarse grid of the extrapolation starts the same way
        self.startup_steps = integer(opts.startup_steps, "model.startup_steps", 0, limit,
                                     note="Crank-Nicolson steps started by two backward-Euler half steps each")
        self.store_every = self._checked_store_every(opts.store_every)
        self.wave = (float(opts.wave_amplitude), float(opts.wave_width))
        self.source_defaults = (float(opts.actuator_amplitude), float(opts.actuator_width))
        self._operators = None
        self._stacked = None

    def _checked_store_every(self, store_every) -> int:
        """Keep the fields of every store_every-th step only: a reference solution with many steps needs its
        values at the sample times, not the memory of every step (the extrapolation's coarse grid keeps every
        store_every / 2-th of its steps: the same times, so it must be 1 or even with richardson)."""
        rule = f"that divides nt = {self.nt}" + (", and 1 or even with richardson" if self.richardson else "")
        store_every = integer(store_every, "model.store_every", low=1, note=rule)
        if self.nt % store_every or (self.richardson and store_every > 1 and store_every % 2):
            raise InputError("model.store_every", f"must be an integer >= 1 ({rule}), got {store_every!r}")
        return store_every

    # -- the cheap model of actuator designs ----------------------------------------

    # what `solve` returns: both pull back (the discrete adjoint, and its Richardson combination) and state field
    # bounds (the spline's own, oed_diffusion.bounds), so the model offers both (oed.core.capability)
    solution_types = (DiffusionSolution, RichardsonSolution)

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

    def fim_error(self, solution, fim):
        """Richardson from three coarser grids with the space order observed (`oed_diffusion.error`)."""
        return estimate_fim_error(self, solution, fim)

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
        return set(GaussianSource.OPTIONS)

    def actuator(self, path: Path, name: str, options: dict, where: str) -> GaussianSource:
        """A Gaussian source (eq. 54); `amplitude` and `width` default to the model's."""
        return GaussianSource.of_model(self, path, name, options, where)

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
            f += actuator.forcing(t, (x1, x2))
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
        return crank_nicolson(self, theta, horizon, actuators)
