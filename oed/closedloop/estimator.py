"""The estimator interface of the online experiment (section 5.1) and its product, the `Estimate`."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from oed.closedloop.measurements import Measurements
from oed.core.model import Solution

__all__ = ["Estimate", "Estimator"]


@dataclass(frozen=True)
class Estimate:
    """One re-estimation of theta.

    On success, theta_hat is the estimate, covariance its approximate
    covariance (for least squares (J^T J)^-1 there) and solution the model's
    `Solution` at theta_hat (reuse it: it is the fit's own solve). On failure
    (success False, status names why), theta_hat, covariance and solution are
    those of the previous estimate, kept, and `attempted` is where the failed
    fit stopped.

    residual_norm is ||r|| of the standardized residuals at theta_hat over all
    n_data samples; iterations counts accepted steps, evaluations the residual
    evaluations, solves the PDE solves among them (pde_seconds their time),
    rejected the trial points outside the admissible set or where the solver
    failed (no solve).

    information is the Fisher information of the n_data samples at theta_hat,
    J^T J of the standardized residuals (= `oed.closedloop.measurements.sample_information`),
    when the estimator has it at hand (None otherwise, and on failure): the loop
    takes it as the next plan's prior instead of computing it again.
    """

    theta_hat: np.ndarray
    covariance: np.ndarray | None
    success: bool
    status: str
    message: str
    residual_norm: float
    n_data: int
    iterations: int
    evaluations: int
    solves: int
    rejected: int
    seconds: float
    solution: Solution | None
    attempted: np.ndarray | None = None
    pde_seconds: float = 0.0
    information: np.ndarray | None = None

    @property
    def standard_errors(self) -> np.ndarray | None:
        return None if self.covariance is None else np.sqrt(np.diag(self.covariance))

    @property
    def reduced_chi2(self) -> float:
        """||r||^2 / (n - m): about 1 when the model fits and the sigmas are right."""
        dof = self.n_data - self.theta_hat.size
        return self.residual_norm**2 / dof if dof > 0 else math.nan

    def summary(self) -> str:
        errors = self.standard_errors
        if errors is None:
            theta = ", ".join(f"{v:.6g}" for v in self.theta_hat)
        else:
            theta = ", ".join(f"{v:.6g} +- {e:.2g}" for v, e in zip(self.theta_hat, errors))
        state = "ok" if self.success else "FAILED, previous estimate kept"
        return (f"theta = ({theta}) [{state}: {self.status}] |r| = {self.residual_norm:.4g} "
                f"over {self.n_data} samples, "
                f"{self.iterations} iterations, {self.solves} solves, {self.rejected} rejected, {self.seconds:.2f} s")

    def to_dict(self) -> dict:
        """Everything but the solution, as plain JSON values (a checkpoint's record)."""
        return {"theta_hat": self.theta_hat.tolist(),
                "covariance": None if self.covariance is None else np.asarray(self.covariance).tolist(),
                "success": self.success, "status": self.status, "message": self.message,
                "residual_norm": self.residual_norm, "n_data": self.n_data, "iterations": self.iterations,
                "evaluations": self.evaluations, "solves": self.solves, "rejected": self.rejected,
                "seconds": self.seconds, "pde_seconds": self.pde_seconds,
                "attempted": None if self.attempted is None else np.asarray(self.attempted).tolist(),
                "information": None if self.information is None else np.asarray(self.information).tolist()}

    @classmethod
    def from_dict(cls, data: dict, solution: Solution | None = None) -> "Estimate":
        return cls(np.array(data["theta_hat"], dtype=float),
                   None if data["covariance"] is None else np.array(data["covariance"], dtype=float),
                   bool(data["success"]), data["status"], data["message"],
                   math.nan if data["residual_norm"] is None else float(data["residual_norm"]), int(data["n_data"]),
                   int(data["iterations"]), int(data["evaluations"]), int(data["solves"]), int(data["rejected"]),
                   float(data["seconds"]), solution,
                   None if data.get("attempted") is None else np.array(data["attempted"], dtype=float),
                   float(data.get("pde_seconds", 0.0)),
                   None if data.get("information") is None else np.array(data["information"], dtype=float))


class Estimator(ABC):
    """Re-estimation of theta from all data so far (section 5.1): ``setup()``, ``make_step(new data)`` per segment.

    `data` holds every sample given so far; `estimate` is the last successful
    `Estimate` (None before one), from which the next step starts.
    """

    data: Measurements
    estimate: Estimate | None

    @property
    @abstractmethod
    def theta(self) -> np.ndarray:
        """The current estimate: theta0 until a step succeeds."""

    @abstractmethod
    def setup(self) -> "Estimator":
        """Forget all data."""

    @abstractmethod
    def make_step(self, measurements: Measurements) -> Estimate:
        """Add the new measurements and re-estimate; a failed fit returns success False and keeps the previous one."""

    @abstractmethod
    def restore(self, data: Measurements, estimate: Estimate | None) -> None:
        """After `setup`, continue from `data` and the last successful `estimate` (a checkpoint's)."""
