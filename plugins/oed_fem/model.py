"""Advection-diffusion-reaction on triangles: y_t + b . grad y = div(kappa grad y) - r y + f.

kappa(x) = sum_i theta_i phi_i(x) (phi = 1, x1, x2: eq. 47 of the paper), a
constant wind b = (b1, b2) and reaction rate r, each of which can be an unknown
parameter beside theta (option `unknown`). y = 0 at t = 0 and on the Dirichlet
part of the boundary; the pieces named in `neumann` have zero total flux (diffusive and advective). Forcing f:
the paper's moving wave 20 exp(-50 (x1 - t)^2) (eq. 48) and/or Gaussian mobile
actuators 1000 exp(-50 |x - x_a(t)|^2) (eq. 54).

Discretization: continuous Galerkin with P1 or P2 Lagrange triangles
(scikit-fem), M y' + S(p) y = F(t), where every unknown enters S linearly:

    S(p) = sum_j p_j S_j + S_fixed,
    S_j in {K_i = (phi_i grad u, grad v), C_1 = -(u, d_x1 v), C_2 = -(u, d_x2 v), M = (u, v)},

(the advection in conservative form: the same as (b . grad u, v) where y = 0 on the boundary, and zero
total flux (kappa grad y - b y) . n on the Neumann pieces, so a closed room keeps its mass),

and Crank-Nicolson in time (as the finite-difference model, so the errors
compare). The sensitivities g_j = dy/dp_j solve the exactly differentiated scheme

    (M + dt/2 S) y^{k+1}   = (M - dt/2 S) y^k   + dt/2 (F^k + F^{k+1}),
    (M + dt/2 S) g_j^{k+1} = (M - dt/2 S) g_j^k - dt/2 S_j (y^k + y^{k+1}),

with one LU factorization of M + dt/2 S per parameter vector, shared by the
state and every sensitivity. The load F^k = B^T W f(x_q, t_k) is a Gauss
quadrature (degree 6) of the forcing; the same B and W carry the adjoint back
to the actuators. Between nodes, values and gradients are the finite-element
functions themselves (error O(h^{p+1}) in L2 for P_p, gradients O(h^p), for smooth solutions: re-entrant
corners lower both, to about O(h^1.3) in the FIM; see plugins/oed_fem/error.py),
linear in time (O(dt^2)).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from oed.core.validate import check_memory, number
from oed.core.geometry import Box, Path, PolygonDomain
from oed.core.model import Actuator, Discretization, MemoryEstimate, Parameter, PDEModel, Solution
from oed.errors import InputError, SolverError
from oed_diffusion.source import GaussianSource  # the paper's eq. 54: one class for both models

from oed_fem import grading
from oed_fem import tolerance as tolerance_loop
from oed_fem.assembly import Assembly
from oed_fem.error import fim_error as error_estimate
from oed_fem.family import DOFS_PER_AREA, MeshFamily
from oed_fem.options import BASES, COEFFICIENT_BOUND, EXTRA_UNKNOWNS, FEMOptions
from oed_fem.tolerance import start_spacing
from oed_fem.solution import FEMSolution, Stepping

__all__ = ["FEMModel", "FEMOptions", "FEMSolution", "GaussianSource"]

THETA_BOUND = COEFFICIENT_BOUND
# Squares per side of the unit square's default mesh (P2: 2 n^2 triangles, (2n+1)^2 nodes): the mesh whose
# FIM entries are within 0.5% of the converged value in the paper's settings, at about the FD default's
# cost (docs/fem.md)
DEFAULT_N = {"P1": 96, "P2": 24}
#: a tolerance on the unit square starts from n = START_N squares per side
START_N = 8
# Memory of a solve beside the fields, per triangle (see FEMModel.memory_estimate)
BYTES_PER_TRIANGLE = {"P1": 4000, "P2": 10500}
PERMC_SPEC = "MMD_AT_PLUS_A"
#: time steps whose loads F^k are computed together (one sparse product; 32 columns of Q quadrature values)
LOAD_BLOCK = 32


class FEMModel(PDEModel):
    """Advection-diffusion-reaction on P1/P2 triangles, exact forward sensitivities, discrete adjoint."""

    name = "fem"
    Options = FEMOptions  # the options a case file may set (the constructor's keywords, declared there once)
    path_options = ("mesh_file",)  # a case file's relative mesh_file is read from its folder
    solution_types = (FEMSolution,)  # it pulls back (the discrete adjoint of the Crank-Nicolson steps): so does the model

    def __init__(self, **options):
        opts = FEMOptions(**options)
        self.options = opts
        self.element = opts.element
        self.nt = int(opts.nt)
        self._build_mesh(opts)
        self.basis_name = opts.basis
        self.kappa_terms = BASES[opts.basis][0]
        self.forcing = opts.forcing
        self.wave = (float(opts.wave_amplitude), float(opts.wave_width))
        self.source_defaults = (float(opts.actuator_amplitude), float(opts.actuator_width))
        self.wind = tuple(float(v) for v in opts.wind_vector)
        self.reaction = float(opts.reaction)
        self.unknown = opts.unknowns
        extra = {"b1": self.wind[0], "b2": self.wind[1], "r": self.reaction}
        self.parameters = tuple(Parameter(f"theta{i + 1}", float(v), -THETA_BOUND, THETA_BOUND)
                                for i, v in enumerate(opts.nominal_values)) + tuple(
            Parameter(u, extra[u], -THETA_BOUND, THETA_BOUND) for u in self.unknown)
        self._assembled = None
        self.check_admissible(self.nominal_theta, "model.nominal")

    def _build_mesh(self, opts: FEMOptions) -> None:
        """The mesh family of the options' domain (`oed_fem.family`), the mesh (a tolerance's first), the
        Neumann pieces, and the domain its paths are checked against."""
        self.tolerance = opts.resolved_tolerance
        self.family = MeshFamily(opts, graded=opts.resolved_refinement == "graded")
        if opts.domain == "unit_square":
            n = opts.n if opts.n is not None else (max(2, int(np.ceil(1 / opts.h))) if opts.h is not None
                                                   else DEFAULT_N[opts.element])
            self.spacing = 1.0 / (START_N if self.tolerance is not None else n)
        elif opts.domain == "polygon":
            self.spacing = opts.h
        else:
            self.spacing = None  # the file's own mesh
        if self.tolerance is not None and opts.domain != "unit_square":  # a coarse first mesh: the rounds refine
            outline = self.family.base(None).mesh.p.T if opts.domain == "file" else opts.polygon
            self.spacing = start_spacing(outline)
        check_memory(self.estimate_before_meshing(opts, self.spacing),
                     {"n": "model", "h": "model", "nt": "model", "element": "model"})
        base = self.family.base(self.spacing)
        neumann = list(opts.neumann or [])
        if any(p not in base.boundaries for p in neumann):
            raise InputError("model.neumann", f"must be a list of boundary pieces among "
                             f"{', '.join(sorted(base.boundaries))}, got {opts.neumann!r}")
        self.neumann = self.family.neumann = tuple(neumann)
        self.mesh = grading.graded(base, self.family.corners(base), self.family.order) if self.family.graded \
            else base
        self.n = None if opts.domain != "unit_square" else max(2, int(np.ceil(1 / self.spacing - 1e-9)))
        self._pending = self.tolerance is not None  # the mesh is chosen at the first solve (meet_tolerance)
        self.adaptation = None
        if opts.domain == "unit_square":
            self.domain = Box((0.0, 0.0), (1.0, 1.0))
            return
        if self.mesh.polygon.geom_type != "Polygon":
            raise InputError(f"model.{'polygon' if opts.domain == 'polygon' else 'mesh_file'}",
                             "the mesh must cover one connected polygon (with holes)")
        self.domain = PolygonDomain.from_shapely(self.mesh.polygon)

    @staticmethod
    def estimate_before_meshing(opts: FEMOptions, spacing: float | None) -> MemoryEstimate | None:
        """`memory_estimate` of the mesh at `spacing` before it is built, for a refusal that costs no meshing:
        the unit square's n x n squares exactly (2 n^2 triangles), a polygon's at least 2 area / h^2 triangles and
        area DOFS_PER_AREA / h^2 degrees of freedom (a structured grid at spacing h; Triangle makes more). None
        for a mesh file and for the first mesh of a tolerance (its rounds check their own sizes)."""
        if spacing is None or opts.resolved_tolerance is not None:
            return None
        m = len(opts.nominal_values) + len(opts.unknowns)
        if opts.domain == "unit_square":
            n = max(2, int(np.ceil(1 / spacing - 1e-9)))
            cells, dofs = 2 * n * n, (n + 1) ** 2 if opts.element == "P1" else (2 * n + 1) ** 2
            size = {"h": opts.h} if opts.h is not None else {"n": n}
        else:
            try:
                from shapely.geometry import Polygon  # deferred, as in oed_fem.mesh: the unit square needs no shapely

                area = float(Polygon(opts.polygon, opts.holes or []).area)
            except Exception:  # a malformed polygon: the mesher names it
                return None
            cells, dofs = 2 * area / spacing**2, DOFS_PER_AREA[opts.element] * area / spacing**2
            size = {"h": opts.h}
        per_cell = BYTES_PER_TRIANGLE[opts.element]
        total = 8 * (m + 1) * (opts.nt + 1) * dofs + per_cell * cells
        return MemoryEstimate(int(min(total, 2**62)), {**size, "nt": opts.nt, "element": opts.element},
                              f"8 (m+1)(nt+1) N + {per_cell} T bytes, about N = {dofs:.3g} degrees of freedom, "
                              f"T = {cells:.3g} triangles, m = {m}; estimated before meshing")

    # -- the error of a FIM, and a tolerance on it ---------------------------------

    def fim_error(self, solution, fim):
        """Richardson from the family's meshes at 2h and 4h, the space order observed (`oed_fem.error`)."""
        return error_estimate(self, solution, fim)

    def meet_tolerance(self, fim, theta=None, horizon: float = 1.0, actuators: Sequence[Actuator] = ()):
        """With a tolerance not yet met: refine the mesh and nt until the estimated error of every entry of
        fim(solution) is within it (`oed_fem.tolerance`), keep them, and return (solution, FIMError); else None."""
        if not self._pending:
            return None
        theta = self.nominal_theta if theta is None else self.check_theta(theta, "model.theta")
        self._pending = False  # the rounds solve as they are
        try:
            solution, error, self.adaptation = tolerance_loop.meet(self, fim, theta, float(horizon), tuple(actuators))
        except BaseException:
            self._pending = True
            raise
        return solution, error

    def use(self, other: "FEMModel") -> None:
        """Take the mesh, spacing and time steps of `other` (a copy of this model on another mesh)."""
        self.mesh, self.spacing, self.nt, self.n, self._assembled = (other.mesh, other.spacing, other.nt, other.n,
                                                                    other._assembled)
        self.__dict__.pop("_error_levels", None)  # the coarser levels of the old mesh

    @property
    def bytes_per_triangle(self) -> int:
        return BYTES_PER_TRIANGLE[self.element]

    # -- size ------------------------------------------------------------

    @property
    def n_dofs(self) -> int:
        m = self.mesh.mesh
        return m.p.shape[1] + (m.facets.shape[1] if self.element == "P2" else 0)

    def memory_estimate(self) -> MemoryEstimate:
        """Peak bytes of one solve: the fields y, g_1..g_m at every degree of freedom and time step
        (8 (m+1)(nt+1) N bytes) plus, per triangle, the assembly (scikit-fem's basis at 12 quadrature
        points, the quadrature matrix of the forcing) and the operators and their LU: 10.5 kB per P2
        triangle, 4 kB per P1 triangle, from the peak resident memory of a solve (`python benchmarks/bench_fem.py
        --memory`: P2 n = 96, nt = 10: 206.1 MB measured, 206.6 estimated; P1 n = 160, nt = 10: 222.6 and 213.9;
        P2 n = 48, nt = 200: 112.1 and 108.9)."""
        mesh = self.mesh.mesh
        m, nt, n_dofs, cells = len(self.parameters), self.nt, self.n_dofs, mesh.t.shape[1]
        per_cell = BYTES_PER_TRIANGLE[self.element]
        total = 8 * (m + 1) * (nt + 1) * n_dofs + per_cell * cells
        options = {"nt": nt, "element": self.element, **({"n": self.n} if self.n is not None else {"h": self.mesh.h})}
        return MemoryEstimate(int(total), options,
                              f"8 (m+1)(nt+1) N + {per_cell} T bytes, N = {n_dofs} degrees of freedom, "
                              f"T = {cells} triangles, m = {m}")

    # -- inputs ------------------------------------------------------------

    def actuator_options(self) -> set[str]:
        return {"amplitude", "width"}

    def actuator(self, path: Path, name: str, options: dict, where: str) -> GaussianSource:
        """A Gaussian source (eq. 54); `amplitude` and `width` default to the model's."""
        return GaussianSource.of_model(self, path, name, options, where)

    # -- assembly -------------------------------------------------------------

    def assembled(self) -> "Assembly":
        if self._assembled is None:
            self._assembled = Assembly(self)
        return self._assembled

    def kappa(self, theta: np.ndarray, x: np.ndarray) -> np.ndarray:
        terms = {"1": np.ones_like(x[0]), "x1": x[0], "x2": x[1]}
        return sum(t * terms[name] for t, name in zip(theta, self.kappa_terms))

    def check_admissible(self, theta, field_name: str = "model.theta") -> None:
        theta = self.check_theta(theta, field_name)
        # kappa is linear on each triangle, so its minimum over the mesh is at a vertex: the check is exact
        p = self.mesh.mesh.p
        k = self.kappa(theta, p)
        i = int(np.argmin(k))
        if not k[i] > 0:
            raise InputError(field_name, f"kappa = theta . phi must be > 0 everywhere in the domain; it is "
                             f"{k[i]:.4g} at x = ({p[0, i]:.3g}, {p[1, i]:.3g}) for theta = {theta.tolist()}")

    def coefficients(self, theta: np.ndarray) -> np.ndarray:
        """The coefficient of every operator of `Assembly.operators` (K_i..., C_1, C_2, M)."""
        values = dict(zip(self.parameter_names, theta))
        nk = len(self.kappa_terms)
        b1, b2, r = (values.get(u, default) for u, default in zip(EXTRA_UNKNOWNS, (*self.wind, self.reaction)))
        return np.concatenate([theta[:nk], [b1, b2, r]])

    # -- the solve -----------------------------------------------------------

    def solve(self, theta=None, horizon: float = 1.0, actuators: Sequence[Actuator] = ()) -> Solution:
        """The solve; a model with a tolerance not yet met first meets it for the FIM of observing the whole
        domain (`FEMSolution.domain_fim`), unless `meet_tolerance` was given the experiment's FIM before."""
        if self._pending:
            return self.meet_tolerance(lambda s: s.domain_fim(), theta, horizon, actuators)[0]
        return self.solve_as_is(theta, horizon, actuators)

    def solve_as_is(self, theta=None, horizon: float = 1.0, actuators: Sequence[Actuator] = ()) -> Solution:
        """One solve on the model's mesh and time steps as they are."""
        self.check_memory({"n": "model", "nt": "model", "element": "model"})
        theta = self.nominal_theta if theta is None else self.check_theta(theta, "model.theta")
        self.check_admissible(theta)
        actuators = tuple(actuators)
        for k, actuator in enumerate(actuators):
            if not isinstance(actuator, GaussianSource):
                raise InputError(f"actuators[{k}]", f"{self.name} is driven by Gaussian sources (eq. 54), got "
                                 f"{type(actuator).__name__}; build them with model.actuator(...)")
        if not (np.isfinite(horizon) and horizon > 0):
            raise InputError("horizon.tf", f"must be > 0, got {horizon}")
        with np.errstate(over="raise", invalid="raise"):
            try:
                return self._solve(theta, float(horizon), actuators)
            except FloatingPointError as exc:
                raise SolverError(f"the solve overflowed double precision ({exc}; horizon.tf = {horizon:g}, "
                                  f"theta = {theta.tolist()})") from None

    def _source(self, t: float, actuators, xq: np.ndarray) -> np.ndarray:
        f = np.zeros(xq.shape[1])
        if callable(self.forcing):
            f += self.forcing(xq[0], xq[1], t)
        elif self.forcing == "wave":
            amplitude, width = self.wave
            f += amplitude * np.exp(-width * (xq[0] - t) ** 2)
        for actuator in actuators:
            f += actuator.forcing(t, xq)
        return f

    def _loads(self, times: np.ndarray, actuators, asm) -> np.ndarray:
        """F^k = B^T W f(x_q, t_k) for a block of times, (N_f, K): one sparse product per block, not per step."""
        sources = np.column_stack([self._source(t, actuators, asm.xq) for t in times])
        return asm.load_free @ sources

    def _solve(self, theta, horizon, actuators) -> "FEMSolution":
        asm = self.assembled()
        nt, dt = self.nt, horizon / self.nt
        half = dt / 2
        coefficients = self.coefficients(theta)
        stiffness = sum((c * op for c, op in zip(coefficients, asm.free_operators) if c != 0), 0 * asm.free_mass)
        lhs = (asm.free_mass + half * stiffness).tocsc()
        explicit = (asm.free_mass - half * stiffness).tocsr()
        try:
            lu = splu(lhs, permc_spec=PERMC_SPEC)
        except RuntimeError as exc:
            raise SolverError(f"the Crank-Nicolson matrix M + dt/2 S cannot be factorized for theta = "
                              f"{theta.tolist()} ({exc})") from None
        # the parameters' operators S_j on the free dofs, stacked (m N_f, N_f)
        stack = sp.vstack([asm.free_operators[asm.parameter_operator[name]] for name in self.parameter_names],
                          format="csr")
        free = asm.free
        m, nf = len(theta), free.size
        times = np.linspace(0.0, horizon, nt + 1)
        fields = np.zeros((nt + 1, m + 1, asm.n_dofs))
        y_old = np.zeros(nf)
        g_old = np.zeros((nf, m))
        loads = self._loads(times[:2], actuators, asm)
        f_old, f_new = loads[:, 0], loads[:, 1]
        y = lu.solve(half * (f_old + f_new))
        fields[1, 0, free] = y
        state = np.empty((nf, m + 1), order="F")  # [y^k, g^(k-1)]: the explicit half step as one product
        for k in range(1, nt):  # [y^{k+1}, g^k] as one right-hand side
            if (k - 1) % LOAD_BLOCK == 0:
                loads = self._loads(times[k + 1:k + 1 + LOAD_BLOCK], actuators, asm)
            f_old, f_new = f_new, loads[:, (k - 1) % LOAD_BLOCK]
            state[:, 0], state[:, 1:] = y, g_old
            rhs = explicit @ state
            rhs[:, 0] += half * (f_old + f_new)
            rhs[:, 1:] -= half * (stack @ (y_old + y)).reshape(m, nf).T
            x = lu.solve(np.asfortranarray(rhs))
            y_old, y, g_old = y, x[:, 0], x[:, 1:]
            fields[k + 1, 0, free] = y
            fields[k, 1:, free] = g_old  # (N_f, m): the advanced index comes first
        g = lu.solve(explicit @ g_old - half * (stack @ (y_old + y)).reshape(m, nf).T)
        fields[nt, 1:, free] = g
        if not np.all(np.isfinite(fields[-1])):
            raise SolverError(f"the solution overflowed (theta = {theta.tolist()}, horizon {horizon})")
        grid = {"element": self.element, "triangles": int(self.mesh.mesh.t.shape[1]), "dofs": asm.n_dofs,
                "h": round(self.mesh.h, 6), "nt": nt, "dt": round(dt, 6)}
        if self.n is not None:
            grid = {"n": self.n, **grid}
        if self.tolerance is not None:
            grid["tolerance"] = self.tolerance
        graded = self.family.graded and bool(self.family.corners(self.mesh))
        p = 2 if self.element == "P2" else 1
        discretization = Discretization(
            method=f"finite elements ({self.element} triangles, scikit-fem{', graded towards corners' if graded else ''}"
                   f") + Crank-Nicolson",
            grid=grid, order_space=p + 1, order_time=2,
            notes="orders of smooth solutions (a corner lowers the space order: the error estimate observes it); "
                  "sensitivities: exact derivative of the discrete scheme")
        stepping = Stepping(lu, explicit, stack, dt)
        return FEMSolution(times, fields, theta, self.parameter_names, discretization, actuators, asm, stepping)
