"""Checks of values read from case files: each failure is an `InputError` naming its field.

The helpers take a value as TOML gives it (numbers, strings, booleans, arrays,
tables) and the dotted field name to blame. `check_options` checks a plugin's
options against the annotations of its declared `Options` dataclass, so every
plugin gets type errors as one clear line without writing the checks itself;
`Registry.create` calls it.
"""

from __future__ import annotations

import math
import os
import re
import types
import typing
from collections.abc import Sequence
from typing import Any

import numpy as np

from oed.errors import InputError


def table(data: dict, key: str, required: bool = False, where: str = "") -> dict:
    value = data.get(key)
    name = f"{where}.{key}" if where else key
    if value is None:
        if required:
            raise InputError(name, "required table is missing")
        return {}
    if not isinstance(value, dict):
        raise InputError(name, f"must be a table, got {type(value).__name__}")
    return value


def list_of_tables(data: dict, key: str, where: str = "") -> list[dict]:
    value = data.get(key, [])
    name = f"{where}.{key}" if where else key
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        raise InputError(name, f"must be an array of tables ([[{name}]])")
    return value


def no_unknown_keys(data: dict, allowed: set, where: str) -> None:
    for key in data:
        if key not in allowed:
            name = f"{where}.{key}" if where else key
            raise InputError(name, f"unknown key; allowed here: {', '.join(sorted(allowed))}")



def renamed(exc: InputError, prefix: str, alias: str) -> InputError:
    """`exc` with the `prefix` of its field said as `alias` (a component's own names said as the case file says
    them: search.starts -> design.search.starts); `exc` itself when its field does not start with `prefix` (as
    whole names: "search" is the prefix of search.starts and search[0], not of searches)."""
    rest = exc.field[len(prefix):]
    if alias == prefix or not exc.field.startswith(prefix) or rest[:1] not in ("", ".", "["):
        return exc
    return InputError(alias + exc.field[len(prefix):], exc.message)

#: the longest text a case file may give: titles and sources (TEXT_LIMIT), names of sensors, actuators and
#: plugins (NAME_LIMIT); they are printed and drawn, and laying out a very long title takes very long
TEXT_LIMIT = 1000
NAME_LIMIT = 100


def text(value: Any, where: str, empty: bool = False, limit: int = TEXT_LIMIT) -> str:
    if not isinstance(value, str) or (not empty and not value.strip()):
        raise InputError(where, f"must be a {'' if empty else 'non-empty '}string, got {_short(value)}")
    if len(value) > limit:
        raise InputError(where, f"must be at most {limit} characters, got {len(value)}")
    return value


def _short(value: Any, limit: int = 80) -> str:
    """repr of a value for a message, cut to `limit` characters (a message is one readable line)."""
    shown = repr(value)
    return shown if len(shown) <= limit else shown[:limit] + f"... ({len(shown)} characters)"


def number(value: Any, where: str, low: float = -math.inf, low_open: bool = False, high: float = math.inf,
           note: str = "", high_open: bool = False) -> float:
    """`value` as a float if it is a finite number (not a boolean) >= low (> low if `low_open`) and <= high (< high
    if `high_open`); else an InputError naming `where`. With a `note` (a few words on what the number means), every
    message says the whole range and the note in brackets."""
    above, below = (">" if low_open else ">="), ("<" if high_open else "<=")
    if note:
        lower = "" if low == -math.inf else f" {above} {low}"
        upper = "" if high == math.inf else (" and" if lower else "") + f" {below} {high}"
        wanted = f"a finite number{lower}{upper} ({note})"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(where, f"must be {wanted if note else 'a finite number'}, got {_short(value)}")
    if value < low or (low_open and value == low):
        raise InputError(where, f"must be {wanted if note else f'{above} {low}'}, got {value}")
    if value > high or (high_open and value == high):
        raise InputError(where, f"must be {wanted if note else f'{below} {high}'}, got {value}")
    return float(value)



def _range_text(low: float | None, high: float | None) -> str:
    if low is not None and high is not None:
        return f" in [{low}, {high}]"
    if low is not None:
        return f" >= {low}"
    return f" <= {high}" if high is not None else ""


def integer(value: Any, where: str, low: int | None = None, high: int | None = None, note: str = "") -> int:
    """`value` if it is an integer (not a boolean) within [low, high] (a None bound: unbounded); else an
    InputError naming `where` and the allowed range, `note` (a few words on what the number means) in brackets.
    A numpy integer counts (as the Python int returned)."""
    if isinstance(value, np.integer):
        value = int(value)
    if (isinstance(value, bool) or not isinstance(value, int) or (low is not None and value < low)
            or (high is not None and value > high)):
        raise InputError(where, f"must be an integer{_range_text(low, high)}{f' ({note})' if note else ''}, "
                         f"got {value!r}")
    return value


def choice(value: Any, where: str, allowed: Sequence, note: str = "") -> Any:
    """`value` if it is one of `allowed`; else an InputError naming `where` and the allowed values."""
    try:
        known = value in allowed
    except TypeError:  # an unhashable value in a set of names: not one of them
        known = False
    if not known:
        raise InputError(where, f"must be one of {', '.join(str(a) for a in allowed)}{f' ({note})' if note else ''}, "
                         f"got {value!r}")
    return value


def bounded(value: Any, where: str, low: float, high: float) -> float:
    """`value` as a float if it is a finite number in [low, high]; else an InputError naming the range."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or not low <= value <= high:
        raise InputError(where, f"must be a number in [{low}, {high}], got {_short(value)}")
    return float(value)


#: a sensor's noise standard deviation: the FIM scales with 1/sigma^2, and far outside this range its
#: entries and criteria overflow or underflow double precision for states of ordinary size
SIGMA_RANGE = (1e-12, 1e12)


def sigma(value: Any, where: str) -> float:
    """The one rule for a noise standard deviation (case files, sensors, vehicles, samples, simulators): a
    finite number > 0 within SIGMA_RANGE."""
    if isinstance(value, np.floating):
        value = float(value)
    value = number(value, where, low=0.0, low_open=True)
    low, high = SIGMA_RANGE
    if not low <= value <= high:
        raise InputError(where, f"must lie in [{low:g}, {high:g}] (the FIM scales with 1/sigma^2: beyond, it "
                         f"leaves double precision), got {value:g}")
    return value


def sigmas(values: np.ndarray, where: str) -> np.ndarray:
    """`sigma`'s rule for every entry of an array (one check for all, the first bad entry named)."""
    values = np.asarray(values, dtype=float)
    low, high = SIGMA_RANGE
    bad = ~(np.isfinite(values) & (values >= low) & (values <= high))
    if np.any(bad):
        sigma(float(values[bad][0]), where)
    return values


def vector(value: Any, where: str, size: int | None = None) -> np.ndarray:
    if not isinstance(value, list) or (size is not None and len(value) != size):
        expected = "an array of numbers" if size is None else f"an array of {size} numbers"
        raise InputError(where, f"must be {expected}, got {_short(value)}")
    return np.array([number(v, f"{where}[{i}]") for i, v in enumerate(value)], dtype=float)


def points(value: Any, where: str, dim: int) -> np.ndarray:
    if not isinstance(value, list) or not value:
        raise InputError(where, f"must be a non-empty array of [x1, x2] points, got {_short(value)}")
    out = []
    for i, p in enumerate(value):
        if not isinstance(p, list) or len(p) != dim:
            raise InputError(f"{where}[{i}]", f"must be a point with {dim} coordinates, got {_short(p)}")
        out.append(vector(p, f"{where}[{i}]"))
    return np.array(out)


def matrix(value: Any, where: str, shape: tuple[int, int]) -> np.ndarray:
    if not isinstance(value, list) or len(value) != shape[0]:
        raise InputError(where, f"must be a {shape[0]}x{shape[1]} array of arrays of numbers, got {_short(value)}")
    return np.array([vector(row, f"{where}[{i}]", shape[1]) for i, row in enumerate(value)])


# -- plugin options -----------------------------------------------------------

_SCALARS = {float: "a finite number", int: "an integer", bool: "true or false", str: "a string"}


def _accepts(value: Any, hint: Any) -> bool | None:
    """Whether `value` fits `hint`; None when the hint is not one a case file can express."""
    if hint is Any:
        return True
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if hint is str:
        return isinstance(value, str)
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        verdicts = [_accepts(value, h) for h in typing.get_args(hint)]
        if any(v for v in verdicts):
            return True
        return None if any(v is None for v in verdicts) else False  # a branch we cannot check: no verdict
    if origin in (list, tuple, Sequence, typing.Sequence):
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            return False
        if origin is tuple and args and Ellipsis not in args:  # tuple[A, B]: one type per position
            if len(value) != len(args):
                return False
            verdicts = [_accepts(v, a) for v, a in zip(value, args)]
        else:
            verdicts = [_accepts(v, args[0] if args else Any) for v in value]
        return None if any(v is None for v in verdicts) else all(verdicts)
    return None


def _describe(hint: Any) -> str:
    if hint in _SCALARS:
        return _SCALARS[hint]
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        known = [_describe(h) for h in typing.get_args(hint) if h is not type(None) and _describe(h)]
        return " or ".join(known)
    if origin in (list, tuple, Sequence, typing.Sequence):
        args = typing.get_args(hint)
        if origin is tuple and args and Ellipsis not in args:
            parts = [_describe(a) for a in args]
            return f"an array [{', '.join(parts)}]" if all(parts) else ""
        inner = _describe(args[0]) if args else "a value"
        if not inner:
            return ""
        inner = inner.removeprefix("a ").removeprefix("an ")
        plural = "arrays" + inner[len("array"):] if inner.startswith("array ") else inner + "s"
        return f"an array of {plural}"
    return ""


def option_hints(declared: type) -> dict[str, Any]:
    """The annotated fields of a plugin's declared `Options` dataclass."""
    try:
        hints = typing.get_type_hints(declared)
    except Exception:  # unresolvable annotations: no type checks, never a crash
        return {}
    hints.pop("return", None)
    return hints


def check_options(declared: type, options: dict, where: str) -> None:
    """Raise `InputError` for an option whose value does not fit its annotation in the declared `Options`."""
    hints = option_hints(declared)
    for key, value in options.items():
        if key in hints and _accepts(value, hints[key]) is False:
            raise InputError(f"{where}.{key}", f"must be {_describe(hints[key]) or hints[key]}, got {_short(value)}")


# -- sizes: the memory of a solve ---------------------------------------------

MEMORY_LIMIT_VARIABLE = "OED_MEMORY_LIMIT"
#: the default limit: this fraction of the machine's memory (of a container's limit, if lower) for one
#: solve, leaving the rest to what a run keeps beside it (its NLP, cached solves, the interpreter)
MEMORY_FRACTION = 0.5
_UNITS = {"": 1, "b": 1, "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12,
          "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40, "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}


def machine_memory() -> int | None:
    """Bytes of physical memory, or of the control group's limit where that is lower; None if unknown."""
    sizes = []
    try:
        sizes.append(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        pass
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(path) as f:
                sizes.append(int(f.read().strip()))
        except (OSError, ValueError):  # absent, or "max"
            pass
    sizes = [s for s in sizes if s > 0]
    return min(sizes) if sizes else None


def parse_size(text: str, where: str) -> int:
    """'8GiB', '500 MB', '2g' (K, M, G, T: powers of 1024), '1e9' (bytes) as bytes; InputError otherwise."""
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([A-Za-z]*)\s*", text)
    unit = match.group(2).lower() if match else None
    if not match or unit not in _UNITS or not 0 < float(match.group(1)) * _UNITS[unit] < 2**63:
        raise InputError(where, f"must be a memory size such as 8GiB, 500MB or 2G (bytes without a unit), "
                         f"got {_short(text)}")
    return int(float(match.group(1)) * _UNITS[unit])


def memory_limit() -> tuple[int, str]:
    """(bytes one solve may use, where that comes from): OED_MEMORY_LIMIT, else half of the machine's memory."""
    given = os.environ.get(MEMORY_LIMIT_VARIABLE)
    if given is not None and given.strip():
        return parse_size(given, MEMORY_LIMIT_VARIABLE), f"{MEMORY_LIMIT_VARIABLE}={given.strip()}"
    total = machine_memory()
    if total is None:
        return 2**63 - 1, "no limit: the machine's memory is unknown"
    return int(MEMORY_FRACTION * total), (f"{MEMORY_FRACTION:g} of this machine's {format_bytes(total)}; "
                                          f"{MEMORY_LIMIT_VARIABLE} sets another")


def format_bytes(size: float) -> str:
    if size >= 2**60:  # and beyond what a float holds, for absurd integer grid sizes
        return "more than 1 EiB"
    for unit, scale in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if size >= scale:
            return f"{size / scale:.3g} {unit}"
    return f"{int(size)} B"


def check_memory(estimate, tables: dict[str, str] | None = None) -> None:
    """InputError naming the options of `estimate` (an `oed.core.model.MemoryEstimate`) if it exceeds the limit."""
    if estimate is None:
        return
    limit, source = memory_limit()
    if estimate.bytes <= limit:
        return
    tables = tables or {}
    fields = ", ".join(f"{tables.get(k, 'grid')}.{k}" for k in estimate.options)
    values = ", ".join(f"{k} = {v}" for k, v in estimate.options.items())
    formula = f" ({estimate.formula})" if estimate.formula else ""
    raise InputError(fields, f"one solve with {values} needs about {format_bytes(estimate.bytes)}{formula}, more "
                     f"than the memory limit of {format_bytes(limit)} ({source}); use a coarser grid")
