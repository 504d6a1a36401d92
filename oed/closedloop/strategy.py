"""The strategy interface of the online experiment: what a strategy decides, nothing more.

A strategy says for which theta each plan is made (`plan_theta`), when theta is re-estimated
(`estimates_at`), whether it re-plans (`replans`) and how a re-plan may change basin (`basin_rule`, a typed
policy, `oed.closedloop.basin.BasinOptions`, or None: always warm). It is built from the case's
``[online.strategy]`` table (its declared `Options`) before the experiment exists; the loop
(`oed.closedloop.loop.Loop`) asks it at each segment, with what it may look at (`Moment`), and owns
everything else: the stages, the plans, the checkpoint and the result. The plugin `oed_online` holds the
paper's strategy (interlaced) and its two baselines (open loop, oracle).

The segments' records (`Segment`, `EstimateRecord`, `PlanRecord`, `BasinRecord`) are `oed.closedloop.records`'s;
they are named here too, where they were first defined.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oed.closedloop.basin import BasinOptions
from oed.closedloop.records import BasinRecord, EstimateRecord, PlanRecord, Segment  # their first home
from oed.plugins import NoOptions

__all__ = ["BasinRecord", "EstimateRecord", "Moment", "PlanRecord", "Segment", "Strategy", "TIME_TOLERANCE"]

TIME_TOLERANCE = 1e-9  # boundaries closer than this are the same time


@dataclass(frozen=True)
class Moment:
    """What a strategy may look at when it decides, at time `t` of a horizon [0, `horizon`]: the current
    estimate (theta^0 until one succeeds), the case's theta^0 and the true theta (which only a bound may use)."""

    t: float
    horizon: float
    theta_hat: np.ndarray
    theta0: np.ndarray
    theta_true: np.ndarray

    @property
    def at_end(self) -> bool:
        return self.t >= self.horizon - TIME_TOLERANCE


class Strategy:
    """What an online strategy decides. The default is the paper's loop: estimate at every segment end,
    re-plan for the estimate, always warm. `Options` are the strategy's [online.strategy] table (none here)."""

    name: str = ""
    Options = NoOptions
    replans: bool = True

    def __init__(self, **options):
        self.options = self.Options(**options)

    @property
    def basin_rule(self) -> BasinOptions | None:
        """The policy by which a re-plan may change basin; None: always warm."""
        return None

    def plan_theta(self, moment: Moment) -> np.ndarray:
        """The theta the next plan is made for (the first plan's too, at t = 0)."""
        return np.asarray(moment.theta_hat, dtype=float)

    def estimates_at(self, moment: Moment) -> bool:
        """Whether theta is re-estimated at the end `moment.t` of a segment."""
        return True
