"""The paper's online strategies (section 5.2): what each decides (`oed.closedloop.strategy.Strategy`); the core's
loop (`oed.closedloop.loop.Loop`) runs them.

- `Interlaced`: the paper's scheme: plan for theta^0 before the experiment, then at each re-plan time t_k
  re-estimate theta from all data so far and re-plan the rest [t_k, tf] for theta_hat; by default each re-plan
  may change basin (`oed.closedloop.basin.BasinOptions`: its [online.strategy] table);
- `OpenLoop`: planned once for theta^0, estimated at the end (the offline design of section 6.1, used as is);
- `Oracle`: planned once for the true theta, estimated at the end (what no real experiment can know: the
  best a single plan can do).
"""

from __future__ import annotations

import numpy as np

from oed.closedloop.basin import BasinOptions
from oed.closedloop.strategy import Moment, Strategy

__all__ = ["Interlaced", "OpenLoop", "Oracle"]


class Interlaced(Strategy):
    """Section 5.2: re-estimate at every re-plan time and re-plan the rest of the horizon for theta_hat, from
    the best of a small cheap global phase when the warm plan is behind it (`oed.closedloop.basin.BasinOptions`)."""

    name = "interlaced"
    Options = BasinOptions

    @property
    def basin_rule(self) -> BasinOptions | None:
        return self.options if self.options.changes_basin else None


class OpenLoop(Strategy):
    """Baseline: the plan for theta^0, followed to the end; theta estimated once, from all data at the end."""

    name = "open_loop"
    replans = False

    def plan_theta(self, moment: Moment) -> np.ndarray:
        return np.asarray(moment.theta0, dtype=float)

    def estimates_at(self, moment: Moment) -> bool:
        return moment.at_end


class Oracle(OpenLoop):
    """Bound: the plan for the true theta (unknowable in practice), followed to the end, estimated at the end."""

    name = "oracle"

    def plan_theta(self, moment: Moment) -> np.ndarray:
        return np.asarray(moment.theta_true, dtype=float)
