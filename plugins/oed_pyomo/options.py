"""The options of the Pyomo.dae planners, as a case file's [design.planner] table sets them, with their ranges."""

from __future__ import annotations

from dataclasses import dataclass

from oed.core.validate import choice, integer, number
from oed.errors import InputError

SCHEMES = ("LAGRANGE-RADAU", "LAGRANGE-LEGENDRE")
WHERE = "design.planner"


# Sane sizes, checked before anything is built: the NLP and its setup time grow linearly with the
# collocation points nfe x ncp (about 0.08 s each for Fig. 2a); Radau with ncp points is of order
# 2 ncp - 1, so more than 10 gain nothing in double precision; the surrogate degrees searched go to 40.
SIZE_BOUNDS = {"nfe": (1, 500), "ncp": (1, 10), "starts": (1, 1000), "max_iter": (1, 100_000),
               "degree": (0, 64), "rank": (0, 65)}
MAX_COLLOCATION_POINTS = 1000
FORMULATIONS = ("auto", "balanced", "modal")
HESSIANS = ("limited-memory", "exact")


@dataclass
class PyomoOptions:
    nfe: int = 20  # finite elements
    ncp: int = 3  # collocation points per element
    scheme: str = "LAGRANGE-RADAU"
    surrogate_tolerance: float = 2e-3  # relative error of the (compressed) Chebyshev fit of g
    degree: int = 0  # fixed surrogate degree (0: the lowest meeting the tolerance)
    rank: int = 0  # fixed surrogate rank (0: the lowest meeting the tolerance at that degree)
    starts: int = 4  # multi-start: the given start (at rest) plus random ones
    seed: int = 0
    solver: str = "casadi-ipopt"
    max_iter: int = 1000
    tol: float = 1e-6  # Ipopt's KKT tolerance; the surrogate's own error is ~1e-3
    cache: bool = True  # reuse an NLP of the same structure built before (in this process or the user cache)
    # distance kept from the outside of a region that is not a box at every collocation point (regions.py);
    # negative: half the longest way a vehicle can go between two collocation points (its speed bound)
    region_margin: float = -1.0

    def __post_init__(self):
        for name, (low, high) in SIZE_BOUNDS.items():
            value = getattr(self, name)
            integer(value, f"{WHERE}.{name}", low, high)
        if self.nfe * self.ncp > MAX_COLLOCATION_POINTS:
            raise InputError(f"{WHERE}.nfe", f"nfe x ncp = {self.nfe} x {self.ncp} collocation points, more than "
                             f"{MAX_COLLOCATION_POINTS}: the NLP grows with them (Fig. 2a's with 60 takes 5 s to "
                             f"set up, 180 take 15 s); use fewer elements or points")
        choice(self.scheme, f"{WHERE}.scheme", SCHEMES)
        integer(self.seed, f"{WHERE}.seed", low=0)
        if not isinstance(self.cache, bool):
            raise InputError(f"{WHERE}.cache", f"must be true or false, got {self.cache!r}")
        fraction(self.tol, "tol", "Ipopt's KKT tolerance")
        fraction(self.surrogate_tolerance, "surrogate_tolerance", "the relative error of the fit of g")
        check_region_margin(self.region_margin)


@dataclass
class ModalOptions:
    nfe: int = 10  # finite elements
    ncp: int = 2  # collocation points per element
    scheme: str = "LAGRANGE-RADAU"
    formulation: str = "auto"  # "balanced" (given sensors), "modal" (any), "auto": balanced when it applies
    modes: int = 40  # r: eigenmodes of A(theta) in the reduced model
    balanced_tolerance: float = 1e-3  # Hankel singular values kept: sigma_q / sigma_1 above this
    balanced_order: int = 24  # at most this many balanced states
    fit_tolerance: float = 2e-3  # relative error of the Chebyshev fits of s(a) and psi(x)
    degree: int = 0  # fixed fit degree (0: the lowest meeting the tolerance)
    rank: int = 0  # fixed fit rank (0: the lowest meeting the tolerance)
    starts: int = 4  # multi-start: the given starts at rest, then random ones
    seed: int = 0
    solver: str = "casadi-ipopt"
    max_iter: int = 1000
    tol: float = 1e-6
    hessian: str = "exact"  # Ipopt's hessian_approximation: "exact" or "limited-memory"
    polish: str = "reduced_space"  # a planner that polishes each plan at full fidelity ("" for none)
    polish_segments: int = 20  # its knots per vehicle
    polish_iter: int = 100  # its iteration limit
    polish_margin: float = 0.05  # polish only plans within this of the best Psi at high fidelity so far (inf: all)
    region_margin: float = -1.0  # as pyomo_dae's: kept from the outside of a region that is not a box (regions.py)

    def __post_init__(self):
        for name, low in (("nfe", 1), ("ncp", 1), ("modes", 1), ("starts", 1), ("max_iter", 1), ("degree", 0),
                          ("rank", 0), ("polish_segments", 1), ("polish_iter", 1), ("balanced_order", 1)):
            value = getattr(self, name)
            integer(value, f"{WHERE}.{name}", low=low)
        choice(self.scheme, f"{WHERE}.scheme", SCHEMES)
        integer(self.seed, f"{WHERE}.seed", low=0)
        choice(self.hessian, f"{WHERE}.hessian", HESSIANS, note="Ipopt's hessian_approximation")
        choice(self.formulation, f"{WHERE}.formulation", FORMULATIONS)
        if not (isinstance(self.polish_margin, (int, float)) and not isinstance(self.polish_margin, bool)
                and self.polish_margin >= 0):
            raise InputError(f"{WHERE}.polish_margin", f"must be a number >= 0 (or inf), got {self.polish_margin!r}")
        check_region_margin(self.region_margin)
        fraction(self.tol, "tol", "Ipopt's KKT tolerance")
        fraction(self.fit_tolerance, "fit_tolerance", "the relative error of the fits")
        fraction(self.balanced_tolerance, "balanced_tolerance", "balanced states kept: sigma_q / sigma_1 above it")


def fraction(value, name: str, note: str) -> None:
    """A tolerance in (0, 1), or an InputError naming design.planner.`name`, the range and `note`."""
    number(value, f"{WHERE}.{name}", 0, low_open=True, high=1, high_open=True, note=note)


def check_region_margin(value) -> None:
    number(value, f"{WHERE}.region_margin", note="a length >= 0, or negative for the automatic margin: half the "
           "longest way between two collocation points")

