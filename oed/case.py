"""Case files: a declarative TOML description of one experiment (docs/case-files.md).

Loading validates every field and raises `InputError` naming it, so a user
sees one clear line instead of a traceback deep in a solver.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Any

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from oed.errors import InputError
from oed.fleet import Sensor
from oed.geometry import Path
from oed.model import Actuator, PDEModel
from oed.plugins import create_plugin, registry
from oed.validate import list_of_tables, no_unknown_keys, number, points, table, text, vector

TOP_LEVEL = {"title", "source", "model", "grid", "horizon", "sensors", "actuators", "design"}
PATH_KEYS = {"static", "waypoints", "times", "points"}


@dataclass
class Case:
    name: str
    title: str
    model: PDEModel
    theta: np.ndarray
    horizon: float
    sensors: list[Sensor]
    actuators: list[Actuator]
    design: dict = field(default_factory=dict)
    source: str = ""

    def solve(self):
        return self.model.solve(self.theta, self.horizon, self.actuators)


def load_case(path: str | FilePath) -> Case:
    path = FilePath(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(str(path), f"cannot read the case file ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise InputError(str(path), "cannot read the case file: it is not UTF-8 text (TOML must be)") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(str(path), f"malformed TOML: {exc}") from None
    return case_from_dict(data, name=path.stem)


def case_from_dict(data: dict, name: str = "case") -> Case:
    no_unknown_keys(data, TOP_LEVEL, "")
    model_table = dict(table(data, "model", required=True))
    model_name = model_table.pop("name", None)
    if not isinstance(model_name, str):
        raise InputError("model.name", f"required: the name of a model plugin ({', '.join(registry().names('models'))})")
    theta = model_table.pop("theta", None)
    grid = table(data, "grid")
    for key in grid:
        if key in model_table:
            raise InputError(f"grid.{key}", f"is also given as model.{key}; give it once")
    options = {**model_table, **grid}
    model = create_plugin("models", model_name, "model", options)

    horizon_table = table(data, "horizon")
    no_unknown_keys(horizon_table, {"tf"}, "horizon")
    tf = number(horizon_table.get("tf", 1.0), "horizon.tf", low=0.0, low_open=True)

    theta = model.nominal_theta if theta is None else model.check_theta(vector(theta, "model.theta"), "model.theta")

    sensors = []
    for j, entry in enumerate(list_of_tables(data, "sensors")):
        where = f"sensors[{j}]"
        no_unknown_keys(entry, PATH_KEYS | {"name", "sigma"}, where)
        sigma = number(entry.get("sigma", 1.0), f"{where}.sigma", low=0.0, low_open=True)
        path = _path(entry, where, tf, model)
        sensors.append(Sensor(path, sigma, text(entry.get("name", f"s{j + 1}"), f"{where}.name")))
    names = [s.name for s in sensors]
    for j, sensor_name in enumerate(names):
        if names.index(sensor_name) != j:
            raise InputError(f"sensors[{j}].name", f"{sensor_name!r} is already the name of sensors[{names.index(sensor_name)}]; names must be unique")
    actuators = []
    for k, entry in enumerate(list_of_tables(data, "actuators")):
        where = f"actuators[{k}]"
        no_unknown_keys(entry, PATH_KEYS | {"name"} | model.actuator_options(), where)
        options = {key: value for key, value in entry.items() if key not in PATH_KEYS | {"name"}}
        path = _path(entry, where, tf, model)
        actuators.append(model.actuator(path, text(entry.get("name", f"a{k + 1}"), f"{where}.name"), options, where))
    return Case(
        name=name,
        title=text(data.get("title", name), "title", empty=True) or name,
        model=model,
        theta=theta,
        horizon=tf,
        sensors=sensors,
        actuators=actuators,
        design=table(data, "design"),
        source=text(data["source"], "source", empty=True) if "source" in data else "",
    )


# -- paths ------------------------------------------------------------------

def _path(table: dict, where: str, tf: float, model: PDEModel) -> Path:
    """One of: static = [x1, x2]; waypoints = [[..], ..]; times = [..] with points = [[..], ..]."""
    dim = model.domain.dim
    given = [k for k in ("static", "waypoints", "times") if k in table]
    if len(given) != 1:
        raise InputError(where, "give exactly one of: static = [x1, x2], waypoints = [[x1, x2], ...], "
                                "or times = [...] with points = [[x1, x2], ...]")
    kind = given[0]
    if "points" in table and kind != "times":
        raise InputError(f"{where}.points", "only goes with times = [...]; with static or waypoints leave it out")
    if kind == "static":
        path = Path.static(points([table["static"]], f"{where}.static", dim)[0])
    elif kind == "waypoints":
        nodes = points(table["waypoints"], f"{where}.waypoints", dim)
        path = Path.waypoints(nodes, 0.0, tf) if len(nodes) > 1 else Path.static(nodes[0])
    else:
        if "points" not in table:
            raise InputError(f"{where}.points", "required together with times")
        times = vector(table["times"], f"{where}.times")
        nodes = points(table["points"], f"{where}.points", dim)
        if len(times) != len(nodes):
            raise InputError(f"{where}.times", f"has {len(times)} entries but points has {len(nodes)}")
        if np.any(np.diff(times) <= 0) or times[0] < 0 or times[-1] > tf:
            raise InputError(f"{where}.times", f"must increase strictly within [0, {tf}]")
        path = Path(times, nodes)
    field_name = f"{where}.{kind if kind != 'times' else 'points'}"
    path.check_inside(model.domain, field_name)
    return path
