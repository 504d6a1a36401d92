"""The `oed` commands a study can run: how each checks a task before any solve, and runs it through `oed.api`.

A new command becomes available to studies by one entry in `COMMANDS`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from oed import api
from oed.cases.case import parse_toml, planner_from_case, read_design
from oed.closedloop.experiment import build_experiment
from oed.errors import InputError
from oed.io import storage
from oed.study.cluster import task_client


@dataclass(frozen=True)
class Command:
    """How a study runs one task with an `oed` command."""

    name: str
    #: the checks the command makes before it solves anything; raises InputError naming the field
    validate: Callable[[Any], None]
    #: (case file, output folder) -> the command's summary, the JSON object `oed NAME --json` prints
    run: Callable[[Path, Path], dict]
    #: small result files in the output folder, sent back to the client
    files: tuple[str, ...] = ()
    #: the key of the summary that holds the criteria at high fidelity
    criteria_key: str = "criteria_hifi"
    #: a table of its own over all rows, written beside the study's: (study, rows, output folder) -> files
    report: Callable[[Any, list, Path], list] | None = None


def as_printed(summary: dict) -> dict:
    """The summary as `oed ... --json` prints it: strict JSON, non-finite numbers null and listed."""
    return json.loads(storage.dumps(summary, note=True))


def _check_evaluate(case) -> None:
    """What `oed evaluate` checks before its PDE solve (its [design] table too)."""
    if not case.sensors:
        raise InputError("sensors", "no [[sensors]] given: the FIM needs at least one sensor")
    if case.design.given:
        read_design(case, case.registry)
        planner_from_case(case, case.registry)


def _evaluate(case_file: Path, out: Path) -> dict:
    case = api.load_case(case_file)
    return as_printed({"case": case.name, **api.evaluate(case).to_dict()})


def _check_run(case) -> None:
    """What `oed run` checks before its PDE solve: the design problem, the planner and its solver."""
    api.design_problem(case)
    api.build_planner(case)


def _run(case_file: Path, out: Path) -> dict:
    """`oed run`; a robust case ([design.robust]) on a Dask worker fans its samples and starts out on the
    study's cluster (`oed.design.robust.optimize` with a client of it)."""
    robust = "robust" in parse_toml(case_file.read_text(), str(case_file)).get("design", {})
    with task_client(robust) as client:
        case, result, files = api.run(case_file, out, command=["oed", "run", str(case_file)], client=client)
    return as_printed(api.summary(case, result, files))


def _check_online(case) -> None:
    """What `oed online` checks before its first solve: [online], [design], the planner and its solver."""
    build_experiment(case, case.registry)


def _online(case_file: Path, out: Path) -> dict:
    return as_printed(api.online(case_file, out, command=["oed", "online", str(case_file)], plot=False).summary)


def _online_report(study, rows, out):
    # deferred on purpose: `python -m oed.study.montecarlo` runs that module as __main__, and a copy imported
    # already with the package would make runpy warn
    from oed.study import montecarlo

    return montecarlo.report(study, rows, out)


COMMANDS: dict[str, Command] = {
    "run": Command("run", _check_run, _run, files=("design.json", "design.npz", "design.png")),
    "evaluate": Command("evaluate", _check_evaluate, _evaluate, criteria_key="criteria"),
    # criteria of the samples' FIM at theta_true; report: the Monte Carlo table (oed.study.montecarlo)
    "online": Command("online", _check_online, _online, files=("online.json",), report=_online_report),
}
