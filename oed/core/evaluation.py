"""Evaluate sensors at high fidelity: PDE solve -> FIM (eq. 8) -> every criterion."""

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


@dataclass
class Evaluation:
    fim: np.ndarray
    criteria: dict[str, float | None]
    discretization: str
    seconds: float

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
        }
        undefined = [name for name, value in self.criteria.items() if value is None]
        if undefined:
            out["note"] = (f"criteria {', '.join(undefined)} are null: the FIM (rank {self.rank} of "
                           f"{self.fim.shape[0]}) is singular for them; these sensors cannot identify every parameter")
        return out


def evaluate_sensors(solution: Solution, sensors: Sequence[Sensor], criteria: dict,
                     window: Window | None = None) -> Evaluation:
    start = time.perf_counter()
    fim = fisher_information(solution, sensors, window)
    if not np.all(np.isfinite(fim)):  # never reported as if it were a FIM
        raise SolverError(f"the FIM has non-finite entries ({fim.tolist()}): the solution or the sensors' sigma "
                          f"are outside the range double precision holds")
    return Evaluation(fim, criteria_values(fim, criteria), solution.discretization.describe(),
                      time.perf_counter() - start)


def evaluate_case(case, criteria: dict) -> tuple[Evaluation, Solution]:
    """The case's sensors on their given paths, driven by its actuators on theirs."""
    start = time.perf_counter()
    solution = case.solve()
    evaluation = evaluate_sensors(solution, case.sensors, criteria)
    evaluation.seconds = time.perf_counter() - start
    return evaluation, solution
