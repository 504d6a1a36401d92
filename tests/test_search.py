"""The global phase (oed/design/search.py) and its cheap models.

Truth: the full PDE solve and its discrete adjoint (the response kernels must reproduce g at the sensors,
Psi and dPsi/d knots of the same scheme), central finite differences of the kernels' own Psi, and, for the
search, a problem whose two basins are mapped by a dense scan: the default start lies in the worse one.
PDE solves run on coarse grids, so the file takes seconds.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path as Path_

import numpy as np
import pytest

from oed.core.fim import fisher_information
from oed.core.geometry import Path, Window
from oed.core.gradients import criterion_gradient
from oed.design.search import Knots, SearchOptions
from oed.design.search_models import ActuatorCheapModel
from oed_diffusion.model import Diffusion2D
from oed_diffusion.response import GaussianResponse
from support import TABLE1_SETUP3_SENSORS as SENSORS
from support import actuator_problem, basins_problem


def coarse_model(**kw):
    return Diffusion2D(forcing="none", nominal=(0.1, -0.05, 0.2), nx=kw.pop("nx", 19), nt=kw.pop("nt", 40), **kw)


def walk(seed: int, n_knots: int = 11, n: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    steps = rng.uniform(-0.06, 0.06, size=(n, n_knots, 2))
    steps[:, 0] = rng.uniform(0.3, 0.7, size=(n, 2))
    return np.clip(np.cumsum(steps, axis=1), 0.0, 1.0)


def full_psi_and_gradient(problem, times, knots):
    sensors = [v.sensor() for v in problem.of_role("sensor")]
    actuators = [v.input(Path(times, k)) for v, k in zip(problem.designed, knots)]
    solution = problem.model.solve(problem.theta, problem.horizon, actuators)
    result = criterion_gradient(solution, sensors, problem.criterion, None, problem.window)
    return solution, result.value, np.array(result.actuators)


@pytest.mark.parametrize("n_actuators", [1, 2])
def test_response_kernels_reproduce_the_full_solve(n_actuators):
    """g at the sensors, Psi_D and dPsi/d knots from the kernels against a full solve + its discrete adjoint."""
    problem = actuator_problem(coarse_model(), SENSORS, n_actuators)
    cheap = ActuatorCheapModel(problem, problem.theta, problem.window, None)
    times = np.linspace(0.0, 1.0, 11)
    for seed in range(3):
        knots = walk(seed, n=n_actuators)
        solution, psi, grad = full_psi_and_gradient(problem, times, knots)
        positions = np.array([Path(times, k).position(cheap.response.times) for k in knots])
        g = cheap.response.sample(positions)
        t = cheap.response.observation_times
        g_full = np.array([solution.evaluate(np.tile(p, (t.size, 1)), t).g for p in SENSORS])
        assert np.abs(g - g_full).max() <= 1e-5 * np.abs(g_full).max()
        value, gradient = cheap.value_and_gradient(times, knots)
        assert value == pytest.approx(psi, abs=1e-5)
        np.testing.assert_allclose(gradient, grad, atol=1e-4 * np.abs(grad).max())


def test_response_gradient_matches_finite_differences():
    """In double precision, the kernels' pullback is the derivative of their own sample (central differences)."""
    model = coarse_model()
    problem = actuator_problem(model, SENSORS, 1)
    sensors = [v.sensor() for v in problem.of_role("sensor")]
    response = GaussianResponse(model, np.asarray(problem.theta), 1.0, sensors, Window(0.0, 1.0), [],
                                [v.input() for v in problem.designed], precision=np.float64)
    positions = Path(np.linspace(0, 1, 11), walk(7)[0]).position(response.times)[None]
    g_bar = np.random.default_rng(0).normal(size=response.sample(positions).shape)
    analytic = response.pullback(positions, g_bar)
    h = 1e-6
    for j, c in [(0, 0), (5, 1), (17, 0), (33, 1), (40, 0)]:
        e = np.zeros_like(positions)
        e[0, j, c] = h
        fd = ((response.sample(positions + e) - response.sample(positions - e)) * g_bar).sum() / (2 * h)
        assert analytic[0, j, c] == pytest.approx(fd, rel=1e-6, abs=1e-8 * np.abs(analytic).max())


def test_search_options_name_the_bad_field():
    from oed.errors import InputError

    with pytest.raises(InputError, match=r"search\.starts: must be an integer in \[1, 10000\]"):
        SearchOptions(starts=0)
    with pytest.raises(InputError, match=r"search\.path_tolerance: must be a finite number > 0 and < 1 "):
        SearchOptions(path_tolerance=2.0)
    with pytest.raises(InputError, match=r"search\.polish_within.*finite number >= 0"):
        SearchOptions(polish_within=float("inf"))


def test_knots_are_made_feasible_exactly():
    """Every step within the speed bounds and every knot in the region after `Knots.feasible`."""
    problem = actuator_problem(coarse_model(), SENSORS, 2)
    space = Knots(problem, problem.window, 10)
    raw = np.random.default_rng(3).uniform(-0.5, 1.5, size=space.shape)
    knots = space.feasible(raw).ravel()
    assert np.all(knots >= space.lower - 1e-15) and np.all(knots <= space.upper + 1e-15)
    steps = space.rows @ knots
    assert np.all(steps >= space.low - 1e-15) and np.all(steps <= space.high + 1e-15)


# -- the search: a problem with several basins, the default start in a worse one -------------------------

@pytest.fixture(scope="module")
def default_start_value():
    from oed_adjoint.planner import ReducedSpacePlanner

    problem = basins_problem()
    planner = ReducedSpacePlanner()
    planner.setup(problem)
    plan = planner.make_step(problem.theta, problem.window)
    assert plan.optimal
    return plan.value_hifi


@pytest.fixture(scope="module")
def best_basin_value():
    """The best basin's Psi found without the global phase: the reduced-space planner started inside it, the
    actuator at rest on the sensor (0.1, 0.7) where the best basin's path ends."""
    from oed_adjoint.planner import ReducedSpacePlanner

    problem = actuator_problem(coarse_model(nx=9, nt=20), SENSORS, 1, starts=[[0.1, 0.7]])
    planner = ReducedSpacePlanner()
    planner.setup(problem)
    plan = planner.make_step(problem.theta, problem.window)
    assert plan.optimal and np.linalg.norm(plan.positions[0, -1] - [0.1, 0.7]) < 0.01
    return plan.value_hifi


def search_design(seed: int):
    from oed.design.multistart import optimize
    from oed_adjoint.planner import ReducedSpacePlanner

    problem = basins_problem()
    return optimize(problem, ReducedSpacePlanner(), search=SearchOptions(seed=seed))


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow),
                                  pytest.param(3, marks=pytest.mark.slow), pytest.param(4, marks=pytest.mark.slow)])
def test_the_global_phase_finds_the_best_basin_from_the_defaults(seed, default_start_value, best_basin_value):
    result = search_design(seed)
    landscape = result.landscape
    # every start screened, the best few followed to their optima
    assert landscape.starts == 200 and landscape.followed == SearchOptions().followed < landscape.starts
    best = result.plan
    assert best.optimal and best.info["projected_gradient_norm"] < 1e-3
    # the planner alone stays in its start's basin; the global phase reaches one more than 1 better
    assert best.value_hifi < default_start_value - 1.0
    # every seed reaches the best basin: the value of the planner started inside it (no global phase)
    assert best.value_hifi == pytest.approx(best_basin_value, abs=2e-3)
    # the cheap model ranked it first, and its Psi is the polished one (the same scheme)
    assert landscape.optima[0].psi == pytest.approx(best.value_hifi, abs=1e-3)
    assert landscape.refinement.within_tolerance


def test_search_through_the_command_line_is_saved_loaded_and_plotted(tmp_path, capsys):
    """`oed run --search` prints the landscape's line and stores it in design.json; `oed.load_result` reads it
    back typed; `oed plot --top 2` draws the two best distinct designs; the same seed gives the same landscape."""
    import json

    import oed
    from oed.cli import main

    text = (Path_(__file__).parent.parent / "cases" / "table1" / "case3_1act.toml").read_text()
    text = text.replace('[model]\n', '[model]\nnx = 9\nnt = 20\n').replace('name = "pyomo_modal"', 'name = "reduced_space"')
    case = tmp_path / "c.toml"
    case.write_text(text)
    for k, out in enumerate([tmp_path / "a", tmp_path / "b"]):
        assert main(["run", str(case), "--search", "--starts", "12", "-o", str(out)]) == 0
        printed = capsys.readouterr().out
        assert "global phase: 12 starts" in printed and "best basin" in printed
    saved = [json.loads((tmp_path / f / "design.json").read_text())["landscape"] for f in "ab"]
    for entry in saved:
        entry.pop("seconds")
    assert saved[0] == saved[1]  # seeded: the same landscape twice
    result = oed.load_result(tmp_path / "a")
    assert result.landscape.starts == 12 and result.landscape.optima[0].knots.shape == (1, 21, 2)
    # every stored optimum's Psi is that of a full PDE solve along its actuator path (eq. 8 at the sensors)
    problem = oed.design_problem(oed.load_case(case))
    for optimum in result.landscape.optima:
        _, psi, _ = full_psi_and_gradient(problem, optimum.times, optimum.knots)
        assert optimum.psi == pytest.approx(psi, abs=1e-5)
    assert result.starts[0].origin.startswith("global optimum 1")
    # polished: the best distinct optima (at most 3) whose cheap Psi is within polish_within = 0.05 of the best
    optima = result.landscape.optima
    assert [r.origin.split(",")[0] for r in result.starts] == [
        f"global optimum {j + 1}" for j, o in enumerate(optima[:3]) if o.psi <= optima[0].psi + 0.05]
    assert result.plan.value_hifi <= result.landscape.optima[0].psi + 1e-3
    png = tmp_path / "top.png"
    assert main(["plot", str(case), "--top", "2", "--result", str(tmp_path / "a"), "-o", str(png)]) == 0
    shown = min(2, len(optima))
    assert f"wrote {png} ({shown} of {len(optima)} distinct optima)" in capsys.readouterr().out
    # on by default: the same landscape without the old --search flag; --no-search turns it off
    assert main(["run", str(case), "--starts", "12", "-o", str(tmp_path / "d")]) == 0
    default = json.loads((tmp_path / "d" / "design.json").read_text())["landscape"]
    default.pop("seconds")
    assert default == saved[0]
    assert main(["run", str(case), "--no-search", "-o", str(tmp_path / "e")]) == 0
    assert json.loads((tmp_path / "e" / "design.json").read_text())["landscape"] is None
    assert main(["run", str(case), "--no-search", "--seed", "1", "-o", str(tmp_path / "c")]) == 2
    assert "--seed" in capsys.readouterr().err


class CountingPlanner:
    """A real planner (reduced_space) whose set-ups are counted: whether the driver built it at all."""

    def __new__(cls, **options):
        from oed_adjoint.planner import ReducedSpacePlanner

        class Counting(ReducedSpacePlanner):
            setups = 0

            def setup(self, problem):
                type(self).setups += 1
                super().setup(problem)

        return Counting(**options)


def small_sensor_problem(**kw):
    from support import sensor_problem

    return sensor_problem(Diffusion2D(nx=14, nt=24), [[0.2, 0.3], [0.7, 0.6]], **kw)


SMALL_SEARCH = SearchOptions(starts=16, segments=10, polish=2, polish_within=1e3)


@pytest.fixture(scope="module")
def exact_search():
    from oed.design.multistart import optimize

    problem, planner = small_sensor_problem(), CountingPlanner(segments=10)
    return problem, planner, optimize(problem, planner, search=SMALL_SEARCH)


def test_sensor_designs_search_on_the_solved_field_and_keep_its_optima(exact_search):
    """For designed sensors the cheap model is the solved field itself: its Psi is the high-fidelity re-check's
    (a full solve and eq. 8) to roundoff, and the best plan is never worse than the global phase's optimum."""
    problem, _, result = exact_search
    landscape = result.landscape
    assert len(landscape.optima) >= 2  # two sensors from two starts: more than one basin, so one is kept as found
    found = [r for r in result.starts if "as found" in r.origin]
    assert len(found) == 1  # polish = 2: the first optimum is polished, the second kept as found
    solution = problem.model.solve(problem.theta, problem.horizon)
    for optimum, report in zip(landscape.optima[1:], found):
        fim = fisher_information(solution, [v.sensor(Path(optimum.times, k)) for v, k in zip(problem.designed,
                                                                                             optimum.knots)])
        psi = problem.criterion.value(fim)  # a full solve and eq. 8 along the optimum's paths
        assert optimum.psi == pytest.approx(psi, abs=1e-9) and report.criterion_hifi == pytest.approx(psi, abs=1e-9)
    assert result.plan.value_hifi <= landscape.optima[0].psi + 1e-9


def test_the_case_file_sets_or_turns_off_the_global_phase():
    """`[design.search]`: on by default with 200 starts; its fields set the options, `enabled = false` turns it
    off, the command line's values win, and bad values are refused naming the case's field."""
    import oed
    from oed.cases.case import search_options
    from oed.errors import InputError

    text = (Path_(__file__).parent.parent / "cases" / "table1" / "case3_1act.toml").read_text()
    assert search_options(oed.parse_case(text)) == SearchOptions()
    assert SearchOptions().starts >= 200
    tuned = oed.parse_case(text + "\n[design.search]\nstarts = 12\nseed = 3\n")
    assert search_options(tuned) == SearchOptions(starts=12, seed=3)
    assert search_options(tuned, starts=40, seed=None) == SearchOptions(starts=40, seed=3)
    assert search_options(tuned, enabled=False) is None
    assert search_options(oed.parse_case(text + "\n[design.search]\nenabled = false\n")) is None
    for table, field in (("starts = 0", r"design\.search\.starts.*\[1, 10000\]"), ("enabled = 1", r"design\.search\.enabled"),
                         ("start = 5", r"design\.search.*start")):
        with pytest.raises(InputError, match=field):
            oed.parse_case(text + f"\n[design.search]\n{table}\n")


def test_an_exact_sensor_search_is_polished_on_the_refined_knots_without_building_the_planner(exact_search):
    """Sensors on a box with no distances: the knots express the whole problem and the cheap model is the
    high-fidelity Psi, so the design is the best optimum converged on 2K segments: the planner is never set up,
    the result says so, the design is admissible (fixed starts, speed bound, region), and its Psi is that of an
    independent full solve and eq. 8 along its paths."""
    problem, planner, result = exact_search
    assert type(planner).setups == 0 and "setup" not in result.timings
    polish = result.polish
    assert polish.by == "global phase" and polish.to_dict()["nlp_built"] is False and polish.segments == 20
    assert "polish" not in result.info and result.to_dict()["info"]["polish"] == polish.to_dict()  # design.json's
    plan = result.plan
    assert plan.optimal and plan.status == "Solve_Succeeded" and plan.iterations == polish.iterations > 0
    assert result.starts[0].origin.startswith("global optimum 1 converged on 20 segments")
    assert plan.times.size == 21  # the refined grid
    np.testing.assert_allclose(plan.positions[:, 0], [[0.2, 0.3], [0.7, 0.6]], atol=1e-12)
    speeds = np.abs(np.diff(plan.positions, axis=1)) / np.diff(plan.times)[None, :, None]
    assert speeds.max() <= np.max(problem.designed[0].dynamics.control_bounds.upper) * (1 + 1e-6)
    assert plan.positions.min() >= 0.0 and plan.positions.max() <= 1.0
    solution = problem.model.solve(problem.theta, problem.horizon)
    fim = fisher_information(solution, [v.sensor(Path(plan.times, p)) for v, p in zip(problem.designed,
                                                                                      plan.positions)])
    assert plan.value_hifi == pytest.approx(problem.criterion.value(fim), abs=1e-9)
    # converging on the finer grid can only help: its start is the coarse optimum itself
    assert plan.value_hifi <= result.landscape.optima[0].psi + 1e-9
    assert plan.value_hifi == pytest.approx(result.landscape.refinement.psi_refined, abs=1e-9)


def test_a_plan_taken_as_found_says_so_in_its_field_and_in_the_files_as_they_always_have(exact_search, tmp_path):
    """`Plan.as_found` is a field; design.json and a plan's record keep it under info "as_found" (the note files
    have always held), so a stored plan, old or new, reads back as found, and a planned one does not."""
    import oed
    from oed.design.planner import AS_FOUND, AS_FOUND_NOTE, Plan

    _, _, result = exact_search
    plan = result.plan
    assert plan.as_found and AS_FOUND not in plan.info
    assert result.to_dict()["info"][AS_FOUND] == AS_FOUND_NOTE
    result.save(tmp_path)
    assert json.loads((tmp_path / "design.json").read_text())["info"][AS_FOUND] == AS_FOUND_NOTE
    loaded = oed.load_result(tmp_path)
    assert loaded.plan.as_found and AS_FOUND not in loaded.info
    assert loaded.to_dict()["info"] == result.to_dict()["info"]  # saved again, the same details
    meta, arrays = plan.to_record("p_")
    assert meta["info"] == {AS_FOUND: AS_FOUND_NOTE, **plan.info}
    assert Plan.from_record(meta, arrays, "p_").as_found
    planned = dataclasses.replace(plan, as_found=False)
    meta, arrays = planned.to_record()
    assert AS_FOUND not in meta["info"] and not Plan.from_record(meta, arrays).as_found


def test_a_sensor_search_with_a_minimum_distance_is_polished_by_the_planner():
    """A minimum distance is not expressed by the knots: the planner is set up and polishes, and the result
    says why."""
    from oed.design.multistart import optimize

    problem = small_sensor_problem(min_distance=0.1)
    planner = CountingPlanner(segments=10)
    result = optimize(problem, planner, search=SMALL_SEARCH)
    assert type(planner).setups == 1
    assert result.polish.to_dict() == {"by": "planner", "why": "a minimum distance (design.min_distance)"}
    polished = result.starts[0]  # the planner's solve from the best optimum
    assert polished.origin.startswith("global optimum 1, cheap Psi") and polished.iterations > 0


def test_an_unconverged_refined_optimum_is_left_to_the_planner(monkeypatch):
    """SLSQP cut to one iteration on the refined grid does not converge: the planner is set up and polishes,
    and the result names SLSQP's message as the reason."""
    import oed.design.search
    from oed.design.multistart import optimize

    monkeypatch.setattr(oed.design.search, "CONVERGE_ITERATIONS", 1)
    planner = CountingPlanner(segments=10)
    result = optimize(small_sensor_problem(), planner, search=SearchOptions(starts=4, segments=10, polish=1,
                                                                            hops=0, converge=1))
    assert type(planner).setups == 1 and result.polish.by == "planner"
    assert result.polish.why.startswith("SLSQP did not converge on the refined grid (Iteration limit")
    assert result.starts[0].iterations > 0  # the planner's own solve


def test_a_run_polished_by_the_global_phase_never_imports_pyomo(tmp_path):
    """The case's planner (pyomo_dae) is built and checked before any work, but an exact sensor search needs no
    NLP: the whole run, picture included, imports neither Pyomo nor CasADi nor pyplot (a new process)."""
    text = (Path_(__file__).parent.parent / "cases" / "fig2a.toml").read_text()
    case = tmp_path / "c.toml"
    case.write_text(text.replace("[model]\n", "[model]\nnx = 14\nnt = 24\n"))
    script = ("import json, sys, oed\n"
              "from oed.design.search import SearchOptions\n"
              f"_, result, _ = oed.run({str(case)!r}, {str(tmp_path / 'out')!r}, "
              "search=SearchOptions(starts=4, segments=6, polish=1, converge=1, hops=0))\n"
              "print(json.dumps({'polish': result.polish.by, "
              "'imported': sorted(m for m in ('pyomo', 'casadi', 'matplotlib.pyplot') if m in sys.modules)}))\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "MPLBACKEND": "Agg"})
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out == {"polish": "global phase", "imported": []}
    # the picture is the design's: drawn here from the saved result, it equals design.png byte for byte
    import oed

    case_ = oed.load_case(case)
    oed.plot_result(case_, oed.load_result(tmp_path / "out"), tmp_path / "here.png", title=case_.title)
    assert (tmp_path / "out" / "design.png").read_bytes() == (tmp_path / "here.png").read_bytes()


# -- what SLSQP is given, and the sensor cheap model's readout ----------------------------------------------

def test_slsqp_gets_the_free_knots_and_only_the_bounds_the_speed_rows_leave_open():
    """Fixed starts are constants, not variables with equal bounds; a region bound is left out exactly where a
    vehicle from its fixed start at full speed cannot reach it by that knot (s - v t_k > 0, s + v t_k < 1),
    worked out here by hand from the starts and the speed bound."""
    problem = small_sensor_problem()
    space = Knots(problem, problem.window, 10)
    free = space.free.reshape(space.shape)
    assert not free[:, 0].any() and free[:, 1:].all()
    np.testing.assert_array_equal(space.fixed_values, [0.2, 0.3, 0.7, 0.6])
    speed = np.max(problem.designed[0].dynamics.control_bounds.upper)
    bounds = np.array(space.bounds, dtype=object).reshape(space.shape[0], space.segments, 2, 2)  # free knots
    for j, start in enumerate([[0.2, 0.3], [0.7, 0.6]]):
        for k, t in enumerate(space.times[1:]):
            for c in range(2):
                low, high = bounds[j, k, c]
                assert (low is None) == (start[c] - speed * t > 1e-6), (j, k, c)
                assert (high is None) == (start[c] + speed * t < 1 - 1e-6), (j, k, c)


def test_slsqp_steps_keep_the_speed_rows_from_fixed_starts():
    """Every point SLSQP asks the cheap model about keeps the speed rows, from Fig. 2a's fixed starts and the
    global phase's 200 seeded starts (3 iterations each, as screened): its QP subproblems are not degenerate.
    With the fixed starts given as variables with equal bounds, some steps left the rows by 0.33."""
    import oed
    from oed.design.search import cheap_model, local_optimum, seed_knots

    problem = oed.design_problem(oed.load_case(Path_(__file__).parent.parent / "cases" / "fig2a.toml"))
    space = Knots(problem, problem.window, 10)
    model, _ = cheap_model(problem, problem.theta, problem.window, None)
    asked = []

    class Recording:
        def value_and_gradient(self, times, knots):
            asked.append(np.array(knots))
            return model.value_and_gradient(times, knots)

    for _, knots in seed_knots(problem, space, SearchOptions(), model):
        local_optimum(Recording(), space, knots, 3)
    steps = np.array([space.rows @ k.ravel() for k in asked])
    assert len(asked) > 1000
    assert np.all(steps >= space.low - 1e-9) and np.all(steps <= space.high + 1e-9)


def test_the_diffusion_readout_is_evaluate_at_fixed_times():
    """`DiffusionSolution.readout`: g and dg/dx at moving points for fixed times equal `evaluate` at those
    points and times to roundoff (boundary zeros included), and dg/dx is the derivative of its own g
    (central differences)."""
    model = Diffusion2D(nx=14, nt=24)
    solution = model.solve(None, 1.0)
    times = np.linspace(0.0, 1.0, 37)  # between the solve's steps too
    readout = solution.readout(times)
    rng = np.random.default_rng(2)
    x = rng.uniform(0.0, 1.0, size=(3, times.size, 2))
    x[0, 5] = [0.0, 0.4]  # on the boundary
    g, dg = readout(x)
    values = solution.evaluate(x.reshape(-1, 2), np.tile(times, 3), gradient=True)
    scale = np.abs(values.g).max()
    np.testing.assert_allclose(g.reshape(-1, 3), values.g, rtol=0, atol=1e-13 * scale)
    np.testing.assert_allclose(dg.reshape(-1, 3, 2), values.dg, rtol=0, atol=1e-12 * np.abs(values.dg).max())
    assert np.all(g[0, 5] == 0.0)
    h = 1e-6
    inner = x.copy()
    inner[0, 5] = [0.3, 0.4]
    for c in range(2):
        e = np.zeros_like(inner)
        e[..., c] = h
        fd = (readout(inner + e)[0] - readout(inner - e)[0]) / (2 * h)
        np.testing.assert_allclose(readout(inner)[1][..., c], fd, rtol=0, atol=1e-6 * np.abs(fd).max())


def test_the_sensor_screening_copy_keeps_psi_within_its_stated_error():
    """`SensorCheapModel.for_screening` reads every other time node: on Fig. 2a's case its Psi_D is within
    1e-3 of the full quadrature's (the solved field's eq. 8) at the median of 50 seeded starts and at the
    optimum the global phase converges to, and the window's ends are kept."""
    import oed
    from oed.design.search import cheap_model, local_optimum, seed_knots

    problem = oed.design_problem(oed.load_case(Path_(__file__).parent.parent / "cases" / "fig2a.toml"))
    model, _ = cheap_model(problem, problem.theta, problem.window, None)
    screening = model.for_screening()
    assert screening.times[0] == model.times[0] and screening.times[-1] == model.times[-1]
    assert screening.times.size == (model.times.size + 1) // 2 + (model.times.size % 2 == 0)
    space = Knots(problem, problem.window, 20)
    starts = seed_knots(problem, space, SearchOptions(starts=50), model)
    errors = [abs(model.value_and_gradient(space.times, k)[0] - screening.value_and_gradient(space.times, k)[0])
              for _, k in starts]
    assert np.median(errors) <= 1e-3
    _, optimum, converged = local_optimum(model, space, starts[0][1], 500)
    assert converged
    assert abs(model.value_and_gradient(space.times, optimum)[0]
               - screening.value_and_gradient(space.times, optimum)[0]) <= 1e-3


def test_a_landscape_written_before_converged_was_stored_loads_and_round_trips():
    """design.json files whose optima marked a representative not converged by the text '(not converged)' in
    its kind load with `Optimum.converged` from that text; a record written now round-trips exactly."""
    from oed.design.landscape import Landscape

    optimum = {"psi": -1.5, "count": 3, "times": [0.0, 1.0], "knots": [[[0.1, 0.2], [0.3, 0.4]]]}
    old = {"starts": 4, "followed": 3, "stopped_psi": None, "best_share": 0.75, "model": "m", "criterion": "D",
           "seconds": 0.5, "options": {}, "optima": [{**optimum, "kinds": ["walk"]},
                                                     {**optimum, "psi": -1.0, "kinds": ["line (not converged)"]}],
           "refinement": {"segments": 1, "psi": -1.5, "psi_refined": -1.5004, "change": 4e-4,
                          "within_tolerance": True}}
    landscape = Landscape.from_dict(old)
    assert [o.converged for o in landscape.optima] == [True, False]
    assert landscape.refinement.segments == 1 and landscape.refinement.change == 4e-4
    again = Landscape.from_dict(landscape.to_dict())
    assert again.to_dict() == landscape.to_dict()
    assert [o.converged for o in again.optima] == [True, False]
    assert Landscape.from_dict({**old, "refinement": {}}).refinement is None


def test_the_polish_record_reads_back_every_stored_form():
    """info["polish"] in design.json (three forms: planner, planner with why, the global phase's own) is the
    typed Polish's stored form: each reads back to the same dict, and its fields are the stored values."""
    from oed.design.result import Polish

    own = {"by": "global phase", "nlp_built": False, "method": "SLSQP on the path knots of the exact model",
           "segments": 20, "iterations": 7, "converged": True, "message": "Optimization terminated successfully"}
    for stored in ({"by": "planner"}, {"by": "planner", "why": "a minimum distance (design.min_distance)"}, own):
        assert Polish.from_dict(stored).to_dict() == stored
    polish = Polish.from_dict(own)
    assert (polish.by, polish.segments, polish.iterations, polish.converged) == ("global phase", 20, 7, True)


def test_the_polish_is_stored_where_it_always_was_and_loads_back_typed(exact_search, tmp_path):
    """design.json keeps the polish under info["polish"] (old results load as before); `load_result` gives it back
    as the result's typed `polish`, not among the details."""
    import json

    from oed.design.result import load_result

    _, _, result = exact_search
    result.save(tmp_path)
    stored = json.loads((tmp_path / "design.json").read_text())["info"]["polish"]
    assert stored == {"by": "global phase", "nlp_built": False, "method": result.polish.method,
                      "segments": 20, "iterations": result.plan.iterations, "converged": True,
                      "message": result.polish.message}
    loaded = load_result(tmp_path)
    assert loaded.polish == result.polish and "polish" not in loaded.info
