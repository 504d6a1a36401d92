"""The online experiment of section 5 as an `oed` plugin: the true system, the estimator and the strategies.

- simulator ``pde`` (`PDESimulator`): the PDE at theta_true on its own, finer
  grid, solved once; samples the sensors' actual paths on a global clock with
  seeded Gaussian noise of each sensor's sigma (eq. 4).
- estimator ``least_squares`` (`LeastSquaresEstimator`): nonlinear least squares
  over all data so far (eqs. 44-45) with the exact Jacobian of the sensitivities,
  constrained to the admissible set the model states (linear inequalities in theta).
- strategies ``interlaced`` (section 5.2), ``open_loop`` and ``oracle``
  (`oed_online.strategies`): what each decides (`oed.closedloop.strategy.Strategy`: for which theta it
  plans, when it estimates, whether and how it re-plans); the core's loop plan -> measure -> estimate ->
  re-plan (`oed.closedloop.loop.Loop`) runs them.
- `Measurements`, the samples they speak, and `sample_information`, their
  Fisher information (the prior of the next plan), with its relation to eq. 8
  (`oed_online.measurements`); the types themselves are the core's (`oed.closedloop.measurements`).

Each component follows one lifecycle: construct with settings, ``setup()``,
then ``make_step(...)`` once per segment of the experiment::

    truth = PDESimulator(Diffusion2D, theta_true=(0.15, 0.5, 0.7), sample_every=0.01, seed=1).setup()
    estimator = LeastSquaresEstimator(Diffusion2D(), theta0=(0.1, 0.6, 0.8)).setup()
    for t_start, t_end in segments:                       # e.g. (0, 0.1), (0.1, 0.2), ...
        sensors = ...                                     # planned for estimator.theta over [t_start, 1]
        estimate = estimator.make_step(truth.make_step(t_start, t_end, sensors))
        prior = sample_information(estimate.solution, estimator.data)  # past data at theta_hat

which `oed online CASE.toml` runs from a case file (`oed.closedloop.online_run`).
"""

import importlib

from oed import hookimpl
from oed.plugins import lazy


@hookimpl
def oed_simulators():
    return {"pde": lazy("oed_online.simulator:PDESimulator",
                        "The true system: the PDE at theta_true on a finer grid, sampled with seeded noise")}


@hookimpl
def oed_estimators():
    return {"least_squares": lazy("oed_online.estimator:LeastSquaresEstimator",
                                  "Nonlinear least squares (eqs. 44-45) with the exact Jacobian of the sensitivities")}


@hookimpl
def oed_strategies():
    return {"interlaced": lazy("oed_online.strategies:Interlaced",
                               "Section 5.2: re-estimate and re-plan the rest of the horizon at every re-plan time"),
            "open_loop": lazy("oed_online.strategies:OpenLoop",
                              "Baseline: the plan for theta^0 followed to the end, estimated at the end"),
            "oracle": lazy("oed_online.strategies:Oracle",
                           "Bound: the plan for the true theta followed to the end, estimated at the end")}


def __getattr__(name):  # the package's classes, imported on first use (discovery stays light)
    modules = {"Estimate": "estimator", "LeastSquaresEstimator": "estimator", "Measurements": "measurements",
               "sample_information": "measurements", "PDESimulator": "simulator", "Interlaced": "strategies",
               "OpenLoop": "strategies", "Oracle": "strategies"}
    if name in modules:
        return getattr(importlib.import_module(f"oed_online.{modules[name]}"), name)
    raise AttributeError(f"module 'oed_online' has no attribute {name!r}")


__all__ = ["Estimate", "Interlaced", "LeastSquaresEstimator", "Measurements", "OpenLoop", "Oracle", "PDESimulator",
           "sample_information"]
