"""Solve Pyomo NLPs (including discretized pyomo.dae models) with Ipopt.

(Over 400 lines: one class, `CasadiIpopt`, whose build, warm-start variant and solve share its state, and this
description of the route. What it reads of the Pyomo model is `oed_pyomo.nlmodel`; the reuse of built NLPs,
`oed_pyomo.nlcache`.)

Main route (``solver='casadi-ipopt'``)::

    Pyomo NL writer  ->  casadi.NlpBuilder().import_nl()  ->  casadi.nlpsol('ipopt')

Why: there is no pip-installable Ipopt *executable* (the AMPL ``ipopt``
binary Pyomo's ``SolverFactory('ipopt')`` needs), but the CasADi wheel ships
Ipopt with MUMPS.  Going through the NL file reuses Pyomo's own, well tested
expression compiler; CasADi rebuilds the expressions, and ``expand=True``
turns its MX graph into SX, which makes function and derivative evaluation
much faster.

Column/row order is the NL writer's: ``NLWriterInfo.variables`` is the list
of Pyomo variables in NL column order, so ``x_opt[i]`` belongs to
``info.variables[i]``.  Fixed variables are not written (they keep their
value).  Linear presolve is *off* by default so that every free Pyomo
variable is a column and its initial value reaches Ipopt unchanged (the
presolve averages initial values of merged variables); when it is enabled
through ``writer_config``, the eliminated variables are recomputed from
``info.eliminated_vars``.  ``scaling_factor`` suffixes are honoured and
undone with ``info.scaling``.

Limits of CasADi's NL importer: no if-then-else (``Expr_if``), no
``atanh``/``asinh``/``acosh``, no external functions, no suffix (``S``)
segments and only one objective.  Export suffixes are therefore hidden
from the writer (``scaling_factor`` and ``dual`` are still used).

Parameters (``CasadiIpopt(model, parameters=[...])``): quantities that change
between solves are ordinary Pyomo ``Var``s declared with lb = ub (not
``fix()``ed: fixed variables are not written, their values would be baked into
the NL file as constants).  After ``import_nl`` their columns are moved from
``x`` into the parameter vector ``p`` of ``nlpsol``, so the derivatives are
built once over the decision columns only, and a new parameter value is a
new numeric input, not a new NLP.  A parameter counts by its value; its bounds
are not read.  With ``linear_presolve`` the parameters' bounds are lifted
while the file is written (the presolve would otherwise substitute every lb =
ub variable by a constant); a parameter the presolve still eliminates, through
a linear equality with one other variable, is an error; and decision
variables with lb = ub at the build are presolved into constants, so their
bounds are frozen (keep the presolve off, the default, to pin columns later).

The bounds of the decision columns are re-read from the model at every solve
(a fixed column counts as lb = ub = its value), so a caller may pin or free a
column between solves; constraint bounds and the values of fixed variables
are frozen in the NL file.  ``result.warm`` carries Ipopt's multipliers;
``solve(warm=result.warm)`` passes them back with ``warm_start_init_point``
(a second Ipopt function, built at the first warm solve from the first one's
derivative functions, so its build costs a fraction of the first).
"""

from __future__ import annotations

import math
import os
import tempfile
import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from oed.errors import InputError
from oed.plugins import NoOptions
from oed_pyomo.nlcache import NLPCache, has_scaling
from oed_pyomo.nlmodel import (Parameters, as_column, bounds_lifted, check_dae_discretized, hidden_export_suffixes,
                               load_eliminated, objective_value, pyo, require, single_active_objective)

require("pyomo", "casadi")  # before any work: the registry names a missing package as this solver's

__all__ = [
    'SolveResult',
    'WarmStart',
    'CasadiIpopt',
    'solve_casadi_ipopt',
    'available_solvers',
    'solve',
]


@dataclass
class WarmStart:
    """Multipliers of a finished solve, to start the next one from (Ipopt's ``warm_start_init_point``).

    In the solver's own space: NL order and NL scaling, ``lam_x`` for the
    decision columns (CasADi's sign: negative where a lower bound is active,
    positive at an upper one), ``lam_g`` for the constraint rows. They fit only
    the `CasadiIpopt` that returned them.
    """

    lam_x: np.ndarray
    lam_g: np.ndarray


@dataclass
class SolveResult:
    """Outcome of one NLP solve.

    ``status`` is Ipopt's return status name (e.g. ``'Solve_Succeeded'``);
    ``optimal`` is True only for ``'Solve_Succeeded'``.  ``objective`` is in
    the sense of the Pyomo objective (a maximum stays a maximum).
    ``n_variables``/``n_constraints`` count what Ipopt saw (decision columns
    and rows; parameters are not variables).  ``timings`` holds seconds for
    ``'nl_write'``, ``'casadi_build'`` and ``'ipopt'`` (every solver), and for
    the CasADi route also ``'parameter_update'`` (parameter values read,
    checked and, when passed, stored in the model), ``'model_io'`` (start
    point and bounds read from the model, solution loaded back) and, once the
    warm-start variant exists, ``'warm_build'``.  ``warm`` holds the final
    multipliers for ``solve(warm=...)`` (None when there was no Ipopt run);
    ``n_parameters`` counts the parameters given.
    """

    solver: str
    status: str
    optimal: bool
    iterations: int
    objective: float
    n_variables: int
    n_constraints: int
    timings: dict = field(default_factory=dict)
    warm: WarmStart | None = None
    n_parameters: int = 0

def _ipopt_opts(options, tee):
    opts = {} if tee else {'print_level': 0, 'sb': 'yes'}
    for key, val in (options or {}).items():
        opts[key[6:] if key.startswith('ipopt.') else key] = val
    return opts


# Ipopt's warm start: take the multipliers as given, push the start only slightly
# into the interior and begin with a small barrier parameter.  Measured on
# benchmarks/bench_parametric_nlp.py (9 re-plans): Ipopt's own warm-start
# values (mu_init 0.1, pushes 1e-3) took 14-22 iterations, more than the cold
# start's 9-21; these take 6-9 (mu_init 1e-5: 7-10, 1e-7: 4-8).  The caller's
# `options` override them.
WARM_START_OPTIONS = {'warm_start_init_point': 'yes', 'warm_start_bound_push': 1e-6,
                      'warm_start_bound_frac': 1e-6, 'warm_start_mult_bound_push': 1e-6, 'mu_init': 1e-6}


class CasadiIpopt:
    """An NLP built once from a Pyomo model, solvable from many starting points and parameter values.

    The NL file is written and imported, and the Ipopt function (expanded to
    SX) is built, at construction; `solve()` starts from the model's current
    variable values, so a multi-start pays for the build once. The model's
    structure must not change in between (values and the bounds of decision
    variables may).

    ``parameters``: Pyomo Var components (expanded) or VarData, declared with
    lb = ub and not fixed, that become the parameter vector p of the NLP
    (module docstring). ``solve(parameter_values)`` then solves for new values
    without a rebuild. Attributes: ``parameters`` (the VarData in order),
    ``decision_variables`` (the Ipopt columns, NL order),
    ``unused_parameters`` (parameters that appear in no active constraint or
    objective: their values are stored in the model but change nothing).
    """

    Options = NoOptions  # a solver has no case-file table: its planner hands it Ipopt's options

    def __init__(self, model, *, parameters=(), options=None, tee=False, writer_config=None, cache_key=None):
        self.model = model
        self.objective = single_active_objective(model)
        check_dae_discretized(model)
        self.tee = tee
        self._params = Parameters(parameters, model)
        self.parameters = self._params.vars
        self.unused_parameters = []
        self.decision_variables = []
        wcfg = {'linear_presolve': False, **(writer_config or {})}
        wcfg['symbolic_solver_labels'] = False  # NL comments break the importer
        self.timings = {}
        self.infeasible = False
        self.info = None
        self.solver = self._warm_solver = self._built = None
        self._ipopt_options = _ipopt_opts(options, tee)
        self._nlpsol_options = {
            'print_time': bool(tee),
            'error_on_fail': False,  # report failures through the status instead
            'show_eval_warnings': bool(tee),  # a NaN in a trial point is Ipopt's to handle; its status says the rest
            # lam_p (d Lagrangian / dp) is never used, and its derivative function costs build time.
            'calc_lam_p': False,
            'no_nlp_grad': True,
        }
        # The cache holds NLPs written without presolve or scaling: their NL columns are the model's free variables
        cacheable = cache_key is not None and not wcfg['linear_presolve'] and not has_scaling(model)
        self.cache_key = NLPCache.key(self, cache_key, wcfg) if cacheable else None
        self.cache = 'off' if self.cache_key is None else 'built'
        if self.cache_key is not None and NLPCache.reuse(self):
            return
        lifted = self.parameters if wcfg['linear_presolve'] else ()
        with tempfile.TemporaryDirectory(prefix='oed_nl_') as tmp:
            nl_path = os.path.join(tmp, 'model.nl')
            t0 = time.perf_counter()
            # deferred: only a solve needs Pyomo's NL writer (its import counts in nl_write)
            from pyomo.common.errors import InfeasibleConstraintException
            from pyomo.repn.plugins.nl_writer import NLWriter

            try:
                with hidden_export_suffixes(model), bounds_lifted(lifted), \
                        open(nl_path, 'w', newline='\n', encoding='utf-8') as f:
                    self.info = NLWriter().write(model, f, **wcfg)
            except InfeasibleConstraintException:
                # Presolve / trivial-constraint check proved infeasibility.
                self.infeasible = True
                self.timings.update(nl_write=time.perf_counter() - t0, casadi_build=0.0)
                return
            self.timings['nl_write'] = time.perf_counter() - t0
            info = self.info
            if info.external_function_libraries:
                raise RuntimeError("ExternalFunctions are not supported by casadi import_nl")
            param_cols, decision_cols = self._split_columns(info)
            self.decision_variables = [info.variables[i] for i in decision_cols]
            self._n_rows = len(info.constraints)
            if not decision_cols:  # everything fixed, presolved away, or a parameter
                self.timings['casadi_build'] = 0.0
                return
            scale = np.asarray(info.scaling.variables, dtype=float) if info.scaling else np.ones(len(info.variables))
            self._decision_scale, self._parameter_scale = scale[decision_cols], scale[param_cols]
            t0 = time.perf_counter()
            self._build(nl_path, param_cols, decision_cols)
            self.timings['casadi_build'] = time.perf_counter() - t0
            if self.cache_key is not None:
                NLPCache.store(self, nl_path, param_cols, decision_cols)

    def _build(self, nl_path, param_cols, decision_cols, check_rows=True):
        """CasADi's Ipopt function from the NL file: decision columns x, parameter columns p (expanded to SX)."""
        import casadi as ca  # deferred (all CasADi imports here): only a solve needs it

        nlp = ca.NlpBuilder()
        try:
            nlp.import_nl(nl_path, {})
        except RuntimeError as err:
            raise RuntimeError(
                "casadi import_nl cannot read this model (unsupported: Expr_if, "
                f"atanh/asinh/acosh, logical constraints ...): {err}"
            ) from err
        if any(nlp.discrete):
            warnings.warn("Ipopt ignores integrality: discrete variables are relaxed")
        # Every column is a scalar symbolic primitive, so any subset stacks into a valid nlpsol input.
        columns = nlp.x  # (each access of nlp.x converts the whole list)
        x = ca.vertcat(*[columns[i] for i in decision_cols])
        p = ca.vertcat(*[columns[i] for i in param_cols]) if param_cols else ca.MX(0, 1)
        g = ca.vertcat(*nlp.g) if nlp.g else ca.MX(0, 1)
        if check_rows and param_cols and g.numel():
            self._check_rows_see_decisions(g, x)
        self._g_bounds = dict(lbg=np.asarray(nlp.g_lb, dtype=float), ubg=np.asarray(nlp.g_ub, dtype=float))
        self.solver = ca.nlpsol('solver', 'ipopt', {'x': x, 'p': p, 'f': nlp.f, 'g': g}, {
            **self._nlpsol_options, 'expand': True, 'ipopt': self._ipopt_options})

    def _split_columns(self, info):
        """NL columns of the parameters (in their order) and of the decision variables (NL order)."""
        column = {id(v): i for i, v in enumerate(info.variables)}
        eliminated = {id(v) for v, _ in info.eliminated_vars}
        param_cols, used = [], []
        for v in self.parameters:
            i = column.get(id(v))
            if i is not None:
                param_cols.append(i)
                used.append(True)
                continue
            if id(v) in eliminated:
                raise InputError('parameters', f"'{v.name}' was eliminated by the NL writer's linear presolve (it sits "
                                 "in a linear equality with one other variable); pass writer_config="
                                 "{'linear_presolve': False}")
            self.unused_parameters.append(v)
            used.append(False)
        self._parameter_used = np.array(used, dtype=bool)
        is_param = np.zeros(len(info.variables), dtype=bool)
        is_param[param_cols] = True
        return param_cols, np.flatnonzero(~is_param).tolist()

    def _check_rows_see_decisions(self, g, x):
        import casadi as ca  # deferred: only a solve needs CasADi

        # A row of parameters only has an empty Jacobian row: Ipopt cannot satisfy it, nor say why.
        blind = [i for i, seen in enumerate(ca.which_depends(g, x, 1, True)) if not seen]
        if blind:
            names = ', '.join(f"'{self.info.constraints[i].name}'" for i in blind[:5])
            more = f" and {len(blind) - 5} more" if len(blind) > 5 else ""
            raise InputError('parameters', f"constraint {names}{more} depends on parameters only (no decision "
                             "variable): deactivate it, or make one of its variables a decision variable")

    @property
    def n_parameters(self) -> int:
        return len(self._params)

    def _warm_variant(self):
        """The same NLP with Ipopt's warm start, built from the first solver's (expanded) functions."""
        if self._warm_solver is None and self._built is not None:
            self._warm_solver = self._built.warm_solver
        if self._warm_solver is None:
            import casadi as ca  # deferred: only a solve needs CasADi

            t0 = time.perf_counter()
            base = self.solver
            self._warm_solver = ca.nlpsol('solver_warm', 'ipopt', base.oracle(), {
                **self._nlpsol_options,
                'grad_f': base.get_function('nlp_grad_f'),
                'jac_g': base.get_function('nlp_jac_g'),
                'hess_lag': base.get_function('nlp_hess_l'),
                'ipopt': {**WARM_START_OPTIONS, **self._ipopt_options, 'warm_start_init_point': 'yes'},
            })
            self.timings['warm_build'] = time.perf_counter() - t0
            if self._built is not None:
                self._built.warm_solver = self._warm_solver
        return self._warm_solver

    def _bounds_and_start(self):
        """lbx, ubx, x0 of the decision columns from the model, in NL scaling (fixed: lb = ub = value)."""
        vs, s = self.decision_variables, self._decision_scale
        values = np.array([v.value for v in vs], dtype=float)  # None -> nan
        bounds = np.array([(v.value, v.value) if v.fixed else v.bounds for v in vs], dtype=float).reshape(-1, 2)
        lb = np.where(np.isnan(bounds[:, 0]), -np.inf, bounds[:, 0]) * s
        ub = np.where(np.isnan(bounds[:, 1]), np.inf, bounds[:, 1]) * s
        flip = s < 0  # a negative scaling factor swaps the bounds, as in the NL writer
        lb[flip], ub[flip] = ub[flip], lb[flip].copy()
        return lb, ub, np.where(np.isnan(values), 0.0, values) * s

    def _warm_arrays(self, warm):
        lam_x = warm['lam_x'] if isinstance(warm, Mapping) else getattr(warm, 'lam_x', None)
        lam_g = warm['lam_g'] if isinstance(warm, Mapping) else getattr(warm, 'lam_g', None)
        if lam_x is None or lam_g is None:
            raise InputError('warm', f"needs lam_x and lam_g (e.g. a previous result.warm), got {type(warm).__name__}")
        return (as_column(lam_x, len(self.decision_variables), 'warm.lam_x'),
                as_column(lam_g, len(self._g_bounds['lbg']), 'warm.lam_g'))

    def solve(self, parameter_values=None, warm=None) -> SolveResult:
        """Solve from the model's current values; load the solution into the model.

        ``parameter_values``: None (the parameters' values in the model), a
        mapping VarData -> value (a ``pyomo.common.collections.ComponentMap``:
        VarData are not hashable; it overrides those, the rest keep the
        model's), or one value per parameter in the order given. Values passed are stored
        in the model as value = lb = ub. ``warm``: a previous ``result.warm``
        (or a mapping with ``lam_x``, ``lam_g``) for an Ipopt warm start.
        """
        info, obj = self.info, self.objective
        t0 = time.perf_counter()
        pvals = self._params.values(parameter_values)
        timings = {**self.timings, 'parameter_update': time.perf_counter() - t0}
        n_par = len(self._params)
        if self.infeasible:
            return SolveResult('casadi-ipopt', 'Infeasible_Problem_Detected', False, 0, math.nan, 0, 0,
                               {**timings, 'ipopt': 0.0}, n_parameters=n_par)
        if self.solver is None:
            load_eliminated(info)
            return SolveResult('casadi-ipopt', 'Solve_Succeeded', True, 0, objective_value(obj, math.nan), 0,
                               self._n_rows, {**timings, 'ipopt': 0.0}, n_parameters=n_par)
        solver, args = self.solver, {}
        if warm is not None:
            lam_x, lam_g = self._warm_arrays(warm)
            solver, args = self._warm_variant(), {'lam_x0': lam_x, 'lam_g0': lam_g}
            timings['warm_build'] = self.timings.get('warm_build', 0.0)
        t0 = time.perf_counter()
        lbx, ubx, x0 = self._bounds_and_start()
        io = time.perf_counter() - t0
        p = pvals[self._parameter_used] * self._parameter_scale
        t0 = time.perf_counter()
        sol = solver(x0=x0, lbx=lbx, ubx=ubx, p=p, **self._g_bounds, **args)
        timings['ipopt'] = time.perf_counter() - t0
        stats = solver.stats()

        t0 = time.perf_counter()
        xs = sol['x'].full().ravel() / self._decision_scale
        for var, val in zip(self.decision_variables, xs.tolist()):
            var.set_value(val, skip_validation=True)
        load_eliminated(info)
        timings['model_io'] = io + time.perf_counter() - t0

        # CasADi minimizes sign*f; undo the sign and any objective scaling for
        # the fallback used when Pyomo cannot evaluate the objective.
        sign = -1.0 if obj.sense == pyo.maximize else 1.0
        oscale = info.scaling.objectives[0] if info is not None and info.scaling else 1.0
        status = stats.get('return_status', 'Unknown')
        return SolveResult(
            solver='casadi-ipopt',
            status=status,
            optimal=status == 'Solve_Succeeded',
            iterations=int(stats.get('iter_count', -1)),
            objective=objective_value(obj, sign * float(sol['f']) / oscale),
            n_variables=len(self.decision_variables),
            n_constraints=self._n_rows,
            timings=timings,
            warm=WarmStart(sol['lam_x'].full().ravel(), sol['lam_g'].full().ravel()),
            n_parameters=n_par,
        )


def solve_casadi_ipopt(model, *, options=None, tee=False, writer_config=None):
    """Solve ``model`` with CasADi's Ipopt and load the primal solution.

    ``options`` are Ipopt options (``{'max_iter': 500, 'tol': 1e-8}``; an
    ``'ipopt.'`` prefix is accepted).  ``tee=False`` silences Ipopt and
    CasADi.  ``writer_config`` overrides NL writer options, e.g.
    ``{'linear_presolve': True}``.  The final iterate is loaded into the
    model even when Ipopt did not converge (useful for diagnosis / warm
    starts); check ``result.optimal``.
    """
    return CasadiIpopt(model, options=options, tee=tee, writer_config=writer_config).solve()


def available_solvers():
    """Which backends can run here: {'casadi-ipopt': bool}."""
    try:
        import casadi  # deferred: only this question needs CasADi

        has_casadi = casadi.has_nlpsol('ipopt')
    except ImportError:
        has_casadi = False
    return {'casadi-ipopt': bool(has_casadi)}


_SOLVERS = {'casadi-ipopt': solve_casadi_ipopt}


def solve(model, solver='casadi-ipopt', **kw):
    """Dispatch to a backend by name: 'casadi-ipopt' (the default and only one)."""
    try:
        fn = _SOLVERS[solver]
    except KeyError:
        raise ValueError(
            f"unknown solver {solver!r}; allowed: {', '.join(map(repr, _SOLVERS))}"
        ) from None
    return fn(model, **kw)

