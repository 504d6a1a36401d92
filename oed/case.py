"""Case files: a declarative TOML description of one experiment (docs/case-files.md).

Loading validates every field and raises `InputError` naming it, so a user
sees one clear line instead of a traceback deep in a solver.
"""

from __future__ import annotations

import math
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
from oed.fleet import Actuator, Path, Sensor
from oed.model import PDEModel
from oed.plugins import create_plugin, registry

TOP_LEVEL = {"title", "source", "model", "grid", "horizon", "sensors", "actuators", "design", "online"}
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
    online: dict = field(default_factory=dict)
    source: str = ""

    def solve(self):
        return self.model.solve(self.theta, self.horizon, self.actuators)


def load_case(path: str | FilePath) -> Case:
    path = FilePath(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(str(path), f"cannot read the case file ({exc.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(str(path), f"malformed TOML: {exc}") from None
    return case_from_dict(data, name=path.stem)


def case_from_dict(data: dict, name: str = "case") -> Case:
    _no_unknown_keys(data, TOP_LEVEL, "")
    model_table = dict(_table(data, "model", required=True))
    model_name = model_table.pop("name", None)
    if not isinstance(model_name, str):
        raise InputError("model.name", f"required: the name of a model plugin ({', '.join(registry().names('models'))})")
    theta = model_table.pop("theta", None)
    options = {**model_table, **_table(data, "grid")}
    model = create_plugin("models", model_name, "model", options)

    horizon_table = _table(data, "horizon")
    _no_unknown_keys(horizon_table, {"tf"}, "horizon")
    tf = _number(horizon_table.get("tf", 1.0), "horizon.tf", low=0.0, low_open=True)

    theta = model.nominal_theta if theta is None else model.check_theta(_vector(theta, "model.theta"), "model.theta")

    sensors = []
    for j, table in enumerate(_list_of_tables(data, "sensors")):
        where = f"sensors[{j}]"
        _no_unknown_keys(table, PATH_KEYS | {"name", "sigma"}, where)
        sigma = _number(table.get("sigma", 1.0), f"{where}.sigma", low=0.0, low_open=True)
        path = _path(table, where, tf, model)
        sensors.append(Sensor(path, sigma, str(table.get("name", f"s{j + 1}"))))
    actuators = []
    for k, table in enumerate(_list_of_tables(data, "actuators")):
        where = f"actuators[{k}]"
        _no_unknown_keys(table, PATH_KEYS | {"name", "amplitude", "width"}, where)
        options = {key: _number(table[key], f"{where}.{key}") for key in ("amplitude", "width") if key in table}
        if "width" in options and options["width"] <= 0:
            raise InputError(f"{where}.width", f"must be > 0, got {options['width']}")
        path = _path(table, where, tf, model)
        actuators.append(Actuator(path, str(table.get("name", f"a{k + 1}")), options))
    return Case(
        name=name,
        title=str(data.get("title", name)),
        model=model,
        theta=theta,
        horizon=tf,
        sensors=sensors,
        actuators=actuators,
        design=_table(data, "design"),
        online=_table(data, "online"),
        source=str(data.get("source", "")),
    )


# -- field helpers ------------------------------------------------------------

def _table(data: dict, key: str, required: bool = False) -> dict:
    value = data.get(key)
    if value is None:
        if required:
            raise InputError(key, "required table is missing")
        return {}
    if not isinstance(value, dict):
        raise InputError(key, f"must be a table, got {type(value).__name__}")
    return value


def _list_of_tables(data: dict, key: str) -> list[dict]:
    value = data.get(key, [])
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        raise InputError(key, "must be an array of tables ([[%s]])" % key)
    return value


def _no_unknown_keys(table: dict, allowed: set, where: str) -> None:
    for key in table:
        if key not in allowed:
            name = f"{where}.{key}" if where else key
            raise InputError(name, f"unknown key; allowed here: {', '.join(sorted(allowed))}")


def _number(value: Any, where: str, low: float = -math.inf, low_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(where, f"must be a finite number, got {value!r}")
    if value < low or (low_open and value == low):
        raise InputError(where, f"must be {'>' if low_open else '>='} {low}, got {value}")
    return float(value)


def _vector(value: Any, where: str) -> np.ndarray:
    if not isinstance(value, list):
        raise InputError(where, f"must be an array of numbers, got {value!r}")
    return np.array([_number(v, f"{where}[{i}]") for i, v in enumerate(value)])


def _points(value: Any, where: str, dim: int) -> np.ndarray:
    if not isinstance(value, list) or not value:
        raise InputError(where, f"must be a non-empty array of [x1, x2] points, got {value!r}")
    points = []
    for i, p in enumerate(value):
        if not isinstance(p, list) or len(p) != dim:
            raise InputError(f"{where}[{i}]", f"must be a point with {dim} coordinates, got {p!r}")
        points.append(_vector(p, f"{where}[{i}]"))
    return np.array(points)


def _path(table: dict, where: str, tf: float, model: PDEModel) -> Path:
    """One of: static = [x1, x2]; waypoints = [[..], ..]; times = [..] with points = [[..], ..]."""
    dim = model.domain.dim
    given = [k for k in ("static", "waypoints", "times") if k in table]
    if len(given) != 1:
        raise InputError(where, "give exactly one of: static = [x1, x2], waypoints = [[x1, x2], ...], "
                                "or times = [...] with points = [[x1, x2], ...]")
    kind = given[0]
    if kind == "static":
        path = Path.static(_points([table["static"]], f"{where}.static", dim)[0])
    elif kind == "waypoints":
        points = _points(table["waypoints"], f"{where}.waypoints", dim)
        path = Path.waypoints(points, 0.0, tf) if len(points) > 1 else Path.static(points[0])
    else:
        if "points" not in table:
            raise InputError(f"{where}.points", "required together with times")
        times = _vector(table["times"], f"{where}.times")
        points = _points(table["points"], f"{where}.points", dim)
        if len(times) != len(points):
            raise InputError(f"{where}.times", f"has {len(times)} entries but points has {len(points)}")
        if np.any(np.diff(times) <= 0) or times[0] < 0 or times[-1] > tf:
            raise InputError(f"{where}.times", f"must increase strictly within [0, {tf}]")
        path = Path(times, points)
    field_name = f"{where}.{kind if kind != 'times' else 'points'}"
    path.check_inside(model.domain, field_name)
    return path
