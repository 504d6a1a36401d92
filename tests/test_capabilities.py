"""Capabilities are declared once, by implementing the optional method (`oed.core.capability`): a class that
overrides it is reported capable, one that does not (or withdraws it with None) is not, and the interface's
default refuses to be called."""

import numpy as np
import pytest

from oed.core.capability import NotOffered
from oed.core.criteria import Criterion
from oed.core.model import PDEModel, Solution
from oed.core.reduced import ModalModel
from oed_diffusion.model import Diffusion2D
from oed_diffusion.richardson import RichardsonSolution
from oed_diffusion.solution import DiffusionSolution
from oed_fem.model import FEMModel
from oed_fem.solution import FEMSolution


class PlainSolution(Solution):
    def evaluate(self, x, t, gradient=False):
        raise AssertionError("not called")


class BoundedSolution(PlainSolution):
    def field_bounds(self, times, points1, points2):
        return None


class AdjointSolution(PlainSolution):
    def pullback(self, x, t, g_bar, y_bar=None):
        return []


class PlainModel(PDEModel):
    """Implements no optional method; its solutions neither."""

    solution_types = (PlainSolution,)


class ThirdPartyModel(PlainModel):
    """Implements every optional method, and sets no flag."""

    solution_types = (AdjointSolution, BoundedSolution)

    def source_response(self, theta, horizon, sensors, window, given_actuators, sources):
        return None

    def fim_error(self, solution, fim):
        return None

    def modal_model(self, theta, modes):
        return None


class BothSolutions(PlainSolution):
    pullback = AdjointSolution.pullback
    field_bounds = BoundedSolution.field_bounds


def test_a_model_that_implements_the_methods_offers_them_without_a_flag():
    for flag in ("offers_source_response", "offers_error_estimate", "offers_modal_model"):
        assert getattr(ThirdPartyModel, flag) is True and getattr(PlainModel, flag) is False, flag
    # the solution-side capabilities are those of every solution type: one of two lacking either is not enough
    assert ThirdPartyModel.offers_pullback is False and ThirdPartyModel.offers_field_bounds is False
    both = type("Both", (PlainModel,), {"solution_types": (BothSolutions,)})
    assert both.offers_pullback is True and both.offers_field_bounds is True
    assert PlainModel.offers_pullback is False and PlainModel.offers_field_bounds is False
    assert type("NoTypes", (PlainModel,), {"solution_types": ()}).offers_pullback is False


def test_a_solution_offers_field_bounds_when_it_implements_them():
    assert BoundedSolution.offers_field_bounds is True and PlainSolution.offers_field_bounds is False
    assert AdjointSolution.offers_field_bounds is False


def test_a_subclass_withdraws_an_inherited_capability_with_none():
    withdrawn = type("Withdrawn", (ThirdPartyModel,), {"source_response": None, "modal_model": None})
    assert withdrawn.offers_source_response is False and withdrawn.offers_modal_model is False
    assert withdrawn.offers_error_estimate is True  # the others stay


def test_a_criterion_has_an_nlp_form_when_it_implements_nlp_objective():
    class Trace(Criterion):
        name, description = "trace", "-trace M"

        def value(self, fim):
            return -float(np.trace(fim))

        def gradient(self, fim):
            return -np.eye(len(fim))

    class SmoothTrace(Trace):
        def nlp_objective(self, fim, block, guess):
            return -sum(fim[i][i] for i in range(len(fim)))

    assert SmoothTrace.nlp_form is True and SmoothTrace().nlp_form is True
    assert Trace.nlp_form is False
    with pytest.raises(NotOffered, match="Trace does not implement nlp_objective"):
        Trace().nlp_objective([[1.0]], None, np.eye(1))


def test_a_modal_model_offers_position_gradients_only_with_both_derivatives():
    class Modes(ModalModel):
        def mode_values(self, x):
            return x

        def source_projection(self, actuator, x):
            return x

    class HalfDerivatives(Modes):
        def mode_values_and_gradients(self, x):
            return x, x

    class Derivatives(HalfDerivatives):
        def source_projection_and_gradient(self, actuator, x):
            return x, x

    assert Derivatives.offers_position_gradients is True
    assert HalfDerivatives.offers_position_gradients is False and Modes.offers_position_gradients is False


def test_the_built_in_models_offer_what_their_classes_implement():
    """The diffusion model's solutions (one grid, Richardson) both implement pullback and field_bounds; the FEM
    solution implements pullback only: the flags follow the classes' own methods."""
    for cls in (DiffusionSolution, RichardsonSolution):
        assert "pullback" in vars(cls) and "field_bounds" in vars(cls)
    assert "pullback" in vars(FEMSolution) and "field_bounds" not in vars(FEMSolution)
    assert Diffusion2D.offers_pullback and Diffusion2D.offers_field_bounds and Diffusion2D.offers_source_response
    assert Diffusion2D.offers_error_estimate and Diffusion2D.offers_modal_model
    assert FEMModel.offers_pullback and FEMModel.offers_error_estimate
    assert not FEMModel.offers_field_bounds and not FEMModel.offers_source_response and not FEMModel.offers_modal_model
