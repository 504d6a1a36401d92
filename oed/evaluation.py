"""Evaluate sensors at high fidelity: PDE solve -> FIM (eq. 8) -> every criterion."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from oed.fim import fisher_information
from oed.fleet import Sensor
from oed.geometry import Window
from oed.model import Solution
from oed.problem import criteria_values


@dataclass
class Evaluation:
    fim: np.ndarray
    criteria: dict[str, float | None]
    discretization: str
    seconds: float

    def to_dict(self) -> dict:
        return {
            "fim": self.fim.tolist(),
            "criteria": self.criteria,
            "discretization": self.discretization,
            "seconds": round(self.seconds, 4),
        }


def evaluate_sensors(solution: Solution, sensors: Sequence[Sensor], criteria: dict,
                     window: Window | None = None) -> Evaluation:
    start = time.perf_counter()
    fim = fisher_information(solution, sensors, window)
    return Evaluation(fim, criteria_values(fim, criteria), solution.discretization.describe(),
                      time.perf_counter() - start)


def evaluate_case(case, criteria: dict) -> tuple[Evaluation, Solution]:
    """The case's sensors on their given paths, driven by its actuators on theirs."""
    start = time.perf_counter()
    solution = case.solve()
    evaluation = evaluate_sensors(solution, case.sensors, criteria)
    evaluation.seconds = time.perf_counter() - start
    return evaluation, solution
