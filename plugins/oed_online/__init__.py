"""The online experiment's true system and estimator (section 5) as an `oed` plugin.

- simulator ``pde`` (`PDESimulator`): the PDE at theta_true on its own, finer
  grid, solved once; samples the sensors' actual paths on a global clock with
  seeded Gaussian noise of each sensor's sigma (eq. 4).
- estimator ``least_squares`` (`LeastSquaresEstimator`): nonlinear least squares
  over all data so far (eqs. 44-45) with the exact Jacobian of the sensitivities,
  never solving the PDE outside its admissible set.
- `Measurements`, the samples both speak, and `sample_information`, their
  Fisher information (the prior of the next plan), with its relation to eq. 8.

Both follow one lifecycle: construct with settings, ``setup()``, then
``make_step(...)`` once per segment of the experiment.
"""

from oed import hookimpl
from oed_online.estimator import Estimate, LeastSquaresEstimator
from oed_online.measurements import Measurements, sample_information
from oed_online.simulator import PDESimulator


@hookimpl
def oed_simulators():
    return {"pde": PDESimulator}


@hookimpl
def oed_estimators():
    return {"least_squares": LeastSquaresEstimator}


__all__ = ["Estimate", "LeastSquaresEstimator", "Measurements", "PDESimulator", "sample_information"]
