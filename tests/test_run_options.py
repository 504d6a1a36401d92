"""A run's options from the case's [design] table (oed/cases/run_options.py): [design.search] takes every field
of SearchOptions, and FROM_CASE resolves to the case's table by one rule."""

from pathlib import Path

import pytest

import oed
from oed.cases.run_options import FROM_CASE, SEARCH_KEYS, resolve_search, search_options
from oed.design.search import SearchOptions
from oed.errors import InputError

TEXT = (Path(__file__).resolve().parent.parent / "cases" / "table1" / "case3_1act.toml").read_text()


def test_the_search_table_takes_every_field_of_the_options_and_nothing_else():
    assert SEARCH_KEYS == {"enabled", "starts", "seed", "segments", "screen_segments", "first_segments",
                           "first_iterations", "followed", "iterations", "converge", "hop_from", "hops", "polish",
                           "polish_within", "psi_tolerance", "path_tolerance", "refine_tolerance"}
    tuned = oed.parse_case(TEXT + "\n[design.search]\npsi_tolerance = 0.002\npath_tolerance = 0.1\n"
                                  "refine_tolerance = 0.0005\n")
    assert search_options(tuned) == SearchOptions(psi_tolerance=0.002, path_tolerance=0.1, refine_tolerance=0.0005)
    with pytest.raises(InputError, match=r"^design\.search\.psi_tolerance: "):
        search_options(oed.parse_case(TEXT + "\n[design.search]\npsi_tolerance = 2.0\n", check_design=False))
    with pytest.raises(InputError, match=r"^design\.search\.tolerance: unknown key"):
        search_options(oed.parse_case(TEXT + "\n[design.search]\ntolerance = 0.1\n", check_design=False))


def test_from_case_resolves_to_the_case_table_a_dict_over_it_and_anything_else_as_given():
    case = oed.parse_case(TEXT + "\n[design.search]\nstarts = 12\n")
    assert resolve_search(case, FROM_CASE) == SearchOptions(starts=12)
    assert resolve_search(case, {"seed": 4, "starts": None}) == SearchOptions(starts=12, seed=4)
    assert resolve_search(case, {"enabled": False}) is None
    given = SearchOptions(starts=3)
    assert resolve_search(case, given) is given and resolve_search(case, None) is None
    assert resolve_search(None, FROM_CASE) is None  # a bare problem has no case table: no global phase
