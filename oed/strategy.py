"""The strategy interface of the online experiment and the record of one segment (`Segment`)."""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from oed.online import Experiment

__all__ = ["Segment", "Strategy"]


@dataclass
class Segment:
    """What happened in one segment (t0, t] of an online experiment: the record a run keeps and prints.

    `estimate` and `plan` are None when the strategy did not estimate or re-plan
    at t. `seconds` splits the compute time at t by stage (pde, least_squares,
    refit, ipopt, ...; `total` is estimate + re-plan, `measure` the true system's
    sampling, which is the world's time, not ours). `notes` say what went wrong
    and what was kept instead (a failed estimate, a failed re-plan).
    """

    index: int
    t0: float
    t: float
    samples: int
    samples_total: int
    theta_hat: list[float]
    covariance: list | None
    estimate: dict | None = None
    plan: dict | None = None
    seconds: dict = field(default_factory=dict)
    pde_solves: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "Segment":
        return cls(**data)


class Strategy(ABC):
    """Drives an online experiment segment by segment: ``setup(experiment)``, then ``make_step()`` until `done`.

    ``setup`` prepares the components and makes the first plan; each
    ``make_step()`` runs one segment (measure along the active plan, and as the
    strategy decides, estimate and re-plan) and returns its `Segment`.
    `checkpoint()` is everything needed to continue (plain JSON values and numpy
    arrays), `restore(experiment, state, arrays)` continues from it as if never
    stopped, and `result()` is the run's summary and arrays.
    """

    name: str = ""

    @abstractmethod
    def setup(self, experiment: "Experiment") -> None:
        """Set the components up and make the first plan (before the experiment starts)."""

    @abstractmethod
    def make_step(self) -> Segment:
        """One segment: measure, estimate, re-plan (as the strategy decides)."""

    @property
    @abstractmethod
    def done(self) -> bool:
        """Whether the horizon is over."""

    @property
    @abstractmethod
    def segments(self) -> list[Segment]:
        """The segments so far."""

    @abstractmethod
    def checkpoint(self) -> tuple[dict, dict[str, np.ndarray]]:
        """(JSON-able state, arrays): all that `restore` needs."""

    @abstractmethod
    def restore(self, experiment: "Experiment", state: dict, arrays: dict[str, np.ndarray]) -> None:
        """Instead of `setup`: continue from a checkpoint."""

    @abstractmethod
    def result(self) -> tuple[dict, dict[str, np.ndarray]]:
        """(summary, arrays) of the run so far: see `oed.online_run` for the keys `oed online --json` promises."""
