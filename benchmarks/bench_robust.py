"""Robust designs against the nominal design on fresh samples, and their cost as a multiple of the nominal run.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_robust.py [--quick] [--only NAME]
        [--workers N] [--json out.json]

Fig. 2a (cases/fig2a.toml, three mobile sensors) and Table 1 setup 1 with one actuator
(cases/table1/case1_1act.toml, planner reduced_space: the pyomo planners hold one theta), theta uniform on the
box [0.05, 0.15] x [0.2, 1.0] x [0.4, 1.2] (Fig. 2a's theta^0 -50%/+50%; for Table 1 a box away from its
theta^0 = (0.1, -0.05, 0.2): the guess is off), and Table 1 setup 1 on its own box, theta^0 -25%/+25% per
component (OWN_BOX: kappa = theta_1 + theta_2 x1 + theta_3 x2 is least at the corner (1, 0), theta_1 + theta_2,
which the box's worst corner keeps at 0.0125 > 0; at -1/3 it would reach 0, so +-50% is not admissible there).
Designs: nominal (theta^0 alone), expected Psi, worst loss against Psi*(theta_k) (relative), and
for Fig. 2a the worst Psi when any one sensor may be lost (lose = 1; a single actuator cannot be lost and
losing actuators is not implemented). Each is planned on K scrambled-Sobol samples (seed 0) and scored on
FRESH samples of seed 1 not used to plan: mean, worst and CVaR_0.25 of Psi, the worst loss against Psi*(theta)
(the global phase's best at each fresh sample, REFERENCE_STARTS starts; `--workers N`: one Dask task per fresh
sample on a local cluster, the design runs themselves stay in this process), and for Fig. 2a the worst Psi over
the drop-one fleets. Time: wall and CPU seconds of each design run (its nominal run included) over the nominal
run's, the robust global phase's over the nominal global phase's and that divided by K (K samples should cost
about K times one), and the Psi*(theta_k) references' over the nominal global phase, divided by K.

Stationary sensors (`static`, cases/fig2a_static.toml, planner static_convex, the Fig. 2a box): the robust
convex program (expected and worst) on K = 4, 8, 16 samples against the nominal one: the robust solve's wall
seconds over the nominal run's (both in the same `optimize`), and divided by K.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# -- settings (our choices) ----------------------------------------------------------
BOX = {"distribution": "uniform", "low": [0.05, 0.2, 0.4], "high": [0.15, 1.0, 1.2]}
# Table 1's theta^0 = (0.1, -0.05, 0.2) -25%/+25% per component (the module docstring says why not +-50%)
OWN_BOX = {"distribution": "uniform", "low": [0.075, -0.0625, 0.15], "high": [0.125, -0.0375, 0.25]}
SAMPLES = {"fig2a": 16, "table1 setup 1": 4, "table1 setup 1, own box": 4}  # K planning samples (seed 0); fewer
# for the actuator case, whose polish (reduced_space: a PDE solve and an adjoint per sample and iteration)
# dominates its time
FRESH = 64  # held-out samples (seed 1)
STARTS = 30  # global phase starts of every design run (and of Psi*(theta_k) at the planning samples)
REFERENCE_STARTS = 15  # global phase starts of Psi*(theta) at each fresh sample
STATIC_SAMPLES = (4, 8, 16)  # K of the robust stationary designs
TABLE1 = ROOT / "cases" / "table1" / "case1_1act.toml"
TABLE1_DESIGNS = [("expected", {"aggregate": "expected"}), ("worst relative", {"aggregate": "worst", "relative": True})]
CASES = {
    "fig2a": (ROOT / "cases" / "fig2a.toml", {}, BOX, [("expected", {"aggregate": "expected"}),
                                                       ("worst relative", {"aggregate": "worst", "relative": True}),
                                                       ("lose 1 (worst)", {"aggregate": "worst", "lose": 1})]),
    "table1 setup 1": (TABLE1, {"planner": {"name": "reduced_space"}}, BOX, TABLE1_DESIGNS),
    "table1 setup 1, own box": (TABLE1, {"planner": {"name": "reduced_space"}}, OWN_BOX, TABLE1_DESIGNS),
}


def with_robust(case, extra: dict, robust: dict | None, samples: int = 8, box: dict = BOX):
    """The case read from its file (`oed.load_case`) with `extra` [design] entries and a [design.robust] table: its
    TOML data changed, then read again (as `oed study` changes a case)."""
    from oed.cases.case import case_from_dict, parse_toml

    data = parse_toml(case.text, case.path)
    design = {**data.get("design", {}), **extra}
    if robust is not None:
        design["robust"] = {**box, "samples": samples, "seed": 0, **robust}
    data["design"] = design
    return case_from_dict(data, case.name, case.registry, Path(case.path).parent)


def timed(fn):
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def run_case(name: str, path: Path, extra: dict, box: dict, designs: list, search, client=None) -> dict:
    import oed
    from oed.design import robust as rb
    from oed.design.search import SearchOptions

    loaded = oed.load_case(path)
    case = with_robust(loaded, extra, None)
    nominal, wall0, cpu0 = timed(lambda: oed.optimize(case, search=search))
    phase0 = nominal.timings.get("global_phase", math.nan)
    print(f"{name}: nominal Psi_D {nominal.value_hifi:.5g} at theta^0, {wall0:.1f} s wall, {cpu0:.1f} s CPU "
          f"(global phase {phase0:.1f} s)", flush=True)
    scoring = oed.design_problem(with_robust(loaded, extra, {"aggregate": "expected"}, box=box))
    fresh = rb.fresh_samples(scoring, seed=1, count=FRESH)
    ref, ref_wall, ref_cpu = timed(lambda: rb.fresh_references(scoring, fresh, SearchOptions(
        starts=REFERENCE_STARTS, followed=min(10, REFERENCE_STARTS), polish=1), client))
    print(f"{name}: Psi* at {FRESH} fresh samples in {ref_wall:.1f} s wall, {ref_cpu:.1f} s CPU here"
          + (" (one Dask task per sample)" if client is not None else ""), flush=True)
    drop = None
    if any(r.get("lose") for _, r in designs):
        drop = oed.design_problem(with_robust(loaded, extra, {"aggregate": "worst", "lose": 1}, box=box))
    rows = [_row("nominal", nominal.plan, scoring, drop, fresh, ref, 1.0, 1.0, 1.0, None, None)]
    pictures = {}
    for label, robust in designs:
        c = with_robust(loaded, extra, robust, SAMPLES[name], box)
        result, wall, cpu = timed(lambda: oed.optimize(c, search=search))
        r = result.robust
        seconds = r["seconds"]
        phase_ratio = seconds["robust_global_phase"] / r["nominal_global_phase_seconds"]
        reference_ratio = seconds["references"] / r["nominal_global_phase_seconds"] if "references" in seconds else None
        rows.append(_row(label, result.plan, scoring, drop, fresh, ref, wall / wall0, cpu / cpu0, phase_ratio,
                         reference_ratio, r))
        pictures[label] = result
        print(f"{name}: {label}: {rb.describe(r)}; {wall:.1f} s wall ({wall / wall0:.2f}x), {cpu:.1f} s CPU "
              f"({cpu / cpu0:.2f}x); robust global phase {phase_ratio:.2f}x the nominal one "
              f"({phase_ratio / SAMPLES[name]:.2f}x per sample); seconds {seconds}", flush=True)
    return {"case": name, "rows": rows, "results": pictures, "problem": scoring, "samples": SAMPLES[name],
            "box": box}


def _row(label, plan, scoring, drop, fresh, reference, wall_ratio, cpu_ratio, phase_ratio, reference_ratio, robust):
    from oed.design import robust as rb

    score = rb.held_out(scoring, plan.trajectories, fresh, reference)
    out = {"design": label, "psi_theta0": plan.value_hifi, "mean": score["mean"], "worst": score["worst"],
           "cvar_0.25": score["cvar_0.25"], "worst_loss": score["loss_worst"], "mean_loss": score["loss_mean"],
           "wall_x_nominal": wall_ratio, "cpu_x_nominal": cpu_ratio, "global_phase_x_nominal": phase_ratio}
    if drop is not None:
        out["worst_drop_one"] = rb.held_out(drop, plan.trajectories, fresh)["worst"]
    if robust is not None:
        k = len(robust["per_sample"])
        out["in_sample"] = robust["value"]
        out["in_sample_nominal"] = robust["nominal_value"]
        out["global_phase_x_nominal_per_k"] = phase_ratio / k
        if reference_ratio is not None:
            out["references_x_nominal_phase_per_k"] = reference_ratio / k
    return out


def table(report: dict) -> str:
    keys = ["psi_theta0", "mean", "worst", "cvar_0.25", "worst_loss", "worst_drop_one", "in_sample",
            "in_sample_nominal", "cpu_x_nominal", "wall_x_nominal", "global_phase_x_nominal",
            "global_phase_x_nominal_per_k", "references_x_nominal_phase_per_k"]
    keys = [k for k in keys if any(k in r for r in report["rows"])]
    lines = [f"| {report['case']} | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for r in report["rows"]:
        cells = [("" if r.get(k) is None else f"{r[k]:.4g}") for k in keys]
        lines.append(f"| {r['design']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def static_cost(samples=STATIC_SAMPLES) -> list[dict]:
    """Robust stationary designs (static_convex) on the Fig. 2a box against the nominal one, per K."""
    import oed

    case = oed.load_case(ROOT / "cases" / "fig2a_static.toml")
    oed.optimize(case, progress=False)  # once untimed: the imports and caches of the first run
    nominal, wall0, cpu0 = timed(lambda: oed.optimize(case, progress=False))
    rows = []
    for k in samples:
        for aggregate in ("expected", "worst"):
            c = with_robust(case, {}, {"aggregate": aggregate}, k)
            result, wall, cpu = timed(lambda: oed.optimize(c, progress=False))
            seconds = result.robust["seconds"]
            solve = seconds["polish"] / seconds["nominal"]  # the robust convex program over the nominal run
            rows.append({"K": k, "aggregate": aggregate, "value": result.robust["value"],
                         "nominal_value": result.robust["nominal_value"], "nominal_seconds": seconds["nominal"],
                         "robust_seconds": seconds["polish"], "solve_x_nominal": solve,
                         "solve_x_nominal_per_k": solve / k, "run_cpu_x_nominal": cpu / cpu0,
                         "run_wall_x_nominal": wall / wall0})
            print(f"static K = {k} {aggregate}: {result.robust['value']:.5g} (nominal design "
                  f"{result.robust['nominal_value']:.5g}); robust solve {seconds['polish']:.2f} s over the nominal "
                  f"run's {seconds['nominal']:.2f} s = {solve:.2f}x ({solve / k:.2f}x per sample); whole run "
                  f"{cpu / cpu0:.2f}x CPU, {wall / wall0:.2f}x wall", flush=True)
    print(f"static nominal run: {wall0:.2f} s wall, {cpu0:.2f} s CPU, Psi_D {nominal.value_hifi:.5g}", flush=True)
    return rows


def static_table(rows: list[dict]) -> str:
    keys = ["value", "nominal_value", "nominal_seconds", "robust_seconds", "solve_x_nominal", "solve_x_nominal_per_k",
            "run_cpu_x_nominal", "run_wall_x_nominal"]
    lines = ["| static K | aggregate | " + " | ".join(keys) + " |", "|---" * (len(keys) + 2) + "|"]
    for r in rows:
        lines.append(f"| {r['K']} | {r['aggregate']} | " + " | ".join(f"{r[k]:.4g}" for k in keys) + " |")
    return "\n".join(lines)


def picture(reports: list, out: Path) -> None:
    """Per case: each design's Psi_D on the fresh samples, sorted (the distribution the table summarizes)."""
    from oed.plotting import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(1, len(reports), figsize=(5.2 * len(reports), 3.8), squeeze=False)
    for ax, report in zip(axes[0], reports):
        for label, values in report["fresh_psi"].items():
            row = next(r for r in report["rows"] if r["design"] == label)
            values = np.sort(values)
            ax.plot(np.arange(1, values.size + 1), values, "--" if label == "nominal" else "-",
                    label=f"{label} (mean {row['mean']:.3f}, worst {row['worst']:.3f})")
        ax.set(xlabel=f"fresh sample, sorted ({FRESH}, seed 1)", ylabel="Psi_D", title=report["case"])
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def fresh_curves(report: dict) -> None:
    """Each design's Psi at the fresh samples, for the picture."""
    from oed.core.problem import Trajectories
    from oed.design import robust as rb

    fresh = rb.fresh_samples(report["problem"], seed=1, count=FRESH)
    report["fresh_psi"] = {}
    nominal_traj = None
    for label, result in report["results"].items():
        report["fresh_psi"][label] = rb.sample_values(report["problem"], result.plan.trajectories, fresh)[:, 0]
        nominal_traj = result.robust["nominal_trajectories"]
    report["fresh_psi"]["nominal"] = rb.sample_values(report["problem"], Trajectories(
        np.array(nominal_traj["times"]), np.array(nominal_traj["positions"])), fresh)[:, 0]


def main(argv=None) -> int:
    from oed.design.search import SearchOptions
    from oed.study import client as dask_client

    global SAMPLES, FRESH, STARTS, REFERENCE_STARTS
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="4 planning and 16 fresh samples, 10 starts")
    parser.add_argument("--only", default=None, help="one part: fig2a, table1 (both boxes) or static")
    parser.add_argument("--workers", type=int, default=None, help="Psi* at the fresh samples on a local Dask "
                        "cluster of this many workers (the design runs stay in this process)")
    parser.add_argument("--json", default=None, help="write the table as JSON here")
    parser.add_argument("--picture", default=str(ROOT / "docs" / "images" / "robust.png"))
    args = parser.parse_args(argv)
    if args.quick:
        SAMPLES, FRESH, STARTS, REFERENCE_STARTS = {k: 4 for k in SAMPLES}, 16, 10, 6
    logging.basicConfig(level=logging.WARNING)
    search = SearchOptions(starts=STARTS, followed=min(20, STARTS), polish=1)
    print(f"K = {SAMPLES} planning samples, {FRESH} fresh, {STARTS} starts per global phase, {REFERENCE_STARTS} "
          "per Psi* at a fresh sample", flush=True)
    out = {"settings": {"samples": SAMPLES, "fresh": FRESH, "starts": STARTS, "reference_starts": REFERENCE_STARTS},
           "cases": []}
    if args.only in (None, "static"):
        out["static"] = static_cost((4,) if args.quick else STATIC_SAMPLES)
        print(static_table(out["static"]), flush=True)
    reports = []
    chosen = [n for n in CASES if args.only is None or n.startswith(args.only)]
    with contextlib.ExitStack() as stack:
        client = stack.enter_context(dask_client(workers=args.workers)) if args.workers and chosen else None
        for name in chosen:
            path, extra, box, designs = CASES[name]
            report = run_case(name, path, extra, box, designs, search, client)
            fresh_curves(report)
            print(table(report), flush=True)
            reports.append(report)
            out["cases"].append({"case": name, "box": box, "samples": report["samples"], "rows": report["rows"]})
            if args.json:  # after every case: a run cut short keeps what finished
                Path(args.json).write_text(json.dumps(out, indent=1))
    if args.picture and reports:
        picture(reports, Path(args.picture))
        print(f"wrote {args.picture}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
