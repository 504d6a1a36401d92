"""Solve Pyomo NLPs (including discretized pyomo.dae models) with Ipopt.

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

import importlib
import importlib.util
import logging
import math
import os
import sys
import tempfile
import time
import warnings
from collections.abc import Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from oed.errors import InputError
from oed.io import cache
from oed.plugins import NoOptions


class _Module:
    """A module imported on first attribute access: loading this solver (a case's planner is built before any
    work) must not import Pyomo (about 1 s) when the planner is never set up."""

    def __init__(self, name: str):
        self._name = name

    def __getattr__(self, attribute):
        return getattr(importlib.import_module(self._name), attribute)


def _require(*packages: str) -> None:
    """ModuleNotFoundError for the first of `packages` that is not installed, found without importing it: the
    registry reports it as this solver's missing package (`oed.plugins.Entry.factory`) before any work."""
    for name in packages:
        try:
            found = importlib.util.find_spec(name) is not None
        except ValueError:  # in sys.modules as None: blocked
            found = False
        if not found:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)


_require("pyomo", "casadi")
pyo = _Module("pyomo.environ")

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


def _single_active_objective(model):
    objs = list(model.component_data_objects(pyo.Objective, active=True))
    if not objs:
        raise RuntimeError(f"model '{model.name}' has no active objective")
    if len(objs) > 1:
        # CasADi's importer would silently add all objectives together.
        raise RuntimeError(
            f"model '{model.name}' has {len(objs)} active objectives; "
            "exactly one is supported"
        )
    return objs[0]


def _check_dae_discretized(model):
    from pyomo.dae import ContinuousSet, DerivativeVar  # deferred (all Pyomo imports here): only an NLP needs it

    if next(model.component_data_objects(DerivativeVar), None) is None:
        return
    for cs in model.component_objects(ContinuousSet):
        if not cs.get_discretization_info():
            # Otherwise derivatives would be written as free variables.
            raise RuntimeError(
                f"ContinuousSet '{cs.name}' is not discretized; apply "
                "dae.collocation or dae.finite_difference first"
            )


@contextmanager
def _hide_export_suffixes(model):
    """The NL importer rejects S segments, so hide suffixes that would emit them."""
    hidden = [
        s
        for s in model.component_objects(pyo.Suffix, active=True)
        if s.export_enabled() and s.local_name not in ('scaling_factor', 'dual')
    ]
    for s in hidden:
        s.deactivate()
    try:
        yield
    finally:
        for s in hidden:
            s.activate()


def _objective_value(obj, fallback):
    val = pyo.value(obj, exception=False)
    return float(fallback if val is None else val)


def _load_eliminated(info):
    # Order matters: each expression only uses columns or earlier entries.
    for var, expr in (info.eliminated_vars if info is not None else ()):
        var.set_value(pyo.value(expr), skip_validation=True)


def _ipopt_opts(options, tee):
    opts = {} if tee else {'print_level': 0, 'sb': 'yes'}
    for key, val in (options or {}).items():
        opts[key[6:] if key.startswith('ipopt.') else key] = val
    return opts


class _Parameters:
    """The NLP parameters: Pyomo VarData in the order given, and their values for a solve."""

    def __init__(self, parameters, model):
        from pyomo.core.base.var import VarData

        self.vars, seen = [], set()
        for k, obj in enumerate(parameters):
            if getattr(obj, 'ctype', None) is not pyo.Var:
                raise InputError('parameters', f"entry {k} ({obj!r}) is not a Pyomo Var or VarData")
            datas = list(obj.values()) if obj.is_indexed() else [obj]
            if datas and obj.model() is not model:  # one look per component
                raise InputError('parameters', f"'{obj.name}' belongs to another model than '{model.name}'")
            for v in datas:
                if not isinstance(v, VarData):
                    raise InputError('parameters', f"entry {k} ({obj!r}) is not a Pyomo Var or VarData")
                if v.fixed:
                    raise InputError('parameters', f"'{v.name}' is fixed, and the NL writer does not write fixed "
                                     "variables: declare a parameter with lb = ub (setlb, setub) instead of fix()")
                if id(v) in seen:
                    raise InputError('parameters', f"'{v.name}' is given twice")
                seen.add(id(v))
                self.vars.append(v)
        self.position = {id(v): i for i, v in enumerate(self.vars)}

    def __len__(self):
        return len(self.vars)

    def values(self, given=None):
        """Values in the order given: the model's, overridden by `given` (a mapping VarData -> value, or all values).

        Values passed in are stored in the model as value = lb = ub, so that it
        stays a plain description of the problem solved.
        """
        if given is None:
            vals, changed = np.array([v.value for v in self.vars], dtype=float), ()  # None -> nan
        elif isinstance(given, Mapping):
            vals = np.array([v.value for v in self.vars], dtype=float)
            changed = []
            for key, val in given.items():
                i = self.position.get(id(key))
                if i is None:
                    raise InputError('parameter_values', f"{getattr(key, 'name', key)!r} is not one of the parameters")
                try:
                    vals[i] = val
                except (TypeError, ValueError):
                    raise InputError('parameter_values', f"'{key.name}' must be a number, got {val!r}") from None
                changed.append(i)
        else:
            try:
                vals = np.array(given, dtype=float)
            except (TypeError, ValueError):
                raise InputError('parameter_values', "must be a mapping VarData -> value or "
                                 f"{len(self)} numbers, got {type(given).__name__}") from None
            if vals.shape != (len(self),):
                raise InputError('parameter_values', f"needs {len(self)} values (one per parameter, in the order "
                                 f"given), got shape {vals.shape}")
            changed = range(len(self))
        bad = np.flatnonzero(~np.isfinite(vals))
        if bad.size:
            v = self.vars[bad[0]]
            where = 'parameter_values' if bad[0] in changed else 'parameters'
            raise InputError(where, f"'{v.name}' needs a finite value, got {v.value if where == 'parameters' else vals[bad[0]]}")
        for i in changed:
            v, x = self.vars[i], float(vals[i])
            v.set_value(x, skip_validation=True)
            v.setlb(x)
            v.setub(x)
        return vals


@contextmanager
def _bounds_lifted(variables):
    """Variables without bounds for a while: the linear presolve substitutes any lb = ub variable by a constant."""
    saved = [(v, v.lower, v.upper) for v in variables]
    for v, _, _ in saved:
        v.setlb(None)
        v.setub(None)
    try:
        yield
    finally:
        for v, lb, ub in saved:
            v.lower, v.upper = lb, ub


def _as_column(values, n, where):
    try:
        arr = np.asarray(values, dtype=float).ravel()
    except (TypeError, ValueError):
        raise InputError(where, f"must be {n} numbers, got {type(values).__name__}") from None
    if arr.size != n or not np.all(np.isfinite(arr)):
        raise InputError(where, f"needs {n} finite values, got {arr.size}"
                         + ("" if arr.size != n else " with non-finite entries"))
    return arr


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
        self.objective = _single_active_objective(model)
        _check_dae_discretized(model)
        self.tee = tee
        self._params = _Parameters(parameters, model)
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
        cacheable = cache_key is not None and not wcfg['linear_presolve'] and not _has_scaling(model)
        self.cache_key = _NLPCache.key(self, cache_key, wcfg) if cacheable else None
        self.cache = 'off' if self.cache_key is None else 'built'
        if self.cache_key is not None and _NLPCache.reuse(self):
            return
        lifted = self.parameters if wcfg['linear_presolve'] else ()
        with tempfile.TemporaryDirectory(prefix='oed_nl_') as tmp:
            nl_path = os.path.join(tmp, 'model.nl')
            t0 = time.perf_counter()
            from pyomo.common.errors import InfeasibleConstraintException
            from pyomo.repn.plugins.nl_writer import NLWriter

            try:
                with _hide_export_suffixes(model), _bounds_lifted(lifted), \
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
                _NLPCache.store(self, nl_path, param_cols, decision_cols)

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
        import casadi as ca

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
            import casadi as ca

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
        return (_as_column(lam_x, len(self.decision_variables), 'warm.lam_x'),
                _as_column(lam_g, len(self._g_bounds['lbg']), 'warm.lam_g'))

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
            _load_eliminated(info)
            return SolveResult('casadi-ipopt', 'Solve_Succeeded', True, 0, _objective_value(obj, math.nan), 0,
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
        _load_eliminated(info)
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
            objective=_objective_value(obj, sign * float(sol['f']) / oscale),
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
        import casadi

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


# -- reuse of built NLPs --------------------------------------------------------------------------------------


def _has_scaling(model) -> bool:
    return any(s.local_name == 'scaling_factor'
               for s in model.component_objects(pyo.Suffix, active=True, descend_into=True))


def _ref(data) -> list:
    """A component's data as [its component's name in the model, its index]: JSON, found again by `_deref`."""
    index = data.index()
    return [data.parent_component().name, list(index) if isinstance(index, tuple) else index]


def _deref(model, ref):
    name, index = ref
    component = model.find_component(name)
    if component is None:
        raise KeyError(name)
    return component[tuple(index) if isinstance(index, list) else index]


def _parameter_runs(parameters) -> list:
    """The parameters' components in order, run-length coded: [[name, count], ...]."""
    runs = []
    for v in parameters:
        name = v.parent_component().name
        if runs and runs[-1][0] == name:
            runs[-1][1] += 1
        else:
            runs.append([name, 1])
    return runs


class _Built:
    """A built NLP that may serve another `CasadiIpopt` of the same structure: its Ipopt functions and columns."""

    def __init__(self, solver, layout: dict, g_bounds: dict):
        self.solver, self.layout, self.g_bounds = solver, layout, g_bounds
        self.warm_solver = None


class _NLPCache:
    """NLPs already built, found by their structure's key: in this process (the CasADi functions, so that a
    study's tasks on one worker build each structure once) and in the user cache folder (`oed.io.cache`: the NL
    file and its columns, which saves writing the NL file; CasADi's own serialization of this NLP's expanded
    derivatives is larger and slower to read than a rebuild).

    The key is the caller's description of what the structure depends on, the model's components and their
    sizes, the values of its fixed variables (written into the NL file as numbers), the options and the
    versions of this code, CasADi and Pyomo. And every reuse is checked: at a random point (the parameters at
    the model's values) the cached objective and a dozen random rows of every constraint component must equal
    the model's own to 1e-9 relative, or the entry is dropped and the NLP built anew (`CasadiIpopt.cache`
    says which happened).
    """

    KIND = 'nlp'
    IN_MEMORY = 2  # structures kept in this process (their derivative functions take 100-300 MB each)
    TOLERANCE = 1e-9
    ROWS_PER_COMPONENT = 12
    built: dict = {}

    @staticmethod
    def key(nlp, description, writer_config) -> str:
        import casadi
        import pyomo.version

        model = nlp.model
        kinds = (pyo.Var, pyo.Constraint, pyo.Objective, pyo.Expression)
        components = [[c.name, c.ctype.__name__, len(c)]
                      for c in model.component_objects(kinds, active=True, descend_into=True)]
        fixed = [[_ref(v), v.value] for v in model.component_data_objects(pyo.Var, descend_into=True) if v.fixed]
        return cache.key({'description': description, 'components': components, 'fixed': fixed,
                          'parameters': _parameter_runs(nlp.parameters), 'sense': int(nlp.objective.sense),
                          'writer': writer_config, 'ipopt': nlp._ipopt_options, 'nlpsol': nlp._nlpsol_options,
                          'casadi': casadi.__version__, 'pyomo': pyomo.version.version,
                          'code': cache.source_digest(sys.modules[__name__])})

    @classmethod
    def reuse(cls, nlp) -> bool:
        """Adopt a cached NLP of `nlp`'s structure (True), or leave `nlp` to build its own (False)."""
        t0 = time.perf_counter()
        entry, where = cls.built.get(nlp.cache_key), 'memory'
        if entry is None:
            entry, where = cls._from_disk(nlp), 'disk'
        if entry is None:
            return False
        build = time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            cls._adopt(nlp, entry)
            reason = cls._mismatch(nlp)
        except (KeyError, IndexError, TypeError, ValueError, ZeroDivisionError, OverflowError) as exc:
            reason = f"its columns do not fit the model ({type(exc).__name__}: {exc})"
        if reason is not None:
            logging.getLogger('oed').info(f"NLP cache: the entry for this structure is not used ({reason}); "
                                          "building anew")
            cls.built.pop(nlp.cache_key, None)
            cache.discard(cls.KIND, nlp.cache_key)
            nlp.solver, nlp.decision_variables, nlp.unused_parameters = None, [], []
            return False
        cls._remember(nlp.cache_key, entry)
        nlp._built, nlp.cache = entry, where
        nlp.timings.update(nl_write=0.0, casadi_build=build, cache_check=time.perf_counter() - t0)
        return True

    @classmethod
    def _remember(cls, key, entry) -> None:
        cls.built.pop(key, None)
        cls.built[key] = entry
        while len(cls.built) > cls.IN_MEMORY:
            cls.built.pop(next(iter(cls.built)))

    @classmethod
    def store(cls, nlp, nl_path, param_cols, decision_cols) -> None:
        """Keep the NLP just built: in this process, and its NL file and columns on disk."""
        layout = {'decision': [_ref(v) for v in nlp.decision_variables],
                  'rows': [_ref(c) for c in nlp.info.constraints],
                  'param_cols': param_cols, 'decision_cols': decision_cols,
                  'used': np.flatnonzero(nlp._parameter_used).tolist(), 'n_parameters': len(nlp.parameters)}
        entry = _Built(nlp.solver, layout, nlp._g_bounds)
        cls._remember(nlp.cache_key, entry)
        nlp._built = entry
        with open(nl_path, 'rb') as f:
            cache.store(cls.KIND, nlp.cache_key, f.read(), layout=layout, model=nlp.model.name)

    @classmethod
    def _from_disk(cls, nlp):
        stored = cache.load(cls.KIND, nlp.cache_key)
        if stored is None:
            return None
        layout = stored.meta.get('layout')
        if not isinstance(layout, dict) or layout.get('n_parameters') != len(nlp.parameters):
            cache.discard(cls.KIND, nlp.cache_key)
            return None
        with tempfile.TemporaryDirectory(prefix='oed_nl_') as tmp:
            nl_path = os.path.join(tmp, 'model.nl')
            with open(nl_path, 'wb') as f:
                f.write(stored.payload)
            try:
                nlp._build(nl_path, layout['param_cols'], layout['decision_cols'], check_rows=False)
            except (RuntimeError, KeyError, IndexError, TypeError) as exc:
                logging.getLogger('oed').info(f"NLP cache: the stored NL file does not import ({exc}); building anew")
                cache.discard(cls.KIND, nlp.cache_key)
                nlp.solver = None
                return None
        return _Built(nlp.solver, layout, nlp._g_bounds)

    @staticmethod
    def _adopt(nlp, entry) -> None:
        layout, model = entry.layout, nlp.model
        nlp.solver, nlp._g_bounds = entry.solver, entry.g_bounds
        nlp.decision_variables = [_deref(model, ref) for ref in layout['decision']]
        nlp._rows = [_deref(model, ref) for ref in layout['rows']]
        nlp._n_rows = len(nlp._rows)
        used = np.zeros(len(nlp.parameters), dtype=bool)
        used[layout['used']] = True
        nlp._parameter_used = used
        nlp.unused_parameters = [v for v, u in zip(nlp.parameters, used) if not u]
        nlp._decision_scale = np.ones(len(nlp.decision_variables))
        nlp._parameter_scale = np.ones(int(used.sum()))

    @classmethod
    def _mismatch(cls, nlp) -> str | None:
        """None if the cached f and g equal the model's at a random point (the parameters at their values)."""
        variables, rows = nlp.decision_variables, nlp._rows
        params = {id(v) for v in nlp.parameters}
        if any(v.fixed or id(v) in params for v in variables):
            return "a column is fixed or a parameter in this model"
        if len(rows) != len(nlp._g_bounds['lbg']) or nlp.solver.size1_in(0) != len(variables):
            return "its sizes differ from the model's"
        rng = np.random.default_rng(0)
        x = rng.uniform(0.25, 0.75, len(variables))
        p = nlp._params.values()[nlp._parameter_used]
        f_cached, g_cached = (np.asarray(out, dtype=float).ravel() for out in nlp.solver.oracle()(x, p))
        checked = cls._sample_rows(rows, rng)
        saved = [v.value for v in variables]
        try:
            for v, value in zip(variables, x.tolist()):
                v.set_value(value, skip_validation=True)
            f_model = pyo.value(nlp.objective.expr)
            own = np.array([pyo.value(rows[i].body) for i in checked])
            shift_own = np.array([pyo.value(rows[i].lower if rows[i].has_lb() else rows[i].upper) for i in checked])
        finally:
            for v, value in zip(variables, saved):
                v.set_value(value, skip_validation=True)
        sign = -1.0 if nlp.objective.sense == pyo.maximize else 1.0
        if not abs(float(f_cached[0]) - sign * f_model) <= cls.TOLERANCE * (1 + abs(f_model)):
            return f"its objective is {float(f_cached[0]):.12g} where the model's is {f_model:.12g}"
        lbg, ubg = nlp._g_bounds['lbg'][checked], nlp._g_bounds['ubg'][checked]
        cached = g_cached[checked] - np.where(np.isfinite(lbg), lbg, ubg)
        bad = np.flatnonzero(~(np.abs(cached - (own - shift_own))
                               <= cls.TOLERANCE * (1 + np.abs(own) + np.abs(shift_own))))
        if bad.size:
            i = checked[bad[0]]
            return f"{bad.size} of {len(checked)} rows checked differ, e.g. '{rows[i].name}'"
        return None

    @classmethod
    def _sample_rows(cls, rows, rng) -> np.ndarray:
        """Up to ROWS_PER_COMPONENT random rows of every constraint component (Pyomo evaluates about 1000 rows a
        second here, the NLP has thousands): each family of rows is checked, at a small cost."""
        families: dict = {}
        for i, con in enumerate(rows):
            families.setdefault(id(con.parent_component()), []).append(i)
        picked = [rng.choice(members, min(cls.ROWS_PER_COMPONENT, len(members)), replace=False)
                  for members in families.values()]
        return np.sort(np.concatenate(picked)) if picked else np.zeros(0, dtype=int)
