"""The certificate of a sensor trajectory design: a rigorous lower bound on Psi* and the design's gap to it.

For a criterion Psi convex in M with (sub)gradient G, every M_bar gives, for every admissible design,

    Psi(M) >= Psi(M_bar) + <G(M_bar), M - M_bar>,

so Psi* >= Psi(M_bar) + <G, M0 - M_bar> + min over admissible paths of sum_j (1/sigma_j^2) sum_k w_k
g(x_j(t_k), t_k)^T G g(x_j(t_k), t_k), with M0 the prior and the given sensors' FIM. The minimum separates by
sensor; relaxing each sensor's path to the time-expanded grid (`oed.certificate.grid`) and each node's integrand to
a lower bound over the cells it may occupy (`oed.certificate.field`) makes it a shortest path (`oed.certificate.sweep`)
whose value is below the continuous minimum. The design's FIM is the first M_bar; Frank-Wolfe iterates on the
relaxation (`oed.certificate.frankwolfe`) are the next, and the best bound over them is kept.

(Over 400 lines: the bound, its options and the levels of refinement are one argument, whose assumptions are
checked where it is made; the grid, the field's bounds, the sweep and Frank-Wolfe are modules of their own.)
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from oed.certificate.field import CellField
from oed.certificate.frankwolfe import Relaxation
from oed.certificate.grid import CellGrid, Layers, Reach, automatic_grid, cell_mask, check_cells, node_boxes
from oed.certificate.sweep import node_minimum, sweep, window_argmin
from oed.core.validate import format_bytes, integer, memory_limit, number
from oed.core.fim import fisher_information, quadrature_nodes, trapezoid_weights
from oed.core.geometry import Box
from oed.core.problem import Trajectories
from oed.errors import InputError, SolverError

#: cells along the longer side of the region that the automatic grid aims at (then moved so that a layer's reach is
#: just below a whole number of cells)
TARGET_CELLS = 160
#: a relative allowance for roundoff subtracted from every bound
ROUNDOFF = 1e-11
OPTION_KEYS = ("cells", "block", "refine", "iterations", "tolerance")


@dataclass(frozen=True)
class CertifyOptions:
    """How a certificate is computed: the grid (`cells` along the longer side of the region, default chosen from
    the speed bound; `block` quadrature nodes per layer, default chosen with it), `refine` halvings of the spacing
    after the first grid (each refined bound is never below the coarser one), at most `iterations` Frank-Wolfe
    oracle calls per grid, stopped when the relaxation's own Frank-Wolfe gap is below `tolerance`."""

    cells: int | None = None
    block: int | None = None
    refine: int = 0
    iterations: int = 40
    tolerance: float = 1e-3

    def __post_init__(self):
        where = "design.certify"
        if self.cells is not None:
            check_cells(self.cells, f"{where}.cells")
        if self.block is not None:
            integer(self.block, f"{where}.block", low=1)
        integer(self.refine, f"{where}.refine", low=0, high=4,
                note="halvings of the spacing: each quarters the cells' area and multiplies the memory by 4")
        integer(self.iterations, f"{where}.iterations", low=1)
        number(self.tolerance, f"{where}.tolerance", low=0, low_open=True, note="the relaxed gap that stops the "
               "iterations")

    @classmethod
    def from_value(cls, value, where: str = "design.certify") -> "CertifyOptions | None":
        """`[design] certify = true` (the defaults), false (None), or a table of the options."""
        if value is None or value is False:
            return None
        if value is True:
            return cls()
        if not isinstance(value, dict):
            raise InputError(where, f"must be true, false or a table of {', '.join(OPTION_KEYS)}, got {value!r}")
        unknown = sorted(set(value) - set(OPTION_KEYS))
        if unknown:
            raise InputError(f"{where}.{unknown[0]}", f"unknown option; allowed: {', '.join(OPTION_KEYS)}")
        return cls(**value)


@dataclass
class Certificate:
    """A lower bound on Psi* over every admissible design, beside one design.

    `lower_bound` <= Psi* <= `psi` (the design's Psi at high fidelity), `gap` = psi - lower_bound, `ratio` what the
    gap means in the criterion's own scale (D: det M* / det M <= exp(gap); A, E: the criterion's ratio), None where
    there is none. `error_term`: how far below the cell-centre values the certified costs lie along the bound's
    minimizing paths (the price of making it rigorous); `relaxed_psi`: Psi of the relaxation's last iterate on the
    cell centres (no bound); `design_bound`: the bound at the design's own FIM (the first M_bar). `density`: the
    relaxed optimum's occupation of each cell (sensor-time), on `edges`."""

    criterion: str
    psi: float
    lower_bound: float
    gap: float
    ratio: float | None
    ratio_meaning: str
    error_term: float
    relaxed_psi: float
    design_bound: float
    grid: dict
    relaxation: str
    assumptions: list
    iterations: int
    seconds: float
    refinement: list = field(default_factory=list)
    density: np.ndarray | None = None
    edges: tuple | None = None

    def to_dict(self) -> dict:
        return {"criterion": self.criterion, "psi": self.psi, "lower_bound": self.lower_bound, "gap": self.gap,
                "ratio": self.ratio, "ratio_meaning": self.ratio_meaning, "error_term": self.error_term,
                "relaxed_psi": self.relaxed_psi, "design_bound": self.design_bound, "grid": self.grid,
                "relaxation": self.relaxation, "assumptions": list(self.assumptions), "iterations": self.iterations,
                "seconds": round(self.seconds, 3), "refinement": self.refinement}

    @classmethod
    def from_dict(cls, data: dict, arrays: dict | None = None) -> "Certificate":
        arrays = arrays or {}
        density = arrays.get("certificate_density")
        edges = (arrays["certificate_edges1"], arrays["certificate_edges2"]) if "certificate_edges1" in arrays else None
        return cls(data["criterion"], data["psi"], data["lower_bound"], data["gap"], data.get("ratio"),
                   data.get("ratio_meaning", ""), data.get("error_term", math.nan), data.get("relaxed_psi", math.nan),
                   data.get("design_bound", math.nan), data.get("grid", {}), data.get("relaxation", ""),
                   list(data.get("assumptions", [])), int(data.get("iterations", 0)), float(data.get("seconds", 0.0)),
                   list(data.get("refinement", [])), None if density is None else np.asarray(density), edges)

    def arrays(self) -> dict:
        """The arrays design.npz keeps of it (the occupation density and its cell edges)."""
        if self.density is None:
            return {}
        return {"certificate_density": self.density, "certificate_edges1": self.edges[0],
                "certificate_edges2": self.edges[1]}

    def describe(self) -> str:
        """The one line `oed run --certify` prints."""
        ratio = f"; {self.ratio_meaning} {self.ratio:.4g}" if self.ratio is not None else ""
        grid = self.grid
        return (f"certificate: Psi_{self.criterion} {self.psi:.6g} >= lower bound {self.lower_bound:.6g}, gap "
                f"{self.gap:.4g}{ratio} (grid {grid['cells'][0]} x {grid['cells'][1]} cells of "
                f"{grid['spacing'][0]:.3g}, {grid['layers']} layers; {self.iterations} iterations, "
                f"{self.seconds:.1f} s)")


# -- what can be certified ---------------------------------------------------------------------------------------

def check_certifiable(problem, where: str = "certify") -> None:
    """InputError (one line) if the problem's design cannot be certified: designed actuators, a criterion not declared
    convex in M, a model whose solutions state no bounds on the field, a vehicle with no speed bound."""
    if any(v.role == "actuator" for v in problem.designed):
        raise InputError(where, "no certificate: the FIM is not linear in an actuator's position (a designed actuator "
                         "moves the source and so the field itself); certificates cover sensor designs only")
    criterion = problem.criterion
    if not getattr(criterion, "convex_in_fim", False):
        raise InputError(where, f"no certificate: criterion '{criterion.name}' does not declare itself convex in M "
                         "with a (sub)gradient (Criterion.convex_in_fim); D, A and E do")
    model = problem.model
    if model.domain.dim != 2:
        raise InputError(where, f"no certificate: the grid of a certificate is 2-d, the domain is {model.domain.dim}-d")
    if not getattr(model, "offers_field_bounds", False):
        raise InputError(where, f"no certificate: model '{model.name}' states no bounds on its field's derivatives "
                         "(PDEModel.offers_field_bounds, Solution.field_bounds), which the error term needs")
    for v in problem.designed:
        reach_of(v, where)


def reach_of(vehicle, where: str = "certify") -> Reach:
    """How far a designed sensor can move: per axis for velocity-controlled vehicles (dx/dt = u, the bound of u),
    through its speed bound otherwise (a relaxation)."""
    dyn = vehicle.dynamics
    d = len(dyn.position_indices)
    if len(dyn.state_names) == d == len(dyn.control_names) and tuple(dyn.position_indices) == tuple(range(d)):
        bounds = dyn.control_bounds
        speed = max(max(abs(lo), abs(hi)) for lo, hi in zip(bounds.lower, bounds.upper))
        return Reach(float(speed), per_axis=True, exact=True)
    speed = dyn.speed_bound
    if speed is None or not math.isfinite(speed):
        raise InputError(where, f"no certificate: vehicle '{dyn.name}' of {vehicle.name} states no speed bound "
                         "(VehicleDynamics.speed_bound)")
    return Reach(float(speed), per_axis=False, exact=False)


# -- memory ------------------------------------------------------------------------------------------------------

def estimate_bytes(grid: CellGrid, nodes: int, m: int, layers: int, refine: int) -> int:
    """Peak bytes of a certificate: per grid level, g, dg/dx1, dg/dx2 and the remainder bound at every node and cell
    (3m + 1 arrays), the costs and bounds of one G (4), the field's evaluation (2m), the sweep's value function
    (`layers` arrays) and a chunk's temporaries; the coarser levels are kept while a refined one runs."""
    total = 0
    for level in range(refine + 1):
        cells = grid.shape[0] * grid.shape[1] * 4 ** level
        total += 8 * cells * (nodes * (5 * m + 5) + layers + CellField.CHUNK * (3 * m + 8))
    return int(total)


def check_memory(grid: CellGrid, nodes: int, m: int, layers: int, options: CertifyOptions, where: str) -> None:
    need = estimate_bytes(grid, nodes, m, layers, options.refine)
    limit, source = memory_limit()
    if need <= limit:
        return
    longer = max(grid.shape)
    scale = max(grid.shape) / min(grid.shape)
    per_cell = need / (grid.shape[0] * grid.shape[1])
    largest = int(math.sqrt(limit / per_cell * scale))  # cells along the longer side that fit
    fields = f"{where}.cells" + (f", {where}.refine" if options.refine else "")
    refined = f", refined {options.refine} time(s) to {longer * 2 ** options.refine} cells" if options.refine else ""
    allowed = (f"allowed here: cells from 2 to {largest}" if largest >= 2
               else "no grid fits: lower design.certify.refine or the model's nt")
    raise InputError(fields, f"a certificate grid of {grid.shape[0]} x {grid.shape[1]} cells{refined} at {nodes} time "
                     f"nodes needs about {format_bytes(need)} (8 bytes x cells x (nodes (5m + 5) + layers + ...)), "
                     f"more than the memory limit of {format_bytes(limit)} ({source}); {allowed}")


# -- the certificate ---------------------------------------------------------------------------------------------

@dataclass
class _Group:
    """Designed sensors that share a relaxed set (same noise, start cell or free start, cells and reach)."""

    names: list
    precision: float
    start: tuple | None
    allowed: np.ndarray
    footprints: list


class _Level:
    """One grid of a certificate: its field data, the groups' sweeps, and (refined) the coarser level under it."""

    def __init__(self, problem, solution, grid, times, weights, layers, vehicles, reaches, parent=None):
        self.grid, self.times, self.weights, self.layers, self.parent = grid, times, weights, layers, parent
        spacing = grid.spacing
        self.reach_cells, half_widths = node_boxes(layers, reaches, spacing)
        self.field = CellField(solution, grid, times, half_widths)
        self.starts = np.r_[0, np.flatnonzero(np.diff(layers.assignment)) + 1]  # first node of each layer's run
        spans = np.diff(times[layers.nodes])
        groups: dict = {}
        for v, reach in zip(vehicles, reaches):
            allowed = cell_mask(grid, v.region, problem.keep_out)
            start = grid.cell_of(v.start(problem.window.t0)) if v.fixed_start else None
            key = (1.0 / v.sigma ** 2, start, allowed.tobytes(), reach)
            if key not in groups:
                groups[key] = _Group([], key[0], start, allowed, [reach.footprint(s, spacing) for s in spans])
            groups[key].names.append(v.name)
        self.groups = list(groups.values())

    def node_bounds(self, gradient: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(certified node bounds L, centre costs C, centre values c) per unit precision, (K, n1, n2) each: L_k at a
        layer cell bounds w_k g^T G g below over every place the sensor can be at node k; refined, it is the larger of
        its own bound and the coarser level's (both valid), so a refined sweep is never below the coarser one."""
        c, e = self.field.costs(gradient)
        w = self.weights[:, None, None]
        bound = w * (c - e)
        centre = w * c
        for k, reach in enumerate(self.reach_cells):
            if np.any(reach):
                bound[k] = node_minimum(bound[k], reach)
                centre[k] = node_minimum(centre[k], reach)
        if self.parent is not None:
            coarse = self.parent.node_bounds(gradient)[0]
            np.maximum(bound, np.repeat(np.repeat(coarse, 2, axis=1), 2, axis=2), out=bound)
        return bound, centre, c

    def layer_sum(self, node_values: np.ndarray) -> np.ndarray:
        if self.starts.size == node_values.shape[0]:  # a layer per node
            return node_values
        return np.add.reduceat(node_values, self.starts, axis=0)

    def node_cells(self, layer_cells: np.ndarray, centre_values: np.ndarray) -> np.ndarray:
        """The cell of each node on a path (its layer's cell, or the cheapest one within its reach)."""
        out = layer_cells[self.layers.assignment].copy()
        w = self.weights[:, None, None]
        for k, reach in enumerate(self.reach_cells):
            if np.any(reach):
                out[k] = window_argmin(w[k] * centre_values[k], out[k], reach)
        return out

    def vertex(self, node_cells: np.ndarray, precision: float) -> np.ndarray:
        g = self.field.values_at(np.arange(self.times.size), node_cells)
        return precision * np.einsum("k,ka,kb->ab", self.weights, g, g)


def certify(problem, design, options: CertifyOptions | None = None, where: str = "certify"):
    """The certificate of `design` (a `DesignResult`, `Plan` or `Trajectories` of the problem's designed sensors):
    a lower bound on the best Psi any admissible design can reach, valid for continuous paths on the model as
    discretized (`oed.certify`), and the design's gap to it. Raises InputError for what cannot be certified."""
    clock = time.perf_counter()
    options = options or CertifyOptions()
    check_certifiable(problem, where)
    trajectories = _trajectories(design)
    recheck = problem.recheck(trajectories)
    criterion = problem.criterion
    psi = float(criterion.value(recheck.fim))
    solution = recheck.solution
    times = quadrature_nodes(solution, problem.window)
    weights = trapezoid_weights(times)
    vehicles = list(problem.designed)
    reaches = [reach_of(v, where) for v in vehicles]
    base = np.zeros_like(recheck.fim) if problem.prior_fim is None else np.array(problem.prior_fim, dtype=float)
    given = [v.sensor() for v in problem.of_role("sensor", designed=False)]
    if given:
        base = base + fisher_information(solution, given, problem.window)
    grid, block, layers = plan_grid(problem, times, options, where)
    positions = np.array([trajectories.path(j).position(times) for j in range(len(vehicles))])

    levels, records, parent, best_fims = [], [], None, []
    for level_index in range(options.refine + 1):
        level_clock = time.perf_counter()
        level = _Level(problem, solution, grid, times, weights, layers, vehicles, reaches, parent)
        record = _run_level(level, criterion, base, recheck.fim, positions, vehicles, best_fims, options)
        record["seconds"] = time.perf_counter() - level_clock
        records.append(record)
        best_fims = [record["best_fim"]] + best_fims
        levels.append(level)
        parent, grid = level, grid.halved()
    final, level = records[-1], levels[-1]
    bound = final["bound"]
    ratio, meaning = _ratio(criterion.name, psi, bound)
    spacing = level.grid.spacing
    return Certificate(
        criterion=criterion.name, psi=psi, lower_bound=bound, gap=psi - bound, ratio=ratio, ratio_meaning=meaning,
        error_term=final["error_term"], relaxed_psi=final["relaxed_psi"], design_bound=records[0]["design_bound"],
        grid={"cells": list(level.grid.shape), "spacing": [float(s) for s in spacing],
              "lower": list(level.grid.lower), "upper": list(level.grid.upper), "layers": int(layers.count),
              "nodes_per_layer": int(block), "nodes": int(times.size), "refined": int(options.refine)},
        relaxation=_relaxation_text(level, layers, block, reaches),
        assumptions=_assumptions(problem, vehicles, reaches, level.field.how),
        iterations=int(final["iterations"]), seconds=time.perf_counter() - clock,
        refinement=[{"cells": list(r["cells"]), "lower_bound": r["bound"], "iterations": r["iterations"],
                     "seconds": round(r["seconds"], 3)} for r in records],
        density=final["density"], edges=level.grid.edges())


def plan_grid(problem, times: np.ndarray, options: CertifyOptions, where: str = "certify"):
    """(the first grid, nodes per layer, the layers) for the problem's designed sensors at quadrature nodes `times`;
    InputError if the certificate would need more memory than the limit (estimated before anything is allocated)."""
    vehicles = list(problem.designed)
    reaches = [reach_of(v, where) for v in vehicles]
    bounds = _region_bounds(vehicles, problem.model.domain)
    grid, block = automatic_grid(bounds, times, max(r.speed for r in reaches), options.cells, options.block,
                                 TARGET_CELLS)
    layers = Layers.every(times, block)
    check_memory(grid, times.size, len(problem.parameter_names), layers.count, options,
                 where if where.startswith("design.certify") else "design.certify")
    return grid, block, layers


def preflight(problem, options: CertifyOptions, where: str = "design.certify") -> None:
    """Everything `certify` would refuse, checked before a design runs: what can be certified, and the memory of the
    grid (the PDE solved at theta^0 for its time nodes; a sensor design solves it anyway, and the solve is cached)."""
    check_certifiable(problem, where)
    plan_grid(problem, quadrature_nodes(problem.solve(), problem.window), options, where)


def _run_level(level: _Level, criterion, base, design_fim, positions, vehicles, earlier_fims, options) -> dict:
    """Frank-Wolfe on one level: the bound at the design's FIM, at the coarser levels' best M_bar, then at each
    iterate; the best is kept."""
    best = {"bound": -math.inf}

    def evaluate(fim, add_vertices: bool):
        bound, error, new, relaxed_gap = _bound_at(level, criterion, base, fim, add_vertices)
        if bound > best["bound"]:
            best.update(bound=bound, fim=np.array(fim), error_term=error)
        return bound, new, relaxed_gap

    design_bound, _, _ = evaluate(design_fim, add_vertices=False)
    for fim in earlier_fims:  # the coarser grids' best M_bar: this grid's bound there is at least theirs
        evaluate(fim, add_vertices=False)
    relaxation = _design_relaxation(level, base, positions, vehicles)
    iterations, relaxed_psi = 0, math.nan
    for iterations in range(1, options.iterations + 1):
        fim = relaxation.fim()
        _, new, relaxed_gap = evaluate(fim, add_vertices=True)
        relaxed_psi = float(criterion.value(fim))
        if relaxed_gap is None or relaxed_gap <= options.tolerance:
            break
        for gi, vertex, cells in new:
            relaxation.add(gi, vertex, cells, 0.0)
        relaxation.correct(criterion)
    if not math.isfinite(best["bound"]):
        raise SolverError(f"no certificate: Psi_{criterion.name} is infinite at the design's FIM and at the "
                          "relaxation's first iterate (a singular FIM: these sensors cannot identify every parameter)")
    return {"bound": best["bound"], "best_fim": best["fim"], "error_term": best["error_term"],
            "design_bound": design_bound, "relaxed_psi": relaxed_psi, "iterations": iterations,
            "cells": level.grid.shape, "density": relaxation.occupation(level.grid.shape, level.weights)}


def _bound_at(level: _Level, criterion, base, fim, add_vertices: bool):
    """The certified lower bound linearized at M_bar = fim: (bound, its error term, the relaxation's new vertices
    if asked, the relaxed gap if asked); -inf and nothing else at a singular M_bar (no linearization)."""
    value = float(criterion.value(fim))
    if not math.isfinite(value):
        return -math.inf, None, [], None
    gradient = criterion.gradient(fim)
    gradient = (gradient + gradient.T) / 2
    bound_nodes, centre_nodes, centre_values = level.node_bounds(gradient)
    certified_layers, centre_layers = level.layer_sum(bound_nodes), level.layer_sum(centre_nodes)
    total, error, linear = 0.0, 0.0, 0.0
    new = []
    for gi, group in enumerate(level.groups):
        n = len(group.names)
        low, cells = sweep(certified_layers, group.footprints, group.allowed, group.start)
        total += n * group.precision * low
        on_path = certified_layers[np.arange(cells.shape[0]), cells[:, 0], cells[:, 1]]
        centre_on_path = centre_layers[np.arange(cells.shape[0]), cells[:, 0], cells[:, 1]]
        error += n * group.precision * float(np.sum(centre_on_path - on_path))
        if add_vertices:
            low_c, cells_c = sweep(centre_layers, group.footprints, group.allowed, group.start)
            node_cells = level.node_cells(cells_c, centre_values)
            vertex = level.vertex(node_cells, group.precision)
            linear += n * float(np.sum(gradient * vertex))
            new.append((gi, vertex, node_cells))
    constant = value + float(np.sum(gradient * (base - fim)))
    # roundoff of the sums is relative to |<G, M>|-sized terms; the allowance depends on M_bar alone, not on the
    # grid, so that a refined grid's bound at the same M_bar is never below the coarser one's
    allowance = ROUNDOFF * (abs(value) + float(np.sum(np.abs(gradient * fim)) + np.sum(np.abs(gradient * base))))
    relaxed_gap = value - (constant + linear) if add_vertices else None
    return constant + total - allowance, error, new, relaxed_gap


def _design_relaxation(level: _Level, base, positions, vehicles) -> Relaxation:
    """The relaxation's first iterate: the design itself, each vehicle's path snapped to the cells."""
    relaxation = Relaxation(base, [len(g.names) for g in level.groups])
    index = {name: (gi, g) for gi, g in enumerate(level.groups) for name in g.names}
    for j, v in enumerate(vehicles):
        gi, group = index[v.name]
        cells = level.grid.cells_of(positions[j])
        relaxation.add(gi, level.vertex(cells, group.precision), cells, 1.0 / (len(relaxation.weights[gi]) + 1))
    return relaxation


def _trajectories(design):
    if isinstance(design, Trajectories):
        return design
    plan = getattr(design, "plan", design)
    if not hasattr(plan, "trajectories"):
        raise InputError("design", f"must be a DesignResult, Plan or Trajectories, got {type(design).__name__}")
    return plan.trajectories


def _region_bounds(vehicles, domain):
    lower = np.min([v.region.lower for v in vehicles], axis=0)
    upper = np.max([v.region.upper for v in vehicles], axis=0)
    return Box(tuple(np.maximum(lower, domain.lower)), tuple(np.minimum(upper, domain.upper)))


def _ratio(name: str, psi: float, bound: float) -> tuple[float | None, str]:
    """What the gap means in the criterion's scale (D, A, E); None for other criteria or a bound of the wrong sign."""
    if name == "D":
        return float(np.exp(min(psi - bound, 700.0))), "det M* / det M <="
    if name == "A" and bound > 0:
        return psi / bound, "trace M^-1 / trace M*^-1 <="
    if name == "E" and bound < 0 and psi < 0:
        return bound / psi, "lambda_min(M*) / lambda_min(M) <="
    return None, ""


def _relaxation_text(level: _Level, layers: Layers, block: int, reaches) -> str:
    fixed = sum(1 for g in level.groups if g.start is not None)
    return (f"each designed sensor's path relaxed to a distribution over the paths of a time-expanded grid: "
            f"{level.grid.describe()} over the sensors' regions, {layers.count} layers ({block} quadrature node(s) "
            f"each); between layers a sensor moves to any cell some point of which is within its reach of some point "
            f"of its cell (the speed bound inflated by the snapping distance); {len(level.groups)} group(s) of "
            f"sensors ({fixed} with fixed start cells); the linear minimum is a shortest path per group")


def _assumptions(problem, vehicles, reaches, how: str) -> list[str]:
    out = ["the model as discretized: g is the solution's own field and M is eq. 8 by the trapezoid rule on the "
           "window's quadrature nodes (oed.core.fim), plus the prior and the given sensors; M depends on a sensor's path "
           "only through its positions at those nodes",
           f"criterion {problem.criterion.name}: convex in M with (sub)gradient G (declared: Criterion.convex_in_fim); "
           "any positive definite M_bar gives Psi* >= Psi(M_bar) + <G(M_bar), M - M_bar> minimized over the relaxation",
           "error term: g^T G g at each node bounded below over every place a sensor in a cell can be (the cell, "
           "widened by its reach between a node and its layer) by a Taylor expansion about the cell centre, exact to "
           "second order, with the remainder from bounds on g's second derivatives: " + how,
           f"roundoff: {ROUNDOFF:g} relative subtracted from each bound"]
    kinds: dict = {}
    for v, reach in zip(vehicles, reaches):
        kinds.setdefault((v.dynamics.name, reach), []).append(v.name)
    for (name, reach), names in kinds.items():
        out.append(reach.describe(f"the vehicles of {', '.join(names)} ({name})"))
    out.append("regions: cells wholly outside a sensor's region" + (" or wholly inside a keep-out disc" if
               problem.keep_out else "") + " are removed; cells that touch it are kept (honoured, valid)")
    if problem.distances.sensors > 0:
        out.append(f"minimum distance between sensors (design.min_distance = {problem.distances.sensors:g}) dropped: "
                   "it couples sensors; the bound stays valid, looser")
    if any(not v.fixed_start for v in vehicles):
        out.append("free starts: any start cell in the region; sensors alike in noise, region and reach share one "
                   "relaxed set (the sum of n points of a convex set is n times one of its points)")
    if any(v.fixed_start for v in vehicles):
        out.append("fixed starts: the first layer is the cell of each sensor's start")
    return out
