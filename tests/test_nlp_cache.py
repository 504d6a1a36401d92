"""The NLP cache: a structure built once is reused (in the process and from the user cache folder), any change
of structure builds anew, a damaged entry is rebuilt, and a reused NLP gives the plan a fresh build gives.

Small settings (PDE nx=30, 6 Radau elements of 2 points, surrogate degree 8 and rank 4) keep each build well
under a second.
"""

import numpy as np
import pytest

from oed.io import cache
from oed_diffusion.model import Diffusion2D
from oed_pyomo.nlcache import NLPCache
from oed_pyomo.planner import PyomoDaePlanner
from support import REGISTRY, sensor_problem

MODEL = Diffusion2D(nx=30, nt=60)
STARTS = np.array([[0.1, 0.1], [0.1, 0.5], [0.1, 0.9]])  # Fig. 2a's (section 6.1)
SMALL = dict(nfe=6, ncp=2, degree=8, rank=4, starts=1)


@pytest.fixture(scope="module")
def solution():
    return MODEL.solve((0.1, 0.6, 0.8), 1.0)


@pytest.fixture
def folder(tmp_path, monkeypatch):
    """An empty cache folder and an empty in-process cache for each test."""
    monkeypatch.setenv(cache.ENVIRONMENT_VARIABLE, str(tmp_path))
    monkeypatch.setattr(NLPCache, "built", {})
    return tmp_path


def set_up(solution, starts=STARTS, sigmas=1.0, **options):
    problem = sensor_problem(MODEL, starts, solution=solution, sigmas=sigmas)
    planner = PyomoDaePlanner(REGISTRY, **{**SMALL, **options})
    planner.setup(problem)
    return problem, planner


def plan_of(problem, planner):
    return planner.make_step(problem.theta, problem.window, None, problem.prior_fim, planner.initial_guesses()[0])


def entries(folder):
    return sorted((folder / NLPCache.KIND).glob(f"*{cache.SUFFIX}"))


def test_same_structure_is_reused_and_every_change_of_structure_builds_anew(folder, solution):
    _, first = set_up(solution)
    assert first.solver.cache == "built"
    assert set_up(solution)[1].solver.cache == "memory"
    variants = {"nfe": dict(nfe=7), "vehicles": dict(starts=STARTS[:2]), "rank": dict(rank=3)}
    for name, change in variants.items():
        _, planner = set_up(solution, **change)
        assert planner.solver.cache == "built", name  # a new structure is never served an old NLP
        assert planner.solver.cache_key != first.solver.cache_key, name
        assert len(planner.solver.decision_variables) != len(first.solver.decision_variables) or name == "rank"
    assert len(entries(folder)) == 1 + len(variants)
    NLPCache.built.clear()  # a new process: the NL files on disk
    for change in ({}, *variants.values()):
        assert set_up(solution, **change)[1].solver.cache == "disk"


def test_a_reused_nlp_gives_the_plan_of_a_fresh_build(folder, solution):
    fresh = plan_of(*set_up(solution, cache=False))
    built = plan_of(*set_up(solution))
    NLPCache.built.clear()
    problem, planner = set_up(solution)
    assert planner.solver.cache == "disk"
    from_disk = plan_of(problem, planner)
    problem, planner = set_up(solution)
    assert planner.solver.cache == "memory"
    from_memory = plan_of(problem, planner)
    for plan in (built, from_disk, from_memory):
        assert plan.optimal and plan.iterations == fresh.iterations
        np.testing.assert_allclose(plan.positions, fresh.positions, rtol=0, atol=1e-8)
        assert plan.criteria_hifi["D"] == pytest.approx(fresh.criteria_hifi["D"], abs=1e-8)


def test_an_entry_under_the_same_key_for_other_constants_is_caught_and_rebuilt(folder, solution, monkeypatch):
    # Sigma is a constant in the FIM rows (not a component size). Forge a key that forgets it: the check of
    # the cached rows against the model's must still refuse the stale NLP.
    monkeypatch.setattr(PyomoDaePlanner, "structure", lambda self, problem: "the same for every problem")
    assert set_up(solution, sigmas=1.0)[1].solver.cache == "built"
    problem, planner = set_up(solution, sigmas=2.0)
    assert planner.solver.cache == "built"
    NLPCache.built.clear()
    assert set_up(solution, sigmas=1.0)[1].solver.cache == "built"  # the disk entry (sigma 2) is refused too
    reused = plan_of(*set_up(solution, sigmas=1.0))
    fresh = plan_of(*set_up(solution, sigmas=1.0, cache=False))
    assert reused.criteria_hifi["D"] == pytest.approx(fresh.criteria_hifi["D"], abs=1e-8)


@pytest.mark.parametrize("damage", ["truncated", "bytes changed", "empty", "header garbled"])
def test_a_damaged_entry_is_ignored_and_rebuilt(folder, solution, damage):
    expected = plan_of(*set_up(solution))
    (path,) = entries(folder)
    data = path.read_bytes()
    if damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "bytes changed":
        middle = len(data) * 3 // 4
        data = data[:middle] + bytes(b ^ 0x5A for b in data[middle:middle + 64]) + data[middle + 64:]
    elif damage == "empty":
        data = b""
    else:
        data = b"{not json" + data[data.index(b"\n"):]
    path.write_bytes(data)
    NLPCache.built.clear()
    problem, planner = set_up(solution)
    assert planner.solver.cache == "built"
    assert plan_of(problem, planner).criteria_hifi["D"] == pytest.approx(expected.criteria_hifi["D"], abs=1e-8)
    assert len(entries(folder)) == 1 and entries(folder)[0].read_bytes() != data  # written anew


def test_cache_entries_are_keyed_by_version_and_checked(folder, monkeypatch):
    key = cache.key({"n": 1})
    assert key != cache.key({"n": 2}) and key == cache.key({"n": 1})
    assert cache.load("x", key) is None
    cache.store("x", key, b"payload", note="test")
    assert cache.load("x", key).payload == b"payload"
    monkeypatch.setattr("oed._version.__version__", "another")
    assert cache.load("x", key) is None  # written by another version: not used, and removed
    assert not cache.path_of("x", key).exists()
    assert cache.key({"n": 1}) != key


def test_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(cache.ENVIRONMENT_VARIABLE, str(tmp_path / "c"))
    assert cache.cache_dir() == tmp_path / "c"
    monkeypatch.delenv(cache.ENVIRONMENT_VARIABLE)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.cache_dir() == tmp_path / "xdg" / "oed"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache.cache_dir() == tmp_path / "home" / ".cache" / "oed"
