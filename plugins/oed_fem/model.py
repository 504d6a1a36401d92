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
functions themselves (error O(h^{p+1}) in L2 for P_p, gradients O(h^p)),
linear in time (O(dt^2)).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from oed.core.geometry import Box, Path, PolygonDomain
from oed.core.model import Actuator, Discretization, FieldValues, MemoryEstimate, Parameter, PDEModel, Solution
from oed.errors import InputError, SolverError

from oed_fem import mesh as meshes

BASES = {
    # kappa basis (eq. 47) and the nominal theta of section 6.1
    "linear": (("1", "x1", "x2"), (0.1, 0.6, 0.8)),
    "constant": (("1",), (0.5,)),
}
ELEMENTS = ("P1", "P2")
FORCINGS = ("wave", "none")
EXTRA_UNKNOWNS = ("b1", "b2", "r")
THETA_BOUND = 1e6
DOMAINS = ("unit_square", "polygon", "file")
# Squares per side of the unit square's default mesh (P2: 2 n^2 triangles, (2n+1)^2 nodes): the mesh whose
# FIM entries are within 0.5% of the converged value in the paper's settings, at about the FD default's
# cost (docs/fem.md)
DEFAULT_N = {"P1": 96, "P2": 24}
DEFAULT_NT = 120
QUADRATURE_ORDER = 6
# Memory of a solve beside the fields, per triangle (see FEMModel.memory_estimate)
BYTES_PER_TRIANGLE = {"P1": 4000, "P2": 10500}
PERMC_SPEC = "MMD_AT_PLUS_A"


@dataclass(frozen=True)
class GaussianSource(Actuator):
    """A mobile source amplitude * exp(-width |x - x_a(t)|^2) (eq. 54)."""

    amplitude: float = 1000.0
    width: float = 50.0

    def __post_init__(self):
        where = self.name or "actuator"
        for key in ("amplitude", "width"):
            value = getattr(self, key)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"{where}.{key}", f"must be a number > 0, got {value}")

    def forcing(self, t: float, xq: np.ndarray) -> np.ndarray:
        a = self.path.position(t)[0]
        return self.amplitude * np.exp(-self.width * ((xq[0] - a[0]) ** 2 + (xq[1] - a[1]) ** 2))

    def forcing_pullback(self, times: np.ndarray, xq: np.ndarray, f_bar: np.ndarray) -> np.ndarray:
        """Gradient of sum_kq f_bar[k, q] forcing(times[k], xq[:, q]) w.r.t. path.points.

        d forcing / d a = forcing * 2 width (x - a).
        """
        a = self.path.position(times)  # (K, 2)
        d1 = xq[0][None, :] - a[:, :1]
        d2 = xq[1][None, :] - a[:, 1:]
        weighted = f_bar * self.amplitude * np.exp(-self.width * (d1 ** 2 + d2 ** 2)) * 2 * self.width
        d_position = np.column_stack([np.sum(weighted * d1, axis=1), np.sum(weighted * d2, axis=1)])
        return self.path.interpolation_weights(times).T @ d_position


def _number(value, field, low=None, low_open=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise InputError(field, f"must be a finite number, got {value!r}")
    if low is not None and (value <= low if low_open else value < low):
        raise InputError(field, f"must be {'>' if low_open else '>='} {low}, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class FEMOptions:
    """The options of `FEMModel`, as a case file's [model] table sets them (ranges checked by the model)."""

    domain: str = "unit_square"
    element: str = "P2"
    n: int | None = None
    h: float | None = None
    nt: int = DEFAULT_NT
    polygon: list | None = None
    holes: list | None = None
    pieces: dict | None = None
    mesher: str = "auto"
    mesh_file: str = ""
    basis: str = "linear"
    nominal: list | None = None
    forcing: str = "wave"
    wave_amplitude: float = 20.0
    wave_width: float = 50.0
    actuator_amplitude: float = 1000.0
    actuator_width: float = 50.0
    wind: list | None = None
    reaction: float = 0.0
    unknown: list | None = None
    neumann: list | None = None


class FEMModel(PDEModel):
    """Advection-diffusion-reaction on P1/P2 triangles, exact forward sensitivities, discrete adjoint."""

    name = "fem"
    Options = FEMOptions  # the options a case file may set (the constructor's keywords)
    offers_pullback = True  # FEMSolution.pullback: the discrete adjoint of the Crank-Nicolson steps

    def __init__(
        self,
        domain: str = "unit_square",
        element: str = "P2",
        n: int | None = None,
        h: float | None = None,
        nt: int = DEFAULT_NT,
        polygon: list | None = None,
        holes: list | None = None,
        pieces: dict | None = None,
        mesher: str = "auto",
        mesh_file: str = "",
        basis: str = "linear",
        nominal: list | None = None,
        forcing: str = "wave",
        wave_amplitude: float = 20.0,
        wave_width: float = 50.0,
        actuator_amplitude: float = 1000.0,
        actuator_width: float = 50.0,
        wind: list | None = None,
        reaction: float = 0.0,
        unknown: list | None = None,
        neumann: list | None = None,
    ):
        if element not in ELEMENTS:
            raise InputError("model.element", f"must be one of {', '.join(ELEMENTS)}, got {element!r}")
        self.element = element
        if domain not in DOMAINS:
            raise InputError("model.domain", f"must be one of {', '.join(DOMAINS)}, got {domain!r}")
        if not isinstance(nt, (int, np.integer)) or isinstance(nt, bool) or nt < 2:
            raise InputError("model.nt", f"must be an integer >= 2, got {nt!r}")
        self.nt = int(nt)
        if n is not None and (not isinstance(n, (int, np.integer)) or isinstance(n, bool) or not 2 <= n <= 2000):
            raise InputError("model.n", f"must be an integer in [2, 2000] (squares per side), got {n!r}")
        if h is not None:
            h = _number(h, "model.h", 0.0, low_open=True)
        if domain == "unit_square":
            if polygon is not None or holes is not None or pieces is not None or mesh_file or mesher != "auto":
                raise InputError("model.domain", "is 'unit_square': give polygon/holes (and mesher) with domain = "
                                 "'polygon', mesh_file with domain = 'file'")
            self.n = int(n) if n is not None else (max(2, int(np.ceil(1 / h))) if h is not None else DEFAULT_N[element])
            self.mesh = meshes.unit_square(self.n)
            self.domain = Box((0.0, 0.0), (1.0, 1.0))
        else:
            if n is not None:
                raise InputError("model.n", "applies to domain = 'unit_square'; give the grid spacing h instead")
            if domain == "polygon":
                if polygon is None:
                    raise InputError("model.polygon", "required with domain = 'polygon': a list of [x, y] vertices")
                if h is None:
                    raise InputError("model.h", "required with domain = 'polygon': the grid spacing (> 0)")
                if pieces is not None and not isinstance(pieces, dict):
                    raise InputError("model.pieces", f"must be a table of name = [[x0, y0], [x1, y1]], got {pieces!r}")
                self.mesh = meshes.polygon_mesh(polygon, holes or [], h, "model", pieces, mesher)
            else:
                if mesher != "auto":
                    raise InputError("model.mesher", "applies to domain = 'polygon' (a mesh file comes meshed)")
                if not isinstance(mesh_file, str) or not mesh_file:
                    raise InputError("model.mesh_file", "required with domain = 'file': a path meshio reads")
                self.mesh = meshes.from_file(mesh_file, "model")
            self.n = None
            if self.mesh.polygon.geom_type != "Polygon":
                raise InputError(f"model.{'polygon' if domain == 'polygon' else 'mesh_file'}",
                                 "the mesh must cover one connected polygon (with holes)")
            self.domain = PolygonDomain.from_shapely(self.mesh.polygon)
        if basis not in BASES:
            raise InputError("model.basis", f"must be one of {', '.join(BASES)}, got {basis!r}")
        self.basis_name = basis
        self.kappa_terms, default_nominal = BASES[basis]
        if not callable(forcing) and forcing not in FORCINGS:
            raise InputError("model.forcing", f"must be one of {', '.join(FORCINGS)} (or a callable f(x1, x2, t) "
                             f"in Python), got {forcing!r}")
        self.forcing = forcing
        for field_name, value in (("model.wave_width", wave_width), ("model.actuator_width", actuator_width),
                                  ("model.actuator_amplitude", actuator_amplitude)):
            _number(value, field_name, 0.0, low_open=True)
        self.wave = (_number(wave_amplitude, "model.wave_amplitude"), float(wave_width))
        self.source_defaults = (float(actuator_amplitude), float(actuator_width))
        wind = [0.0, 0.0] if wind is None else wind
        if not isinstance(wind, (list, tuple)) or len(wind) != 2:
            raise InputError("model.wind", f"must be [b1, b2], got {wind!r}")
        self.wind = tuple(_number(v, f"model.wind[{i}]") for i, v in enumerate(wind))
        self.reaction = _number(reaction, "model.reaction")
        unknown = [] if unknown is None else unknown
        if not isinstance(unknown, (list, tuple)) or any(u not in EXTRA_UNKNOWNS for u in unknown) \
                or len(set(unknown)) != len(unknown):
            raise InputError("model.unknown", f"must be a list of distinct names among {', '.join(EXTRA_UNKNOWNS)} "
                             f"(wind b1, b2 and reaction r to estimate beside theta), got {unknown!r}")
        self.unknown = tuple(u for u in EXTRA_UNKNOWNS if u in unknown)
        nominal = list(default_nominal) if nominal is None else nominal
        if not isinstance(nominal, (list, tuple)) or len(nominal) != len(self.kappa_terms):
            raise InputError("model.nominal", f"needs {len(self.kappa_terms)} values (kappa's theta), got {nominal!r}")
        extra = {"b1": self.wind[0], "b2": self.wind[1], "r": self.reaction}
        self.parameters = tuple(Parameter(f"theta{i + 1}", _number(v, f"model.nominal[{i}]"), -THETA_BOUND, THETA_BOUND)
                                for i, v in enumerate(nominal)) + tuple(
            Parameter(u, extra[u], -THETA_BOUND, THETA_BOUND) for u in self.unknown)
        neumann = [] if neumann is None else neumann
        pieces = sorted(self.mesh.boundaries)
        if not isinstance(neumann, (list, tuple)) or any(p not in self.mesh.boundaries for p in neumann):
            raise InputError("model.neumann", f"must be a list of boundary pieces among {', '.join(pieces)}, "
                             f"got {neumann!r}")
        self.neumann = tuple(neumann)
        self._assembled = None
        self.check_admissible(self.nominal_theta, "model.nominal")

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
        for key in options:
            if key not in self.actuator_options():
                raise InputError(f"{where}.{key}", f"unknown option of a {self.name} actuator; allowed: amplitude, width")
        values = {}
        for key, default in (("amplitude", self.source_defaults[0]), ("width", self.source_defaults[1])):
            values[key] = _number(options.get(key, default), f"{where}.{key}", 0.0, low_open=True)
        path.check_inside(self.domain, where, "the domain")
        return GaussianSource(path, name, **values)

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

    def _solve(self, theta, horizon, actuators) -> "FEMSolution":
        asm = self.assembled()
        nt, dt = self.nt, horizon / self.nt
        half = dt / 2
        coefficients = self.coefficients(theta)
        stiffness = sum(c * op for c, op in zip(coefficients, asm.operators) if c != 0)
        if not sp.issparse(stiffness):
            stiffness = 0 * asm.mass
        free = asm.free
        lhs = (asm.mass + half * stiffness)[free][:, free].tocsc()
        explicit = (asm.mass - half * stiffness)[free][:, free].tocsr()
        try:
            lu = splu(lhs, permc_spec=PERMC_SPEC)
        except RuntimeError as exc:
            raise SolverError(f"the Crank-Nicolson matrix M + dt/2 S cannot be factorized for theta = "
                              f"{theta.tolist()} ({exc})") from None
        # the parameters' operators S_j on the free dofs, stacked (m N_f, N_f)
        sens_ops = [asm.operators[asm.parameter_operator[name]][free][:, free] for name in self.parameter_names]
        stack = sp.vstack(sens_ops, format="csr")
        m, nf = len(theta), free.size
        times = np.linspace(0.0, horizon, nt + 1)
        load = asm.load_free  # (N_f, Q): F = load @ f(x_q)
        fields = np.zeros((nt + 1, m + 1, asm.n_dofs))
        y_old = np.zeros(nf)
        g_old = np.zeros((nf, m))
        f_old = load @ self._source(0.0, actuators, asm.xq)
        f_new = load @ self._source(times[1], actuators, asm.xq)
        y = lu.solve(half * (f_old + f_new))
        fields[1, 0, free] = y
        rhs = np.empty((nf, m + 1), order="F")
        for k in range(1, nt):  # [y^{k+1}, g^k] as one right-hand side
            f_old, f_new = f_new, load @ self._source(times[k + 1], actuators, asm.xq)
            rhs[:, 0] = explicit @ y + half * (f_old + f_new)
            rhs[:, 1:] = explicit @ g_old - half * (stack @ (y_old + y)).reshape(m, nf).T
            x = lu.solve(rhs)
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
        p = 2 if self.element == "P2" else 1
        discretization = Discretization(
            method=f"finite elements ({self.element} triangles, scikit-fem) + Crank-Nicolson",
            grid=grid, order_space=p + 1, order_time=2,
            notes=f"values O(h^{p + 1}), gradients O(h^{p}); sensitivities: exact derivative of the discrete scheme")
        stepping = Stepping(lu, explicit, stack, dt)
        return FEMSolution(times, fields, theta, self.parameter_names, discretization, actuators, asm, stepping)


class Assembly:
    """What does not depend on the parameters: the mesh, its basis, the operators, the quadrature of f."""

    def __init__(self, model: FEMModel):
        from skfem import Basis, BilinearForm, ElementTriP1, ElementTriP2
        from skfem.helpers import dot, grad

        mesh = model.mesh.mesh
        element = ElementTriP2() if model.element == "P2" else ElementTriP1()
        basis = Basis(mesh, element, intorder=QUADRATURE_ORDER)
        self.mesh = mesh
        self.polygon = model.mesh.polygon
        self.element = model.element
        self.n_dofs = basis.N
        self.element_dofs = basis.element_dofs  # (k, T)

        def kappa_form(term):
            def form(u, v, w):
                phi = {"1": 1.0, "x1": w.x[0], "x2": w.x[1]}[term]
                return phi * dot(grad(u), grad(v))
            return BilinearForm(form)

        operators = [kappa_form(term).assemble(basis) for term in model.kappa_terms]
        # advection in conservative form, (b . grad y, v) = -(y, b . grad v) for constant b up to the boundary
        # term, which vanishes on Dirichlet pieces: on Neumann pieces the total flux (kappa grad y - b y) . n is 0
        operators.append(BilinearForm(lambda u, v, w: -u * grad(v)[0]).assemble(basis))
        operators.append(BilinearForm(lambda u, v, w: -u * grad(v)[1]).assemble(basis))
        self.mass = BilinearForm(lambda u, v, w: u * v).assemble(basis)
        operators.append(self.mass)
        self.operators = [op.tocsr() for op in operators]
        nk = len(model.kappa_terms)
        self.parameter_operator = {f"theta{i + 1}": i for i in range(nk)} | {"b1": nk, "b2": nk + 1, "r": nk + 2}
        dirichlet = [f for name, f in model.mesh.boundaries.items() if name not in model.neumann]
        facets = np.unique(np.concatenate(dirichlet)) if dirichlet else np.array([], dtype=int)
        fixed = basis.get_dofs(facets).all() if facets.size else np.array([], dtype=int)
        self.free = np.setdiff1d(np.arange(basis.N), fixed)
        # quadrature: points x_q, weights w_q and B[q, dof] = phi_dof(x_q), so F = B^T W f(x_q)
        xq = basis.mapping.F(basis.X)  # (2, T, nq)
        weights = basis.dx  # (T, nq)
        cells, nq = weights.shape
        self.xq = xq.reshape(2, -1)
        rows = np.arange(cells * nq).reshape(cells, nq)
        r, c, v = [], [], []
        for local in range(len(basis.basis)):
            r.append(rows.ravel())
            c.append(np.repeat(basis.element_dofs[local], nq))
            v.append(basis.basis[local][0].value.ravel())
        b = sp.csr_matrix((np.concatenate(v), (np.concatenate(r), np.concatenate(c))), shape=(cells * nq, basis.N))
        weighted = sp.diags(weights.ravel()) @ b
        self.load_free = weighted[:, self.free].T.tocsr()  # (N_f, Q)
        # per triangle: vertex 0 and the inverse Jacobian of x = p0 + J (l1, l2), for barycentric coordinates
        p = mesh.p[:, mesh.t]  # (2, 3, T)
        jac = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]], axis=1)  # (2, 2, T): columns p1 - p0, p2 - p0
        self.origin = p[:, 0].T  # (T, 2)
        self.inverse = np.linalg.inv(np.moveaxis(jac, 2, 0))  # (T, 2, 2)
        self._buckets = _TriangleBuckets(mesh.p, mesh.t)

    def locate(self, x: np.ndarray):
        """(element, local basis values (P, k), their gradients (P, k, 2)) at points x (P, 2)."""
        cells = self._buckets.find(x, self.origin, self.inverse)
        if np.any(cells < 0):
            bad = x[np.argmax(cells < 0)]
            raise InputError("x", f"point {bad.tolist()} lies outside the mesh")
        lam12 = np.einsum("pij,pj->pi", self.inverse[cells], x - self.origin[cells])  # (P, 2)
        l1, l2 = lam12[:, 0], lam12[:, 1]
        l0 = 1 - l1 - l2
        grads = np.stack([-self.inverse[cells].sum(axis=1), self.inverse[cells][:, 0], self.inverse[cells][:, 1]],
                         axis=1)  # (P, 3, 2): grad l0, l1, l2
        lam = np.stack([l0, l1, l2], axis=1)
        if self.element == "P1":
            return cells, lam, grads
        # P2, scikit-fem's local order: vertices 0, 1, 2, then edges (0,1), (1,2), (0,2)
        values = np.empty((x.shape[0], 6))
        dvalues = np.empty((x.shape[0], 6, 2))
        for i in range(3):
            values[:, i] = lam[:, i] * (2 * lam[:, i] - 1)
            dvalues[:, i] = (4 * lam[:, i] - 1)[:, None] * grads[:, i]
        for e, (i, j) in enumerate(((0, 1), (1, 2), (0, 2))):
            values[:, 3 + e] = 4 * lam[:, i] * lam[:, j]
            dvalues[:, 3 + e] = 4 * (lam[:, i, None] * grads[:, j] + lam[:, j, None] * grads[:, i])
        return cells, values, dvalues


class _TriangleBuckets:
    """Point location: a uniform grid of buckets over the bounding box, each listing the triangles whose
    bounding box meets it; a point is in the candidate whose barycentric coordinates are all >= -1e-10."""

    def __init__(self, p: np.ndarray, t: np.ndarray):
        corners = p[:, t]  # (2, 3, T)
        self.lower, upper = p.min(axis=1), p.max(axis=1)
        cells = t.shape[1]
        self.shape = np.maximum(1, np.round(np.sqrt(cells / 2) * (upper - self.lower)
                                            / max(upper - self.lower))).astype(int)
        self.size = (upper - self.lower) / self.shape
        lo = np.clip(((corners.min(axis=1).T - self.lower) / self.size - 1e-9).astype(int), 0, self.shape - 1)
        hi = np.clip(((corners.max(axis=1).T - self.lower) / self.size + 1e-9).astype(int), 0, self.shape - 1)
        lists = [[] for _ in range(int(np.prod(self.shape)))]
        for e in range(cells):
            for i in range(lo[e, 0], hi[e, 0] + 1):
                for j in range(lo[e, 1], hi[e, 1] + 1):
                    lists[i * self.shape[1] + j].append(e)
        width = max(len(c) for c in lists)
        self.candidates = np.full((len(lists), width), -1)
        for b, c in enumerate(lists):
            self.candidates[b, :len(c)] = c

    def find(self, x: np.ndarray, origin: np.ndarray, inverse: np.ndarray) -> np.ndarray:
        """The triangle of each point (P,), -1 outside the mesh."""
        ij = np.floor((x - self.lower) / self.size).astype(int)
        outside_box = np.any((ij < 0) | (ij >= self.shape), axis=1) & np.any(
            (x < self.lower - 1e-12) | (x > self.lower + self.size * self.shape + 1e-12), axis=1)
        ij = np.clip(ij, 0, self.shape - 1)
        candidates = self.candidates[ij[:, 0] * self.shape[1] + ij[:, 1]]  # (P, C)
        safe = np.maximum(candidates, 0)
        lam = np.einsum("pcij,pcj->pci", inverse[safe], x[:, None, :] - origin[safe])
        inside = (candidates >= 0) & (lam[..., 0] >= -1e-10) & (lam[..., 1] >= -1e-10) & (lam.sum(axis=2) <= 1 + 1e-10)
        found = np.where(inside.any(axis=1), candidates[np.arange(x.shape[0]), np.argmax(inside, axis=1)], -1)
        found[outside_box] = -1
        return found


class Stepping:
    """What the adjoint sweep reuses of a forward solve: the LU of M + dt/2 S, M - dt/2 S, the S_j, dt."""

    def __init__(self, lu, explicit, stack, dt):
        self.lu = lu
        self.explicit = explicit
        self.stack = stack  # [S_1; ...; S_m] on the free dofs
        self.dt = dt

    def __getstate__(self):
        raise TypeError("a FEM solution's factorization cannot be pickled; solve again where it is needed")


@dataclass(frozen=True)
class _Location:
    k: np.ndarray
    w: np.ndarray
    dofs: np.ndarray  # (P, k)
    values: np.ndarray  # (P, k)
    gradients: np.ndarray  # (P, k, 2)


class FEMSolution(Solution):
    """y, g_1..g_m at every degree of freedom and time step, evaluated as finite-element functions.

    `fields` is (nt+1, m+1, N). Point lookups (triangle and basis values) are cached for the last
    few point sets, as the FIM and the planners evaluate the same points at many times.
    """

    CACHE = 8

    def __init__(self, times, fields, theta, parameter_names, discretization, actuators, assembly, stepping=None):
        self.times = times
        self.fields = fields
        self.theta = theta
        self.parameter_names = tuple(parameter_names)
        self.discretization = discretization
        self.actuators = tuple(actuators)
        self.assembly = assembly
        self._stepping = stepping
        self._cache: dict = {}

    def __getstate__(self):
        return {**self.__dict__, "_stepping": None, "_cache": {}}  # the LU stays behind: pullback needs a new solve

    def _space(self, x: np.ndarray):
        key = x.tobytes()
        hit = self._cache.get(key)
        if hit is None:
            cells, values, gradients = self.assembly.locate(x)
            hit = (self.assembly.element_dofs[:, cells].T, values, gradients)
            if len(self._cache) >= self.CACHE:
                self._cache.pop(next(iter(self._cache)))
            self._cache[key] = hit
        return hit

    def _locate(self, x, t) -> _Location:
        x = np.atleast_2d(np.asarray(x, dtype=float))
        if x.ndim != 2 or x.shape[1] != 2:
            raise InputError("x", f"must be points (P, 2), got shape {x.shape}")
        t = np.broadcast_to(np.asarray(t, dtype=float), (x.shape[0],))
        tf, nt = self.times[-1], self.times.size - 1
        if np.any((t < -1e-12) | (t > tf * (1 + 1e-12))) or not np.all(np.isfinite(t)):
            raise InputError("t", f"times must lie in [0, {tf}]")
        s = np.clip(t / tf * nt, 0, nt)
        k = np.minimum(np.floor(s).astype(int), nt - 1)
        dofs, values, gradients = self._space(x)
        return _Location(k, s - k, dofs, values, gradients)

    def evaluate(self, x, t, gradient=False) -> FieldValues:
        at = self._locate(x, t)
        w = at.w[:, None, None]
        # (P, m+1, k): the fields at each point's dofs, interpolated in time
        local = (1 - w) * self.fields[at.k[:, None], :, at.dofs].transpose(0, 2, 1) \
            + w * self.fields[(at.k + 1)[:, None], :, at.dofs].transpose(0, 2, 1)
        values = np.einsum("pfk,pk->pf", local, at.values)
        out = FieldValues(y=values[:, 0], g=values[:, 1:])
        if gradient:
            d = np.einsum("pfk,pkd->pfd", local, at.gradients)
            out.dy, out.dg = d[:, 0], d[:, 1:]
        return out

    def pullback(self, x, t, g_bar, y_bar=None) -> list[np.ndarray]:
        """Gradients of J = sum_p g_bar[p] . g(x_p, t_p) + y_bar[p] y(x_p, t_p) w.r.t. each actuator's points.

        The discrete adjoint of `evaluate` and `FEMModel.solve`: (1) the evaluation transposed gives
        cotangents c^k of the fields at the free dofs; (2) a backward sweep with the forward LU
        (A = M + dt/2 S, E = M - dt/2 S, mu^{nt+1} = lambda^{nt+1} = 0):

            A^T mu_j^k   = c_gj^k + E^T mu_j^{k+1}
            A^T lambda^k = c_y^k  + E^T lambda^{k+1} - dt/2 sum_j S_j^T (mu_j^k + mu_j^{k+1});

        (3) dJ/dF^k = dt/2 (lambda^k + lambda^{k+1}) reaches the forcing at the quadrature points
        through F = B^T W f, and each Gaussian source's position through its derivative and the
        path's interpolation weights. Cost: about one forward solve.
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
        if not self.actuators:
            return []
        if self._stepping is None:
            raise NotImplementedError("this solution does not carry the forward factorization: solve it with "
                                      "FEMModel.solve to pull gradients back")
        nt = self.times.size - 1
        c = np.zeros((nt + 1, m + 1, self.assembly.n_dofs))
        for weight, k in ((1 - at.w, at.k), (at.w, at.k + 1)):
            contribution = (weight[:, None, None] * cotangent[:, :, None] * at.values[:, None, :])  # (P, m+1, k)
            np.add.at(c, (k[:, None, None], np.arange(m + 1)[None, :, None], at.dofs[:, None, :]), contribution)
        c = c[:, :, self.assembly.free]
        f_bar = self._adjoint_sweep(c)  # (nt+1, N_f): dJ/dF^k
        q_bar = (self.assembly.load_free.T @ f_bar.T).T  # (nt+1, Q): dJ/df(x_q, t_k)
        return [a.forcing_pullback(self.times, self.assembly.xq, q_bar) for a in self.actuators]

    def _adjoint_sweep(self, c: np.ndarray) -> np.ndarray:
        st = self._stepping
        half, nt = st.dt / 2, self.times.size - 1
        m, nf = c.shape[1] - 1, c.shape[2]
        explicit_t = st.explicit.T.tocsr()
        stack_t = st.stack.T.tocsr()
        lam_next = np.zeros(nf)
        mu_next = np.zeros((nf, m))
        f_bar = np.zeros((nt + 1, nf))
        for k in range(nt, 0, -1):
            mu = st.lu.solve(np.asfortranarray(c[k, 1:].T + explicit_t @ mu_next), trans="T")
            lam = st.lu.solve(c[k, 0] + explicit_t @ lam_next - half * (stack_t @ (mu + mu_next).T.ravel()),
                              trans="T")
            f_bar[k] = half * (lam + lam_next)
            lam_next, mu_next = lam, mu
        f_bar[0] = half * lam_next
        return f_bar
