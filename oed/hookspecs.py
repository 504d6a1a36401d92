"""Every hook an `oed` plugin can implement, in one place.

A plugin is a module (or object) listed under the entry-point group ``oed``
in its package metadata, e.g. in pyproject.toml::

    [project.entry-points.oed]
    mymodel = "my_package.oed_plugin"

and implementing any of the hooks below with ``@oed.hookimpl``. Our own
diffusion model, criteria, vehicles and planners use exactly these hooks.
Each hook returns a dict mapping a public name (used in case files) to a
factory; names must be unique across all installed plugins of a kind.

A factory may be given lazily as ``oed.plugins.lazy("package.module:Name",
"one-line summary")``: discovery then imports nothing, and the module (with
its heavy dependencies, e.g. Pyomo) is imported only when a case uses it. A
missing package is reported in one line naming it.
"""

import pluggy

hookspec = pluggy.HookspecMarker("oed")


# -- the model ------------------------------------------------------------

@hookspec
def oed_models():
    """Return {name: factory}; ``factory(**options)`` builds an `oed.core.model.PDEModel`.

    ``options`` are the keys of a case file's ``[model]`` and ``[grid]`` tables
    other than ``name`` and ``theta``. The factory raises `oed.errors.InputError`
    for a bad option, naming it. The model builds its own actuator inputs
    (`PDEModel.actuator`) from ``[[actuators]]`` entries.
    """


# -- the design criterion -------------------------------------------------

@hookspec
def oed_criteria():
    """Return {name: factory}; ``factory()`` builds an `oed.core.criteria.Criterion`.

    The criterion is posed for minimization and provides value and gradient
    dPsi/dM; a smooth NLP form (`nlp_objective`) makes it usable by the Pyomo.dae
    planner too.
    """


# -- the vehicles ---------------------------------------------------------

@hookspec
def oed_vehicles():
    """Return {name: factory}; ``factory(**options)`` builds an `oed.core.vehicles.VehicleDynamics`.

    ``options`` are the keys of a case file's vehicle table (``[design.vehicle]``,
    ``[design.actuators.vehicle]``) other than ``name`` (e.g. bounds on the controls).
    """


# -- the planners ---------------------------------------------------------

@hookspec
def oed_planners():
    """Return {name: factory}; ``factory(registry, **options)`` builds an `oed.design.planner.Planner`.

    ``registry`` is the `oed.plugins.Registry` in use (for a planner that needs
    other plugins, e.g. an NLP solver); ``options`` are the case file's
    ``[design.planner]`` table (formerly ``[design.transcription]``) other than
    ``name``. The planner follows the lifecycle of `oed.design.planner.Planner`:
    ``setup(problem)`` once, then ``make_step(theta, window, start_state,
    prior_fim, warm)`` per plan, each returning a frozen `oed.design.planner.Plan`
    with the solver's status and the criterion re-checked at high fidelity.
    """


@hookspec
def oed_solvers():
    """Return {name: factory}; ``factory(model, parameters=(), options=dict, tee=bool, cache_key=None)`` prepares
    a Pyomo model.

    ``parameters`` are Pyomo variables with lb = ub that change between solves
    (the NLP is built once; their values are read at each solve). ``cache_key``
    (a JSON-able description of what the NLP's structure depends on, or None)
    lets the solver reuse an NLP of that structure it built before; the prepared
    object says how it came in ``cache`` ("built", "memory", "disk", "off", or
    "none" for a solver that keeps nothing) and the seconds it took in
    ``timings``. The prepared
    object's ``solve(parameter_values=None, warm=None)`` starts from the model's
    current variable values (and ``warm``, the multipliers a previous solve
    returned as ``result.warm``), loads the solution into the model, and returns
    an object with ``status`` (the solver's own word), ``optimal`` (True only
    for a proven local optimum, never for "acceptable"), ``iterations``,
    ``objective``, ``timings`` and ``warm``. A factory may have
    ``unavailable_reason() -> str | None`` saying why it cannot run here.
    """


# -- the online experiment (section 5.2): the true system, the estimator, the strategy ----

@hookspec
def oed_simulators():
    """Return {name: factory}; ``factory(model_factory, theta_true, horizon=, actuators=, **options)``
    builds the true system of an online experiment.

    ``model_factory(**grid)`` builds the case's model (its [model] options
    bound) on the simulator's own grid; ``horizon`` and ``actuators`` are the
    case's; ``options`` are the keys of the case's simulator table other than
    ``name`` (e.g. ``sample_every``, ``seed``, ``grid``). ``setup()`` prepares
    the truth (e.g. one PDE solve). ``make_step(t_start, t_end, sensors)``
    returns the measurements (`oed.closedloop.measurements.Measurements`: times, sensor index,
    positions, values, sigma) each `oed.core.fleet.Sensor` of the list takes along
    its path on (t_start, t_end], with zero-mean Gaussian noise of its sigma;
    a step starts where the last one ended, and steps never repeat or skip a
    sample. The noise is reproducible from the options (a seed), and
    ``resume_at(t)`` continues a run at t (the interface: `oed.closedloop.simulator.Simulator`).
    Bad options raise `oed.errors.InputError` naming them.
    """


@hookspec
def oed_estimators():
    """Return {name: factory}; ``factory(model, theta0=, horizon=, actuators=, **options)`` builds an estimator.

    ``model`` is the design's `oed.core.model.PDEModel` (the planner's grid),
    ``theta0`` the first estimate. ``setup()``, then ``make_step(measurements)``
    adds the new measurements to all data so far and re-estimates theta from
    the last estimate, returning an `oed.closedloop.estimator.Estimate`: theta_hat, its
    covariance, success, status and message, residual norm, iterations,
    evaluations and solves, seconds, and the model's `Solution` at theta_hat
    (for the next plan, without another solve). It never solves the model
    where ``model.check_admissible`` refuses theta. A failed fit is returned
    with success False and the previous estimate kept, never silently.
    ``restore(data, estimate)`` continues from a checkpoint (the interface:
    `oed.closedloop.estimator.Estimator`).
    """


@hookspec
def oed_strategies():
    """Return {name: factory}; ``factory(**options)`` builds an `oed.closedloop.strategy.Strategy`: what an online
    experiment decides.

    A strategy decides, segment by segment, when to estimate and whether to
    re-plan, for which theta, and by which basin rule (interlaced: re-plan for
    each new estimate; open loop: plan once for theta^0; oracle: plan once for
    the true theta). The core's loop, `oed.closedloop.loop.Loop`, runs it: the
    stages, the plans, the checkpoint and the result are the loop's. A failed
    estimate or re-plan keeps the previous one and says so in the segment,
    never silently.
    """
