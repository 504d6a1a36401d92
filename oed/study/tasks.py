"""A study's tasks: each a complete case file (TOML text) that `oed run`, `evaluate` or `online` could run alone.

`expand` makes them (bases outermost, then the sweep as a product or zip of
its axes), `validate_tasks` checks every one as its command would before
solving, and `execute_task` runs one in the process it is called in (a Dask
worker's) through `oed.api`, returning a `TaskOutcome`: the command's summary
and the bytes of its small result files, never a solved PDE field.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import os
import re
import socket
import sys
import tempfile
import threading
import time
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass, field
from io import StringIO
from pathlib import Path

import tomli_w

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from oed.cases.case import case_from_dict
from oed.errors import InputError, Interrupted, OedError
from oed.io import storage
from oed.study.cluster import waiting_outside_the_pool
from oed.study.commands import COMMANDS
from oed.study.fields import label, set_field
from oed.study.spec import Study


@dataclass(frozen=True)
class Task:
    """One case of a study: its case text, the command that runs it, the swept values that made it."""

    id: str  # also the name of its results folder
    index: int
    command: str
    values: dict
    case_text: str

    @property
    def digest(self) -> str:
        """Hash of what the task computes: a changed case or command is a different task."""
        return hashlib.sha256(f"{self.command}\n{self.case_text}".encode()).hexdigest()

    def describe(self) -> str:
        """`sigma=0.5__len_sensors=1 (sensors[0].sigma = 0.5, len(sensors) = 1)`."""
        values = ", ".join(f"{k} = {label(v)}" for k, v in self.values.items())
        return self.id + (f" ({values})" if values else "")


def _short_names(names: list[str]) -> list[str]:
    """The shortest dotted suffix of each name that no other name ends with: max_speed, sigma, len_sensors."""
    out = []
    for name in names:
        inner = re.fullmatch(r"len\((.*)\)", name)
        if inner:
            out.append("len_" + inner.group(1).split(".")[-1])
            continue
        mine = name.split(".")
        others = [other.split(".") for other in names if other != name and not other.startswith("len(")]
        k = next((k for k in range(1, len(mine)) if not any(o[-k:] == mine[-k:] for o in others)), len(mine))
        out.append(".".join(mine[-k:]))
    return out


def _safe(text: str) -> str:
    """Letters, digits and . _ = , + - only: theta[1] -> theta_1."""
    return re.sub(r"[^A-Za-z0-9._=,+-]+", "_", text.replace("]", "")).strip("_")


def _task_ids(study: Study, combos: list[tuple[str, tuple]]) -> list[str]:
    """Names of the tasks' folders from their values (a sweep extended later keeps the old names)."""
    shorts = _short_names([a.name for a in study.axes])
    ids = []
    for base, values in combos:
        parts = [base] if len(study.bases) > 1 or not values else []
        parts += [f"{short}={label(v)}" for short, v in zip(shorts, values)]
        ids.append(_safe("__".join(parts)))
    if len(set(ids)) < len(ids) or any(len(i) > 120 or not i for i in ids):
        width = len(str(len(ids) - 1))
        ids = [f"task{i:0{width}d}" for i in range(len(ids))]
    return ids


def expand(study: Study) -> list[Task]:
    """Every task of the study, in order: bases outermost, then the sweep (product or zip of its axes)."""
    names = [a.name for a in study.axes]
    if study.combine == "zip":
        sweep = list(zip(*(a.values for a in study.axes))) if study.axes else [()]
    else:
        sweep = list(itertools.product(*(a.values for a in study.axes)))
    combos = [(base, values) for base in study.bases for values in sweep]
    first: dict[str, int] = {}
    for i, (base, values) in enumerate(combos):
        j = first.setdefault(storage.dumps([base, values], sort_keys=True), i)
        if j != i:
            raise InputError("sweep", f"tasks {j} and {i} have the same values {dict(zip(names, values))}; "
                                      "give each value once")
    ids = _task_ids(study, combos)
    tasks = []
    for index, ((base, values), task_id) in enumerate(zip(combos, ids)):
        base_path, base_data = study.bases[base]
        data = copy.deepcopy(base_data)
        swept = dict(zip(names, values))
        text = ", ".join(f"{k} = {label(v)}" for k, v in swept.items())
        if text:  # the task's plots and reports say which values made it
            data["title"] = f"{data.get('title', base)} [{text}]"
        lengths = [(k, v) for k, v in swept.items() if k.startswith("len(")]
        for key, value in swept.items():  # fields first, then len(): a field of an entry that is dropped may be set
            if not key.startswith("len("):
                set_field(data, key, value, base_path.name)
        for key, value in lengths:
            set_field(data, key, value, base_path.name)
        header = f"# task {task_id} of a study on {base_path.name}" + (f": {text}" if text else "") + "\n"
        all_values = ({"base": base} if len(study.bases) > 1 else {}) | swept
        tasks.append(Task(id=task_id, index=index, command=study.command, values=all_values,
                          case_text=header + tomli_w.dumps(data)))
    return tasks


class TaskInputError(InputError):
    """Bad input in one task of a study: names the task, then the field."""

    def __init__(self, task: Task, error: InputError):
        self.task = task
        super().__init__(error.field, error.message)

    def __str__(self) -> str:
        return f"task {self.task.describe()}: {self.field}: {self.message}"


def validate_tasks(tasks: list[Task]) -> None:
    """Every task as its command would check it before solving; the first bad one raises TaskInputError."""
    for task in tasks:
        try:
            case = case_from_dict(tomllib.loads(task.case_text), name=task.id)
            COMMANDS[task.command].validate(case)
        except InputError as exc:
            raise TaskInputError(task, exc) from None


# -- one task, on a worker --------------------------------------------------------------------


@dataclass(frozen=True)
class TaskOutcome:
    """What a worker sends back for one task; a failed task is an outcome too, never an exception."""

    id: str
    digest: str
    ok: bool
    exit_code: int  # what `oed COMMAND` would exit with: 0 done, 1 solver failure, 2 bad input, -1 a bug
    summary: dict | None  # the command's summary (its --json object); None if it failed
    error: str | None  # one line; None if ok
    seconds: float
    cpu_seconds: float  # well below `seconds`: the core was shared
    files: dict[str, bytes] = field(default_factory=dict)  # the command's small result files
    worker: str = ""  # host:pid of the process that ran it


def failed_outcome(task: Task, error: str) -> TaskOutcome:
    """The outcome of a task whose worker died or could not run it."""
    return TaskOutcome(task.id, task.digest, False, -1, None, " ".join(error.split()), 0.0, 0.0)


# the command's printed output goes to StringIOs: tasks of one process run one at a time (a robust run fans its
# samples out on the cluster, oed.study.commands, and the next task waits for it outside the worker's pool)
_ONE_TASK_AT_A_TIME = threading.Lock()


def execute_task(task: Task) -> TaskOutcome:
    """Run one task in this process (its case written to a temporary folder); never raises for a failed task."""
    command = COMMANDS[task.command]
    with waiting_outside_the_pool(_ONE_TASK_AT_A_TIME), tempfile.TemporaryDirectory(prefix="oed-task-") as tmp:
        case_file = Path(tmp) / f"{task.id}.toml"
        case_file.write_text(task.case_text)
        out = Path(tmp) / "out"
        summary, error, code = None, None, 0
        clock, cpu = time.perf_counter(), time.process_time()
        try:
            with redirect_stdout(StringIO()), redirect_stderr(StringIO()):  # a solver's or a plugin's chatter
                summary = command.run(case_file, out)
        except InputError as exc:
            code, error = 2, str(exc)
        except Interrupted as exc:
            code, error = 130, str(exc)
        except OedError as exc:
            code, error = 1, str(exc)
        except MemoryError:
            code, error = 1, "out of memory (the grid or the planner's sizes are too large for this machine)"
        except Exception as exc:  # a bug in a command fails its task, not the worker
            code, error = -1, f"{type(exc).__name__}: {exc}"
        seconds, cpu_seconds = time.perf_counter() - clock, time.process_time() - cpu
        files = {name: (out / name).read_bytes() for name in command.files if (out / name).is_file()}
        missing = [name for name in command.files if name not in files]
        if error is None and missing:
            error = f"the command wrote no {', '.join(missing)}"
        ok = error is None
        return TaskOutcome(task.id, task.digest, ok, code, summary if ok else None,
                           None if ok else " ".join(error.split()), seconds, cpu_seconds, files,
                           f"{socket.gethostname()}:{os.getpid()}")
