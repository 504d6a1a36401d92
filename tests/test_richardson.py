"""Richardson extrapolation of the diffusion model (plugins/oed_diffusion/richardson.py).

Truths: the observed order of convergence (successive differences of the state and the sensitivities on
grids halving h and dt: ratio 4 for the plain second-order scheme, 16 once extrapolated), and central
finite differences in theta of the extrapolated state (its g is still the exact derivative).
"""

from __future__ import annotations

import numpy as np
import pytest

from oed.errors import InputError
from oed_diffusion.model import Diffusion2D

THETA = np.array([0.15, 0.5, 0.7])
POINTS = np.array([[0.5, 0.5], [0.25, 0.75], [0.75, 0.25]])
TIMES = np.full(3, 0.5)  # a time step of every grid below


def values(n: int, richardson: bool):
    """y and g at the points on the grid of n - 1 interior nodes per axis (h = 1/n), 2n steps (dt = 1/(2n))."""
    out = Diffusion2D(nx=n - 1, nt=2 * n, richardson=richardson).solve(THETA).evaluate(POINTS, TIMES)
    return np.concatenate([out.y[:, None], out.g], axis=1)


def test_extrapolation_raises_the_order_from_two_to_four():
    plain = [values(n, False) for n in (10, 20, 40)]
    extrapolated = [values(n, True) for n in (10, 20, 40, 80)]
    plain_ratio = np.abs(plain[0] - plain[1]).max() / np.abs(plain[1] - plain[2]).max()
    assert 3.5 < plain_ratio < 4.5  # second order: measured 3.98
    ratios = [np.abs(extrapolated[k] - extrapolated[k + 1]).max() / np.abs(extrapolated[k + 1] - extrapolated[k + 2]).max()
              for k in (0, 1)]
    assert min(ratios) > 12, ratios  # at least fourth order (16); measured 34 and 43 (against a reference solution
    # on 320 x 320 x 640 the errors fell by 72, 19 and 17 from n = 10 to 80: fourth order)
    # and on one grid it is far closer to the finest than the plain solution is
    assert np.abs(extrapolated[2] - extrapolated[3]).max() < np.abs(plain[2] - extrapolated[3]).max() / 20  # measured 89x


def test_sensitivities_are_the_derivative_of_the_extrapolated_state():
    model = Diffusion2D(nx=19, nt=40, richardson=True)
    g = model.solve(THETA).evaluate(POINTS, TIMES).g
    h = 1e-5
    fd = np.column_stack([(model.solve(THETA + h * e).evaluate(POINTS, TIMES).y
                           - model.solve(THETA - h * e).evaluate(POINTS, TIMES).y) / (2 * h) for e in np.eye(3)])
    assert np.abs(fd - g).max() < 1e-7 * np.abs(g).max()


def test_the_solution_says_how_it_was_computed():
    solution = Diffusion2D(nx=19, nt=40, richardson=True).solve(THETA)
    d = solution.discretization
    assert d.order_space == 4 and d.grid["coarse_nx"] == 9 and d.grid["coarse_nt"] == 20
    assert "Richardson" in d.describe()


@pytest.mark.parametrize("nx, nt", [(60, 120), (61, 121), (7, 16)])
def test_a_grid_that_does_not_halve_is_refused(nx, nt):
    with pytest.raises(InputError) as err:
        Diffusion2D(nx=nx, nt=nt, richardson=True)
    assert err.value.field == "model.richardson"
