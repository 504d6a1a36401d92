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


def test_the_case_holds_its_design_and_online_tables_as_typed_records_read_once():
    """`Case.design` is the [design] table in typed parts and `Case.online` the checked [online] settings (None
    without the table); a planner's options stay as given, for its plugin to check; the run options read them."""
    from oed.cases.design_table import DesignTable, PlannerChoice
    from oed.certificate import CertifyOptions
    from oed.closedloop.experiment import OnlineSettings, online_settings

    case = oed.parse_case(TEXT)
    assert isinstance(case.design, DesignTable) and case.design.given and case.online is None
    assert case.design.optimize == ("actuators",) and case.design.criterion == "D"
    assert isinstance(case.design.planner, PlannerChoice) and case.design.planner.where == "design.planner"
    text = TEXT.replace("[design]\n", "[design]\nonly_start = 2\ncertify = { refine = 1 }\n", 1) + (
        "\n[online]\ntheta_true = [0.1, -0.05, 0.2]\nsample_every = 0.02\nreplan_every = 0.25\nseed = 4\n")
    tuned = oed.parse_case(text)
    assert tuned.design.only_start == 2 and tuned.design.certify == CertifyOptions(refine=1)
    assert isinstance(tuned.online, OnlineSettings)
    assert tuned.online.boundaries == (0.0, 0.25, 0.5, 0.75, 1.0) and tuned.online.sample_every == 0.02
    assert tuned.online.planning_scale == pytest.approx(0.02 ** 0.5) and tuned.online.seed == 4
    assert online_settings(tuned, None, seed=7).seed == 7 and tuned.online.seed == 4  # --seed: a changed copy
    with pytest.raises(InputError, match=r"^--seed: "):
        online_settings(tuned, None, seed=-1)
    with pytest.raises(InputError, match=r"^online: required"):
        online_settings(case, None)
    for given, bad, field in (("[design]\n", "[design]\nonly_start = -1\n", r"design\.only_start"),
                              ('optimize = ["actuators"]', "optimize = []", r"design\.optimize"),
                              ('criterion = "D"  ', 'criterion = "nothing"  ', r"design\.criterion")):
        assert given in TEXT
        with pytest.raises(InputError, match=rf"^{field}: "):  # named when the case is read
            oed.parse_case(TEXT.replace(given, bad, 1), check_design=False)
