"""Case files: a declarative TOML description of one experiment (docs/case-files.md).

Loading validates every field and raises `InputError` naming it, so a user
sees one clear line instead of a traceback deep in a solver.

The module is over 400 lines because it reads the whole file, [design] included, into the core's objects; the
[design] and [online] tables are read into their typed parts by `oed.cases.design_table` and
`oed.cases.online_table`, a run's options from them (`[design.search]`, `certify`, `only_start`) by
`oed.cases.run_options`.
"""

from __future__ import annotations

import dataclasses
import stat
import sys
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Any

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

# the [design] table's parts and the run options' readers, also under the names this module has always offered
from oed.cases.design_table import (DEFAULT_ACTUATOR_PLANNER, DEFAULT_PLANNER, DESIGN_KEYS,  # noqa: F401
                                    DesignTable, design_table)
from oed.cases.online_table import OnlineSettings, read_online
from oed.cases.run_options import FROM_CASE, SEARCH_KEYS, certify_options, only_start, search_options  # noqa: F401
from oed.core.validate import NAME_LIMIT, list_of_tables, matrix, no_unknown_keys, number, points, table, text, vector
from oed.core.validate import SIGMA_RANGE, renamed
from oed.core.validate import sigma as check_sigma
from oed.core.validate import table as validate_table
from oed.core.fleet import Sensor
from oed.core.geometry import Box, Path, PolygonDomain, Window
from oed.core.model import Actuator, PDEModel
from oed.core.problem import DesignProblem, Distances, Vehicle, check_prior
from oed.core.robust import robust_spec
from oed.errors import InputError
from oed.plugins import default_registry

TOP_LEVEL = {"title", "source", "model", "grid", "horizon", "sensors", "actuators", "design", "online", "published"}
PUBLISHED_KEYS = {"value", "criterion", "note"}
PATH_KEYS = {"static", "waypoints", "times", "points"}


@dataclass(frozen=True)
class Case:
    """One experiment as a case file describes it, validated; frozen (a changed copy: `dataclasses.replace`).

    `design` is the [design] table in typed parts (`DesignTable`), which `read_design` checks against the model and
    the vehicles into a `DesignSpec`; `online` the [online] table's settings (None without one)."""

    name: str
    title: str
    model: PDEModel
    theta: np.ndarray
    horizon: float
    sensors: list[Sensor]
    actuators: list[Actuator]
    design: DesignTable = DesignTable()
    source: str = ""
    registry: Any = None  # the plugins the case was loaded with
    online: OnlineSettings | None = None  # for `oed online` (oed.closedloop.experiment)
    published: dict = field(default_factory=dict)  # [published]: the source's value of the criterion, for tables
    model_name: str = ""  # the model plugin and its options, to build the model again on another grid
    model_options: dict = field(default_factory=dict)
    text: str = ""  # the TOML the case was read from (`load_case`): an online run's checkpoint keeps it to resume
    path: str = ""  # the file it was read from

    def solve(self):
        """The PDE solution of the case as given (sensors and actuators on their paths)."""
        return self.model.solve(self.theta, self.horizon, self.actuators)


#: the largest case file read: the published ones are under 5 kB; a larger file is a mistake (a data file, a
#: device), refused before it is read
MAX_CASE_BYTES = 1 << 20


def read_case_text(path: str | FilePath, what: str = "case file") -> str:
    """The text of a case (or study) file; a folder, a FIFO or device, a file over MAX_CASE_BYTES or one that
    is not UTF-8 is an InputError naming the path (nothing blocks or reads without end)."""
    path = FilePath(path)
    try:
        info = path.stat()
    except OSError as exc:
        raise InputError(str(path), f"cannot read the {what} ({exc.strerror})") from None
    if not stat.S_ISREG(info.st_mode):
        kind = "a folder" if stat.S_ISDIR(info.st_mode) else "not a regular file (a pipe, socket or device)"
        raise InputError(str(path), f"cannot read the {what}: it is {kind}")
    if info.st_size > MAX_CASE_BYTES:
        raise InputError(str(path), f"the {what} has {info.st_size} bytes, more than the limit of {MAX_CASE_BYTES} "
                         f"(1 MiB); a {what} is a short TOML text")
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_CASE_BYTES + 1)  # a file that grows while read is still bounded
    except OSError as exc:
        raise InputError(str(path), f"cannot read the {what} ({exc.strerror})") from None
    if len(data) > MAX_CASE_BYTES:
        raise InputError(str(path), f"the {what} has more than {MAX_CASE_BYTES} bytes (1 MiB)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(str(path), f"cannot read the {what}: it is not UTF-8 text (TOML must be)") from None


def load_case(path: str | FilePath, registry=None) -> Case:
    path = FilePath(path)
    text = read_case_text(path)
    case = case_from_dict(parse_toml(text, str(path)), name=path.stem, registry=registry, folder=path.parent)
    return dataclasses.replace(case, text=text, path=str(path))


def parse_toml(text: str, where: str) -> dict:
    """TOML text as a dict; malformed or absurdly nested text is an InputError naming `where`."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(where, f"malformed TOML: {exc}") from None
    except RecursionError:
        raise InputError(where, "malformed TOML: nested too deeply to read") from None


def case_from_dict(data: dict, name: str = "case", registry=None, folder: str | FilePath | None = None) -> Case:
    """A case from parsed TOML; plugins come from `registry` (default: every installed one). `folder`: the case
    file's, against which a relative path in the model's `path_options` is read (None: the working folder)."""
    if registry is None:
        registry = default_registry()
    no_unknown_keys(data, TOP_LEVEL, "")
    built = _model(data, registry, folder)
    model = built.model
    horizon_table = table(data, "horizon")
    no_unknown_keys(horizon_table, {"tf"}, "horizon")
    tf = number(horizon_table.get("tf", 1.0), "horizon.tf", low=0.0, low_open=True)
    model.check_time_step(tf, built.tables)
    theta = built.theta
    theta = model.nominal_theta if theta is None else model.check_theta(vector(theta, "model.theta"), "model.theta")
    sensors, actuators = _sensors(data, tf, model), _actuators(data, tf, model)
    title = text(data.get("title", name), "title", empty=True) or name
    source = text(data["source"], "source", empty=True) if "source" in data else ""
    published = published_value(data)
    return Case(name=name, title=title, model=model, theta=theta, horizon=tf, sensors=sensors, actuators=actuators,
                design=design_table(data, registry), source=source, registry=registry,
                online=read_online(data, model, tf, registry), published=published, model_name=built.name,
                model_options=built.options)


@dataclass(frozen=True)
class _BuiltModel:
    """The case's model as its [model] and [grid] tables build it."""

    model: PDEModel
    name: str
    options: dict  # the options it was built with (relative paths read against the case file's folder)
    tables: dict  # option -> the table that gave it ("model" or "grid"), for messages
    theta: Any  # [model] theta as given (None: the model's nominal values)


def _model(data: dict, registry, folder) -> _BuiltModel:
    """The model plugin of [model] name, built with the [model] and [grid] options; an option given in [grid]
    is named there, and the grid's memory is checked before any solve."""
    model_table = dict(table(data, "model", required=True))
    model_name = model_table.pop("name", None)
    if not isinstance(model_name, str):
        raise InputError("model.name", f"required: the name of a model plugin ({', '.join(registry.names('models'))})")
    theta = model_table.pop("theta", None)
    if theta is not None and "nominal" in model_table:  # theta is the case's theta^0: nominal would go unused
        raise InputError("model.nominal", "is the default of model.theta, which is given too; give one of them")
    grid = table(data, "grid")
    for key in grid:
        if key in model_table:
            raise InputError(f"grid.{key}", f"is also given as model.{key}; give it once")
    options = {**model_table, **grid}
    for key in getattr(registry.get("models", model_name, "model.name").factory, "path_options", ()):
        value = options.get(key)
        if folder is not None and isinstance(value, str) and value and not FilePath(value).is_absolute():
            options[key] = str(FilePath(folder) / value)
    model_options = dict(options)
    try:
        model = registry.create("models", model_name, "model", options)
    except InputError as exc:  # an option given in [grid] is named there
        key = exc.field[len("model."):].split(".")[0].split("[")[0] if exc.field.startswith("model.") else None
        raise (renamed(exc, "model", "grid") if key in grid else exc) from None
    tables = {**{k: "model" for k in model_table}, **{k: "grid" for k in grid}}
    model.check_memory(tables)  # before any solve
    return _BuiltModel(model, model_name, model_options, tables, theta)


def _sensors(data: dict, tf: float, model: PDEModel) -> list[Sensor]:
    """The [[sensors]] on their given paths, with unique names."""
    sensors = []
    for j, entry in enumerate(list_of_tables(data, "sensors")):
        where = f"sensors[{j}]"
        no_unknown_keys(entry, PATH_KEYS | {"name", "sigma"}, where)
        sigma = check_sigma(entry.get("sigma", 1.0), f"{where}.sigma")
        path = _path(entry, where, tf, model)
        sensors.append(Sensor(path, sigma, text(entry.get("name", f"s{j + 1}"), f"{where}.name", limit=NAME_LIMIT)))
    names = [s.name for s in sensors]
    for j, sensor_name in enumerate(names):
        if names.index(sensor_name) != j:
            raise InputError(f"sensors[{j}].name", f"{sensor_name!r} is already the name of sensors[{names.index(sensor_name)}]; names must be unique")
    return sensors


def _actuators(data: dict, tf: float, model: PDEModel) -> list[Actuator]:
    """The [[actuators]] on their given paths, with the model's actuator options."""
    actuators = []
    for k, entry in enumerate(list_of_tables(data, "actuators")):
        where = f"actuators[{k}]"
        no_unknown_keys(entry, PATH_KEYS | {"name"} | model.actuator_options(), where)
        options = {key: value for key, value in entry.items() if key not in PATH_KEYS | {"name"}}
        path = _path(entry, where, tf, model)
        actuators.append(model.actuator(path, text(entry.get("name", f"a{k + 1}"), f"{where}.name", limit=NAME_LIMIT),
                                         options, where))
    return actuators


def published_value(data: dict) -> dict:
    """The [published] table: {"value": the source's criterion value, "criterion": its name, "note": ...}.

    Only reported beside ours (e.g. in a study's table); a source may scale its FIM differently.
    """
    entry = table(data, "published")
    if not entry:
        return {}
    no_unknown_keys(entry, PUBLISHED_KEYS, "published")
    if "value" not in entry:
        raise InputError("published.value", "required: the source's value of the criterion")
    out = {"value": number(entry["value"], "published.value")}
    for key in ("criterion", "note"):
        if key in entry:
            out[key] = text(entry[key], f"published.{key}")
    return out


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


# -- the [design] table ---------------------------------------------------------

ACTUATOR_KEYS = {"vehicle", "region", "initial_positions", "min_distance", "min_distance_to_sensors"}


@dataclass
class RoleSettings:
    vehicle: Any
    region: Box
    fixed_start: bool
    min_distance: float


@dataclass(frozen=True)
class DesignSpec:
    """A case file's [design] table, validated: what a `DesignProblem` is built from (docs/case-files.md)."""

    model: PDEModel
    vehicles: list  # oed.core.problem.Vehicle: every sensor and actuator, designed or on its given path
    criterion: Any  # the criterion minimized (oed.core.criteria.Criterion)
    theta: np.ndarray
    window: Window
    criteria: dict  # every installed criterion, reported beside it
    prior_fim: np.ndarray | None
    keep_out: list  # (centre, radius) discs
    distances: Any  # oed.core.problem.Distances
    robust: Any = None  # oed.core.robust.RobustSpec of [design.robust], None without it

    @property
    def designed(self) -> list:
        return [v for v in self.vehicles if v.designed]

    def describe(self) -> str:
        """One line: what is designed, for which criterion, over which window."""
        roles = {}
        for v in self.designed:
            roles[v.role] = roles.get(v.role, 0) + 1
        what = ", ".join(f"{n} {role}{'s' if n > 1 else ''}" for role, n in roles.items()) or "nothing"
        prior = "" if self.prior_fim is None else ", with a prior FIM"
        return (f"design {what} for Psi_{self.criterion.name} on [{self.window.t0:g}, {self.window.tf:g}] "
                f"({len(self.vehicles)} vehicles in all, {len(self.keep_out)} keep-out discs{prior})")

    def problem(self):
        """The `DesignProblem`: this spec and the fleet's geometry checked (feasible starts, distances)."""
        return DesignProblem(self.model, self.vehicles, self.criterion, theta=self.theta, window=self.window,
                             criteria=self.criteria, prior_fim=self.prior_fim, keep_out=self.keep_out,
                             distances=self.distances, robust=self.robust)


def read_design(case: Case, registry) -> DesignSpec:
    """Everything of a case file's [design] table, validated (docs/case-files.md). Checks the table alone:
    whether the fleet's starts are feasible is `DesignProblem`'s check, so `oed evaluate` and `oed plot` can
    check the table without it."""
    table = case.design.fleet_entries()  # the rest of the table (its own parts were checked when it was read)
    criterion = registry.criterion(case.design.criterion, "design.criterion")
    optimize = case.design.optimize
    domain = case.model.domain
    sensors = _role_settings(table, "design", registry, domain, default_free=False, keys=None)
    actuator_table = validate_table(table, "actuators", where="design")
    no_unknown_keys(actuator_table, ACTUATOR_KEYS, "design.actuators")
    actuators = _role_settings(actuator_table, "design.actuators", registry, domain, default_free=True, keys=None)
    to_sensors = number(actuator_table.get("min_distance_to_sensors", 0.0), "design.actuators.min_distance_to_sensors",
                        low=0.0)
    m = len(case.model.parameters)
    prior = None if "prior_fim" not in table else check_prior(matrix(table["prior_fim"], "design.prior_fim", (m, m)), m)
    keep_out = []
    for k, disc in enumerate(list_of_tables(table, "keep_out", where="design")):
        where = f"design.keep_out[{k}]"
        no_unknown_keys(disc, {"centre", "radius"}, where)
        keep_out.append((tuple(vector(disc.get("centre"), f"{where}.centre", domain.dim)),
                         number(disc.get("radius"), f"{where}.radius", low=0.0, low_open=True)))
    obstacles = obstacle_polygons(table, domain)
    if obstacles:
        sensors.region = cut_out(sensors.region, obstacles)
        actuators.region = cut_out(actuators.region, obstacles)
    window = Window(0.0, case.horizon)
    if "window" in table:
        t0, tf = vector(table["window"], "design.window", 2)
        if not 0 <= t0 < tf <= case.horizon:
            raise InputError("design.window", f"must be [t0, tf] with 0 <= t0 < tf <= {case.horizon} (the horizon), "
                             f"got [{t0:g}, {tf:g}]")
        window = Window(t0, tf)
    vehicles = []
    for j, sensor in enumerate(case.sensors):
        designed = "sensors" in optimize
        vehicles.append(Vehicle("sensor", sensor.name, sensor.path, sensors.vehicle if designed else None,
                                sensors.fixed_start, sensor.sigma, None, sensors.region if designed else None, j))
    for k, actuator in enumerate(case.actuators):
        designed = "actuators" in optimize
        vehicles.append(Vehicle("actuator", actuator.name, actuator.path, actuators.vehicle if designed else None,
                                actuators.fixed_start, 1.0, actuator, actuators.region if designed else None, k))
    for role in optimize:
        if not any(v.role == role[:-1] for v in vehicles):
            raise InputError("design.optimize", f"asks to design {role}, but the case has no [[{role}]]")
    robust = robust_spec(validate_table(table, "robust", where="design"), case.model, sum(v.designed for v in vehicles))
    return DesignSpec(model=case.model, vehicles=vehicles, criterion=criterion, theta=case.theta, window=window,
                      criteria=registry.criteria(), prior_fim=prior, keep_out=keep_out,
                      distances=Distances(sensors.min_distance, actuators.min_distance, to_sensors), robust=robust)


def obstacle_polygons(table: dict, domain) -> list:
    """[[design.obstacles]] polygon = [[x1, x2], ...]: regions no designed vehicle may enter (shapely polygons,
    each valid, with area > 0, meeting the domain's bounding box)."""
    from shapely.geometry import Polygon, box  # deferred: shapely, for obstacle polygons only

    out = []
    for k, entry in enumerate(list_of_tables(table, "obstacles", where="design")):
        where = f"design.obstacles[{k}]"
        no_unknown_keys(entry, {"polygon"}, where)
        if domain.dim != 2:
            raise InputError(where, f"obstacle polygons need a 2-d domain, the domain is {domain.dim}-d")
        vertices = points(entry.get("polygon"), f"{where}.polygon", 2)
        if len(vertices) < 3:
            raise InputError(f"{where}.polygon", f"needs at least 3 vertices [x1, x2], got {len(vertices)}")
        polygon = Polygon(vertices)
        if not polygon.is_valid or polygon.area <= 0:
            raise InputError(f"{where}.polygon", "the vertices must form a simple polygon (no self-intersection) "
                             f"with area > 0, got {vertices.tolist()}")
        if not polygon.intersects(box(*domain.lower, *domain.upper)):
            raise InputError(f"{where}.polygon", f"lies outside the domain's bounding box {domain.bounds}")
        out.append(polygon)
    return out


def cut_out(region, obstacles: list):
    """The region without the obstacles: a `PolygonDomain` (one connected piece, else an InputError)."""
    import shapely  # deferred: shapely, for obstacle polygons only
    from shapely.geometry import box

    shape = region.polygon if isinstance(region, PolygonDomain) else box(*region.lower, *region.upper)
    free = shape.difference(shapely.union_all(obstacles))
    if free.geom_type != "Polygon" or free.area <= 0:
        pieces = len(getattr(free, "geoms", [free]))
        raise InputError("design.obstacles", f"the obstacles must leave one connected free region in {region}, "
                         f"they leave {pieces} pieces")
    return PolygonDomain.from_shapely(free)


def _role_settings(table: dict, where: str, registry, domain: Box, default_free: bool, keys) -> RoleSettings:
    starts = table.get("initial_positions", "free" if default_free else "fixed")
    if starts not in ("fixed", "free"):
        raise InputError(f"{where}.initial_positions", f"must be \"fixed\" or \"free\", got {starts!r}")
    vehicle_table = dict(validate_table(table, "vehicle", where=where) or {"name": "single_integrator"})
    vehicle_name = vehicle_table.pop("name", "single_integrator")
    vehicle = registry.create("vehicles", vehicle_name, f"{where}.vehicle", vehicle_table)
    region = domain
    if "region" in table:
        r = validate_table(table, "region", where=where)
        no_unknown_keys(r, {"lower", "upper"}, f"{where}.region")
        lower, upper = (vector(r.get(k), f"{where}.region.{k}", domain.dim) for k in ("lower", "upper"))
        region = Box(tuple(lower), tuple(upper))
        if not region.inside(domain):
            raise InputError(f"{where}.region", f"must be a non-empty box (lower < upper) inside the domain "
                             f"{domain}, got {lower.tolist()}..{upper.tolist()}")
    min_distance = number(table.get("min_distance", 0.0), f"{where}.min_distance", low=0.0)
    return RoleSettings(vehicle, region, starts == "fixed", min_distance)


def design_problem(case: Case, registry, sigma_scale: float = 1.0, scaled_by: str = ""):
    """The `DesignProblem` a case file describes: [design] validated, then the fleet's geometry.

    Each sensor's sigma is multiplied by `sigma_scale` (an online experiment plans with sigma sqrt(dt):
    `oed.closedloop.experiment.OnlineSettings.planning_scale`); `scaled_by` names the field the scale comes from, for the
    error when a scaled sigma leaves the range every sigma must keep."""
    spec = read_design(case, registry)
    if sigma_scale != 1.0:
        low, high = SIGMA_RANGE
        for v in spec.vehicles:
            if v.role == "sensor" and not low <= v.sigma * sigma_scale <= high:
                raise InputError(f"{v.where}.sigma, {scaled_by}",
                                 f"the plans' sigma = {v.sigma:g} x {sigma_scale:.6g} (the scale of {scaled_by}) "
                                 f"= {v.sigma * sigma_scale:.3g} must lie in [{low:g}, {high:g}], as every sigma "
                                 f"(the FIM scales with 1/sigma^2)")
        spec = dataclasses.replace(spec, vehicles=[dataclasses.replace(v, sigma=v.sigma * sigma_scale)
                                                   if v.role == "sensor" else v for v in spec.vehicles])
    if not spec.designed:
        raise InputError("sensors", "a design needs at least one [[sensors]] entry (its start and sigma)")
    return spec.problem()


def planner_table(case: Case) -> tuple[str, dict]:
    """(the table's name, its options): [design.planner], or its older name [design.transcription]."""
    return case.design.planner.where, dict(case.design.planner.options)


def planner_from_case(case: Case, registry):
    """The planner named in [design.planner] (default pyomo_dae; pyomo_modal when actuators are designed)."""
    choice = case.design.planner
    try:
        return registry.create("planners", choice.name, choice.where, dict(choice.options), registry)
    except InputError as exc:  # planners name their options design.planner.*; say it as the case does
        raise renamed(exc, "design.planner", choice.where) from None
