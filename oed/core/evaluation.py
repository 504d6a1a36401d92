"""Evaluate sensors at high fidelity: PDE solve -> FIM (eq. 8) -> every criterion, each with its estimated error.

The error against the converged model is the model's own estimate (`PDEModel.fim_error`, `oed.core.fim_error`);
None for a model that offers none.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from oed.core.fim import fisher_information
from oed.core.fleet import Sensor
from oed.core.geometry import Window
from oed.core.model import Solution
from oed.core.problem import criteria_values
from oed.errors import SolverError
from oed.core.fim_error import FIMError, estimate_for


@dataclass
class Evaluation:
    fim: np.ndarray
    criteria: dict[str, float | None]
    discretization: str
    seconds: float
    error: FIMError | None = None  # the estimated error of `fim` and of each criterion

    @property
    def rank(self) -> int:
        """The numerical rank of the FIM (singular values above its largest x size x machine epsilon)."""
        return int(np.linalg.matrix_rank(self.fim))

    def to_dict(self) -> dict:
        out = {
            "fim": self.fim.tolist(),
            "fim_rank": self.rank,
            "singular": self.rank < self.fim.shape[0],
            "criteria": self.criteria,
            "discretization": self.discretization,
            "seconds": round(self.seconds, 4),
            "error": None if self.error is None else self.error.to_dict(),
        }
        undefined = [name for name, value in self.criteria.items() if value is None]
        if undefined:
            out["note"] = (f"criteria {', '.join(undefined)} are null: the FIM (rank {self.rank} of "
                           f"{self.fim.shape[0]}) is singular for them; these sensors cannot identify every parameter")
        return out


def evaluate_sensors(solution: Solution, sensors: Sequence[Sensor], criteria: dict,
                     window: Window | None = None, model=None, error: FIMError | None = None) -> Evaluation:
    """FIM and criteria of the sensors; with the `model` that solved `solution`, their estimated errors too
    (or with `error`, that estimate of this FIM: a tolerance's last round made it)."""
    start = time.perf_counter()
    fim = fisher_information(solution, sensors, window)
    if not np.all(np.isfinite(fim)):  # never reported as if it were a FIM
        raise SolverError(f"the FIM has non-finite entries ({fim.tolist()}): the solution or the sensors' sigma "
                          f"are outside the range double precision holds")
    if error is not None:
        error.with_criteria(criteria)
    else:
        error = estimate_for(model, solution, lambda s: fisher_information(s, sensors, window), criteria, fim)
    discretization = solution.discretization.describe(None if error is None else error.describe_orders())
    return Evaluation(fim, criteria_values(fim, criteria), discretization, time.perf_counter() - start, error)


def evaluate_case(case, criteria: dict) -> tuple[Evaluation, Solution]:
    """The case's sensors on their given paths, driven by its actuators on theirs."""
    start = time.perf_counter()
    met = case.model.meet_tolerance(lambda s: fisher_information(s, case.sensors), case.theta, case.horizon,
                                    case.actuators)  # a model with a tolerance refines for these sensors first
    solution, error = met if met is not None else (case.solve(), None)
    evaluation = evaluate_sensors(solution, case.sensors, criteria, model=case.model, error=error)
    evaluation.seconds = time.perf_counter() - start
    return evaluation, solution
