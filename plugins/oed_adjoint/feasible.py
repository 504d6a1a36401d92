"""The feasible set of a reduced-space design: the path knots of every designed vehicle, exactly constrained.

Variables z are the knots x_{j,k} (k = 0..K) of every designed vehicle j at the
times t_k = t0 + k (tf - t0) / K of the window, stacked vehicle by vehicle, then
knot by knot, then coordinate. A path is linear between its knots (a `Path`):
the control u = dx/dt of eq. 55 is constant on each of the K intervals. Every
constraint below holds for the whole continuous path, not only at the knots:

- speed (eqs. 12, 21, 56): lower_c dt <= x_{k+1,c} - x_{k,c} <= upper_c dt, linear rows;
- region (eqs. 13-15, 22-24), an axis-aligned box: bounds on every knot (a piecewise
  linear path lies in a convex box when its knots do);
- region not a box (a polygon domain with holes, obstacles cut out; eqs. 13-15 with b = -sd): the bounds above
  hold the knots in its bounding box, and on the same sample times as below the signed distance sd to the
  region's boundary (1-Lipschitz, > 0 inside) gives the rows sd(x(s_i)) - L_i/2 >= 0 and
  sd(x(s_{i+1})) - L_i/2 >= 0 with L_i = |x(s_{i+1}) - x(s_i)|: every point of the segment between two samples
  lies within L_i/2 of one of them, so sd >= 0 on the whole path (knots and segments), conservative by at most
  L_i/2 (a quarter of a knot step with the default 4 subdivisions). The rows are smooth wherever the nearest
  boundary point is unique (always near a wall; exact gradients from shapely's nearest point);
- fixed start (eqs. 17-18 and 30-31 with a given start): lower = upper bound on the first knot;
- minimum distance R between two vehicles (eq. 16) and keep-out discs (eq. 14 with
  b = r^2 - |x - c|^2): on sample times s_0 < s_1 < ... (the knot times, each
  interval subdivided, plus the knots of the given paths involved) every path is
  linear between consecutive samples, so the squared distance q(s) = |d(s)|^2 is a
  convex quadratic there, q(tau) = (1 - tau) q_i + tau q_{i+1} - tau (1 - tau) L_i^2 with
  L_i = |d(s_{i+1}) - d(s_i)|, whose minimum is at least min(q_i, q_{i+1}) - L_i^2 / 4.
  The two smooth rows q_i - L_i^2/4 >= R^2 and q_{i+1} - L_i^2/4 >= R^2 per interval
  therefore keep q >= R^2 at every time; they are exact when the two vehicles do not
  move relative to each other and conservative by at most L_i^2/4 otherwise.

`projected_gradient_norm` is the first-order optimality measure reported with
every reduced-space design (its definition is in its docstring).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import nnls

from oed.core.geometry import Path, Window
from oed.core.problem import DesignProblem, Vehicle
from oed.errors import InputError


# Feasible on the continuous paths means within this (length, or speed) of every constraint: the solvers' own
# roundoff on the constraints is ~1e-12 (SLSQP) and ~1e-10 (Ipopt with constr_viol_tol 1e-10).
FEASIBILITY_TOLERANCE = 1e-8
# L_i = sqrt(|step|^2 + floor^2) in the wall rows: differentiable at rest, conservative by floor / 2
WALL_LENGTH_FLOOR = 1e-9


@dataclass
class Separation:
    """Rows q_i - L_i^2/4 >= R^2 for a pair of paths (or a path and a fixed centre) at the sample times."""

    label: str  # e.g. "a1-a2", "a1-s1", "a1-keep_out[0]"
    field: str  # the case-file field that asks for it
    radius: float
    first: int  # designed vehicle index
    second: int | None  # designed vehicle index, or None for a given path / fixed point
    other: Path | None  # the given vehicle's path or the disc's centre (a static path)
    other_at_samples: np.ndarray | None = None  # its positions (S, d) at the sample times


@dataclass
class FeasibleSet:
    """Knots, bounds, linear speed rows and the separation rows of a design on a window."""

    problem: DesignProblem
    window: Window
    segments: int
    subdivisions: int
    fixed: np.ndarray  # (N,) bool: start knot pinned
    starts: np.ndarray  # (N, d): the pinned starts (where fixed)
    times: np.ndarray = field(init=False)
    samples: np.ndarray = field(init=False)
    separations: list = field(init=False)

    def __post_init__(self):
        problem = self.problem
        self.vehicles = problem.designed
        self.n_vehicles = len(self.vehicles)
        self.dim = problem.model.domain.dim
        self.times = np.linspace(self.window.t0, self.window.tf, self.segments + 1)
        self.n_knots = self.segments + 1
        self.size = self.n_vehicles * self.n_knots * self.dim
        self.lower, self.upper = self._bounds()
        self.speed_rows, self.speed_low, self.speed_high = self._speed_rows()
        self.separations = []
        extra_times = []
        for a, b, radius, fld in self._pairs():
            if isinstance(b, Vehicle):
                extra_times.append(b.path.times)
            self.separations.append((a, b, radius, fld))
        self.samples = self._sample_times(extra_times)
        self.sample_weights = Path(self.times, np.zeros((self.n_knots, 1))).interpolation_weights(self.samples)
        self.separations = [self._separation(*s) for s in self.separations]
        self.walls = [j for j, v in enumerate(self.vehicles) if not v.region.is_convex_box()]

    # -- layout ------------------------------------------------------------------

    def index(self, j: int) -> slice:
        n = self.n_knots * self.dim
        return slice(j * n, (j + 1) * n)

    def positions(self, z: np.ndarray) -> np.ndarray:
        """Knots (N, K+1, d) of z."""
        return np.asarray(z, dtype=float).reshape(self.n_vehicles, self.n_knots, self.dim)

    def flatten(self, positions: np.ndarray) -> np.ndarray:
        return np.asarray(positions, dtype=float).reshape(-1)

    def free(self) -> np.ndarray:
        """Columns not pinned by lower = upper bounds."""
        return self.upper > self.lower

    # -- bounds and speed rows -------------------------------------------------------

    def _bounds(self):
        lower = np.empty((self.n_vehicles, self.n_knots, self.dim))
        upper = np.empty_like(lower)
        for j, v in enumerate(self.vehicles):
            lower[j] = v.region.lower
            upper[j] = v.region.upper
            if self.fixed[j]:
                lower[j, 0] = upper[j, 0] = self.starts[j]
        return lower.ravel(), upper.ravel()

    def _speed_rows(self):
        """x_{k+1,c} - x_{k,c} in [lower_c dt, upper_c dt]: one sparse-as-dense row per vehicle, interval, axis."""
        dt = np.diff(self.times)
        rows, low, high = [], [], []
        for j, v in enumerate(self.vehicles):
            bounds = v.dynamics.control_bounds
            for k in range(self.segments):
                for c in range(self.dim):
                    row = np.zeros(self.size)
                    base = self.index(j).start
                    row[base + (k + 1) * self.dim + c] = 1.0
                    row[base + k * self.dim + c] = -1.0
                    rows.append(row)
                    low.append(bounds.lower[c] * dt[k])
                    high.append(bounds.upper[c] * dt[k])
        return np.array(rows).reshape(-1, self.size), np.array(low), np.array(high)

    # -- separations -------------------------------------------------------------

    def _pairs(self):
        """(designed index, designed index | given Vehicle | (centre,), radius, field) for every separation asked."""
        problem = self.problem
        out = []
        separations = problem.separations()
        for i in range(len(self.vehicles)):
            out += [s for s in separations if s[0] == i]
            for k, (centre, radius) in enumerate(problem.keep_out):
                out.append((i, (np.asarray(centre, dtype=float),), radius, f"design.keep_out[{k}]"))
        return out

    def _sample_times(self, extra_times) -> np.ndarray:
        fine = np.linspace(self.window.t0, self.window.tf, self.segments * self.subdivisions + 1)
        inner = [t[(t > self.window.t0) & (t < self.window.tf)] for t in extra_times]
        return np.unique(np.concatenate([fine, *inner])) if inner else fine

    def _separation(self, a, b, radius, fld) -> Separation:
        names = [v.name for v in self.vehicles]
        if isinstance(b, tuple):
            other, label = Path.static(b[0]), f"{names[a]}-{fld.removeprefix('design.')}"
        elif isinstance(b, Vehicle):
            other, label = b.path, f"{names[a]}-{b.name}"
        else:
            return Separation(f"{names[a]}-{names[b]}", fld, radius, a, b, None)
        return Separation(label, fld, radius, a, None, other, other.position(self.samples))

    def _relative(self, z, s: Separation):
        """d(s_i) at the samples (S, d) and its Jacobian pieces (weights on the two vehicles' knots)."""
        p = self.positions(z)
        xa = self.sample_weights @ p[s.first]
        xb = self.sample_weights @ p[s.second] if s.second is not None else s.other_at_samples
        return xa - xb

    def separation_values(self, z: np.ndarray) -> np.ndarray:
        """All separation rows (>= 0 when feasible): q_i - L_i^2/4 - R^2 and q_{i+1} - L_i^2/4 - R^2."""
        out = []
        for s in self.separations:
            d = self._relative(z, s)
            q = np.sum(d**2, axis=1)
            l2 = np.sum(np.diff(d, axis=0) ** 2, axis=1)
            out.append(np.concatenate([q[:-1] - l2 / 4, q[1:] - l2 / 4]) - s.radius**2)
        return np.concatenate(out) if out else np.zeros(0)

    def separation_jacobian(self, z: np.ndarray) -> np.ndarray:
        rows = []
        w = self.sample_weights
        for s in self.separations:
            d = self._relative(z, s)
            dd = np.diff(d, axis=0)
            wd = np.diff(w, axis=0)
            # d/dz of q_i - |d_{i+1} - d_i|^2 / 4 for the first vehicle's knots (coordinate c):
            # 2 d_i,c w_i - (dd_i,c / 2) (w_{i+1} - w_i)
            for first_rows in (slice(0, -1), slice(1, None)):
                block = np.zeros((dd.shape[0], self.size))
                for c in range(self.dim):
                    coeff = 2 * d[first_rows, c][:, None] * w[first_rows] - 0.5 * dd[:, c][:, None] * wd
                    cols_a = self.index(s.first).start + np.arange(self.n_knots) * self.dim + c
                    block[:, cols_a] += coeff
                    if s.second is not None:
                        cols_b = self.index(s.second).start + np.arange(self.n_knots) * self.dim + c
                        block[:, cols_b] -= coeff
                rows.append(block)
        return np.concatenate(rows) if rows else np.zeros((0, self.size))

    # -- regions that are not boxes ---------------------------------------------------

    def _wall_pieces(self, z, j):
        x = self.sample_weights @ self.positions(z)[j]  # (S, d)
        step = np.diff(x, axis=0)
        length = np.sqrt(np.sum(step**2, axis=1) + WALL_LENGTH_FLOOR**2)
        return x, step, length

    def wall_values(self, z: np.ndarray) -> np.ndarray:
        """sd(x(s_i)) - L_i/2 and sd(x(s_{i+1})) - L_i/2 for every vehicle whose region is not a box (>= 0 feasible)."""
        out = []
        for j in self.walls:
            x, _, length = self._wall_pieces(z, j)
            sd = self.vehicles[j].region.signed_distance(x)
            out.append(np.concatenate([sd[:-1] - length / 2, sd[1:] - length / 2]))
        return np.concatenate(out) if out else np.zeros(0)

    def wall_jacobian(self, z: np.ndarray) -> np.ndarray:
        rows = []
        w = self.sample_weights
        wd = np.diff(w, axis=0)
        for j in self.walls:
            x, step, length = self._wall_pieces(z, j)
            g = self.vehicles[j].region.signed_distance_gradient(x)  # (S, d)
            cols = self.index(j).start + np.arange(self.n_knots)[:, None] * self.dim + np.arange(self.dim)
            for ends in (slice(0, -1), slice(1, None)):
                block = np.zeros((step.shape[0], self.size))
                for c in range(self.dim):
                    block[:, cols[:, c]] = g[ends, c][:, None] * w[ends] - 0.5 * (step[:, c] / length)[:, None] * wd
                rows.append(block)
        return np.concatenate(rows) if rows else np.zeros((0, self.size))

    def admissible(self, z: np.ndarray) -> np.ndarray:
        """z with every vehicle whose region is not a box made to satisfy its wall rows: a free first knot moved to
        the nearest point inside, then each knot whose interval would break a row held at the previous knot (a
        halt, which every speed bound admitting rest allows). Turns any guess into a start that stays inside."""
        p = self.positions(np.array(z, dtype=float)).copy()
        fraction = np.linspace(0.0, 1.0, self.subdivisions + 1)[:, None]
        for j in self.walls:
            region = self.vehicles[j].region
            if not self.fixed[j]:
                p[j, 0] = region.nearest_inside(p[j, :1], margin=1e-6)[0]
            elif region.signed_distance(p[j, :1])[0] < 0:
                raise InputError(self.vehicles[j].where, f"start {p[j, 0].tolist()} lies outside the region {region}")
            for k in range(1, self.n_knots):
                a, b = p[j, k - 1], p[j, k]
                pieces = a + fraction * (b - a)
                half = np.linalg.norm(b - a) / self.subdivisions / 2
                if np.any(region.signed_distance(pieces) < half):
                    p[j, k] = a
        return self.flatten(p)

    # -- checks --------------------------------------------------------------------

    def violation(self, z: np.ndarray) -> float:
        """The largest amount by which z breaks a row of the NLP (box, speed, separation or wall rows; 0 if none)."""
        worst = [np.max(self.lower - z, initial=0.0), np.max(z - self.upper, initial=0.0)]
        if self.speed_rows.size:
            speed = self.speed_rows @ z
            worst += [np.max(self.speed_low - speed, initial=0.0), np.max(speed - self.speed_high, initial=0.0)]
        worst += [np.max(-self.separation_values(z), initial=0.0), np.max(-self.wall_values(z), initial=0.0)]
        return float(max(worst))

    def project_into_box(self, z: np.ndarray) -> np.ndarray:
        return np.clip(z, self.lower, self.upper)

    def dense_report(self, positions: np.ndarray, samples: int = 2001) -> dict:
        """The constraints on the continuous paths, checked at `samples` times (not only at knots)."""
        t = np.linspace(self.window.t0, self.window.tf, samples)
        paths = [Path(self.times, positions[j]) for j in range(self.n_vehicles)]
        at = np.array([p.position(t) for p in paths])
        report = {"samples": samples}
        region = 0.0
        speed = 0.0
        segments_inside = True
        for j, v in enumerate(self.vehicles):
            lo, hi = np.array(v.region.lower), np.array(v.region.upper)
            region = max(region, float(np.max(np.maximum(lo - at[j], at[j] - hi))))
            if j in self.walls:  # the dense samples' distance outside, and every knot and segment exactly
                region = max(region, float(np.max(-v.region.signed_distance(at[j]))))
                segments_inside &= bool(np.all(v.region.contains_path(positions[j], FEASIBILITY_TOLERANCE)))
            u = np.diff(positions[j], axis=0) / np.diff(self.times)[:, None]
            b = v.dynamics.control_bounds
            speed = max(speed, float(np.max(np.maximum(np.array(b.lower) - u, u - np.array(b.upper)))))
        report["region_excess"] = max(region, 0.0)
        report["speed_excess"] = max(speed, 0.0)
        report["segments_inside"] = segments_inside
        worst = {}
        for s in self.separations:
            xb = at[s.second] if s.second is not None else s.other.position(t)
            gap = float(np.min(np.linalg.norm(at[s.first] - xb, axis=1)))
            worst[s.label] = {"min_distance": gap, "required": s.radius, "field": s.field}
        report["separations"] = worst
        tol = FEASIBILITY_TOLERANCE
        report["feasible"] = bool(report["region_excess"] <= tol and report["speed_excess"] <= tol and segments_inside
                                  and all(v["min_distance"] >= v["required"] - tol for v in worst.values()))
        report["tolerance"] = tol
        return report

    def projected_gradient_norm(self, z: np.ndarray, gradient: np.ndarray, active_tolerance: float = 1e-6) -> dict:
        """First-order optimality of z: the gradient projected on the feasible directions.

        With A the constraints active at z (a bound, speed row or separation row whose
        slack is at most `active_tolerance`, in its own units: length for bounds and speed
        rows, squared length for separations) and n_a their inward normals (the gradients
        of the rows written as c_a(z) >= 0), and F the free columns (not pinned by
        lower = upper bounds),

            pgn = min_{lambda >= 0} || P_F ( grad Psi - sum_a lambda_a n_a ) ||_2,

        the distance of grad Psi from the cone of the active normals, which by Moreau's
        decomposition is the norm of the projection of -grad Psi on the linearized
        tangent cone: 0 exactly at a KKT point (with multipliers lambda), and the
        steepest first-order descent rate along feasible directions otherwise. Units:
        Psi per unit length of a knot coordinate. `gradient_norm` is || P_F grad Psi ||
        for comparison; `relative` is their ratio.
        """
        z = np.asarray(z, dtype=float)
        g = np.asarray(gradient, dtype=float)
        free = self.free()
        normals, labels = [], []
        low_slack, up_slack = z - self.lower, self.upper - z
        for i in np.flatnonzero(free & (low_slack <= active_tolerance)):
            normals.append(np.eye(1, self.size, i)[0])
            labels.append("bound")
        for i in np.flatnonzero(free & (up_slack <= active_tolerance)):
            normals.append(-np.eye(1, self.size, i)[0])
            labels.append("bound")
        if self.speed_rows.size:
            value = self.speed_rows @ z
            for i in np.flatnonzero(value - self.speed_low <= active_tolerance):
                normals.append(self.speed_rows[i])
                labels.append("speed")
            for i in np.flatnonzero(self.speed_high - value <= active_tolerance):
                normals.append(-self.speed_rows[i])
                labels.append("speed")
        if self.separations:
            values = self.separation_values(z)
            jac = self.separation_jacobian(z)
            for i in np.flatnonzero(values <= active_tolerance):
                normals.append(jac[i])
                labels.append("separation")
        if self.walls:
            values = self.wall_values(z)
            jac = self.wall_jacobian(z)
            for i in np.flatnonzero(values <= active_tolerance):
                normals.append(jac[i])
                labels.append("region")
        g_free = g[free]
        if normals:
            n = np.array(normals)[:, free].T  # (free, active)
            lam, residual = nnls(n, g_free, maxiter=50 * max(n.shape))
        else:
            residual = float(np.linalg.norm(g_free))
        norm = float(np.linalg.norm(g_free))
        return {"projected_gradient_norm": float(residual), "gradient_norm": norm,
                "relative": float(residual / norm) if norm > 0 else 0.0,
                "active": {k: labels.count(k) for k in ("bound", "speed", "separation", "region")},
                "active_tolerance": active_tolerance, "free_variables": int(free.sum())}


def check_vehicles(problem: DesignProblem, planner: str) -> None:
    """The reduced-space parametrization needs velocity-controlled vehicles (dx/dt = u, eq. 55)."""
    rng = np.random.default_rng(0)
    for v in problem.designed:
        dyn = v.dynamics
        d = problem.model.domain.dim
        ok = len(dyn.state_names) == d and tuple(dyn.position_indices) == tuple(range(d)) and len(dyn.control_names) == d
        if ok:
            s, u = rng.normal(size=d), rng.normal(size=d)
            ok = np.allclose(np.asarray(dyn.rhs(s, u), dtype=float), u)
        if not ok:
            where = "design.vehicle" if v.role == "sensor" else "design.actuators.vehicle"
            raise InputError(where, f"the {planner} planner parametrizes paths by their knots and needs a velocity-"
                             f"controlled vehicle (dx/dt = u: single_integrator), got {dyn.name!r}")
