"""The typed records of an online experiment's segments: what the loop keeps of each estimate (`EstimateRecord`),
of each plan (`PlanRecord`, with the basin rule's word, `BasinRecord`) and of each segment (`Segment`), each with
`to_dict` / `from_dict` (a checkpoint's and online.json's plain values)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from oed.closedloop.estimator import Estimate
from oed.design.result import Polish
from oed.design.search import Landscape

__all__ = ["BasinRecord", "EstimateRecord", "PlanRecord", "Segment"]


@dataclass(frozen=True)
class EstimateRecord:
    """The estimator's word on one re-estimation, as a segment keeps it (the `oed.closedloop.estimator.Estimate` without
    its solution and covariance, which the segment holds as theta_hat and covariance)."""

    success: bool
    status: str
    message: str
    iterations: int
    solves: int
    rejected: int
    residual_norm: float
    reduced_chi2: float
    samples: int
    attempted: tuple[float, ...] | None = None

    @classmethod
    def of(cls, estimate: Estimate) -> "EstimateRecord":
        return cls(estimate.success, estimate.status, estimate.message, estimate.iterations, estimate.solves,
                   estimate.rejected, estimate.residual_norm, estimate.reduced_chi2, estimate.n_data,
                   None if estimate.attempted is None else tuple(float(v) for v in estimate.attempted))

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["attempted"] = None if self.attempted is None else list(self.attempted)
        return data

    @classmethod
    def from_dict(cls, data: dict) -> "EstimateRecord":
        attempted = data.get("attempted")
        return cls(bool(data["success"]), data["status"], data["message"], int(data["iterations"]),
                   int(data["solves"]), int(data["rejected"]), _number(data["residual_norm"]),
                   _number(data["reduced_chi2"]), int(data["samples"]),
                   None if attempted is None else tuple(float(v) for v in attempted))


@dataclass(frozen=True)
class BasinRecord:
    """The basin rule at one re-plan (`oed.closedloop.basin.BasinOptions`): the plan the re-plan would start from (`warm`,
    its rest of the horizon) and a fresh cheap global phase from where the vehicles are, both scored by the
    criterion at the new estimate at high fidelity (prior included), and whether the polish started from the
    global phase's best (`changed`: when the warm plan is behind it by more than `threshold`). `global_psi` is
    None when no global phase ran (`note` says why); `fallback`: the polish from the global start failed and
    the warm re-plan ran instead."""

    rule: str
    threshold: float
    warm_psi: float | None
    global_psi: float | None
    gap: float | None  # warm_psi - global_psi: > threshold changes basin
    changed: bool
    starts: int = 0
    optima: int = 0  # distinct local optima of the global phase
    seconds: float = 0.0
    fallback: bool = False
    note: str = ""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "BasinRecord":
        return cls(data["rule"], float(data["threshold"]), _optional_number(data["warm_psi"]),
                   _optional_number(data["global_psi"]), _optional_number(data["gap"]), bool(data["changed"]),
                   int(data.get("starts", 0)), int(data.get("optima", 0)), float(data.get("seconds", 0.0)),
                   bool(data.get("fallback", False)), data.get("note", ""))

    def describe(self) -> str:
        """One line for the log and the segment's line."""
        if self.global_psi is None:
            return f"basin kept (no global phase: {self.note})"
        verb = "changed" if self.changed else "kept"
        warm = "singular" if self.warm_psi is None else f"{self.warm_psi:.4f}"
        gap = "inf" if self.gap is None else f"{self.gap:+.4f}"
        return (f"basin {verb}: warm plan {warm}, global phase {self.global_psi:.4f} ({self.starts} starts, "
                f"{self.optima} optima, {self.seconds:.2f} s), gap {gap} vs threshold {self.threshold:g}"
                + ("; the polish from it failed, re-planned warm" if self.fallback else ""))


@dataclass(frozen=True)
class PlanRecord:
    """One plan as the run keeps it: made at `made_at` for `theta`, over `window` (from when it acts to
    tf), the solver's word, whether the vehicles adopted it, its criterion (planner's model and high
    fidelity; None when the planner failed to return a plan, status "error"), and the basin rule's word (a
    re-plan's, `Segment.plan`). The first plan (`Loop.first_record`, online.json's `first_plan`) also keeps
    what `oed.design.optimize` says of it: the global phase's `landscape` (None when it did not run) and
    `polish` (which polish ran: the planner's NLP, or the global phase's own refined optimum, and why)."""

    made_at: float
    window: tuple[float, float]
    theta: tuple[float, ...]
    status: str
    optimal: bool
    iterations: int
    adopted: bool
    criterion: str
    criterion_hifi: float | None
    criterion_model: float | None
    basin: BasinRecord | None = None  # the basin rule's word, when the strategy has one
    landscape: "Landscape | None" = None  # the global phase ahead of the plan (the first plan's), if it ran
    polish: Polish | None = None  # the first plan's polish (`oed.design.optimize`: `DesignResult.polish`)
    #: a robust plan's word (`oed.design.robust`'s record: aggregate, value, nominal_value, per_sample, ...): the
    #: first plan's over [design.robust], a re-plan's over the estimate's normal (`oed.closedloop.robust_replan`)
    robust: dict | None = None

    def to_dict(self) -> dict:
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        data.update(window=list(self.window), theta=list(self.theta),
                    basin=None if self.basin is None else self.basin.to_dict(),
                    landscape=None if self.landscape is None else self.landscape.to_dict(),
                    polish=None if self.polish is None else self.polish.to_dict(),
                    robust=None if self.robust is None else dict(self.robust))
        return data

    @classmethod
    def from_dict(cls, data: dict) -> "PlanRecord":
        return cls(float(data["made_at"]), tuple(float(v) for v in data["window"]),
                   tuple(float(v) for v in data["theta"]), data["status"], bool(data["optimal"]),
                   int(data["iterations"]), bool(data["adopted"]), data["criterion"],
                   _optional_number(data["criterion_hifi"]), _optional_number(data["criterion_model"]),
                   None if data.get("basin") is None else BasinRecord.from_dict(data["basin"]),
                   None if data.get("landscape") is None else Landscape.from_dict(data["landscape"]),
                   None if data.get("polish") is None else Polish.from_dict(data["polish"]),
                   None if data.get("robust") is None else dict(data["robust"]))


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
    estimate: EstimateRecord | None = None
    plan: PlanRecord | None = None
    seconds: dict[str, float] = field(default_factory=dict)
    pde_solves: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        """Plain JSON values (a checkpoint's and online.json's record of the segment)."""
        data = dataclasses.asdict(self)
        data.update(estimate=None if self.estimate is None else self.estimate.to_dict(),
                    plan=None if self.plan is None else self.plan.to_dict())
        return data

    @classmethod
    def from_dict(cls, data: dict) -> "Segment":
        data = dict(data)
        data["estimate"] = None if data.get("estimate") is None else EstimateRecord.from_dict(data["estimate"])
        data["plan"] = None if data.get("plan") is None else PlanRecord.from_dict(data["plan"])
        return cls(**data)


def _number(value) -> float:
    return math.nan if value is None else float(value)  # JSON writes NaN as null


def _optional_number(value) -> float | None:
    return None if value is None else float(value)
