"""Every hook an `oed` plugin can implement, in one place.

A plugin is a module (or object) listed under the entry-point group ``oed``
in its package metadata, e.g. in pyproject.toml::

    [project.entry-points.oed]
    mymodel = "my_package.oed_plugin"

and implementing any of the hooks below with ``@oed.hookimpl``. Our own
diffusion model, criteria, vehicles and transcriptions use exactly these hooks.
Each hook returns a dict mapping a public name (used in case files) to a
factory; names must be unique across all installed plugins.
"""

import pluggy

hookspec = pluggy.HookspecMarker("oed")


# -- the model ------------------------------------------------------------

@hookspec
def oed_models():
    """Return {name: factory}; ``factory(**options)`` builds an `oed.model.PDEModel`.

    ``options`` are the keys of a case file's ``[model]`` table other than
    ``name`` and ``theta``. The factory raises `oed.errors.InputError` for a
    bad option, naming it.
    """


# -- the design criterion -------------------------------------------------

@hookspec
def oed_criteria():
    """Return {name: factory}; ``factory()`` builds an `oed.criteria.Criterion`.

    The criterion is posed for minimization and provides value and gradient.
    """


# -- the vehicles ---------------------------------------------------------

@hookspec
def oed_vehicles():
    """Return {name: factory}; ``factory(**options)`` builds an `oed.vehicles.VehicleDynamics`.

    ``options`` are the keys of a case file's ``[design.vehicle]`` table other
    than ``name`` (e.g. bounds on the controls).
    """


# -- the optimizers -------------------------------------------------------

@hookspec
def oed_transcriptions():
    """Return {name: factory}; ``factory(**options)`` builds a trajectory optimizer.

    ``options`` are the case file's ``[design.transcription]`` table, plus
    ``progress`` (bool: messages on stderr while it works) when the factory
    accepts it. The optimizer has ``optimize(problem, on_start=None) -> Design``
    (see `oed.design`); if it accepts ``on_start``, it calls
    ``on_start(design, report)`` after each start, so that an interrupted run
    keeps what it finished. Both extras are optional for a plugin.
    """


@hookspec
def oed_solvers():
    """Return {name: factory}; ``factory(model, options=dict, tee=bool)`` prepares a Pyomo model.

    The prepared object's ``solve()`` starts from the model's current variable
    values, loads the solution into the model, and returns an object with
    ``status`` (the solver's own word), ``optimal`` (True only for a proven
    local optimum, never for "acceptable"), ``iterations``, ``objective`` and
    ``timings``. It may be called again after the values (not the structure)
    of the model changed, e.g. for a multi-start.
    """


# -- the online experiment (section 5.2): the true system and the estimator ----

@hookspec
def oed_simulators():
    """Return {name: factory}; ``factory(model_factory, theta_true, horizon=, actuators=, **options)``
    builds the true system of an online experiment.

    ``model_factory(**grid)`` builds the case's model (its [model] options
    bound) on the simulator's own grid; ``horizon`` and ``actuators`` are the
    case's; ``options`` are the keys of the case's simulator table other than
    ``name`` (e.g. ``sample_every``, ``seed``, ``grid``). ``setup()`` prepares
    the truth (e.g. one PDE solve). ``make_step(t_start, t_end, sensors)``
    returns the measurements (``oed_online.Measurements``: times, sensor index,
    positions, values, sigma) each `oed.fleet.Sensor` of the list takes along
    its path on (t_start, t_end], with zero-mean Gaussian noise of its sigma;
    a step starts where the last one ended, and steps never repeat or skip a
    sample. The noise is reproducible from the options (a seed). Bad options
    raise `oed.errors.InputError` naming them.
    """


@hookspec
def oed_estimators():
    """Return {name: factory}; ``factory(model, theta0=, horizon=, actuators=, **options)`` builds an estimator.

    ``model`` is the design's `oed.model.PDEModel` (the planner's grid),
    ``theta0`` the first estimate. ``setup()``, then ``make_step(measurements)``
    adds the new measurements to all data so far and re-estimates theta from
    the last estimate, returning an ``oed_online.Estimate``: theta_hat, its
    covariance, success, status and message, residual norm, iterations,
    evaluations and solves, seconds, and the model's `Solution` at theta_hat
    (for the next plan, without another solve). It never solves the model
    where ``model.check_admissible`` refuses theta. A failed fit is returned
    with success False and the previous estimate kept, never silently.
    """
