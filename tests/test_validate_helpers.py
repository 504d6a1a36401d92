"""The validation helpers integer, choice and bounded: what they accept, and the one line they raise."""

import math

import numpy as np
import pytest

from oed.core.validate import bounded, choice, integer, number, renamed
from oed.errors import InputError


def test_integer_accepts_integers_within_the_range_and_returns_them():
    assert integer(3, "a.n", 1, 5) == 3
    assert integer(1, "a.n", 1, 5) == 1 and integer(5, "a.n", 1, 5) == 5  # both ends are allowed
    assert integer(-7, "a.n") == -7  # no bounds: any integer
    value = integer(np.int64(4), "a.n", low=0)
    assert value == 4 and type(value) is int


@pytest.mark.parametrize("value, low, high, expected", [
    (0, 1, 5, "a.n: must be an integer in [1, 5], got 0"),
    (6, 1, 5, "a.n: must be an integer in [1, 5], got 6"),
    (-1, 0, None, "a.n: must be an integer >= 0, got -1"),
    (9, None, 8, "a.n: must be an integer <= 8, got 9"),
    (True, 0, None, "a.n: must be an integer >= 0, got True"),  # a boolean is not a count
    (2.0, 0, None, "a.n: must be an integer >= 0, got 2.0"),
    ("3", 0, None, "a.n: must be an integer >= 0, got '3'"),
])
def test_integer_names_the_field_and_the_range(value, low, high, expected):
    with pytest.raises(InputError) as info:
        integer(value, "a.n", low, high)
    assert str(info.value) == expected and info.value.field == "a.n"


def test_integer_note_says_what_the_number_means():
    with pytest.raises(InputError, match=r"^a.k: must be an integer >= 0 \(a start's index\), got -2$"):
        integer(-2, "a.k", low=0, note="a start's index")


def test_choice_accepts_a_listed_value_and_names_the_others():
    assert choice("b", "a.kind", ("a", "b")) == "b"
    assert choice("y", "a.kind", {"x": 1, "y": 2}) == "y"  # a table of names: its keys
    with pytest.raises(InputError) as info:
        choice("c", "a.kind", ("a", "b"))
    assert str(info.value) == "a.kind: must be one of a, b, got 'c'"
    with pytest.raises(InputError, match=r"^a.kind: must be one of a, b, got \[1\]$"):
        choice([1], "a.kind", {"a": 0, "b": 0})  # an unhashable value is not a name
    with pytest.raises(InputError, match=r"^a.kind: must be one of a, b, got \{\}$"):
        choice({}, "a.kind", {"a": 0, "b": 0})


@pytest.mark.parametrize("value", [-0.1, 1.5, float("nan"), float("inf"), True, "0.5", None])
def test_bounded_rejects_what_lies_outside_or_is_no_number(value):
    with pytest.raises(InputError, match=r"^a.x: must be a number in \[0.0, 1.0\], got "):
        bounded(value, "a.x", 0.0, 1.0)


def test_bounded_returns_a_float_within_the_closed_range():
    assert bounded(0, "a.x", 0.0, 1.0) == 0.0 and type(bounded(1, "a.x", 0.0, 1.0)) is float
    assert bounded(0.25, "a.x", 0.0, 1.0) == 0.25


@pytest.mark.parametrize("value, expected", [
    (-0.5, "a.x: must be a finite number >= 0 (a share), got -0.5"),
    (float("inf"), "a.x: must be a finite number >= 0 (a share), got inf"),
    (True, "a.x: must be a finite number >= 0 (a share), got True"),
    (2, "a.x: must be a finite number >= 0 and <= 1 (a share), got 2"),
])
def test_number_with_a_note_says_the_whole_range_in_every_message(value, expected):
    high = 1 if value == 2 else float("inf")
    with pytest.raises(InputError) as info:
        number(value, "a.x", low=0, high=high, note="a share")
    assert str(info.value) == expected


@pytest.mark.parametrize("value, note, expected", [
    (1.0, "", "a.x: must be < 1.0, got 1.0"),  # the open end itself is refused
    (1.5, "", "a.x: must be < 1.0, got 1.5"),
    (1.0, "a share", "a.x: must be a finite number >= 0.0 and < 1.0 (a share), got 1.0"),
    (0.0, "a share", "a.x: must be a finite number > 0.0 and < 1.0 (a share), got 0.0"),
])
def test_number_with_open_ends_refuses_the_ends_themselves(value, note, expected):
    low_open = value == 0.0
    with pytest.raises(InputError) as info:
        number(value, "a.x", low=0.0, low_open=low_open, high=1.0, high_open=True, note=note)
    assert str(info.value) == expected


def test_number_with_an_open_upper_end_accepts_what_lies_just_below_it():
    below = float(np.nextafter(1.0, 0.0))
    assert number(below, "a.x", high=1.0, high_open=True) == below
    assert number(1.0, "a.x", high=1.0) == 1.0  # closed by default


@pytest.mark.parametrize("value, expected", [
    (0, "a.x: must be a finite number > 0 and < 1 (a share), got 0"),
    (1, "a.x: must be a finite number > 0 and < 1 (a share), got 1"),
    ("1", "a.x: must be a finite number > 0 and < 1 (a share), got '1'"),
])
def test_number_in_an_open_interval_refuses_both_ends(value, expected):
    with pytest.raises(InputError) as info:
        number(value, "a.x", low=0, low_open=True, high=1, high_open=True, note="a share")
    assert str(info.value) == expected


def test_number_in_an_open_interval_takes_what_lies_just_inside():
    inside = (math.nextafter(0.0, 1.0), 0.5, math.nextafter(1.0, 0.0))
    assert [number(v, "a.x", low=0, low_open=True, high=1, high_open=True) for v in inside] == list(inside)
    with pytest.raises(InputError, match=r"^a.x: must be < 1, got 1$"):
        number(1, "a.x", high=1, high_open=True)


def test_renamed_replaces_a_whole_leading_name_only():
    error = InputError("simulator.seed", "must be an integer >= 0, got -1")
    assert renamed(error, "simulator.seed", "online.seed").field == "online.seed"
    assert renamed(InputError("simulator.seed[0]", "m"), "simulator.seed", "online.seed").field == "online.seed[0]"
    assert renamed(InputError("simulator.seeds", "m"), "simulator.seed", "online.seed").field == "simulator.seeds"
    assert renamed(error, "estimator", "online.estimator") is error
