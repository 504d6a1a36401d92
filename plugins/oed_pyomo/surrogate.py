"""A smooth representation of the sensitivity field for the NLP.

At each collocation time t_k the high-fidelity sensitivities are interpolated
in space by a tensor-product Chebyshev polynomial of degree p,

    g_i(x, t_k) ~ sum_{a,b <= p} C[k, i, a, b] T_a(xi_1) T_b(xi_2),  xi = 2 (x - lo) / (hi - lo) - 1,

at the (p+1)^2 Chebyshev-Lobatto points. A polynomial is C-infinity in x, so
Ipopt sees exact first and second derivatives. Its error against the
high-fidelity solution is measured on an independent grid (`error`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.polynomial import chebyshev

from oed.model import Box, Solution


@dataclass
class ChebyshevField:
    times: np.ndarray  # (K,)
    coefficients: np.ndarray  # (K, m, p+1, p+1)
    domain: Box

    @property
    def degree(self) -> int:
        return self.coefficients.shape[-1] - 1

    @classmethod
    def fit(cls, solution: Solution, times: np.ndarray, degree: int, domain: Box) -> "ChebyshevField":
        times = np.asarray(times, dtype=float)
        xi = np.cos(np.pi * np.arange(degree + 1) / degree)[::-1]  # Chebyshev-Lobatto points
        lo, hi = np.array(domain.lower), np.array(domain.upper)
        x1, x2 = np.meshgrid(lo[0] + (xi + 1) / 2 * (hi[0] - lo[0]), lo[1] + (xi + 1) / 2 * (hi[1] - lo[1]), indexing="ij")
        n = x1.size
        points = np.tile(np.column_stack([x1.ravel(), x2.ravel()]), (times.size, 1))
        g = solution.evaluate(points, np.repeat(times, n)).g  # (K*n, m)
        g = g.reshape(times.size, degree + 1, degree + 1, -1).transpose(0, 3, 1, 2)
        v_inv = np.linalg.inv(chebyshev.chebvander(xi, degree))
        coefficients = np.einsum("ak,tmkl,bl->tmab", v_inv, g, v_inv)
        return cls(times, coefficients, domain)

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
        return np.einsum("ia,tmab,jb->tmij", v1, self.coefficients, v2)

    def error(self, solution: Solution, n_check: int = 37, _exact=None) -> dict:
        """Max |g_surrogate - g_hifi| on an offset grid at every fitted time, relative to max |g_hifi|."""
        s, exact = _exact if _exact is not None else check_values(solution, self.times, self.domain, n_check)
        approx = self.on_grid(s, s)
        scale = np.abs(exact).max(axis=(0, 2, 3))
        rel = np.abs(approx - exact).max(axis=(0, 2, 3)) / np.where(scale > 0, scale, 1.0)
        return {"degree": self.degree, "max_rel_error": float(rel.max()), "per_parameter": rel.tolist(),
                "check_points": int(exact.shape[0] * s.size**2)}

    @classmethod
    def fit_to_tolerance(cls, solution, times, domain, tolerance=1e-3, degrees=(12, 16, 20, 24, 28, 32, 40)):
        """The lowest listed degree whose measured relative error is within `tolerance`."""
        exact = check_values(solution, times, domain)
        for degree in degrees:
            field = cls.fit(solution, times, degree, domain)
            err = field.error(solution, _exact=exact)
            if err["max_rel_error"] <= tolerance:
                break
        return field, err

    def monomial_coefficients(self) -> np.ndarray:
        """The same polynomials in the power basis of xi: (K, m, p+1, p+1)."""
        n = self.degree + 1
        to_power = np.zeros((n, n))  # column a: T_a in the power basis
        for a in range(n):
            to_power[: a + 1, a] = chebyshev.cheb2poly(np.eye(n)[a])[: a + 1]
        return np.einsum("ia,jb,tmab->tmij", to_power, to_power, self.coefficients)

    def pyomo_expressions(self, x1, x2, k: int):
        """The m sensitivities at Pyomo expressions (x1, x2) and fitted time index k.

        Nested Horner form in the power basis: a tree of (p+1)^2 multiply-adds
        with no shared subexpressions, which the NL writer would otherwise copy
        out exponentially (the Chebyshev recurrence shares every term). Powers
        of xi in [-1, 1] lose at most ~2^p * 1e-16 relative, below 1e-9 for p <= 30.
        """
        if not hasattr(self, "_monomial"):
            self._monomial = self.monomial_coefficients()
        lo, hi = np.array(self.domain.lower), np.array(self.domain.upper)
        z1 = (2 / (hi[0] - lo[0])) * x1 - (2 * lo[0] / (hi[0] - lo[0]) + 1)
        z2 = (2 / (hi[1] - lo[1])) * x2 - (2 * lo[1] / (hi[1] - lo[1]) + 1)
        return [_horner2(c, z1, z2) for c in self._monomial[k]]


def check_values(solution, times, domain, n_check=37):
    """Fractions s of an n_check^2 grid offset from the Chebyshev nodes, and hifi g there: (K, m, n, n)."""
    lo, hi = np.array(domain.lower), np.array(domain.upper)
    s = (np.arange(n_check) + 0.5) / n_check
    x1, x2 = np.meshgrid(lo[0] + s * (hi[0] - lo[0]), lo[1] + s * (hi[1] - lo[1]), indexing="ij")
    pts = np.tile(np.column_stack([x1.ravel(), x2.ravel()]), (len(times), 1))
    g = solution.evaluate(pts, np.repeat(times, x1.size)).g
    return s, g.reshape(len(times), n_check, n_check, -1).transpose(0, 3, 1, 2)


def _horner(coefficients, z):
    expr = float(coefficients[-1])
    for c in coefficients[-2::-1]:
        expr = expr * z + float(c)
    return expr


def _horner2(c, z1, z2):
    """sum_ab c[a, b] z1^a z2^b as Horner in z2 of Horner polynomials in z1."""
    expr = _horner(c[:, -1], z1)
    for b in range(c.shape[1] - 2, -1, -1):
        expr = expr * z2 + _horner(c[:, b], z1)
    return expr
