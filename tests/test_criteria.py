"""Tests of the design criteria plugin (plugins/oed_criteria), through the plugin registry.

Values are checked against formulas in the eigenvalues (computed here
independently), gradients against central finite differences of the value.
"""

import numpy as np
import pytest

from oed.core.criteria import Criterion
from oed.plugins import default_registry

NAMES = ("D", "A", "E", "turing")


def criterion(name) -> Criterion:
    c = default_registry().criterion(name)
    assert isinstance(c, Criterion)
    return c


def random_spd(rng, m, spread=2.0):
    """Q diag(l) Q^T with eigenvalues l = 10**U(-spread/2, spread/2): SPD, cond <= 10**spread."""
    q, _ = np.linalg.qr(rng.standard_normal((m, m)))
    lam = 10.0 ** rng.uniform(-spread / 2, spread / 2, m)
    return (q * lam) @ q.T, lam


def random_symmetric(rng, m):
    d = rng.standard_normal((m, m))
    d = d + d.T
    return d / np.linalg.norm(d)


def independent_value(name, lam):
    lam = np.asarray(lam)
    if name == "D":
        return -np.sum(np.log(lam))
    if name == "A":
        return np.sum(1.0 / lam)
    if name == "E":
        return -np.min(lam)
    if name == "turing":
        return np.sqrt(np.sum(lam**2)) * np.sqrt(np.sum(1.0 / lam**2)) / lam.size
    raise KeyError(name)


CASES = [(m, seed) for m in (1, 2, 3, 5) for seed in range(3)]


def test_all_four_are_registered():
    assert set(NAMES) <= set(default_registry().names("criteria"))


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("m, seed", CASES)
def test_value_against_eigenvalue_formula(name, m, seed):
    rng = np.random.default_rng(100 * m + seed)
    fim, lam = random_spd(rng, m)
    assert criterion(name).value(fim) == pytest.approx(independent_value(name, lam), rel=1e-11, abs=1e-13)
    assert criterion(name)(fim) == criterion(name).value(fim)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("m, seed", CASES)
def test_gradient_against_central_differences(name, m, seed):
    rng = np.random.default_rng(1000 + 100 * m + seed)
    fim, _ = random_spd(rng, m, spread=1.0)
    c = criterion(name)
    g = c.gradient(fim)
    assert g.shape == (m, m)
    np.testing.assert_allclose(g, g.T, rtol=0, atol=1e-12 * np.abs(g).max())
    for _ in range(3):
        dm = random_symmetric(rng, m)
        eps = 1e-5
        fd = (c.value(fim + eps * dm) - c.value(fim - eps * dm)) / (2 * eps)
        analytic = np.trace(g @ dm)
        # measured disagreement <= 1.6e-8 relative (E; D, A, turing ~2e-9) (FD truncation and roundoff); the absolute
        # floor only matters for turing at m = 1, whose value is identically 1 (gradient 0)
        assert abs(fd - analytic) <= 1e-6 * max(abs(analytic), 1e-3 * np.abs(g).max()) + 1e-9, (fd, analytic)


@pytest.mark.parametrize("m", [1, 2, 3, 4, 6])
@pytest.mark.parametrize("c", [1e-3, 0.5, 1.0, 7.0, 1e4])
def test_turing_is_one_exactly_for_multiples_of_identity(m, c):
    assert criterion("turing").value(c * np.eye(m)) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("m, seed", [(m, s) for m, s in CASES if m > 1])
def test_turing_exceeds_one_otherwise(m, seed):
    rng = np.random.default_rng(500 + 10 * m + seed)
    fim, _ = random_spd(rng, m)
    assert criterion("turing").value(fim) > 1.0 + 1e-6
    nearly = np.eye(m)
    nearly[0, 0] = 1.01
    assert criterion("turing").value(nearly) > 1.0


@pytest.mark.parametrize("m, seed", CASES)
def test_more_information_is_better(m, seed):
    """Doubling M (twice the data) lowers D, A and E.

    Turing's measure is scale invariant, (1/m)||2M|| ||(2M)^-1|| = (1/m)||M|| ||M^-1||,
    so it measures only the shape (conditioning) of M, and Psi(2M) == Psi(M).
    """
    rng = np.random.default_rng(700 + 10 * m + seed)
    fim, _ = random_spd(rng, m)
    for name in ("D", "A", "E"):
        assert criterion(name).value(2 * fim) < criterion(name).value(fim), name
    # the exact changes: D by -m log 2, A halves, E doubles
    assert criterion("D").value(2 * fim) == pytest.approx(criterion("D").value(fim) - m * np.log(2), rel=1e-12, abs=1e-12)
    assert criterion("A").value(2 * fim) == pytest.approx(criterion("A").value(fim) / 2, rel=1e-12)
    assert criterion("E").value(2 * fim) == pytest.approx(2 * criterion("E").value(fim), rel=1e-12)
    assert criterion("turing").value(2 * fim) == pytest.approx(criterion("turing").value(fim), rel=1e-12)
