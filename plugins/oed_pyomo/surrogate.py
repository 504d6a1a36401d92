"""A smooth representation of the sensitivity field for the NLP.

At each collocation time t_k the high-fidelity sensitivities are interpolated
in space by a tensor-product Chebyshev polynomial of degree p,

    g_i(x, t_k) ~ sum_{a,b <= p} C[k, i, a, b] T_a(xi_1) T_b(xi_2),  xi = 2 (x - lo) / (hi - lo) - 1,

at the (p+1)^2 Chebyshev-Lobatto points, then compressed to rank R: the
stacked matrix [C_1 ... C_m] of each time is projected on its R leading left
singular vectors U, so that

    g_i(x, t_k) ~ sum_{r < R} u_r(xi_1) w_ir(xi_2),   u_r = U_r . T(xi_1),  w_ir = (U_r^T C_i) . T(xi_2).

The R modes u_r are shared by all m sensitivities; in the NLP each is one
named expression, which cuts the expression size from m (p+1)^2 to about
(m + 1) R (p+1) multiply-adds per sensor and time (4x less for Fig. 2a) at no
loss of smoothness: everything is a polynomial, so Ipopt gets exact first and
second derivatives. The error of exactly this representation against the
high-fidelity solution is measured on an independent grid (`error`).

On a domain that is not a box (a polygon with holes: the field exists only on
its mesh) no field value outside the domain is used. The coefficients are then
a weighted least-squares fit on the tensor grid of the (2p+1)-degree
Chebyshev-Lobatto points: weight 1 and the field's value at the points inside
the domain; at the points outside, weight EXTENSION_WEIGHT and the value at the
nearest point inside, which only keeps the polynomial near the field's size where
a solver's iterate may stray before the region rows pull it back (regions.py).
The error is measured at the check points inside the domain only.

`fit_vector_field` fits functions of position alone the same way (an actuator's source projection s(a), the
modes psi(x) a designed sensor reads: `oed_pyomo.modal`), to a measured tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.polynomial import chebyshev

from oed.core.model import Box, FieldValues, Solution
from oed_pyomo.trajectory import pin

# the weight of the points outside a domain that is not a box, relative to the inside points (module docstring)
EXTENSION_WEIGHT = 0.1


@dataclass
class ChebyshevField:
    times: np.ndarray  # (K,)
    coefficients: np.ndarray  # (K, m, p+1, p+1): the (possibly rank-R projected) Chebyshev coefficients
    domain: Box
    modes: np.ndarray | None = None  # (K, p+1, R): U, orthonormal columns; None: full rank

    @property
    def degree(self) -> int:
        return self.coefficients.shape[-1] - 1

    @property
    def rank(self) -> int:
        return self.degree + 1 if self.modes is None else self.modes.shape[-1]

    @classmethod
    def fit(cls, solution: Solution, times: np.ndarray, degree: int, domain: Box) -> "ChebyshevField":
        times = np.asarray(times, dtype=float)
        if not domain.is_convex_box():
            return cls(times, _least_squares(solution, times, degree, domain), domain)
        xi = np.cos(np.pi * np.arange(degree + 1) / degree)[::-1]  # Chebyshev-Lobatto points
        lo, hi = np.array(domain.lower), np.array(domain.upper)
        x1, x2 = np.meshgrid(lo[0] + (xi + 1) / 2 * (hi[0] - lo[0]), lo[1] + (xi + 1) / 2 * (hi[1] - lo[1]), indexing="ij")
        n = x1.size
        points = np.tile(np.column_stack([x1.ravel(), x2.ravel()]), (times.size, 1))
        g = solution.evaluate(points, np.repeat(times, n)).g  # (K*n, m)
        g = g.reshape(times.size, degree + 1, degree + 1, -1).transpose(0, 3, 1, 2)
        v_inv = np.linalg.inv(chebyshev.chebvander(xi, degree))
        coefficients = np.einsum("ak,tmkl,bl->tmab", v_inv, g, v_inv, optimize=True)
        return cls(times, coefficients, domain)

    def compressed(self, rank: int) -> "ChebyshevField":
        """The rank-`rank` projection described in the module docstring."""
        n = self.degree + 1
        stacked = np.concatenate(list(np.moveaxis(self.coefficients, 1, 0)), axis=2)  # (K, n, m n)
        u = np.linalg.svd(stacked, full_matrices=False)[0][:, :, :rank]  # (K, n, R)
        projected = np.einsum("kar,kbr,kmbc->kmac", u, u, self.coefficients, optimize=True)
        return ChebyshevField(self.times, projected, self.domain, u if rank < n else None)

    def reference_coordinates(self, x: np.ndarray) -> np.ndarray:
        lo, hi = np.array(self.domain.lower), np.array(self.domain.upper)
        return 2 * (np.asarray(x) - lo) / (hi - lo) - 1

    def evaluate(self, x: np.ndarray, k: np.ndarray) -> np.ndarray:
        """g at points x (P, 2) and time indices k (P,): shape (P, m)."""
        xi = self.reference_coordinates(np.atleast_2d(x))
        t1 = chebyshev.chebvander(xi[:, 0], self.degree)
        t2 = chebyshev.chebvander(xi[:, 1], self.degree)
        return np.einsum("pa,pb,pmab->pm", t1, t2, self.coefficients[np.asarray(k)])

    def on_grid(self, s1: np.ndarray, s2: np.ndarray) -> np.ndarray:
        """g on the tensor grid s1 x s2 (fractions of the domain) at every fitted time: (K, m, n1, n2)."""
        v1 = chebyshev.chebvander(2 * np.asarray(s1) - 1, self.degree)
        v2 = chebyshev.chebvander(2 * np.asarray(s2) - 1, self.degree)
        return np.einsum("ia,tmab,jb->tmij", v1, self.coefficients, v2, optimize=True)

    def error(self, solution: Solution, n_check: int = 37, _exact=None) -> dict:
        """Max |g_surrogate - g_hifi| on an offset grid at every fitted time, relative to max |g_hifi|."""
        s, exact = _exact if _exact is not None else check_values(solution, self.times, self.domain, n_check)
        approx = self.on_grid(s, s)
        inside = np.isfinite(exact[0, 0])  # (n, n): check points in the domain (all of them in a box)
        exact, approx = exact[:, :, inside], approx[:, :, inside]
        scale = np.abs(exact).max(axis=(0, 2))
        rel = np.abs(approx - exact).max(axis=(0, 2)) / np.where(scale > 0, scale, 1.0)
        return {"degree": self.degree, "rank": self.rank, "max_rel_error": float(rel.max()),
                "per_parameter": rel.tolist(), "check_points": int(exact.shape[0] * inside.sum())}

    @classmethod
    def fit_to_tolerance(cls, solution, times, domain, tolerance=1e-3, degrees=(12, 16, 20, 24, 28, 32, 40)):
        """The lowest listed degree, then the lowest rank, whose measured relative error is within `tolerance`."""
        exact = check_values(solution, times, domain)
        for degree in degrees:
            full = cls.fit(solution, times, degree, domain)
            err = full.error(solution, _exact=exact)
            if err["max_rel_error"] <= tolerance:
                break
        else:
            return full, err
        for rank in range(1, degree + 1):
            field = full.compressed(rank)
            err_rank = field.error(solution, _exact=exact)
            if err_rank["max_rel_error"] <= tolerance:
                return field, err_rank
        return full, err

    # -- in the Pyomo model ------------------------------------------------

    def power_form(self):
        """Per time: the modes u_r and the weights w_ir in the power basis of xi.

        Returns (K, p+1, R) and (K, m, p+1, R) arrays. Powers of xi in [-1, 1]
        lose at most ~2^p * 1e-16 relative, below 1e-9 for p <= 30.
        """
        if not hasattr(self, "_power_form"):
            n = self.degree + 1
            to_power = np.zeros((n, n))  # column a: T_a in the power basis
            for a in range(n):
                to_power[: a + 1, a] = chebyshev.cheb2poly(np.eye(n)[a])[: a + 1]
            u = self.modes if self.modes is not None else np.broadcast_to(np.eye(n), (len(self.times), n, n))
            w = np.einsum("kar,kmab->kmbr", u, self.coefficients)  # w_ir in Chebyshev coefficients of xi_2
            self._power_form = (np.einsum("ia,kar->kir", to_power, u), np.einsum("ib,kmbr->kmir", to_power, w))
        return self._power_form

    def reference(self, x, axis: int):
        """xi = 2 (x - lo) / (hi - lo) - 1 along `axis`, for numbers or Pyomo expressions."""
        lo, hi = self.domain.lower[axis], self.domain.upper[axis]
        return (2 / (hi - lo)) * x - (2 * lo / (hi - lo) + 1)

    def mode_expressions(self, xi1, k: int) -> list:
        """The R modes u_r(xi_1) at time index k, by Horner's rule (no shared subtrees to copy out)."""
        u, _ = self.power_form()
        return [_horner(u[k, :, r], xi1) for r in range(u.shape[-1])]

    def field_expressions(self, modes, xi2, k: int) -> list:
        """The m sensitivities sum_r u_r w_ir(xi_2), given the (named) mode expressions."""
        _, w = self.power_form()
        return [sum(modes[r] * _horner(w[k, i, :, r], xi2) for r in range(w.shape[-1])) for i in range(w.shape[1])]


def check_values(solution, times, domain, n_check=37):
    """Fractions s of an n_check^2 grid offset from the Chebyshev nodes, and hifi g there: (K, m, n, n), NaN at the
    points outside a domain that is not a box."""
    lo, hi = np.array(domain.lower), np.array(domain.upper)
    s = (np.arange(n_check) + 0.5) / n_check
    x1, x2 = np.meshgrid(lo[0] + s * (hi[0] - lo[0]), lo[1] + s * (hi[1] - lo[1]), indexing="ij")
    grid = np.column_stack([x1.ravel(), x2.ravel()])
    inside = np.ones(grid.shape[0], dtype=bool) if domain.is_convex_box() else domain.signed_distance(grid) >= 0
    pts = np.tile(grid[inside], (len(times), 1))
    g = solution.evaluate(pts, np.repeat(times, int(inside.sum()))).g.reshape(len(times), int(inside.sum()), -1)
    out = np.full((len(times), grid.shape[0], g.shape[2]), np.nan)
    out[:, inside] = g
    return s, out.reshape(len(times), n_check, n_check, -1).transpose(0, 3, 1, 2)


def _least_squares(solution, times, degree: int, domain) -> np.ndarray:
    """Chebyshev coefficients (K, m, p+1, p+1) of g on a domain that is not a box, from the field inside it only
    (module docstring): weighted least squares on the (2p+2)^2 Chebyshev-Lobatto grid of its bounding box."""
    lo, hi = np.array(domain.lower), np.array(domain.upper)
    n = 2 * degree + 2
    xi = np.cos(np.pi * np.arange(n) / (n - 1))[::-1]
    x1, x2 = np.meshgrid(lo[0] + (xi + 1) / 2 * (hi[0] - lo[0]), lo[1] + (xi + 1) / 2 * (hi[1] - lo[1]), indexing="ij")
    grid = np.column_stack([x1.ravel(), x2.ravel()])
    inside = domain.signed_distance(grid) >= 0
    read_at = grid.copy()
    read_at[~inside] = domain.nearest_inside(grid[~inside], margin=1e-9)
    g = solution.evaluate(np.tile(read_at, (times.size, 1)), np.repeat(times, grid.shape[0])).g
    g = g.reshape(times.size, grid.shape[0], -1)  # (K, P, m)
    weights = np.where(inside, 1.0, EXTENSION_WEIGHT)
    v = chebyshev.chebvander(xi, degree)  # (n, p+1)
    design = np.einsum("ia,jb->ijab", v, v).reshape(n * n, (degree + 1) ** 2) * weights[:, None]
    rhs = (g * weights[None, :, None]).transpose(1, 0, 2).reshape(n * n, -1)  # (P, K m)
    coefficients = np.linalg.lstsq(design, rhs, rcond=None)[0]  # ((p+1)^2, K m)
    return coefficients.reshape(degree + 1, degree + 1, times.size, -1).transpose(2, 3, 0, 1)


def _horner(coefficients, z):
    expr = float(coefficients[-1])
    for c in coefficients[-2::-1]:
        expr = expr * z + float(c)
    return expr


class _Sampled:
    """A vector field given as a function of position, dressed as a `Solution` for `ChebyshevField.fit`."""

    def __init__(self, function):
        self.function = function

    def evaluate(self, x, t, gradient=False):
        values = self.function(np.atleast_2d(x))
        return FieldValues(y=np.zeros(values.shape[0]), g=values)


def fit_vector_field(function, region: Box, tolerance: float, degree: int = 0, rank: int = 0,
                     degrees=(8, 12, 16, 20, 24, 28, 32, 40)) -> tuple[ChebyshevField, dict]:
    """Chebyshev fit of r functions of position over `region`: the lowest degree, then rank, whose error is
    within `tolerance`. Error: max over an offset 37 x 37 grid of |fit - f|_2 / max |f|_2 (vector norms
    over the r components), i.e. relative to the size of the whole vector, not of each component."""
    sampled = _Sampled(function)
    s = (np.arange(37) + 0.5) / 37
    lo, hi = np.array(region.lower), np.array(region.upper)
    x1, x2 = np.meshgrid(lo[0] + s * (hi[0] - lo[0]), lo[1] + s * (hi[1] - lo[1]), indexing="ij")
    exact = function(np.column_stack([x1.ravel(), x2.ravel()]))  # (P, r)
    size = np.linalg.norm(exact, axis=1).max()

    def error(field):
        approx = field.on_grid(s, s)[0].reshape(exact.shape[1], -1).T  # (P, r)
        return float(np.linalg.norm(approx - exact, axis=1).max() / size) if size > 0 else 0.0

    for p in ((degree,) if degree else degrees):
        full = ChebyshevField.fit(sampled, np.array([0.0]), p, region)
        err = error(full)
        if err <= tolerance or degree:
            break
    best, best_err = full, err
    for q in ((rank,) if rank else range(1, p + 1)):
        if q >= p + 1:
            break
        field = full.compressed(q)
        e = error(field)
        if e <= max(tolerance, err) or rank:
            best, best_err = field, e
            break
    return best, {"degree": best.degree, "rank": min(best.rank, best.degree + 1), "max_rel_error": best_err,
                  "check_points": int(exact.shape[0])}


# -- the surrogate in the pyomo_dae planner's NLP ---------------------------------------------------------------


def declare_coefficients(model, tau: np.ndarray, degree: int, rank: int) -> list:
    """The surrogate's coefficients in power form as NLP parameters, cu (modes) and cw (the m components), at the
    collocation times after tau = 0; returns their indices k (`pin_coefficients` sets them per plan)."""
    import pyomo.environ as pyo  # deferred (all Pyomo imports here): only an NLP needs it

    n = degree + 1
    later = [k for k, t in enumerate(tau) if t > 0.0]  # Radau never uses tau = 0, and g(x, 0) = 0
    m = len(model.P)
    model.cu = pyo.Var(later, range(n), range(rank), initialize=0.0)
    model.cw = pyo.Var(later, range(m), range(n), range(rank), initialize=0.0)
    return later


def pin_coefficients(model, later: list, field: ChebyshevField, degree: int, rank: int) -> None:
    """The coefficients of `field` (power form) into the parameters of `declare_coefficients`."""
    u, w = field.power_form()
    for k in later:
        for a in range(degree + 1):
            for r in range(rank):
                pin(model.cu[k, a, r], u[k, a, r])
                for i in model.P:
                    pin(model.cw[k, i, a, r], w[k, i, a, r])


def field_rows(model, field: ChebyshevField, tau: np.ndarray, degree: int, rank: int, pos) -> None:
    """g_j(t) = sum_r u_r(xi_1) w_ir(xi_2) at vehicle j's position (coordinates `pos` of its state) at every
    collocation time, from the coefficient parameters (Horner's scheme): the rows `model.field`."""
    import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

    t_index = {t: k for k, t in enumerate(tau)}
    cache = {}  # each rule builds all components of a (sensor, time) at once

    def coefficients_u(k, r):
        return [model.cu[k, a, r] for a in range(degree + 1)]

    def coefficients_w(k, i, r):
        return [model.cw[k, i, a, r] for a in range(degree + 1)]

    def modes_rule(mdl, j, t, r):
        k = t_index[t]
        return _horner_of_parameters(coefficients_u(k, r), mdl.field_xi[j, 0, t])

    # Named expressions are written once and shared (the NL writer copies out anything
    # else): the reference coordinates, and the modes u_r(xi_1) used by all m components of g.
    later = [t for t in model.t if t != 0.0]
    model.field_xi = pyo.Expression(model.J, [0, 1], later,
                                    rule=lambda mdl, j, a, t: field.reference(mdl.s[j, pos[a], t], a))
    model.field_modes = pyo.Expression(model.J, later, range(rank), rule=modes_rule)

    def field_rule(mdl, j, i, t):
        if t == 0.0:
            return pyo.Constraint.Skip
        k = t_index[t]
        if ("g", j, t) not in cache:
            xi2 = mdl.field_xi[j, 1, t]
            cache["g", j, t] = [sum(mdl.field_modes[j, t, r] * _horner_of_parameters(coefficients_w(k, c, r), xi2)
                                    for r in range(rank)) for c in mdl.P]
        return mdl.g[j, i, t] == cache["g", j, t][i]

    model.field = pyo.Constraint(model.J, model.P, model.t, rule=field_rule)


def _horner_of_parameters(coefficients, z):
    """Horner's scheme over coefficients that are NLP parameters (`_horner` makes numbers constants)."""
    expr = coefficients[-1]
    for c in coefficients[-2::-1]:
        expr = expr * z + c
    return expr
