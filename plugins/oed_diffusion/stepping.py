"""Crank-Nicolson steps of the diffusion model's state and sensitivities (the scheme, its lagged sensitivities and
Rannacher's start are described in `oed_diffusion.model`), and what the adjoint sweep reuses of them (`Stepping`)."""

from __future__ import annotations

from typing import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from oed.core.model import Actuator, Discretization
from oed.errors import SolverError
from oed_diffusion.solution import DiffusionSolution

# Fill-reducing column ordering of the LU of I - dt/2 A (see `crank_nicolson`)
PERMC_SPEC = "MMD_AT_PLUS_A"


def crank_nicolson(model, theta: np.ndarray, horizon: float, actuators: Sequence[Actuator]) -> DiffusionSolution:
    """One solve of `model` (a `Diffusion2D`) on its grid at a checked theta, horizon and actuators."""
    n, nt = model.nx, model.nt
    dt = horizon / nt
    half = dt / 2
    ops = model.operators()
    a = sum(t * op for t, op in zip(theta, ops))
    try:
        # Minimum degree on A + A^T: 40% fewer LU nonzeros than the default COLAMD on this
        # 5-point matrix (measured by benchmarks/bench_sensitivities.py), and so faster solves.
        matrix = (sp.identity(n * n, format="csc") - half * a).tocsc()
        lu = splu(matrix, permc_spec=PERMC_SPEC)
    except RuntimeError as exc:  # e.g. an exactly singular matrix
        raise SolverError(f"the Crank-Nicolson matrix I - dt/2 A(theta) cannot be factorized for theta = "
                          f"{theta.tolist()} ({exc})") from None
    stack, stack_t, symmetric = model._stacked_operators()
    # I - dt/2 A is symmetric with the A_i (-D^T diag(phi) D), and then its LU solves the adjoint's
    # transposed systems as they are: SuperLU's transposed solve handles one column at a time
    stepping = Stepping(matrix, lu, "N" if symmetric else "T", stack, stack_t, dt, model.nodes[1:-1],
                        min(model.startup_steps, nt - 1), model.store_every)
    x1, x2 = np.meshgrid(model.nodes[1:-1], model.nodes[1:-1], indexing="ij")
    x1, x2 = x1.ravel(), x2.ravel()
    every = model.store_every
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

    startup = min(model.startup_steps, nt - 1)  # the last step is Crank-Nicolson's: it closes the lag below
    y = np.zeros(n * n)  # y^k
    for k in range(startup):  # Rannacher's start: two backward-Euler steps of dt/2 per step
        for t_new in (steps[k] + half, steps[k + 1]):
            y = lu.solve(y + half * model._source(t_new, actuators, x1, x2))
            g_old = lu.solve(np.asfortranarray(g_old + half * stepping.apply_operators(y)))
        y_old = y
        store(k + 1, 0, y)
        for i in range(m):
            store(k + 1, 1 + i, g_old[:, i])
    # g_old = g^startup, y_old = y = y^startup: one Crank-Nicolson step of the state alone, then the lagged loop
    f_old = model._source(steps[startup], actuators, x1, x2)
    f_new = model._source(steps[startup + 1], actuators, x1, x2)
    if startup == 0:
        y = lu.solve(half * (f_old + f_new))  # y^1 (y^0 = 0)
    else:
        y = lu.solve(2 * y + half * (f_old + f_new)) - y
    store(startup + 1, 0, y)
    for k in range(startup + 1, nt):  # solve [y^{k+1}, g^k] at once
        f_old, f_new = f_new, model._source(steps[k + 1], actuators, x1, x2)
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
        grid={"nx": n, "nt": nt, "h": round(model.h, 6), "dt": round(dt, 6)},
        order_space=2,
        order_time=2,
        notes="sensitivities: exact derivative of the discrete scheme"
              + (f"; Rannacher start: the first {startup} steps as {2 * startup} backward-Euler half steps"
                 if startup else "")
              + (f"; fields kept every {every} steps (linear in time between them)" if every > 1 else ""),
    )
    return DiffusionSolution(times, np.moveaxis(fields, 3, 1), theta, model.parameter_names, discretization,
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
