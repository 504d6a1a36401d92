"""The record of a design run (`oed.design.multistart.optimize`): the best plan, every start's report, the
polish that ran, timings and details; saved as design.json and design.npz and loaded back (`load_result`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path as FilePath

import numpy as np

from oed.certificate import Certificate
from oed.core.fim_error import FIMError
from oed.design.landscape import Landscape
from oed.design.planner import Plan
from oed.errors import InputError
from oed.io import storage


@dataclass(frozen=True)
class Polish:
    """Which polish followed the global phase: the planner's (`why`: why not the global phase's own), or the
    global phase's own (SLSQP on the path knots, no NLP built: `method`, its grid and SLSQP's word)."""

    by: str  # "planner" or "global phase"
    why: str | None = None
    method: str | None = None
    segments: int | None = None
    iterations: int | None = None
    converged: bool | None = None
    message: str | None = None

    def to_dict(self) -> dict:
        if self.by == "global phase":
            return {"by": self.by, "nlp_built": False, "method": self.method, "segments": self.segments,
                    "iterations": self.iterations, "converged": self.converged, "message": self.message}
        return {"by": self.by} if self.why is None else {"by": self.by, "why": self.why}

    @classmethod
    def from_dict(cls, data: dict) -> "Polish":
        return cls(data["by"], data.get("why"), data.get("method"), data.get("segments"), data.get("iterations"),
                   data.get("converged"), data.get("message"))


@dataclass
class DesignResult:
    """The outcome of a design run: the best plan, every start's report, timings and details."""

    plan: Plan
    starts: list["StartReport"] = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    interrupted: bool = False
    given: dict = field(default_factory=dict)  # paths of the vehicles that were not designed, for plots
    landscape: Landscape | None = None  # what the global phase found (`oed.design.search`), if it ran
    error: FIMError | None = None  # the estimated error of the plan's high-fidelity FIM and criteria
    certificate: Certificate | None = None  # the lower bound beside the design (`oed.certify`), if asked for
    robust: dict | None = None  # [design.robust]: the design and the nominal one scored on the samples (oed.design.robust)
    polish: Polish | None = None  # which polish followed the global phase (None: no global phase ran)

    # the plan's main fields, for convenience
    @property
    def criterion(self) -> str:
        return self.plan.criterion

    @property
    def status(self) -> str:
        return self.plan.status

    @property
    def optimal(self) -> bool:
        return self.plan.optimal

    @property
    def criteria_hifi(self) -> dict:
        return self.plan.criteria_hifi

    @property
    def criteria_nlp(self) -> dict:
        return self.plan.criteria_model

    @property
    def value_hifi(self) -> float:
        return self.plan.value_hifi

    def positions_of(self, role: str) -> dict[str, np.ndarray]:
        return {n: self.plan.positions[j] for j, (n, r) in enumerate(zip(self.plan.names, self.plan.roles)) if r == role}

    def to_dict(self) -> dict:
        plan = self.plan
        trajectories = {"times": plan.times.tolist(),
                        "sensors": {n: p.tolist() for n, p in self.positions_of("sensor").items()}}
        actuators = {n: p.tolist() for n, p in self.positions_of("actuator").items()}
        if actuators:
            trajectories["actuators"] = actuators
        out = {
            "criterion": plan.criterion,
            "status": plan.status,
            "optimal": plan.optimal,
            "iterations": plan.iterations,
            "interrupted": self.interrupted,
            "window": [plan.window.t0, plan.window.tf],
            "theta": plan.theta.tolist(),
            "criteria_hifi": plan.criteria_hifi,
            "criteria_nlp": plan.criteria_model,
            "projected_gradient_norm": plan.info.get("projected_gradient_norm"),
            "fim_hifi": plan.fim_hifi.tolist(),
            "fim_nlp": plan.fim_model.tolist(),
            "trajectories": trajectories,
            "given": self.given,
            "shared_trajectories": [{"vehicles": [a, b], "sensors": [a, b], "max_gap": gap}
                                    for a, b, gap in plan.coinciding()],
            "starts": [r.to_dict() for r in self.starts],
            "landscape": None if self.landscape is None else self.landscape.to_dict(),
            "error": None if self.error is None else self.error.to_dict(),
            "timings": {k: round(v, 4) for k, v in self.timings.items()},
            "info": {**plan.stored_info(), **self.info, **({} if self.polish is None else {"polish": self.polish.to_dict()})},
        }
        if self.certificate is not None:
            out["certificate"] = self.certificate.to_dict()
        if self.robust is not None:
            out["robust"] = self.robust
        return out

    def save(self, folder: str | FilePath, stem: str = "design") -> dict[str, FilePath]:
        """design.json and design.npz in `folder`, written atomically together (`oed.io.storage.write_group`)."""
        folder = FilePath(folder)
        plan = self.plan
        _, arrays = plan.to_record()
        arrays["fim_nlp"] = arrays.pop("fim_model")  # design.npz's name of it
        arrays.update(names=np.array(plan.names), roles=np.array(plan.roles))
        if len({s.shape for s in plan.states}) == 1 and plan.states:  # one vehicle type: the old layout too
            arrays["states"] = np.array(plan.states)
            arrays["controls"] = np.array(plan.controls)
        if self.certificate is not None:
            arrays.update(self.certificate.arrays())
        paths = {"json": folder / f"{stem}.json", "npz": folder / f"{stem}.npz"}
        # one group: a failed write leaves neither file of this result (nor half of one)
        storage.write_group({paths["json"]: storage.json_bytes(self.to_dict()),
                             paths["npz"]: storage.npz_bytes(**arrays)})
        return paths


def load_result(folder: str | FilePath, stem: str = "design") -> DesignResult:
    """A result saved by `DesignResult.save` (e.g. by `oed run`), with its arrays."""
    folder = FilePath(folder)
    try:
        data = json.loads((folder / f"{stem}.json").read_text())
        arrays = np.load(folder / f"{stem}.npz")
    except (OSError, ValueError) as exc:
        raise InputError(str(folder), f"no readable result there ({exc})") from None
    meta = {"window": data["window"], "names": [str(n) for n in arrays["names"]],
            "roles": [str(r) for r in arrays["roles"]], "criterion": data["criterion"], "status": data["status"],
            "optimal": data["optimal"], "iterations": data["iterations"], "criteria_model": data["criteria_nlp"],
            "criteria_hifi": data["criteria_hifi"]}
    plan = Plan.from_record(meta, {**arrays, "fim_model": arrays["fim_nlp"]})
    landscape = data.get("landscape")
    error = data.get("error")
    certificate = None
    if data.get("certificate") is not None:
        certificate = Certificate.from_dict(data["certificate"], arrays)
    info, as_found = Plan.read_info(data.get("info", {}))  # the plan's mark, kept among the details
    plan = dataclasses.replace(plan, as_found=as_found)
    polish = info.pop("polish", None)  # design.json keeps it among the details, as it always did
    return DesignResult(plan, [StartReport.from_dict(r) for r in data.get("starts", [])], data.get("timings", {}),
                        info, data.get("interrupted", False), data.get("given", {}),
                        None if landscape is None else Landscape.from_dict(landscape),
                        error=None if error is None else FIMError.from_dict(error), certificate=certificate,
                        robust=data.get("robust"), polish=None if polish is None else Polish.from_dict(polish))


@dataclass(frozen=True)
class StartReport:
    """One start of a multi-start: the solver's word and the criterion in the planner's model and at high fidelity."""

    start: int
    status: str
    optimal: bool
    iterations: int
    criterion_nlp: float | None
    criterion_hifi: float | None
    solver_seconds: float
    shared_trajectories: tuple[tuple[str, str], ...] = ()
    origin: str = ""  # where the start came from beyond the planner's own guesses (e.g. the global phase)

    @classmethod
    def of(cls, k: int, plan: Plan, origin: str = "") -> "StartReport":
        return cls(k, plan.status, plan.optimal, plan.iterations, plan.criteria_model.get(plan.criterion),
                   plan.criteria_hifi.get(plan.criterion),
                   round(plan.seconds.solver, 3),
                   tuple((a, b) for a, b, _ in plan.coinciding()), origin)

    def describe(self, planned: int, criterion: str) -> str:
        shared = "".join(f", {a} = {b}" for a, b in self.shared_trajectories)
        origin = f" [{self.origin}]" if self.origin else ""
        return (f"start {self.start + 1}/{planned}{origin}: {self.status}, {self.iterations} iterations, "
                f"Psi_{criterion}: model {_fmt(self.criterion_nlp)}, high fidelity {_fmt(self.criterion_hifi)}{shared}")

    def to_dict(self) -> dict:
        out = {"start": self.start, "status": self.status, "optimal": self.optimal, "iterations": self.iterations,
               "criterion_nlp": self.criterion_nlp, "criterion_hifi": self.criterion_hifi,
               "solver_seconds": self.solver_seconds, "shared_trajectories": [list(p) for p in self.shared_trajectories]}
        if self.origin:
            out["from"] = self.origin
        return out

    @classmethod
    def from_dict(cls, data: dict) -> "StartReport":
        return cls(int(data["start"]), data["status"], bool(data["optimal"]), int(data["iterations"]),
                   data.get("criterion_nlp"), data.get("criterion_hifi"), float(data.get("solver_seconds", 0.0)),
                   tuple(tuple(p) for p in data.get("shared_trajectories", ())), data.get("from", ""))


def _fmt(value) -> str:
    return "n/a" if value is None or (isinstance(value, float) and not math.isfinite(value)) else f"{value:.5g}"
