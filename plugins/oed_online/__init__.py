"""The online experiment's true system (section 5) as an `oed` plugin.

- simulator ``pde`` (`PDESimulator`): the PDE at theta_true on its own, finer
  grid, solved once; samples the sensors' actual paths on a global clock with
  seeded Gaussian noise of each sensor's sigma (eq. 4).
- `Measurements`, the samples of an experiment, and `sample_information`, their
  Fisher information (the prior of the next plan), with its relation to eq. 8.

It follows one lifecycle: construct with settings, ``setup()``, then
``make_step(...)`` once per segment of the experiment.
"""

from oed import hookimpl
from oed_online.measurements import Measurements, sample_information
from oed_online.simulator import PDESimulator


@hookimpl
def oed_simulators():
    return {"pde": PDESimulator}


__all__ = ["Measurements", "PDESimulator", "sample_information"]
