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
