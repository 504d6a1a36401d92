"""Table 1 of section 6.2: the 15 cells (5 sensor setups x 1, 2, 3 free actuators), side by side, timed.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_table1.py            # the case files as they are
    python benchmarks/bench_table1.py --planner reduced_space                            # another planner, same cells
    python benchmarks/bench_table1.py --quick                                            # coarse grid, 1 start (a test)
    python benchmarks/bench_table1.py --no-search                                        # the planner's starts only
    python benchmarks/bench_table1.py --workers 1                                        # one cell after the other

Each cell runs the global phase first (`oed.design.search`: 200 seeded starts on the cheap model, the landscape) and
the case's planner polishes its best distinct few (those within `polish_within` of the best); where there is no
cheap model yet (setups 4 and 5: the given sensors move) the planner's own multi-start runs, as with
`--no-search` everywhere.

Each cell is what `oed run cases/table1/<cell>.toml` does (the case's planner and
starts, re-check at high fidelity, design.json/png into OUT/<cell>/). The cells are tasks on a local Dask
cluster of `--workers` processes (default 2; the same numbers as one after the other in this process with
`--workers 1`: every cell is seeded and runs in one process), the most expensive first. Written: OUT/table.json (every number) and
OUT/table.md (the table against the paper's, the scale-free comparisons, the
time split). Speed is reported as wall seconds per cell and per stage, and as
multiples of one PDE + sensitivities solve with one actuator measured first in
the same run (the unit, best of 3).

The paper's values are the case files' [published] values (Table 1). Its FIM is scaled differently from
eq. 8 as printed (ours gives Psi < 0 here), and any constant factor c in M
shifts every Psi_D by -3 log c, so only differences between cells and the
ranking are compared.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

SETUPS = (1, 2, 3, 4, 5)
ACTUATORS = (1, 2, 3)


def cell_path(setup: int, actuators: int) -> Path:
    return ROOT / "cases" / "table1" / f"case{setup}_{actuators}act.toml"


def load(path: Path, planner: str | None, planner_options: dict, quick: bool):
    from oed.cases.case import case_from_dict, parse_toml, read_design

    data = parse_toml(path.read_text(), str(path))
    if quick:  # a coarse grid and one start: the whole flow in seconds (the test of this script)
        data["model"].update(nx=14, nt=24)
        data["design"]["planner"] = {**data["design"].get("planner", {}), "starts": 1}
        if data["design"]["planner"].get("name", "pyomo_modal") == "pyomo_modal":
            data["design"]["planner"].update(modes=12, nfe=4, polish_segments=6)
    if planner:
        data["design"]["planner"] = {"name": planner, **planner_options}
    elif planner_options:
        data["design"]["planner"] = {**data["design"].get("planner", {}), **planner_options}
    case = case_from_dict(data, name=path.stem)
    read_design(case, case.registry)
    return case


def run_cell(setup: int, actuators: int, out: Path, planner: str | None, planner_options: dict, quick: bool,
             search=None, client=None) -> dict:
    import oed
    from oed.design.multistart import optimize

    path = cell_path(setup, actuators)
    clock, cpu = time.perf_counter(), time.process_time()
    case = load(path, planner, planner_options, quick)
    problem = oed.design_problem(case)
    chosen = oed.build_planner(case)
    result = optimize(problem, chosen, search=search, client=client)
    wall_design, cpu_design = time.perf_counter() - clock, time.process_time() - cpu
    folder = out / path.stem
    folder.mkdir(parents=True, exist_ok=True)
    result.save(folder)
    oed.plot_result(problem, result, folder / "design.png", title=case.title)
    plan = result.plan
    spread = result.info.get("spread", {})
    info = plan.info
    return {
        "cell": path.stem, "setup": setup, "actuators": actuators,
        "planner": case.design.planner.name,
        "psi_hifi": plan.value_hifi, "paper": case.published["value"],
        "status": plan.status, "optimal": plan.optimal,
        "projected_gradient_norm": info.get("projected_gradient_norm"),
        "relative_gradient": info.get("reduced_space", {}).get("relative_gradient"),
        "reduced_model": info.get("reduced_model"),
        "spread": spread, "wall_seconds": wall_design, "cpu_seconds": cpu_design, "pde_solves": problem.stats["pde_solves"],
        "timings": {k: round(v, 3) for k, v in result.timings.items()},
        "starts": [{"psi_hifi": r.criterion_hifi, "status": r.status} for r in result.starts],
        "constraints": info.get("constraints"),
        "landscape": None if result.landscape is None else {
            "line": result.landscape.describe(), "starts": result.landscape.starts,
            "best_share": result.landscape.best_share, "seconds": result.landscape.seconds,
            "refinement": result.landscape.to_dict()["refinement"],
            "optima": [{"psi": o.psi, "count": o.count} for o in result.landscape.optima]},
    }


def unit_seconds(quick: bool) -> float:
    """One PDE + sensitivities solve with one actuator on a cell's grid, best of 3."""
    case = load(cell_path(1, 1), None, {}, quick)
    best = math.inf
    for _ in range(3):
        clock = time.perf_counter()
        case.solve()
        best = min(best, time.perf_counter() - clock)
    return best


def comparisons(rows: list[dict]) -> dict:
    """Differences between cells and rankings, ours against the paper's (scale-free, see the module docstring)."""
    ours = {(r["setup"], r["actuators"]): r["psi_hifi"] for r in rows}
    paper = {(r["setup"], r["actuators"]): r["paper"] for r in rows}  # [published] of the case files
    out = {"actuator_steps": [], "setup_offsets": [], "monotone": {}, "ranking": {}, "stacking": []}
    # The field is linear in the source: k actuators on one path give M = k^2 M_1, so any k-actuator optimum
    # has Psi_D <= Psi_D(1 actuator) - 6 log k, in any scaling of M (a check of ours and of the paper's values).
    for s in SETUPS:
        for a in ACTUATORS[1:]:
            if (s, 1) in ours and (s, a) in ours:
                out["stacking"].append({"setup": s, "actuators": a, "ours": ours[s, a],
                                        "bound": ours[s, 1] - 6 * math.log(a), "paper": paper[s, a],
                                        "paper_bound": paper[s, 1] - 6 * math.log(a)})
    for s in SETUPS:
        if all((s, a) in ours for a in ACTUATORS):
            values = [ours[s, a] for a in ACTUATORS]
            out["monotone"][s] = bool(values[1] < values[0] and values[2] < values[1])
            for a in (2, 3):
                out["actuator_steps"].append({"setup": s, "step": f"{a} - {a - 1}", "ours": ours[s, a] - ours[s, a - 1],
                                              "paper": paper[s, a] - paper[s, a - 1]})
    for a in ACTUATORS:
        present = [s for s in SETUPS if (s, a) in ours]
        if 1 in present:
            for s in present:
                if s != 1:
                    out["setup_offsets"].append({"actuators": a, "setup": f"{s} - 1", "ours": ours[s, a] - ours[1, a],
                                                 "paper": paper[s, a] - paper[1, a]})
        if len(present) > 1:
            ranked_ours = sorted(present, key=lambda s: ours[s, a])
            ranked_paper = sorted(present, key=lambda s: paper[s, a])
            out["ranking"][a] = {"ours": ranked_ours, "paper": ranked_paper, "agree": ranked_ours == ranked_paper}
    return out


def stage_split(timings: dict, wall: float) -> dict:
    """The wall time of a cell by stage: the planner's own timings (setup = the NLP build; polish_* = the
    reduced-space polish; pde, adjoint = the PDE and adjoint solves of a reduced-space planner), without the
    driver's summary `pde` (all PDE time, already inside the stages) and the setup's sub-items; other = the rest
    (the high-fidelity re-check's bookkeeping, saving, plotting)."""
    summary = "polish_pde" in timings or "ipopt" in timings  # a polished plan: `pde` repeats polish_pde
    parts = {k: v for k, v in timings.items() if not k.startswith("setup.") and not (k == "pde" and summary)}
    parts["other"] = max(wall - sum(parts.values()), 0.0)
    return parts


def markdown(rows: list[dict], comp: dict, meta: dict) -> str:
    by = {(r["setup"], r["actuators"]): r for r in rows}
    lines = [f"# Table 1, reproduced ({meta['planner']})", "",
             f"`{meta['command']}` on {meta['date']} ({meta['machine']}); one PDE + sensitivities solve = "
             f"{meta['unit_seconds']:.3f} s; total wall {meta['total_seconds']:.0f} s on {meta.get('workers', 1)} "
             f"worker(s); 1-minute load average {meta.get('load_average', ['?'])[0]} before, "
             f"{meta.get('load_average', ['?', '?'])[-1]} after.", "",
             "Psi_D at high fidelity (the paper's value in brackets; its FIM is scaled differently, so compare "
             "differences):", "",
             "| actuators | " + " | ".join(f"case {s}" for s in SETUPS) + " |",
             "|---|" + "---|" * len(SETUPS)]
    for a in ACTUATORS:
        cells = []
        for s in SETUPS:
            r = by.get((s, a))
            cells.append("-" if r is None else f"{r['psi_hifi']:.4f} ({r['paper']:g})")
        lines.append(f"| {a} | " + " | ".join(cells) + " |")
    lines += ["", "Scale-free: Psi(k actuators) - Psi(k - 1) per setup, ours and the paper's:", "",
              "| setup | step | ours | paper |", "|---|---|---|---|"]
    lines += [f"| {d['setup']} | {d['step']} | {d['ours']:.3f} | {d['paper']:.3f} |" for d in comp["actuator_steps"]]
    lines += ["", "Psi(setup k) - Psi(setup 1) at the same number of actuators:", "",
              "| actuators | setups | ours | paper |", "|---|---|---|---|"]
    lines += [f"| {d['actuators']} | {d['setup']} | {d['ours']:.3f} | {d['paper']:.3f} |" for d in comp["setup_offsets"]]
    lines += ["", "Ranking of the setups (best first) per number of actuators:", ""]
    for a, rk in comp["ranking"].items():
        lines.append(f"- {a} actuator(s): ours {rk['ours']}, paper {rk['paper']} ({'same' if rk['agree'] else 'differs'})")
    lines += ["", "k actuators stacked on the 1-actuator design reach Psi(1) - 6 log k in any scaling of M; where a "
              "k-actuator value is above that bound, stacking beats it:", "",
              "| setup | actuators | ours | bound from ours | paper | bound from the paper's |", "|---|---|---|---|---|---|"]
    lines += [f"| {d['setup']} | {d['actuators']} | {d['ours']:.4f}{' (above)' if d['ours'] > d['bound'] + 1e-4 else ''} | "
              f"{d['bound']:.4f} | {d['paper']:g}{' (above)' if d['paper'] > d['paper_bound'] + 1e-4 else ''} | "
              f"{d['paper_bound']:.4f} |" for d in comp["stacking"]]
    lines += ["", "Psi decreases with every added actuator: "
              + ", ".join(f"setup {s}: {'yes' if v else 'NO'}" for s, v in comp["monotone"].items()), "",
              "Per cell: status, projected-gradient norm (relative to |grad Psi|), distinct local optima among the "
              "optimal starts, wall time and its split:", "",
              "| cell | status | pgn (rel.) | optima / starts | reduced model: NLP g error, FIM error | wall s | x PDE | "
              "stages [s] |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        sp = r["spread"]
        rm = r.get("reduced_model") or {}
        model = (f"{rm.get('nlp_g_error', float('nan')):.1e}, {rm.get('fim_error', float('nan')):.1e}"
                 if rm else "-")
        stages = ", ".join(f"{k} {v:.1f}" for k, v in stage_split(r["timings"], r["wall_seconds"]).items() if v >= 0.05)
        pgn = r["projected_gradient_norm"]
        rel = r["relative_gradient"]
        lines.append(f"| {r['cell']} | {r['status']} | {pgn:.1e} ({rel:.1e}) | {sp.get('distinct_optima', '?')} / "
                     f"{sp.get('optimal_starts', '?')} | {model} | {r['wall_seconds']:.1f} | "
                     f"{r['wall_seconds'] / meta['unit_seconds']:.0f} | {stages} |"
                     if pgn is not None else f"| {r['cell']} | {r['status']} | - | - | {model} | "
                     f"{r['wall_seconds']:.1f} | | {stages} |")
    if any(r.get("landscape") for r in rows):
        lines += ["", "The global phase per cell (cheap model; starts, distinct optima, share of the best basin, the "
                  "best few Psi with their counts, the control grid's refinement K -> 2K):", ""]
        lines += [f"- {r['cell']}: {r['landscape']['line']}" for r in rows if r.get("landscape")]
    totals: dict = {}
    for r in rows:
        for k, v in stage_split(r["timings"], r["wall_seconds"]).items():
            totals[k] = totals.get(k, 0.0) + v
    cpu = sum(r.get("cpu_seconds", 0.0) for r in rows)
    lines += ["", f"All {len(rows)} cells: {sum(r['wall_seconds'] for r in rows):.0f} s of design wall time "
              f"({cpu:.0f} s of CPU time in the processes that ran them), by stage: "
              + ", ".join(f"{k} {v:.0f} s" for k, v in sorted(totals.items(), key=lambda kv: -kv[1])) + "."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--planner", default=None, help="override the case files' planner")
    parser.add_argument("--option", action="append", default=[], help="planner option key=value (JSON value)")
    parser.add_argument("--cells", default="", help="e.g. 1x1,3x2 (setup x actuators); default all 15")
    parser.add_argument("--quick", action="store_true", help="coarse grid and one start: seconds, for the test")
    parser.add_argument("-o", "--output", default=str(ROOT / "results" / "table1"))
    parser.add_argument("--render", action="store_true", help="only rewrite OUT/table.md from OUT/table.json")
    parser.add_argument("--no-search", action="store_true", help="the planner's own starts only (no global phase)")
    parser.add_argument("--starts", type=int, default=None, help="the global phase's starts (default 200)")
    parser.add_argument("--seed", type=int, default=None, help="the global phase's seed (default 0)")
    parser.add_argument("--workers", type=int, default=None, help="cells run as tasks on this many local Dask "
                        "workers (default 2; 1, and the default with --quick: one after the other in this process)")
    args = parser.parse_args(argv)
    if args.render:
        data = json.loads((Path(args.output) / "table.json").read_text())
        (Path(args.output) / "table.md").write_text(markdown(data["cells"], comparisons(data["cells"]), data["meta"]))
        return 0
    logging.getLogger("oed").setLevel(logging.WARNING)
    options = {}
    for item in args.option:
        key, _, value = item.partition("=")
        options[key] = json.loads(value)
    cells = [(s, a) for s in SETUPS for a in ACTUATORS]
    if args.cells:
        cells = [tuple(int(v) for v in c.split("x")) for c in args.cells.split(",")]
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    from oed.design.search import SearchOptions

    given = {k: v for k, v in (("starts", args.starts), ("seed", args.seed)) if v is not None}
    # --quick (the test of this script) keeps the planner's own starts unless --starts asks for a global phase
    search = None if args.no_search or (args.quick and not given) else SearchOptions(**given)
    if args.workers is None:
        args.workers = 1 if args.quick else 2
    load_before = os.getloadavg()[0]
    unit = unit_seconds(args.quick)
    total = time.perf_counter()
    rows = []

    def report(row):
        print(f"{row['cell']:<12} {row['planner']:<14} Psi_D {row['psi_hifi']:9.4f} (paper {row['paper']:g})  "
              f"pgn {row['projected_gradient_norm'] if row['projected_gradient_norm'] is None else format(row['projected_gradient_norm'], '.1e')}  "
              f"{row['spread'].get('distinct_optima', '?')} optima  {row['wall_seconds']:.1f} s "
              f"(CPU {row['cpu_seconds']:.1f} s)", flush=True)

    if args.workers <= 1:
        for s, a in cells:
            rows.append(run_cell(s, a, out, args.planner, options, args.quick, search))
            report(rows[-1])
    else:
        from distributed import as_completed

        from oed.study import client as dask_client

        # the most expensive cells first (more actuators; setups 4 and 5 have no global phase), so that the last
        # task to finish is a short one
        order = sorted(cells, key=lambda c: (-c[1], c[0] in (4, 5)))
        with dask_client(workers=args.workers) as client:
            futures = {client.submit(run_cell, s, a, out, args.planner, options, args.quick, search,
                                     pure=False, key=f"cell-{s}x{a}"): (s, a) for s, a in order}
            done = {}
            for future in as_completed(futures):
                done[futures[future]] = future.result()
                report(done[futures[future]])
        rows = [done[c] for c in cells]
    meta = {"command": "python benchmarks/bench_table1.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "date": time.strftime("%Y-%m-%d %H:%M"), "unit_seconds": unit, "total_seconds": time.perf_counter() - total,
            "machine": f"{platform.machine()}, Python {platform.python_version()}",
            "planner": args.planner or "the case files' planner", "workers": args.workers,
            "load_average": [round(load_before, 2), round(os.getloadavg()[0], 2)],
            "search": None if search is None else search.__dict__}
    comp = comparisons(rows)
    (out / "table.json").write_text(json.dumps({"meta": meta, "cells": rows, "comparisons": comp}, indent=1,
                                               default=float))
    (out / "table.md").write_text(markdown(rows, comp, meta))
    print(f"total {meta['total_seconds']:.0f} s on {args.workers} worker(s), load average {meta['load_average']}; wrote {out / 'table.md'} and {out / 'table.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
