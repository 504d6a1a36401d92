"""The design-criterion interface: a scalar Psi(M) to be minimized.

Every criterion is posed for minimization, so "better design" always means
"smaller Psi". Implementations (D, A, E, Turing) live in plugins.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from oed.core.capability import not_offered, offered


class ConvexForm(ABC):
    """A criterion posed as a convex program in a FIM X that is affine in design weights (Kiefer's
    approximate design), for convex relaxations such as the static_convex planner's.

    The program's optimum is the criterion's: a form of Psi = -log det X maximizes log det X. A criterion
    offers one by setting `Criterion.convex`; a planner that needs one refuses a criterion without it.
    """

    @abstractmethod
    def program(self, x, cp) -> tuple[Any, list]:
        """(cvxpy objective, extra constraints) of the symmetric affine cvxpy expression `x` (module `cp`)."""

    @abstractmethod
    def equivalence_matrix(self, x: np.ndarray, constraints: list) -> np.ndarray | None:
        """G of the equivalence theorem at the solved X: trace(G M_k) is the derivative of the program's
        objective along a candidate's FIM M_k (X^-1 for log det). `constraints` are those `program` returned,
        solved (their duals set). None if the solver gave no such matrix."""

    @abstractmethod
    def efficiency(self, psi_bound: float, psi: float, m: int) -> float:
        """The efficiency in (0, 1] of a design of criterion value psi against the bound psi_bound (the
        relaxation's), in the criterion's own scale (e.g. (det M / det M_bound)^(1/m) for D)."""


class Criterion(ABC):
    """Psi(M) and dPsi/dM for a symmetric positive definite FIM M.

    The gradient G is the symmetric matrix with dPsi = trace(G dM) for every
    symmetric perturbation dM. `convex` is the criterion's `ConvexForm`, None if it has none (Psi not
    convex in M, or not expressible).
    """

    name: str
    description: str
    convex: ConvexForm | None = None
    #: the criterion implements `nlp_objective` (and, if it declares auxiliary variables, `nlp_initialize`): the
    #: Pyomo.dae planners need it
    nlp_form = offered("nlp_objective")
    #: declared by criteria convex in M on the positive definite matrices whose `gradient` is a (sub)gradient
    #: there: Psi(M') >= Psi(M) + trace(G(M) (M' - M)) for every positive definite M'. Certificates of sensor
    #: designs (`oed.certify`) need exactly that inequality, and refuse a criterion that does not declare it.
    convex_in_fim: bool = False

    @abstractmethod
    def value(self, fim: np.ndarray) -> float: ...

    @abstractmethod
    def gradient(self, fim: np.ndarray) -> np.ndarray: ...

    def __call__(self, fim: np.ndarray) -> float:
        return self.value(fim)

    def values(self, fims: np.ndarray) -> np.ndarray:
        """Psi of a stack of FIMs (K, m, m), inf where it is not defined (a singular M, say). Criteria may
        override it with a vectorized form; this one asks `value` for each."""
        out = np.empty(len(fims))
        for k, fim in enumerate(fims):
            try:
                value = float(self.value(fim))
            except np.linalg.LinAlgError:
                value = np.inf
            out[k] = value if np.isfinite(value) else np.inf
        return out

    def nlp_objective(self, fim, block, guess: np.ndarray):
        """A smooth Pyomo expression of Psi for an NLP transcription.

        `fim` is an m x m nested list of Pyomo expressions, `block` a Pyomo
        Block on which auxiliary variables and constraints may be declared, and
        `guess` a numeric FIM to initialize them. Optional (`nlp_form`): criteria without one cannot
        be used as an NLP objective.
        """
        raise not_offered(self, "nlp_objective")

    def nlp_initialize(self, block, guess: np.ndarray) -> None:
        """Re-initialize the auxiliary variables of `nlp_objective` for a new guess."""
