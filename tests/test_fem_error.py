"""The estimated error of a FIM and of Psi_D (`oed.core.fim_error`, both models) against truth built here.

Truth: finer grids with Richardson extrapolation (unit square, FD and FEM), a much finer corner-graded
mesh with the time error extrapolated away (L-shape), and a manufactured case whose FIM is known in closed
form. An estimate passes when it covers the true error (entries whose true error is above 1e-3 of the
largest, and Psi_D) and is within 10 times the largest of it. The tolerance loop must meet its tolerance
(true error too) on an L-shape given without h, and bad tolerances are refused naming the field.
"""

import json
import math
import pathlib

import numpy as np
import pytest
from scipy.integrate import quad

import oed
from oed.cli import main
from oed.errors import InputError
from oed.core.fim import fisher_information
from oed.core.fim_error import FIMError
from oed.core.fleet import Path, Sensor
from oed.plugins import default_registry
from oed_diffusion.model import Diffusion2D
from oed_fem.grading import singular_corners
from oed_fem.model import FEMModel

CRITERIA = default_registry().criteria()
STATIC = [Sensor(Path.static(p)) for p in ([0.1, 0.1], [0.1, 0.5], [0.1, 0.9])]  # Fig. 2's static sensors
MOVING = [Sensor(Path.waypoints([[0.1, 0.5], [0.9, 0.5]], 0.0, 1.0))]
LSHAPE = [[0.0, 0.0], [1.0, 0.0], [1.0, 0.5], [0.5, 0.5], [0.5, 1.0], [0.0, 1.0]]
BESIDE_THE_CORNER = [Sensor(Path.static(p)) for p in ([0.45, 0.9], [0.9, 0.45], [0.6, 0.45])]


def psi_d(fim):
    sign, logdet = np.linalg.slogdet(np.atleast_2d(fim))
    return -logdet if sign > 0 else math.inf


def scaled(e, fim):
    d = np.sqrt(np.abs(np.diag(np.atleast_2d(fim))))
    return np.abs(np.atleast_2d(e)) / np.outer(d, d)


def estimate(model, sensors):
    solution = model.solve()
    fim = fisher_information(solution, sensors)
    error = model.fim_error(solution, lambda s: fim if s is solution else fisher_information(s, sensors))
    return fim, error.with_criteria(CRITERIA)


def assert_covers_within_ten(fim, error, truth):
    true, est = scaled(fim - truth, fim), error.relative(fim)
    big = true > 1e-3 * true.max()
    assert np.all(est[big] >= true[big]), (est, true)
    assert est.max() <= 10 * true.max(), (est.max(), true.max())
    true_d = abs(psi_d(fim) - psi_d(truth))
    assert true_d <= error.criteria["D"] <= 10 * true_d, (error.criteria["D"], true_d)


# -- (a) the unit square ------------------------------------------------------------------------

def test_the_diffusion_models_estimate_covers_its_error_on_the_unit_square():
    fims = [fisher_information(Diffusion2D(nx=nx, nt=2 * (nx + 1)).solve(), STATIC + MOVING) for nx in (79, 119)]
    truth = fims[1] + (fims[1] - fims[0]) / ((120 / 80) ** 2 - 1)  # Richardson, order 2 (docs/convergence.md)
    fim, error = estimate(Diffusion2D(nx=40, nt=80), STATIC + MOVING)
    assert error.orders["space"] == pytest.approx(2.0, abs=0.3)  # the 5-point scheme's order, observed
    assert_covers_within_ten(fim, error, truth)


def test_the_fem_models_estimate_covers_its_error_on_the_unit_square():
    # truth: P2 on n = 48 with the time step extrapolated from nt = 120 and 240 (Crank-Nicolson, order 2)
    fims = [fisher_information(FEMModel(n=48, nt=nt).solve(), STATIC) for nt in (120, 240)]
    truth = fims[1] + (fims[1] - fims[0]) / 3
    fim, error = estimate(FEMModel(n=24, nt=120), STATIC)
    assert_covers_within_ten(fim, error, truth)
    assert error.seconds > 0 and len(error.levels) == 4


# -- (b) an L-shape: a re-entrant corner ----------------------------------------------------------

@pytest.fixture(scope="module")
def lshape_truth():
    """P2 on the corner-graded mesh at h = 0.025 (nt = 120), its time error removed by Richardson from h = 0.05
    at nt = 120 and 240: its own error is below 1e-4 of sqrt(M_ii M_jj) (docs/fem.md)."""
    def fim(h, nt):
        return fisher_information(FEMModel(domain="polygon", polygon=LSHAPE, h=h, nt=nt, refinement="graded").solve(),
                                  BESIDE_THE_CORNER)

    return fim(0.025, 120) - (fim(0.05, 120) - fim(0.05, 240)) * 4 / 3


def test_on_a_uniform_mesh_of_an_l_shape_the_estimate_uses_the_order_the_corner_allows(lshape_truth):
    model = FEMModel(domain="polygon", polygon=LSHAPE, h=0.05)
    fim, error = estimate(model, BESIDE_THE_CORNER)
    assert error.orders["space_cap"] == pytest.approx(4 / 3)  # 2 lambda, lambda = 2/3 at the 3 pi / 2 corner
    assert error.orders["space_used"] <= 4 / 3 + 1e-12
    assert_covers_within_ten(fim, error, lshape_truth)
    # the order observed is stated where the error is printed, and no entry's estimate is below half the largest
    assert f"space order {error.orders['space']:.2f} observed" in error.method
    relative = error.relative(fim)
    assert relative.min() >= 0.5 * relative.max() - 1e-15


def test_a_tolerance_is_met_on_an_l_shape_given_without_h(lshape_truth):
    model = FEMModel(domain="polygon", polygon=LSHAPE, tolerance=2e-3)  # no h: the mesh is the tolerance's
    solution, error = model.meet_tolerance(lambda s: fisher_information(s, BESIDE_THE_CORNER))
    fim = fisher_information(solution, BESIDE_THE_CORNER)
    assert np.max(error.relative(fim)) <= 2e-3
    assert np.max(scaled(fim - lshape_truth, fim)) <= 2e-3  # the true error meets it too
    # graded towards the corner: the triangles there are far smaller than the bulk's
    p, t = model.mesh.mesh.p, model.mesh.mesh.t
    centroid = p[:, t].mean(axis=1)
    u, v = p[:, t[1]] - p[:, t[0]], p[:, t[2]] - p[:, t[0]]
    size = np.sqrt(np.abs(u[0] * v[1] - u[1] * v[0]))
    near = np.hypot(centroid[0] - 0.5, centroid[1] - 0.5) < 0.02
    assert size[near].min() < 0.05 * np.median(size)
    assert model.mesh.mesh.t.shape[1] < 20000  # not a fine mesh everywhere
    assert "tolerance=0.002" in solution.discretization.describe()


def test_a_polygon_without_h_takes_the_default_tolerance():
    from oed_fem.options import DEFAULT_TOLERANCE

    model = FEMModel(domain="polygon", polygon=LSHAPE)  # once "model.h: required"
    assert model.tolerance == DEFAULT_TOLERANCE and model.family.graded


def test_a_model_with_a_tolerance_solved_alone_meets_it_for_the_whole_domain_at_its_first_solve():
    model = FEMModel(domain="polygon", polygon=[[0, 0], [1, 0], [1, 1], [0, 1]], holes=[[[0.4, 0.4], [0.6, 0.4],
                                                                                      [0.6, 0.6], [0.4, 0.6]]],
                     tolerance=1e-2)
    solution = model.solve()  # alone: the goal is the FIM of observing the whole domain
    assert model.adaptation["rounds"] and model.meet_tolerance(lambda s: s.domain_fim()) is None  # chosen once
    assert len(singular_corners(model.mesh, (), 2)) == 4
    assert solution.domain_fim().shape == (3, 3)


# -- (c) a manufactured case with the exact FIM ---------------------------------------------------

def exact_fim(theta: float, sensor) -> float:
    """kappa = theta, f = sin(pi x1) sin(pi x2): y = c(t) sin sin, c' = -lambda c + 1, lambda = 2 pi^2 theta, so
    g = dc/dtheta sin sin with dc/dtheta = 2 pi^2 (lambda t e^(-lambda t) - 1 + e^(-lambda t)) / lambda^2."""
    lam = 2 * np.pi**2 * theta

    def g(t):
        e = math.exp(-lam * t)
        return 2 * np.pi**2 * (lam * t * e - 1 + e) / lam**2

    phi = math.sin(math.pi * sensor[0]) * math.sin(math.pi * sensor[1])
    return phi**2 * quad(lambda t: g(t) ** 2, 0.0, 1.0, epsabs=1e-15, epsrel=1e-13)[0]


def forcing(x1, x2, t):
    return np.sin(np.pi * x1) * np.sin(np.pi * x2) + 0 * t


@pytest.mark.parametrize("make", [lambda: Diffusion2D(basis="constant", forcing=forcing, nx=40, nt=80),
                                  lambda: FEMModel(basis="constant", forcing=forcing, n=24, nt=120)],
                         ids=["fd", "fem"])
def test_the_estimate_covers_the_error_against_an_exact_fim(make):
    sensors = [Sensor(Path.static([0.3, 0.6]))]
    fim, error = estimate(make(), sensors)
    assert_covers_within_ten(fim, error, np.array([[exact_fim(0.5, (0.3, 0.6))]]))


# -- the record, the seams, and bad values ---------------------------------------------------------

def test_the_error_is_a_typed_record_that_round_trips_and_reaches_the_evaluation(tmp_path):
    case = oed.parse_case('[model]\nname = "fem"\nn = 12\n[[sensors]]\nstatic = [0.5, 0.5]\n')
    evaluation = oed.evaluate(case)
    assert isinstance(evaluation.error, FIMError)
    out = evaluation.to_dict()["error"]
    assert set(out) >= {"fim", "criteria", "method"} and set(out["criteria"]) == set(evaluation.criteria)
    again = FIMError.from_dict(out)
    np.testing.assert_array_equal(again.fim, evaluation.error.fim)
    assert again.criteria == evaluation.error.criteria and again.method == evaluation.error.method
    assert "order observed" in evaluation.discretization and "order 3 in space" not in evaluation.discretization


@pytest.mark.parametrize("value", [0, -1e-3, 0.5, "tight", True])
def test_a_bad_tolerance_is_refused_naming_the_field_and_the_range(value):
    with pytest.raises(InputError, match=r"must be a finite number >= 1e-06 and <= 0.1 ") as refused:
        FEMModel(domain="polygon", polygon=LSHAPE, tolerance=value)
    assert refused.value.field == "model.tolerance"


def test_a_tolerance_needs_eight_steps_at_least():
    """The coarsest level of the error estimate takes nt / 4 steps, so a tolerance asks nt >= 8: 7 is refused."""
    with pytest.raises(InputError, match=r"must be an integer >= 8 \(with a tolerance") as refused:
        FEMModel(domain="polygon", polygon=LSHAPE, tolerance=1e-3, nt=7)
    assert refused.value.field == "model.nt"
    assert FEMModel(domain="polygon", polygon=LSHAPE, tolerance=1e-3, nt=8).options.nt == 8


def test_a_tolerance_and_a_size_together_are_refused():
    with pytest.raises(InputError, match="give one of them") as refused:
        FEMModel(domain="polygon", polygon=LSHAPE, h=0.05, tolerance=1e-3)
    assert refused.value.field == "model.tolerance"
    with pytest.raises(InputError) as refused:
        FEMModel(domain="polygon", polygon=LSHAPE, refinement="adaptive")
    assert refused.value.field == "model.refinement"


def test_the_command_line_refuses_a_bad_tolerance_in_one_line(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text('[model]\nname = "fem"\ndomain = "polygon"\npolygon = [[0, 0], [1, 0], [0, 1]]\ntolerance = 0\n'
                    '[[sensors]]\nstatic = [0.2, 0.2]\n')
    assert main(["evaluate", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "model.tolerance" in err[0]


def test_singular_corners_are_the_reentrant_ones_and_the_jambs_of_a_door():
    square = FEMModel(n=4, neumann=["left"])  # Dirichlet meets Neumann at right angles: lambda = 1, smooth
    assert singular_corners(square.mesh, square.neumann, 2) == []
    room = FEMModel(domain="polygon", polygon=[[0, 0], [1, 0], [1, 1], [0, 1]], h=0.1,
                    pieces={"door": [[0.4, 0.0], [0.6, 0.0]]}, neumann=["outer"])
    jambs = singular_corners(room.mesh, room.neumann, 2)
    assert sorted(tuple(np.round(c.point, 6)) for c in jambs) == [(0.4, 0.0), (0.6, 0.0)]
    assert all(c.exponent == pytest.approx(0.5) for c in jambs)  # pi / (2 pi) at a straight wall


def test_a_tolerance_beyond_the_memory_limit_is_refused_before_its_mesh_is_built(monkeypatch):
    monkeypatch.setenv("OED_MEMORY_LIMIT", "40MB")
    model = FEMModel(domain="polygon", polygon=LSHAPE, tolerance=1e-6, refinement="uniform")
    with pytest.raises(InputError, match="over the limit") as refused:
        model.meet_tolerance(lambda s: fisher_information(s, BESIDE_THE_CORNER))
    assert refused.value.field == "model.tolerance"
    assert model.mesh.mesh.t.shape[1] < 20000  # the rounds stopped at the prediction, not after meshing
    assert model._pending  # still to be met: a later solve does not pass the unmet tolerance off as met


def test_a_case_file_with_corners_and_only_a_tolerance_meets_it_and_reports_its_error_bars(capsys):
    """cases/fem/tolerance_corners.toml: an L with a square pillar (five re-entrant corners), no h."""
    path = pathlib.Path(__file__).resolve().parents[1] / "cases" / "fem" / "tolerance_corners.toml"
    case = oed.load_case(str(path))
    assert case.model.options.h is None and case.model.tolerance == 2e-3
    assert main(["evaluate", "--json", str(path)]) == 0
    out = json.loads(capsys.readouterr().out)
    fim, error = np.array(out["fim"]), out["error"]
    assert set(error) >= {"fim", "criteria", "method"} and set(error["criteria"]) == set(out["criteria"])
    assert np.max(FIMError.from_dict(error).relative(fim)) <= 2e-3  # every entry, as the tolerance asks
    assert error["criteria"]["D"] > 0 and "Richardson" in error["method"]
    assert "order observed" in out["discretization"] and "graded towards corners" in out["discretization"]
    model = FEMModel(domain="polygon", polygon=case.model.options.polygon, holes=case.model.options.holes, h=0.1)
    assert len(singular_corners(model.mesh, (), 2)) == 5  # what the grading refines towards
