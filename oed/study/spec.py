"""The study file: its base case(s), the command, and the axes of the sweep, checked before anything runs.

    base = "fig2a.toml"                      # or bases = ["a.toml", "b.toml"]
    command = "run"                          # run, evaluate or online (oed.study.commands)
    [sweep]
    "design.vehicle.max_speed" = {start = 0.3, stop = 1.0, num = 8}
    "len(sensors)" = [1, 2, 3]
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from oed.cases.case import parse_toml, read_case_text
from oed.core.validate import choice, integer, number
from oed.errors import InputError
from oed.study.commands import COMMANDS
from oed.study.fields import parse_name, sweep_field

STUDY_KEYS = {"title", "name", "base", "bases", "command", "combine", "sweep", "plot"}
RANGE_KEYS = {"start", "stop", "num", "step"}
COMBINES = ("product", "zip")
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


def _read_toml(path: Path, field_name: str, what: str) -> dict:
    """The TOML of a study file or a base case, read as a case file is (`read_case_text`: a FIFO, a device or
    a file over 1 MiB is refused before it is read); an error names `field_name`."""
    try:
        return parse_toml(read_case_text(path, what), str(path))
    except InputError as exc:
        named = exc.message if exc.field == field_name else exc.message.replace(f"the {what}", f"the {what} {exc.field}", 1)
        raise InputError(field_name, named) from None


def load_study(path: str | Path) -> Study:
    """Read and check a study file; its base cases are read relative to it."""
    path = Path(path)
    data = _read_toml(path, str(path), "study file")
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
        bases[base_path.stem] = (base_path, _read_toml(base_path, field_name, "base case"))
    command = choice(data.get("command", "run"), "command", COMMANDS)
    combine = choice(data.get("combine", "product"), "combine", COMBINES)
    sweep = data.get("sweep", {})
    if not isinstance(sweep, dict):
        raise InputError("sweep", 'must be a table of "dotted.name" = [values]')
    axes = [Axis(name, _axis_values(name, spec)) for name, spec in _flatten(sweep)]
    for axis in axes:
        parse_name(axis.name, sweep_field(axis.name))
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


def _axis_values(name: str, spec) -> list:
    """A list of values, or a range: {start, stop, num} (linspace) or {start, stop, step} (integers)."""
    where = sweep_field(name)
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
        number(value, f"{where}.{key}")
    start, stop = spec["start"], spec["stop"]
    if "num" in spec:
        num = spec["num"]
        integer(num, f"{where}.num", low=1, high=MAX_TASKS)
        if num == 1:
            return [start]
        # 12 significant digits: 0.3..1.0 in 8 steps gives 0.4, not 0.39999999999999997
        return [float(f"{start + (stop - start) * i / (num - 1):.12g}") for i in range(num)]
    step = spec["step"]
    for key in ("start", "stop", "step"):
        integer(spec[key], f"{where}.{key}", note="step ranges are integers; for numbers between, give num "
                "instead of step")
    if step == 0 or (stop - start) * step < 0:
        raise InputError(f"{where}.step", f"must be non-zero and lead from start {start} to stop {stop}, got {step}")
    if (stop - start) // step + 1 > MAX_TASKS:
        raise InputError(where, f"has {(stop - start) // step + 1} values; a study has at most {MAX_TASKS} tasks")
    return list(range(start, stop + (1 if step > 0 else -1), step))  # stop included, as in linspace
