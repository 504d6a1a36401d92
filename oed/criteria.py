"""The design-criterion interface: a scalar Psi(M) to be minimized.

Every criterion is posed for minimization, so "better design" always means
"smaller Psi". Implementations (D, A, E, Turing) live in plugins.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np


class Criterion(ABC):
    """Psi(M) and dPsi/dM for a symmetric positive definite FIM M.

    The gradient G is the symmetric matrix with dPsi = trace(G dM) for every
    symmetric perturbation dM.
    """

    name: str
    description: str
    #: declared by criteria that implement `nlp_objective` and `nlp_initialize` (the Pyomo.dae planners need them)
    nlp_form: bool = False

    @abstractmethod
    def value(self, fim: np.ndarray) -> float: ...

    @abstractmethod
    def gradient(self, fim: np.ndarray) -> np.ndarray: ...

    def __call__(self, fim: np.ndarray) -> float:
        return self.value(fim)

    def nlp_objective(self, fim, block, guess: np.ndarray):
        """A smooth Pyomo expression of Psi for an NLP transcription.

        `fim` is an m x m nested list of Pyomo expressions, `block` a Pyomo
        Block on which auxiliary variables and constraints may be declared, and
        `guess` a numeric FIM to initialize them. Criteria without one cannot
        be used as an NLP objective.
        """
        raise NotImplementedError(f"criterion '{self.name}' has no smooth NLP formulation")

    def nlp_initialize(self, block, guess: np.ndarray) -> None:
        """Re-initialize the auxiliary variables of `nlp_objective` for a new guess."""


def is_positive_definite(fim: np.ndarray) -> bool:
    try:
        np.linalg.cholesky(fim)
        return True
    except np.linalg.LinAlgError:
        return False
