"""A design run's options read from the case: which start to run (`[design] only_start`), the global phase
(`[design.search]`) and the certificate (`[design] certify`), and the one resolver of the `FROM_CASE` default
that the Python interface and the online experiment pass for "as the case says".
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

from oed.cases.design_table import SEARCH_KEYS, DesignTable  # noqa: F401 (SEARCH_KEYS: importable from here too)
from oed.core.validate import renamed
from oed.certificate import CertifyOptions
from oed.errors import InputError


class HasDesignTable(Protocol):
    """What these readers take of a case (`oed.cases.case.Case`, whose module imports this one): its [design]."""

    design: DesignTable


FROM_CASE = "case"  # a `search=` or `certify=` default: as the case's [design] table says


def is_from_case(value: Any) -> bool:
    """Whether `value` is the `FROM_CASE` default (a SearchOptions, dict, bool or None is not)."""
    return isinstance(value, str) and value == FROM_CASE


def only_start(case: HasDesignTable) -> int | None:
    """`[design] only_start = k`: run only start k (from 0) of the planner's multi-start, e.g. to fan the starts
    of one design out as the tasks of a study; None (the default): every start."""
    return case.design.only_start


def search_options(case: HasDesignTable, **overrides):
    """`[design.search]`: the global phase of a design run (`oed.design.search.SearchOptions`), on by default; None
    when `enabled = false`. `overrides` (e.g. the command line's `starts`, `seed`; None values ignored) win over
    the table; `enabled=False` among them turns the phase off."""
    given = {k: v for k, v in overrides.items() if v is not None}
    enabled = given.pop("enabled", case.design.search_enabled)
    try:
        options = dataclasses.replace(case.design.search, **given) if given else case.design.search
    except InputError as exc:  # SearchOptions names its fields search.*; say it as the case does
        raise renamed(exc, "search", "design.search") from None
    return options if enabled else None


def resolve_search(case: HasDesignTable | None, search):
    """The global phase a run uses: for `FROM_CASE` the case's `[design.search]` (none without a case); for a dict
    that table with the dict's fields over it; otherwise `search` itself (SearchOptions, or None: no phase)."""
    if is_from_case(search):
        return None if case is None else search_options(case)
    if isinstance(search, dict):
        return search_options(case, **search)
    return search


def certify_options(case: HasDesignTable, enabled: bool | None = None, **overrides):
    """`[design] certify = true` or a `[design.certify]` table: a certificate beside the design
    (`oed.certificate.CertifyOptions`), None when absent or false. `enabled` (the command line's `--certify`) turns
    it on or off whatever the table says; `overrides` (None values ignored) win over the table's options."""
    table = case.design.certify
    given = {k: v for k, v in overrides.items() if v is not None}
    if enabled is False:
        return None
    if enabled or given:
        options = dataclasses.asdict(table or CertifyOptions())  # the table's options, or the defaults
        return CertifyOptions.from_value({**options, **given}, "design.certify")
    return table


def resolve_certify(case: HasDesignTable, certify):
    """The certificate's options of a run: for `FROM_CASE` the case's [design] certify, else `certify` (True, False,
    or a dict of options) over it."""
    if is_from_case(certify):
        return certify_options(case)
    if isinstance(certify, dict):
        return certify_options(case, True, **certify)
    return certify_options(case, bool(certify))
