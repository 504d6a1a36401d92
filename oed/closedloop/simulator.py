"""The simulator interface of the online experiment: the true system, measured along the vehicles' paths."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Sequence

from oed.closedloop.measurements import Measurements
from oed.core.model import Solution

__all__ = ["Simulator"]


class Simulator(ABC):
    """The true system (section 5.2, step 2): ``setup()`` once, ``make_step(t0, t1, sensors)`` per segment."""

    #: the truth's solve, for a simulator that holds one (the run reports its discretization); None otherwise
    solution: Solution | None = None

    @abstractmethod
    def setup(self) -> "Simulator":
        """Prepare the truth (e.g. one PDE solve at theta_true)."""

    @abstractmethod
    def make_step(self, t_start: float, t_end: float, sensors: Sequence) -> Measurements:
        """The samples each `oed.core.fleet.Sensor` takes along its path on (t_start, t_end], with noise of its sigma.

        A step starts where the last one ended; steps never repeat or skip a sample.
        """

    @abstractmethod
    def resume_at(self, t: float) -> None:
        """After `setup`, continue as if steps up to t had been taken (the noise depends on time, not on steps)."""
