"""What the online loop keeps: its checkpoint (`LoopState`: all that is needed to continue a run as if never
stopped) and its result (`OnlineResult`: online.json's summary, typed, with the arrays of online.npz).

Both are the loop's (`oed.closedloop.loop.Loop.checkpoint`, `Loop.result`), not a strategy's: a strategy
only decides (`oed.closedloop.strategy.Strategy`). `LoopState.to_record` / `from_record` are plain JSON values
and numpy arrays (`oed.closedloop.online_run` writes them into checkpoint/state.npz, format 1);
`OnlineResult.to_dict` / `from_dict` are online.json's summary (the keys `oed online --json` promises:
`oed.closedloop.online_run`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from oed.closedloop.estimator import Estimate
from oed.closedloop.measurements import Measurements
from oed.closedloop.records import EstimateRecord, PlanRecord, Segment
from oed.design.planner import Plan

__all__ = ["ActedPlan", "LoopState", "OnlineResult"]


@dataclass(frozen=True)
class LoopState:
    """A checkpoint of the loop after its setup or a segment: the segments so far, the data (`given` of them
    given to the estimator) and its last estimate, the plans and when each acts (`acting`: (acts from, plan
    index, made at)), the last plan made (`last_made`, an index) with the planner's warm state when that plan
    was its last (`warm`: e.g. Ipopt's multipliers), the setup's seconds and the first plan's record."""

    segments: tuple[Segment, ...]
    data: Measurements
    given: int
    estimate: Estimate | None
    plans: tuple[Plan, ...]
    acting: tuple[tuple[float, int, float], ...]
    last_made: int | None
    warm: dict[str, np.ndarray] | None
    setup_seconds: dict
    first_plan: PlanRecord | None

    def to_record(self) -> tuple[dict, dict[str, np.ndarray]]:
        """(plain JSON values, arrays) that `from_record` turns back into this state."""
        arrays = dict(self.data.arrays("data_"))
        plans = []
        for i, plan in enumerate(self.plans):
            meta, plan_arrays = plan.to_record(f"plan{i}_")
            plans.append(meta)
            arrays.update(plan_arrays)
        for key, value in (self.warm or {}).items():
            arrays[f"warm_{key}"] = value
        state = {"segments": [s.to_dict() for s in self.segments], "given": self.given,
                 "estimate": None if self.estimate is None else self.estimate.to_dict(),
                 "plans": plans, "schedule": [list(s) for s in self.acting], "last_made": self.last_made,
                 "warm": sorted(self.warm) if self.warm else None, "setup_seconds": self.setup_seconds,
                 "first_plan": None if self.first_plan is None else self.first_plan.to_dict()}
        return state, arrays

    @classmethod
    def from_record(cls, state: dict, arrays: dict[str, np.ndarray]) -> "LoopState":
        """The state `to_record` wrote; a damaged one raises KeyError, IndexError, TypeError or ValueError."""
        plans = tuple(Plan.from_record(meta, arrays, f"plan{i}_") for i, meta in enumerate(state["plans"]))
        acting = tuple((float(a), int(i), float(m)) for a, i, m in state["schedule"])
        last_made = None if state["last_made"] is None else int(state["last_made"])
        warm = {k: arrays[f"warm_{k}"] for k in state["warm"]} if state.get("warm") else None
        first = state.get("first_plan")  # the first plan is never made again: it is in the checkpoint
        return cls(tuple(Segment.from_dict(s) for s in state["segments"]), Measurements.from_arrays(arrays, "data_"),
                   int(state["given"]), None if state["estimate"] is None else Estimate.from_dict(state["estimate"]),
                   plans, acting, last_made, warm, dict(state.get("setup_seconds", {})),
                   None if first is None else PlanRecord.from_dict(first))


@dataclass(frozen=True)
class ActedPlan:
    """A plan the vehicles adopted: made at `made_at`, acting from `acts_from`, over `window`, for `theta`."""

    made_at: float
    acts_from: float
    window: tuple[float, float]
    theta: tuple[float, ...]
    status: str
    iterations: int
    criterion_hifi: float | None

    @classmethod
    def of(cls, plan: Plan, acts_from: float, made_at: float) -> "ActedPlan":
        return cls(made_at, acts_from, (plan.window.t0, plan.window.tf), tuple(plan.theta.tolist()), plan.status,
                   plan.iterations, plan.criteria_hifi.get(plan.criterion))

    def to_dict(self) -> dict:
        return {"made_at": self.made_at, "acts_from": self.acts_from, "window": list(self.window),
                "theta": list(self.theta), "status": self.status, "iterations": self.iterations,
                "criterion_hifi": self.criterion_hifi}

    @classmethod
    def from_dict(cls, data: dict) -> "ActedPlan":
        hifi = data["criterion_hifi"]
        return cls(float(data["made_at"]), float(data["acts_from"]), tuple(float(v) for v in data["window"]),
                   tuple(float(v) for v in data["theta"]), data["status"], int(data["iterations"]),
                   None if hifi is None else float(hifi))


@dataclass(frozen=True)
class OnlineResult:
    """The result of an online run so far (online.json's summary without the run folder's keys, typed), and
    its arrays (online.npz: measurements, the model at theta_hat at them, the executed paths, the estimates
    over time). `fim_true` is the samples' information at theta_true and `criteria_hifi` every criterion of
    it; `timing` the setup's seconds and the medians over the segments; `discretization` the design's and
    the truth's grids."""

    strategy: str
    theta_true: list
    theta0: list
    theta_hat: list
    covariance: list | None
    standard_errors: list | None
    error: list
    final_estimate: EstimateRecord | None
    samples: int
    sigma: list
    sample_every: float
    replan_times: list
    latency: int
    seed: int
    criterion: str
    fim_true: list
    criteria_hifi: dict
    log10_det_fim_true: float | None
    plans: tuple[ActedPlan, ...]
    first_plan: PlanRecord | None
    segments: tuple[Segment, ...]
    timing: dict
    discretization: dict
    arrays: dict[str, np.ndarray] = field(default_factory=dict, repr=False, compare=False)

    @property
    def converged(self) -> bool:
        """Whether the last estimate succeeded."""
        return self.final_estimate is not None and self.final_estimate.success

    def to_dict(self) -> dict:
        """online.json's summary (without the run folder's keys), plain JSON values, in its order."""
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "arrays"}
        data.update(final_estimate=None if self.final_estimate is None else self.final_estimate.to_dict(),
                    plans=[p.to_dict() for p in self.plans],
                    first_plan=None if self.first_plan is None else self.first_plan.to_dict(),
                    segments=[s.to_dict() for s in self.segments])
        order = list(data)
        order.insert(order.index("samples"), "converged")
        data["converged"] = self.converged
        return {key: data[key] for key in order}

    @classmethod
    def from_dict(cls, data: dict, arrays: dict[str, np.ndarray] | None = None) -> "OnlineResult":
        """The result a summary holds (online.json's; its run folder's keys are left out)."""
        names = {f.name for f in dataclasses.fields(cls)} - {"arrays"}
        values = {k: v for k, v in data.items() if k in names}
        final = values["final_estimate"]
        values.update(final_estimate=None if final is None else EstimateRecord.from_dict(final),
                      plans=tuple(ActedPlan.from_dict(p) for p in values["plans"]),
                      first_plan=None if values["first_plan"] is None else PlanRecord.from_dict(values["first_plan"]),
                      segments=tuple(Segment.from_dict(s) for s in values["segments"]))
        return cls(**values, arrays=dict(arrays or {}))
