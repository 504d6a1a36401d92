"""The paper's online strategies (section 5.2) as small subclasses of the core's loop (`oed.closedloop.loop.Loop`).

- `Interlaced`: the paper's scheme: plan for theta^0 before the experiment, then at each re-plan time t_k
  re-estimate theta from all data so far and re-plan the rest [t_k, tf] for theta_hat; by default each re-plan
  may change basin (`oed.closedloop.loop.BasinOptions`: its [online.strategy] table);
- `OpenLoop`: planned once for theta^0, estimated at the end (the offline design of section 6.1, used as is);
- `Oracle`: planned once for the true theta, estimated at the end (what no real experiment can know: the
  best a single plan can do).
"""

from __future__ import annotations

import numpy as np

from oed.closedloop.loop import TIME_TOLERANCE, BasinOptions, Loop

__all__ = ["Interlaced", "Loop", "OpenLoop", "Oracle"]


class Interlaced(Loop):
    """Section 5.2: re-estimate at every re-plan time and re-plan the rest of the horizon for theta_hat, from
    the best of a small cheap global phase when the warm plan is behind it (`oed.closedloop.loop.BasinOptions`)."""

    name = "interlaced"
    Options = BasinOptions


class OpenLoop(Loop):
    """Baseline: the plan for theta^0, followed to the end; theta estimated once, from all data at the end."""

    name = "open_loop"
    replans = False

    def plan_theta(self) -> np.ndarray:
        return np.asarray(self.problem.theta, dtype=float)

    def estimates_at(self, t: float) -> bool:
        return t >= self.horizon - TIME_TOLERANCE


class Oracle(OpenLoop):
    """Bound: the plan for the true theta (unknowable in practice), followed to the end, estimated at the end."""

    name = "oracle"

    def plan_theta(self) -> np.ndarray:
        return np.asarray(self.settings.theta_true, dtype=float)
