"""Studies: a case swept over many values, run as tasks on Dask, gathered into one table (docs/studies.md).

A study file names a base case (or several) and the axes of a sweep, e.g.
``"design.vehicle.max_speed" = {start = 0.3, stop = 1.0, num = 8}``. `expand`
turns it into tasks, each a complete case file (TOML text) that `oed run` or
`oed evaluate` could also run alone, and `validate_tasks` checks every one with
the checks its command makes before solving, before any task runs.

`run_study` sends each task's case text to a Dask worker; `execute_task` runs
the command there in-process and returns its JSON summary and the bytes of the
small result files (no shared filesystem, never a solved PDE field). The client
writes each task's files atomically as the task finishes, with a completion
marker holding the hash of the task's case text, so `resume` skips what is
complete and re-runs what changed. The rows end up in study.json, study.csv
and study.md, and a sweep of one or two axes in a plot.

A new `oed` command becomes available to studies by one entry in `COMMANDS`.
"""

from __future__ import annotations

import copy
import csv
import hashlib
import io
import itertools
import json
import logging
import math
import os
import re
import socket
import sys
import tempfile
import threading
import time
import uuid
from contextlib import contextmanager, redirect_stderr, redirect_stdout
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from oed import storage
from oed.errors import InputError

# -- the commands a study can run -------------------------------------------------


@dataclass(frozen=True)
class Command:
    """How a study runs one task with an `oed` command."""

    name: str
    #: the checks the command makes before it solves anything; raises InputError naming the field
    validate: Callable[[Any], None]
    #: the arguments of `oed.cli.main` for (case file, output folder); they must ask for --json
    argv: Callable[[str, str], list[str]]
    #: small result files in the output folder, sent back to the client
    files: tuple[str, ...] = ()
    #: the key of the printed JSON that holds the criteria at high fidelity
    criteria_key: str = "criteria_hifi"
    #: a table of its own over all rows, written beside the study's: (study, rows, output folder) -> files
    report: Callable[[Any, list, Path], list] | None = None


def _check_evaluate(case) -> None:
    """What `oed evaluate` checks before its PDE solve (its [design] table too)."""
    from oed.case import design_spec, planner_from_case

    if not case.sensors:
        raise InputError("sensors", "no [[sensors]] given: the FIM needs at least one sensor")
    if case.design:
        design_spec(case, case.registry)
        planner_from_case(case, case.registry)


def _check_run(case) -> None:
    """What `oed run` checks before its PDE solve: the design problem, the planner and its solver."""
    from oed.api import build_planner, design_problem

    design_problem(case)
    build_planner(case)


def _check_online(case) -> None:
    """What `oed online` checks before its first solve: [online], [design], the planner and its solver."""
    from oed.online import build_experiment

    build_experiment(case, case.registry)


def _online_report(study, rows, out):
    from oed.montecarlo import report

    return report(study, rows, out)


COMMANDS: dict[str, Command] = {
    "run": Command("run", _check_run, lambda case, out: ["run", case, "--json", "-q", "-o", out],
                   files=("design.json", "design.npz", "design.png")),
    "evaluate": Command("evaluate", _check_evaluate, lambda case, out: ["evaluate", case, "--json"],
                        criteria_key="criteria"),
    # criteria of the samples' FIM at theta_true; report: the Monte Carlo table (oed.montecarlo)
    "online": Command("online", _check_online, lambda case, out: ["online", case, "--json", "-q", "--no-plot", "-o", out],
                      files=("online.json",), report=_online_report),
}

# -- the study file -----------------------------------------------------------------

STUDY_KEYS = {"title", "name", "base", "bases", "command", "combine", "sweep", "plot"}
SUMMARY_FILE = "summary.json"  # the command's printed JSON
CASE_FILE = "case.toml"  # the task as a case file of its own
MARKER_FILE = "complete.json"  # written last: the task's digest and the sizes of its files
ERROR_FILE = "error.txt"
RANGE_KEYS = {"start", "stop", "num", "step"}
MAX_TASKS = 100_000  # a typo in a range should not fill the disk


@dataclass
class Axis:
    """One swept field and its values, in order."""

    name: str  # a dotted name such as "design.vehicle.max_speed", or "len(sensors)"
    values: list


@dataclass
class Study:
    name: str
    title: str
    path: Path
    bases: dict[str, tuple[Path, dict]]  # base name (file stem) -> (path, parsed TOML)
    command: str = "run"
    combine: str = "product"
    axes: list[Axis] = field(default_factory=list)
    plot: str | None = "study.png"  # file name in the output folder, None: no plot

    @property
    def plot_axes(self) -> list[str]:
        """The axes a plot draws: the swept ones, and the base when there are several."""
        return [a.name for a in self.axes] + (["base"] if len(self.bases) > 1 else [])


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


def _read_toml(path: Path, field_name: str) -> dict:
    try:
        return tomllib.loads(path.read_text())
    except OSError as exc:
        raise InputError(field_name, f"cannot read {path} ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise InputError(field_name, f"{path} is not UTF-8 text (TOML must be)") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(field_name, f"{path}: malformed TOML: {exc}") from None


def load_study(path: str | Path) -> Study:
    """Read and check a study file; its base cases are read relative to it."""
    path = Path(path)
    data = _read_toml(path, str(path))
    for key in data:
        if key not in STUDY_KEYS:
            raise InputError(key, f"unknown key of a study file; allowed: {', '.join(sorted(STUDY_KEYS))}")
    name = _string(data.get("name", path.stem), "name")
    if not re.fullmatch(r"[A-Za-z0-9._-]+", name):
        raise InputError("name", f"must be letters, digits, '.', '_' or '-' (it names the output folder), got {name!r}")
    title = _string(data.get("title", name), "title")
    if ("base" in data) == ("bases" in data):
        raise InputError("base", 'give exactly one of base = "CASE.toml" or bases = ["A.toml", "B.toml", ...]')
    if "base" in data:
        files, where = [_string(data["base"], "base")], ["base"]
    else:
        if not isinstance(data["bases"], list) or not data["bases"]:
            raise InputError("bases", "must be a non-empty array of case file names")
        files = [_string(f, f"bases[{i}]") for i, f in enumerate(data["bases"])]
        where = [f"bases[{i}]" for i in range(len(files))]
    bases: dict[str, tuple[Path, dict]] = {}
    for file, field_name in zip(files, where):
        base_path = (path.parent / file)
        if base_path.stem in bases:
            raise InputError(field_name, f"two bases are named {base_path.stem!r}; the base's file name names its "
                                         "tasks, so give each a different one")
        bases[base_path.stem] = (base_path, _read_toml(base_path, field_name))
    command = data.get("command", "run")
    if command not in COMMANDS:
        raise InputError("command", f"must be one of {', '.join(repr(c) for c in COMMANDS)}, got {command!r}")
    combine = data.get("combine", "product")
    if combine not in ("product", "zip"):
        raise InputError("combine", f'must be "product" or "zip", got {combine!r}')
    sweep = data.get("sweep", {})
    if not isinstance(sweep, dict):
        raise InputError("sweep", 'must be a table of "dotted.name" = [values]')
    axes = [Axis(name, _axis_values(name, spec)) for name, spec in _flatten(sweep)]
    for axis in axes:
        parse_name(axis.name, _sweep_field(axis.name))
    if combine == "zip" and len({len(a.values) for a in axes}) > 1:
        lengths = ", ".join(f"{a.name} {len(a.values)}" for a in axes)
        raise InputError("combine", f'"zip" needs axes of one length; the sweep has {lengths}')
    count = len(bases) * (len(axes[0].values) if combine == "zip" and axes else math.prod(len(a.values) for a in axes))
    if count > MAX_TASKS:
        raise InputError("sweep", f"makes {count} tasks; a study has at most {MAX_TASKS}")
    plot = data.get("plot", "study.png")
    if plot is False:
        plot = None
    elif not (isinstance(plot, str) and plot.endswith(".png") and Path(plot).name == plot):
        raise InputError("plot", f'must be a file name ending in .png (written in the output folder), or false; '
                                 f'got {plot!r}')
    return Study(name=name, title=title, path=path, bases=bases, command=command, combine=combine, axes=axes,
                 plot=plot)


def _flatten(sweep: dict, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """Axes as (dotted name, spec): an unquoted design.vehicle.max_speed = [...] is a nested table in TOML."""
    for key, spec in sweep.items():
        name = f"{prefix}.{key}" if prefix else key
        if isinstance(spec, dict) and not set(spec) & RANGE_KEYS:
            yield from _flatten(spec, name)
        else:
            yield name, spec


def _string(value, where: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise InputError(where, f"must be a non-empty string, got {value!r}")
    return value


def _sweep_field(name: str) -> str:
    return f'sweep."{name}"'


def _axis_values(name: str, spec) -> list:
    """A list of values, or a range: {start, stop, num} (linspace) or {start, stop, step} (integers)."""
    where = _sweep_field(name)
    if isinstance(spec, list):
        if not spec:
            raise InputError(where, "needs at least one value")
        return spec
    if not isinstance(spec, dict):
        raise InputError(where, f"must be a list of values or a range {{start, stop, num}} or {{start, stop, step}}, "
                                f"got {spec!r}")
    keys = set(spec)
    if keys not in ({"start", "stop", "num"}, {"start", "stop", "step"}):
        raise InputError(where, f"a range has the keys start, stop and one of num (linspace) or step (integers); "
                                f"got {', '.join(sorted(keys)) or 'none'}")
    for key, value in spec.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise InputError(f"{where}.{key}", f"must be a finite number, got {value!r}")
    start, stop = spec["start"], spec["stop"]
    if "num" in spec:
        num = spec["num"]
        if not isinstance(num, int) or not 1 <= num <= MAX_TASKS:
            raise InputError(f"{where}.num", f"must be an integer in [1, {MAX_TASKS}], got {num!r}")
        if num == 1:
            return [start]
        # 12 significant digits: 0.3..1.0 in 8 steps gives 0.4, not 0.39999999999999997
        return [float(f"{start + (stop - start) * i / (num - 1):.12g}") for i in range(num)]
    step = spec["step"]
    for key in ("start", "stop", "step"):
        if not isinstance(spec[key], int):
            raise InputError(f"{where}.{key}", f"must be an integer (step ranges are integers; for numbers between, "
                                               f"give num instead of step), got {spec[key]!r}")
    if step == 0 or (stop - start) * step < 0:
        raise InputError(f"{where}.step", f"must be non-zero and lead from start {start} to stop {stop}, got {step}")
    if (stop - start) // step + 1 > MAX_TASKS:
        raise InputError(where, f"has {(stop - start) // step + 1} values; a study has at most {MAX_TASKS} tasks")
    return list(range(start, stop + (1 if step > 0 else -1), step))  # stop included, as in linspace


# -- dotted names: addressing any field of a case ---------------------------------------

_KEY = r"[A-Za-z0-9_-]+"
_PART = re.compile(rf"({_KEY})((?:\[\d+\])*)")


def parse_name(name: str, where: str | None = None) -> tuple[bool, list]:
    """`design.vehicle.max_speed` -> (False, ["design", "vehicle", "max_speed"]); `sensors[0].sigma` ->
    (False, ["sensors", 0, "sigma"]); `len(sensors)` -> (True, ["sensors"]): the number of entries."""
    where = where or _sweep_field(name)
    length = re.fullmatch(r"len\((.*)\)", name)
    text = length.group(1) if length else name
    steps: list = []
    for part in text.split("."):
        match = _PART.fullmatch(part)
        if not match:
            raise InputError(where, "is not a field name: give dotted keys with [index] for arrays, e.g. "
                                    "design.vehicle.max_speed, sensors[0].sigma, model.theta[1], or len(sensors)")
        steps.append(match.group(1))
        steps.extend(int(i) for i in re.findall(r"\[(\d+)\]", match.group(2)))
    return bool(length), steps


def _describe(steps: list) -> str:
    out = ""
    for step in steps:
        out += f"[{step}]" if isinstance(step, int) else (f".{step}" if out else step)
    return out


def _walk(data: dict, steps: list, where: str, base: str, create: bool):
    """The container holding the last step, creating missing tables on the way when `create`."""
    node = data
    for i, step in enumerate(steps[:-1]):
        here = _describe(steps[: i + 1])
        if isinstance(step, int):
            if not isinstance(node, list):
                raise InputError(where, f"{_describe(steps[:i]) or 'the case'} is not an array in the base case {base}")
            if step >= len(node):
                raise InputError(where, f"{here} does not exist: the base case {base} has {len(node)} entries in "
                                        f"{_describe(steps[:i])}")
            node = node[step]
        else:
            if not isinstance(node, dict):
                raise InputError(where, f"{_describe(steps[:i])} is not a table in the base case {base}")
            if step not in node:
                if not create or isinstance(steps[i + 1], int):
                    raise InputError(where, f"{here} is not in the base case {base}")
                node[step] = {}
            node = node[step]
    return node


def set_field(data: dict, name: str, value, base: str = "") -> None:
    """Set the field `name` of a case's TOML data (tables on the way are created, array entries must exist)."""
    where = _sweep_field(name)
    length, steps = parse_name(name, where)
    if length:
        array = _walk(data, steps + [None], where, base, create=False)
        if not isinstance(array, list):
            raise InputError(where, f"{_describe(steps)} is not an array in the base case {base}")
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise InputError(where, f"the number of entries must be an integer >= 0, got {value!r}")
        if value > len(array):
            raise InputError(where, f"asks for {value} entries but the base case {base} has {len(array)} in "
                                    f"{_describe(steps)}; give the base at least {value} (len() keeps the first n)")
        del array[value:]
        return
    node = _walk(data, steps, where, base, create=True)
    last = steps[-1]
    if isinstance(last, int):
        if not isinstance(node, list):
            raise InputError(where, f"{_describe(steps[:-1])} is not an array in the base case {base}")
        if last >= len(node):
            raise InputError(where, f"{_describe(steps)} does not exist: the base case {base} has {len(node)} "
                                    f"entries in {_describe(steps[:-1])}")
        node[last] = value
    else:
        if not isinstance(node, dict):
            raise InputError(where, f"{_describe(steps[:-1])} is not a table in the base case {base}")
        node[last] = value


# -- expansion ------------------------------------------------------------------------------


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else _toml_string(key)


def _toml_string(text: str) -> str:
    escaped = text.replace("\\", "\\\\").replace('"', '\\"')
    return '"' + re.sub(r"[\x00-\x1f\x7f]", lambda m: f"\\u{ord(m.group()):04x}", escaped) + '"'


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"no TOML form for {type(value).__name__}")


def _tables_array(value) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def toml_dumps(data: dict, prefix: str = "") -> str:
    """TOML text of parsed TOML data (values on one line each, then [tables], then [[arrays of tables]])."""
    lines = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in data.items()
             if not isinstance(v, dict) and not _tables_array(v)]
    text = "\n".join(lines) + ("\n" if lines else "")
    for key, value in data.items():
        name = f"{prefix}.{_toml_key(key)}" if prefix else _toml_key(key)
        if isinstance(value, dict):
            text += f"\n[{name}]\n" + toml_dumps(value, name)
        elif _tables_array(value):
            for entry in value:
                text += f"\n[[{name}]]\n" + toml_dumps(entry, name)
    return text


def _label(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return ",".join(_label(v) for v in value)
    if isinstance(value, dict):
        return storage.dumps(value, separators=(",", ":"), sort_keys=True)
    return str(value)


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
        parts += [f"{short}={_label(v)}" for short, v in zip(shorts, values)]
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
        label = ", ".join(f"{k} = {_label(v)}" for k, v in swept.items())
        if label:  # the task's plots and reports say which values made it
            data["title"] = f"{data.get('title', base)} [{label}]"
        lengths = [(k, v) for k, v in swept.items() if k.startswith("len(")]
        for key, value in swept.items():  # fields first, then len(): a field of an entry that is dropped may be set
            if not key.startswith("len("):
                set_field(data, key, value, base_path.name)
        for key, value in lengths:
            set_field(data, key, value, base_path.name)
        header = f"# task {task_id} of a study on {base_path.name}" + (f": {label}" if label else "") + "\n"
        text = header + toml_dumps(data)
        all_values = ({"base": base} if len(study.bases) > 1 else {}) | swept
        tasks.append(Task(id=task_id, index=index, command=study.command, values=all_values, case_text=text))
    return tasks


class TaskInputError(InputError):
    """Bad input in one task of a study: names the task, then the field."""

    def __init__(self, task: Task, error: InputError):
        self.task = task
        super().__init__(error.field, error.message)

    def __str__(self) -> str:
        values = ", ".join(f"{k} = {_label(v)}" for k, v in self.task.values.items())
        return f"task {self.task.id}" + (f" ({values})" if values else "") + f": {self.field}: {self.message}"


def validate_tasks(tasks: list[Task]) -> None:
    """Every task as its command would check it before solving; the first bad one raises TaskInputError."""
    from oed.case import case_from_dict

    for task in tasks:
        try:
            case = case_from_dict(tomllib.loads(task.case_text), name=task.id)
            COMMANDS[task.command].validate(case)
        except InputError as exc:
            raise TaskInputError(task, exc) from None


# -- one task, on a worker --------------------------------------------------------------------

# stdout and stderr are per process: tasks of one process run one at a time
_ONE_TASK_AT_A_TIME = threading.Lock()


def execute_task(task: Task) -> dict:
    """Run one task in this process and return what the client needs; never raises for a failed task.

    The case is written to a temporary folder and the command runs in-process
    through `oed.cli.main` with --json (its stdout captured). Returns
    ``{"id", "digest", "ok", "exit_code", "summary", "error", "seconds", "cpu_seconds", "files", "worker"}``:
    the printed JSON (None if it failed), the error's one line (None if ok), the
    wall and CPU time (CPU well below wall: the core was shared), the bytes of
    the command's result files, and host:pid of the process that ran it.
    """
    from oed import cli

    command = COMMANDS[task.command]
    with _ONE_TASK_AT_A_TIME, tempfile.TemporaryDirectory(prefix="oed-task-") as tmp:
        case_file = Path(tmp) / f"{task.id}.toml"
        case_file.write_text(task.case_text)
        out = Path(tmp) / "out"
        stdout, stderr = io.StringIO(), io.StringIO()
        error = None
        clock, cpu = time.perf_counter(), time.process_time()
        try:
            with redirect_stdout(stdout), redirect_stderr(stderr):
                code = cli.main(command.argv(str(case_file), str(out)))
        except SystemExit as exc:  # argparse refusing the arguments
            code = exc.code if isinstance(exc.code, int) else 2
        except Exception as exc:  # a bug in a command fails its task, not the worker
            code, error = -1, f"{type(exc).__name__}: {exc}"
        seconds, cpu_seconds = time.perf_counter() - clock, time.process_time() - cpu
        summary = None
        if code == 0:
            try:
                summary = json.loads(stdout.getvalue().strip().splitlines()[-1])
            except (ValueError, IndexError):
                error = f"the command printed no JSON summary: {stdout.getvalue()[:200]!r}"
        elif error is None:
            lines = [line for line in stderr.getvalue().splitlines() if line.strip()]
            error = lines[-1].removeprefix("oed: error: ") if lines else f"exit status {code}"
        files = {name: (out / name).read_bytes() for name in command.files if (out / name).is_file()}
        missing = [name for name in command.files if name not in files]
        if summary is not None and missing:
            error = f"the command wrote no {', '.join(missing)}"
        ok = summary is not None and error is None
        return {"id": task.id, "digest": task.digest, "ok": ok, "exit_code": code, "summary": summary if ok else None,
                "error": None if ok else " ".join(str(error).split()), "seconds": seconds, "cpu_seconds": cpu_seconds,
                "files": files, "worker": f"{socket.gethostname()}:{os.getpid()}"}


# -- results on the client -----------------------------------------------------------------------


def _criterion_of(task: Task) -> str:
    design = tomllib.loads(task.case_text).get("design", {})
    return design.get("criterion", "D") if isinstance(design, dict) else "D"


def _published_of(task: Task) -> float | None:
    """The case's [published] value (docs/case-files.md), reported beside ours; None if it has none."""
    published = tomllib.loads(task.case_text).get("published", {})
    value = published.get("value") if isinstance(published, dict) else None
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def _row(task: Task, folder: Path, summary: dict | None, seconds: float, error: str | None = None,
         reused: bool = False) -> dict:
    """One line of the study's table."""
    command = COMMANDS[task.command]
    criteria = dict((summary or {}).get(command.criteria_key) or {})
    row = {
        "task": task.id,
        "values": task.values,
        "status": "failed" if summary is None else str(summary.get("status", "ok")),
        "criterion": (summary or {}).get("criterion") or _criterion_of(task),
        "criteria_hifi": criteria,
        "seconds": round(float(seconds), 3),
        "results": str(folder),
    }
    published = _published_of(task)
    if published is not None:
        row["published"] = published
    if error is not None:
        row["error"] = error
    if reused:
        row["reused"] = True
    return row


def store_result(out: Path, task: Task, result: dict) -> dict:
    """Write a finished task's files into out/<task id>/ (each atomically, the marker last); its row."""
    folder = out / task.id
    folder.mkdir(parents=True, exist_ok=True)
    (folder / MARKER_FILE).unlink(missing_ok=True)
    storage.write_text(folder / CASE_FILE, task.case_text)
    if not result["ok"]:
        for name in COMMANDS[task.command].files + (SUMMARY_FILE,):  # no stale results beside an error
            (folder / name).unlink(missing_ok=True)
        storage.write_text(folder / ERROR_FILE, result["error"] + "\n")
        return _row(task, folder, None, result["seconds"], error=result["error"])
    (folder / ERROR_FILE).unlink(missing_ok=True)
    summary = dict(result["summary"])
    if "files" in summary:  # the worker's temporary paths mean nothing here
        summary["files"] = {Path(p).suffix.lstrip("."): str(folder / Path(p).name) for p in summary["files"].values()}
    files = {SUMMARY_FILE: storage.dumps(summary, indent=1).encode(), **result["files"]}
    for name, data in files.items():
        storage.write_bytes(folder / name, data)
    marker = {"digest": task.digest, "seconds": result["seconds"], "cpu_seconds": result.get("cpu_seconds"),
              "worker": result.get("worker"),
              "files": {n: len(d) for n, d in files.items()}}
    storage.write_text(folder / MARKER_FILE, storage.dumps(marker, indent=1))
    return _row(task, folder, summary, result["seconds"])


def completed_row(out: Path, task: Task) -> dict | None:
    """The row of a task whose results in out/<task id>/ are complete for this very task, else None."""
    folder = out / task.id
    try:
        marker = json.loads((folder / MARKER_FILE).read_text())
        if marker.get("digest") != task.digest:
            return None
        for name, size in marker["files"].items():
            if (folder / name).stat().st_size != size:
                return None
        summary = json.loads((folder / SUMMARY_FILE).read_text())
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    return _row(task, folder, summary, marker.get("seconds", 0.0), reused=True)


# -- running on Dask --------------------------------------------------------------------------------

WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
CONNECT_TIMEOUT = "10s"  # to reach a --scheduler


def default_workers() -> int:
    """One worker per core this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover (not Linux)
        return os.cpu_count() or 1


@contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None) -> Iterator:
    """A client of the Dask scheduler at `scheduler`, or of a local cluster of `workers` processes
    (default: one per core), one thread each, BLAS and OpenMP single-threaded in the workers."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError("--scheduler", f"cannot reach a Dask scheduler at {scheduler} ({exc})") from None
        with client:
            yield client
        return
    n = workers or default_workers()
    with _workers_ignore_ctrl_c():
        # logs at ERROR: a task cancelled on Ctrl-C is no warning; failures are reported per task
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                               env=dict(WORKER_ENV), silence_logs=logging.ERROR)
    with cluster, Client(cluster) as client:
        yield client


@contextmanager
def _workers_ignore_ctrl_c() -> Iterator[None]:
    """Worker processes started inside inherit SIGINT ignored: Ctrl-C on a terminal reaches the whole
    process group, and only this process should answer it (keep what finished, close the cluster)."""
    import signal

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@dataclass
class StudyResult:
    rows: list[dict]  # in task order; of finished tasks only when interrupted
    output: Path
    files: list[Path]  # the table files and the plot
    interrupted: bool = False
    reused: int = 0  # tasks skipped by resume

    @property
    def failed(self) -> int:
        return sum(r["status"] == "failed" for r in self.rows)


def run_study(study: Study, output: str | Path | None = None, client=None, scheduler: str | None = None,
              workers: int | None = None, resume: bool = False, progress: bool = True, stream=None,
              tasks: list[Task] | None = None) -> StudyResult:
    """Expand and validate the study, run its tasks on Dask, and write the results and the table.

    `client`: an existing `distributed.Client` (else one is made: `scheduler`
    or a local cluster of `workers`). A failed task is reported in one line and
    the others go on; Ctrl-C keeps the finished ones and returns with
    `interrupted` set.
    """
    from oed.progress import ProgressBar

    tasks = expand(study) if tasks is None else tasks
    validate_tasks(tasks)
    out = Path(output) if output is not None else Path("results") / study.name
    if out.exists() and not out.is_dir():
        raise InputError("--output", f"{out} is a file; give a folder for the results")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError("--output", f"cannot create the folder {out} ({exc.strerror})") from None
    stream = stream if stream is not None else sys.stderr
    rows: dict[str, dict] = {}
    if resume:
        for task in tasks:
            row = completed_row(out, task)
            if row is not None:
                rows[task.id] = row
    reused = len(rows)
    pending = [t for t in tasks if t.id not in rows]
    interrupted = False
    if progress and reused:
        print(f"oed study {study.name}: {reused} of {len(tasks)} tasks complete already (--resume)", file=stream)
    if pending:
        label = f"oed study {study.name}"
        try:
            if client is not None:
                _run_tasks(client, pending, out, rows, ProgressBar(len(pending), stream, label) if progress else None)
            else:
                with dask_client(scheduler, workers) as own:
                    _run_tasks(own, pending, out, rows, ProgressBar(len(pending), stream, label) if progress else None)
        except KeyboardInterrupt:
            interrupted = True
            for task in pending:  # Ctrl-C may land between a task's marker and its row
                if task.id not in rows and (row := completed_row(out, task)) is not None:
                    rows[task.id] = {k: v for k, v in row.items() if k != "reused"}
    ordered = [rows[t.id] for t in tasks if t.id in rows]
    files = write_table(study, ordered, out)
    report = COMMANDS[study.command].report
    if report is not None and ordered and not interrupted:
        files.extend(report(study, ordered, out))
    if study.plot and not interrupted:
        picture = plot_study(study, ordered, out / study.plot)
        if picture is not None:
            files.append(picture)
    return StudyResult(rows=ordered, output=out, files=files, interrupted=interrupted, reused=reused)


def _run_tasks(client, tasks: list[Task], out: Path, rows: dict, bar) -> None:
    from distributed import as_completed

    futures = {client.submit(execute_task, task, key=f"oed-{task.id}-{uuid.uuid4().hex[:8]}", pure=False): task
               for task in tasks}
    done = failed = 0
    threads, asked, waiting = 0, -math.inf, False
    remaining = len(futures)
    finished = as_completed(futures)
    try:
        while remaining:
            if time.monotonic() - asked > 1.0:  # workers may come and go on a shared cluster
                threads, asked = sum(client.nthreads().values()), time.monotonic()
                if threads == 0 and not waiting and bar:
                    bar.message("no Dask workers yet: the tasks wait for workers to join the scheduler")
                waiting = threads == 0
            if bar:
                bar.update(done=done, failed=failed, running=min(remaining, threads))
            batch = finished.next_batch(block=False)
            if not batch:
                time.sleep(0.1)
                if bar:
                    bar.tick()
                continue
            for future in batch:
                task = futures[future]
                try:
                    result = future.result()
                except Exception as exc:  # the worker died (KilledWorker) or could not run it
                    result = {"ok": False, "error": " ".join(f"{type(exc).__name__}: {exc}".split()),
                              "seconds": 0.0, "files": {}}
                future.release()
                row = store_result(out, task, result)
                rows[task.id] = row
                remaining -= 1
                if row["status"] == "failed":
                    failed += 1
                    if bar:
                        bar.message(f"task {task.id} failed: {row['error']}")
                else:
                    done += 1
        if bar:
            bar.update(done=done, failed=failed, running=0)
    except BaseException:
        client.cancel([f for f in futures if not f.done()])
        raise
    finally:
        if bar:
            bar.close()


# -- the table and the plot -----------------------------------------------------------------------------


def _axis_names(rows: list[dict]) -> list[str]:
    names: list[str] = []
    for row in rows:
        names += [k for k in row["values"] if k not in names]
    return names


def _criteria_names(rows: list[dict]) -> list[str]:
    names: list[str] = []
    for row in rows:
        names += [k for k in row["criteria_hifi"] if k not in names]
    return names


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}" if math.isfinite(value) else ""
    return _label(value)


def _csv_cell(value) -> str:
    """Full precision: the CSV is for further work."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    if isinstance(value, (list, dict)):
        return storage.dumps(value, separators=(",", ":"))
    return str(value) if not isinstance(value, bool) else _label(value)


def criterion_value(row: dict) -> float:
    """The row's own criterion at high fidelity; NaN where it failed or M is singular."""
    value = row["criteria_hifi"].get(row["criterion"])
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else math.nan


def table_json(rows: list[dict]) -> str:
    """`{"rows": [...]}` as strict JSON (non-finite numbers as null)."""
    return storage.dumps({"rows": rows})


def write_table(study: Study, rows: list[dict], out: Path) -> list[Path]:
    """study.json, study.csv and study.md in `out`: one row per task."""
    axes = (["base"] if len(study.bases) > 1 else []) + [a.name for a in study.axes]
    criteria = _criteria_names(rows)
    paths = [out / "study.json", out / "study.csv", out / "study.md"]
    document = {"study": study.name, "title": study.title, "command": study.command, "axes": axes, "rows": rows}
    storage.write_text(paths[0], storage.dumps(document, indent=1) + "\n")

    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    published = any("published" in r for r in rows)
    writer.writerow(["task", *axes, "status", "criterion", "value_hifi", *[f"{c}_hifi" for c in criteria],
                     *(["published"] if published else []), "seconds", "results", "error"])
    for row in rows:
        writer.writerow([row["task"], *[_csv_cell(row["values"].get(a)) for a in axes], row["status"],
                         row["criterion"], _csv_cell(criterion_value(row)),
                         *[_csv_cell(row["criteria_hifi"].get(c)) for c in criteria],
                         *([_csv_cell(row.get("published"))] if published else []), row["seconds"], row["results"],
                         row.get("error", "")])
    storage.write_text(paths[1], buffer.getvalue())
    storage.write_text(paths[2], markdown_table(study, rows, axes, out))
    return paths


def markdown_table(study: Study, rows: list[dict], axes: list[str] | None = None, out: Path | None = None) -> str:
    """The table for reading: the swept values, the status, the criterion at high fidelity, the time."""
    axes = axes if axes is not None else _axis_names(rows)
    names = sorted({r["criterion"] for r in rows})
    header = f"Psi_{names[0]} (hifi)" if len(names) == 1 else "Psi (hifi)"
    published = ["published"] if any("published" in r for r in rows) else []  # the sources' values, beside ours
    lines = [f"| {' | '.join(['task', *axes, 'status', header, *published, 'seconds', 'results'])} |",
             "|" + "---|" * (len(axes) + 5 + len(published))]
    for row in rows:
        value = _cell(criterion_value(row)) + ("" if len(names) == 1 else f" ({row['criterion']})")
        status = row["status"] + (f": {row['error']}" if row.get("error") else "")
        results = row["results"]
        if out is not None:
            results = os.path.relpath(results, out)
        cells = [row["task"], *[_cell(row["values"].get(a)) for a in axes], status.replace("|", "/"), value,
                 *[_cell(row.get("published")) for _ in published], f"{row['seconds']:.2f}", results]
        lines.append(f"| {' | '.join(cells)} |")
    return "\n".join(lines) + "\n"


def plot_study(study: Study, rows: list[dict], out: Path) -> Path | None:
    """The criterion at high fidelity against the swept value (one axis), or lines and a heat map (two axes,
    combined as a product). Returns None, drawing nothing, for other sweeps."""
    import numpy as np
    from matplotlib.figure import Figure

    axes = study.plot_axes
    if study.combine == "zip" and len(study.axes) > 1:  # zipped axes move together: draw against the first
        axes = [study.axes[0].name] + (["base"] if len(study.bases) > 1 else [])
    if not rows or not 1 <= len(axes) <= 2:
        return None
    names = sorted({r["criterion"] for r in rows})
    ylabel = (f"Psi_{names[0]}" if len(names) == 1 else "Psi") + " (high fidelity)"
    x_name = axes[0]
    x_values = _values_in_order(rows, x_name)
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in x_values)
    x_pos = {_key(v): (float(v) if numeric else i) for i, v in enumerate(x_values)}
    groups = _values_in_order(rows, axes[1]) if len(axes) == 2 else [None]

    by_values = {(_key(r["values"].get(x_name)), _key(r["values"].get(axes[1])) if len(axes) == 2 else _key(None)):
                 criterion_value(r) for r in rows}

    def value_at(x, g) -> float:  # NaN: failed, or not run (an interrupted study)
        return by_values.get((_key(x), _key(g)), math.nan)

    fig = Figure(figsize=(11, 4.5) if len(axes) == 2 else (6, 4.5), layout="constrained")
    ax = fig.add_subplot(1, 2 if len(axes) == 2 else 1, 1)
    for g in groups:
        ys = [value_at(x, g) for x in x_values]
        ax.plot([x_pos[_key(x)] for x in x_values], ys, "o-", label=None if g is None else f"{axes[1]} = {_label(g)}")
    ax.set_xlabel(x_name + (" (zipped with " + ", ".join(a.name for a in study.axes[1:]) + ")"
                            if study.combine == "zip" and len(study.axes) > 1 else ""))
    ax.set_ylabel(ylabel)
    if not numeric:
        ax.set_xticks(range(len(x_values)), [_label(v) for v in x_values])
    if len(axes) == 2:
        ax.legend(fontsize="small")
    ax.grid(alpha=0.3)
    if len(axes) == 2:
        grid = np.array([[value_at(x, g) for x in x_values] for g in groups])
        heat = fig.add_subplot(1, 2, 2)
        image = heat.imshow(grid, origin="lower", aspect="auto", cmap="viridis_r")
        heat.set_xticks(range(len(x_values)), [_label(v) for v in x_values])
        heat.set_yticks(range(len(groups)), [_label(g) for g in groups])
        heat.set_xlabel(x_name)
        heat.set_ylabel(axes[1])
        finite = grid[np.isfinite(grid)]
        middle = (finite.min() + finite.max()) / 2 if finite.size else 0.0
        for (i, j), v in np.ndenumerate(grid):
            heat.text(j, i, "n/a" if not math.isfinite(v) else f"{v:.3g}", ha="center", va="center",
                      fontsize="small", color="white" if math.isfinite(v) and v > middle else "black")
        fig.colorbar(image, ax=heat, label=ylabel)
    fig.suptitle(study.title)
    storage.write_figure(out, fig, dpi=110)
    return out


def _key(value) -> str:
    return storage.dumps(value, sort_keys=True)


def _values_in_order(rows: list[dict], name: str) -> list:
    seen: dict[str, Any] = {}
    for row in rows:
        value = row["values"].get(name)
        seen.setdefault(_key(value), value)
    return list(seen.values())


# -- the command line -------------------------------------------------------------------------------------


def add_arguments(parser) -> None:
    """The options of `oed study`."""
    parser.add_argument("study", help="the study file (TOML, docs/studies.md)")
    parser.add_argument("--json", action="store_true", help='print {"rows": [...]} as one JSON object')
    parser.add_argument("-o", "--output", default=None, help="output folder (default results/STUDY)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="an existing Dask scheduler, e.g. tcp://127.0.0.1:8786 (default: a local cluster)")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes of the local cluster (default: one per core)")
    parser.add_argument("--resume", action="store_true", help="skip tasks whose results are complete")
    parser.add_argument("--check", action="store_true", help="expand and validate the tasks, list them, run none")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def main(args) -> int:
    """`oed study`: exit 0 if every task succeeded, 1 if any failed, 130 on Ctrl-C (2 for bad input)."""
    if args.workers is not None and args.workers < 1:
        raise InputError("--workers", f"must be >= 1, got {args.workers}")
    if args.workers is not None and args.scheduler:
        raise InputError("--workers", "sizes the local cluster; with --scheduler the cluster has its own workers")
    study = load_study(args.study)
    tasks = expand(study)
    if args.check:
        validate_tasks(tasks)
        if args.json:
            print(storage.dumps({"tasks": [{"id": t.id, "values": t.values} for t in tasks]}))
        else:
            for task in tasks:
                print(f"{task.id}: " + ", ".join(f"{k} = {_label(v)}" for k, v in task.values.items()))
            print(f"{len(tasks)} tasks ({study.command}), all valid")
        return 0
    result = run_study(study, output=args.output, scheduler=args.scheduler, workers=args.workers,
                       resume=args.resume, progress=not args.quiet, tasks=tasks)
    if args.json:
        print(table_json(result.rows))
    else:
        print(markdown_table(study, result.rows, out=result.output), end="")
        print("wrote " + ", ".join(str(p) for p in result.files))
    if result.interrupted:
        print(f"oed: interrupted; the {len(result.rows)} finished tasks are in {result.output}", file=sys.stderr)
        return 130
    if result.failed:
        print(f"oed: {result.failed} of {len(result.rows)} tasks failed", file=sys.stderr)
        return 1
    return 0
