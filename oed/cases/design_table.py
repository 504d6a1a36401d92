"""A case file's [design] table read once into typed parts (`DesignTable`, `Case.design`).

What the table says by itself is checked here, when the case is read: its keys, the run options (`only_start`,
`[design.search]`, `certify`), the criterion's name, what is designed and which planner designs it. The fleet's
entries (vehicles, regions, starts, distances, keep-out discs, obstacles, the prior, the window, `[design.robust]`)
are checked against the case's model, horizon and vehicles by `oed.cases.case.read_design`, which builds the
`DesignSpec` a `DesignProblem` is made from.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from oed.certificate import CertifyOptions
from oed.core.validate import integer, no_unknown_keys, renamed
from oed.core.validate import table as validate_table
from oed.design.search import SearchOptions
from oed.errors import InputError

DESIGN_KEYS = {"criterion", "initial_positions", "min_distance", "region", "keep_out", "obstacles", "prior_fim", "vehicle",
               "transcription", "planner", "optimize", "actuators", "window", "only_start", "search", "certify",
               "robust"}
#: the entries `read_design` checks against the case's model, horizon and vehicles
FLEET_KEYS = DESIGN_KEYS - {"criterion", "transcription", "planner", "optimize", "only_start", "search", "certify"}
#: the keys of `[design.search]`: `enabled` and every field of `SearchOptions`
SEARCH_KEYS = {"enabled"} | {f.name for f in dataclasses.fields(SearchOptions)}
DEFAULT_PLANNER = "pyomo_dae"
DEFAULT_ACTUATOR_PLANNER = "pyomo_modal"  # carries the field's dependence on the actuators (docs/actuators.md)


@dataclass(frozen=True)
class PlannerChoice:
    """[design.planner] (or its older name [design.transcription]): the planner plugin and its options."""

    where: str = "design.planner"  # the table's name as the case gives it, for messages
    name: str = DEFAULT_PLANNER
    #: the plugin's own options as given: the plugin checks them against its declared `Options` when the registry
    #: creates it (`oed.cases.case.planner_from_case`), so they stay the table's values until then
    options: dict = field(default_factory=dict)


@dataclass(frozen=True)
class DesignTable:
    """A case file's [design] table in typed parts (a changed copy: `dataclasses.replace`).

    `search` holds the table's settings of the global phase even when `search_enabled` is false, so that a run
    may turn it on (`oed run --search ...`); `certify` is None unless the table asks for a certificate."""

    given: bool = False  # whether the case has a (non-empty) [design] table
    criterion: str = "D"  # the criterion's name (a plugin of the case's registry)
    optimize: tuple[str, ...] = ("sensors",)
    planner: PlannerChoice = PlannerChoice()
    only_start: int | None = None
    search: SearchOptions = SearchOptions()
    search_enabled: bool = True
    certify: CertifyOptions | None = None
    #: the fleet's entries (`FLEET_KEYS`) as given: `read_design` checks them against the case's model, horizon
    #: and vehicles, which this table alone does not know
    _fleet: dict = field(default_factory=dict, repr=False)

    def fleet_entries(self) -> dict:
        """The fleet's entries as the case gives them (for `oed.cases.case.read_design`)."""
        return self._fleet


def design_table(data: dict, registry) -> DesignTable:
    """The [design] table of a case's TOML data (`data["design"]`), what it says by itself checked."""
    table = validate_table(data, "design")
    no_unknown_keys(table, DESIGN_KEYS, "design")
    start = table.get("only_start")
    only_start = None if start is None else integer(start, "design.only_start", low=0, note="a start's index")
    search, enabled = _search(table)
    certify = CertifyOptions.from_value(table.get("certify"), "design.certify")
    criterion = table.get("criterion", "D")
    registry.criterion(criterion, "design.criterion")
    optimize = table.get("optimize", ["sensors"])
    if (not isinstance(optimize, list) or not optimize or any(r not in ("sensors", "actuators") for r in optimize)
            or len(set(optimize)) != len(optimize)):
        raise InputError("design.optimize", f"must be a list of \"sensors\" and/or \"actuators\", got {optimize!r}")
    fleet = {key: value for key, value in table.items() if key in FLEET_KEYS}
    return DesignTable(bool(table), criterion, tuple(optimize), _planner(table, optimize), only_start, search,
                       enabled, certify, fleet)


def _search(table: dict) -> tuple[SearchOptions, bool]:
    """[design.search]: the global phase's settings and whether it is on (`enabled`, default true)."""
    search = validate_table(table, "search", where="design")
    no_unknown_keys(search, SEARCH_KEYS, "design.search")
    enabled = search.get("enabled", True)
    if not isinstance(enabled, bool):
        raise InputError("design.search.enabled", f"must be true or false, got {enabled!r}")
    try:
        return SearchOptions(**{k: v for k, v in search.items() if k != "enabled"}), enabled
    except InputError as exc:  # SearchOptions names its fields search.*; say it as the case does
        raise renamed(exc, "search", "design.search") from None


def _planner(table: dict, optimize: list) -> PlannerChoice:
    """[design.planner], or its older name [design.transcription] (default pyomo_dae; pyomo_modal when actuators
    are designed)."""
    given = [k for k in ("planner", "transcription") if k in table]
    if len(given) == 2:
        raise InputError("design.transcription", "give the planner once, as [design.planner] "
                         "([design.transcription] is its older name)")
    key = given[0] if given else "planner"
    options = dict(validate_table(table, key, where="design"))
    name = options.pop("name", DEFAULT_ACTUATOR_PLANNER if "actuators" in optimize else DEFAULT_PLANNER)
    return PlannerChoice(f"design.{key}", name, options)
