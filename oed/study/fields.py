"""Dotted names: addressing any field of a case's TOML data, and a value's text in task names and tables.

`design.vehicle.max_speed`, `sensors[0].sigma`, `model.theta[1]` name one
field; `len(sensors)` names the number of entries of an array (a study keeps
the first n of the base case's).
"""

from __future__ import annotations

import re

from oed.core.validate import integer
from oed.errors import InputError
from oed.io import storage

_KEY = r"[A-Za-z0-9_-]+"
_PART = re.compile(rf"({_KEY})((?:\[\d+\])*)")


def sweep_field(name: str) -> str:
    """How an error names a swept field: the study file's key."""
    return f'sweep."{name}"'


def parse_name(name: str, where: str | None = None) -> tuple[bool, list]:
    """`design.vehicle.max_speed` -> (False, ["design", "vehicle", "max_speed"]); `sensors[0].sigma` ->
    (False, ["sensors", 0, "sigma"]); `len(sensors)` -> (True, ["sensors"]): the number of entries."""
    where = where or sweep_field(name)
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
    where = sweep_field(name)
    length, steps = parse_name(name, where)
    if length:
        array = _walk(data, steps + [None], where, base, create=False)
        if not isinstance(array, list):
            raise InputError(where, f"{_describe(steps)} is not an array in the base case {base}")
        integer(value, where, low=0, note="the number of entries")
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


def label(value) -> str:
    """A swept value as text: in task names, plot ticks and the tables."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return ",".join(label(v) for v in value)
    if isinstance(value, dict):
        return storage.dumps(value, separators=(",", ":"), sort_keys=True)
    return str(value)
