"""A DesignProblem does not change once made; its PDE solutions live in an explicit cache that the copies for
another estimate share and a problem for another fleet does not."""

import dataclasses
from pathlib import Path

import pytest

import oed
from oed.core.problem import SolveCache

CASE = Path(__file__).resolve().parent.parent / "cases" / "fig2a.toml"


@pytest.fixture(scope="module")
def problem():
    return oed.design_problem(oed.load_case(CASE))


def test_a_problem_refuses_assignment_and_replace_makes_the_changed_copy(problem):
    with pytest.raises(dataclasses.FrozenInstanceError, match="theta"):
        problem.theta = problem.theta * 2
    moved = dataclasses.replace(problem, theta=problem.theta * 1.1)
    assert moved is not problem and moved.theta == pytest.approx(problem.theta * 1.1)
    assert moved.cache is problem.cache  # keyed by theta: the copy's solves serve both
    with pytest.raises(oed.errors.InputError, match=r"model.theta\[0\]"):
        dataclasses.replace(problem, theta=[1e9, 0.6, 0.8])  # a copy is checked as the original was


def test_solves_are_counted_once_per_theta_and_shared_with_the_copies(problem):
    own = dataclasses.replace(problem, cache=None)  # a fresh cache: counts start at 0
    assert own.cache is not problem.cache and own.stats == {"pde_solves": 0, "pde_seconds": 0.0}
    first = own.solve()
    assert own.solve() is first and own.stats["pde_solves"] == 1
    assert own.at(own.theta).solve() is first and own.stats["pde_solves"] == 1  # at(): the same cache
    other_fleet = own.with_vehicles(own.vehicles)
    assert other_fleet.cache is not own.cache and other_fleet.stats["pde_solves"] == 0


def test_the_cache_keeps_the_last_size_entries():
    cache = SolveCache(size=2)
    for key in "abc":
        cache.put(key, key.upper())
    assert cache.get("a") is None and cache.get("b") == "B" and cache.get("c") == "C"
    cache.get("b")  # b is the most recent now: d evicts c
    cache.put("d", "D")
    assert cache.get("c") is None and cache.get("b") == "B"
