"""Evaluate a design at high fidelity: PDE solve -> FIM -> every criterion."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from oed.fim import fisher_information
from oed.fleet import Sensor
from oed.model import Solution
from oed.plugins import registry


def criteria_values(fim: np.ndarray, names: Sequence[str] | None = None) -> dict[str, float | None]:
    """Every installed criterion of M; None where M is singular for it."""
    out = {}
    for name in names or registry().names("criteria"):
        criterion = registry().create("criteria", name, "criterion")
        try:
            value = float(criterion.value(fim))
        except np.linalg.LinAlgError:
            value = None
        out[name] = value if value is not None and np.isfinite(value) else None
    return out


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


def evaluate_sensors(solution: Solution, sensors: Sequence[Sensor]) -> Evaluation:
    start = time.perf_counter()
    fim = fisher_information(solution, sensors)
    return Evaluation(fim, criteria_values(fim), solution.discretization.describe(), time.perf_counter() - start)


def evaluate_case(case) -> tuple[Evaluation, Solution]:
    start = time.perf_counter()
    solution = case.solve()
    evaluation = evaluate_sensors(solution, case.sensors)
    evaluation.seconds = time.perf_counter() - start
    return evaluation, solution
