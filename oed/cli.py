"""The `oed` command line: plugins, evaluate, plot, run, study."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from oed.errors import InputError, OedError


def _print_matrix(name: str, m: np.ndarray) -> None:
    print(f"{name} =")
    for row in m:
        print("  [" + "  ".join(f"{v: .6e}" for v in row) + "]")


def cmd_plugins(args) -> int:
    from oed.plugins import KINDS, registry

    reg = registry()
    for kind in KINDS:
        print(f"{kind}:")
        if not reg.entries[kind]:
            print("  (none)")
        for name, entry in sorted(reg.entries[kind].items()):
            doc = (getattr(entry.factory, "__doc__", "") or "").strip().splitlines()
            summary = doc[0] if doc else ""
            print(f"  {name:<20} plugin '{entry.plugin}' from {entry.package}   {summary}")
    return 0


def _load(path: str, sensors_needed: bool = False):
    """The case, with its [design] table checked too (a typo there must not wait for `oed run`)."""
    from oed.case import load_case
    from oed.design import design_settings, optimizer_from_case

    case = load_case(path)
    if sensors_needed and not case.sensors:
        raise InputError("sensors", "no [[sensors]] given: the FIM needs at least one sensor")
    if case.design:  # the table alone: whether its solver is installed matters to `oed run` only
        design_settings(case, geometry=False)
        optimizer_from_case(case, progress=False)
    return case


def _output_file(path: str):
    from pathlib import Path

    out = Path(path)
    if out.is_dir():
        raise InputError("--output", f"{path} is a folder; give a file name such as {out / 'plot.png'}")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError("--output", f"cannot create the folder {out.parent} ({exc.strerror})") from None
    return out


def cmd_evaluate(args) -> int:
    from oed.evaluation import evaluate_case

    case = _load(args.case, sensors_needed=True)
    evaluation, _ = evaluate_case(case)
    if args.json:
        print(json.dumps({"case": case.name, **evaluation.to_dict()}))
        return 0
    print(f"case: {case.title}")
    print(f"discretization: {evaluation.discretization}")
    print(f"theta: {case.theta.tolist()}   horizon: [0, {case.horizon}]   sensors: {len(case.sensors)}   "
          f"actuators: {len(case.actuators)}")
    _print_matrix("FIM", evaluation.fim)
    for name, value in evaluation.criteria.items():
        print(f"  {name:<7} = {'singular FIM' if value is None else f'{value:.6g}'}")
    print(f"({evaluation.seconds:.2f} s)")
    return 0


def cmd_plot(args) -> int:
    from oed.plotting import plot_field_and_paths

    case = _load(args.case)
    if args.time is not None and not 0 <= args.time <= case.horizon:
        raise InputError("--time", f"must lie in [0, {case.horizon}] (the horizon), got {args.time}")
    args.output = _output_file(args.output)
    solution = case.solve()
    plot_field_and_paths(solution, case.sensors, case.actuators, time=args.time, title=case.title, out=args.output)
    print(f"wrote {args.output}")
    return 0


def cmd_run(args) -> int:
    from pathlib import Path

    from oed.case import load_case
    from oed.design import optimizer_from_case, problem_from_case
    from oed.plotting import plot_design

    case = load_case(args.case)
    if args.criterion is not None:  # compare criteria on one case without editing it
        case.design["criterion"] = args.criterion
        case.title = f"{case.title} [run with criterion {args.criterion}]"
    out = Path(args.output or Path("results") / (case.name + (f"_{args.criterion}" if args.criterion else "")))
    if out.exists() and not out.is_dir():
        raise InputError("--output", f"{out} is a file; give a folder for the results")
    progress = not args.quiet
    optimizer = optimizer_from_case(case, progress=progress)
    reason = getattr(optimizer, "unavailable_reason", lambda: None)()
    if reason:  # before the PDE solve
        raise InputError("design.transcription.solver", reason)
    problem = problem_from_case(case, progress=progress)
    solution = problem.solution
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError("--output", f"cannot create the folder {out} ({exc.strerror})") from None

    def save_start(design, report):  # an interrupted run keeps every finished start
        design.save(out / "starts", stem=f"start{report['start']}")

    from oed.plugins import accepts

    extra = {"on_start": save_start} if accepts(optimizer.optimize, "on_start") else {}
    try:
        design = optimizer.optimize(problem, **extra)
    except KeyboardInterrupt:
        print(f"oed: interrupted before any start finished; finished starts (if any) are in {out / 'starts'}",
              file=sys.stderr)
        return 130
    files = design.save(out)
    files["png"] = out / "design.png"
    plot_design(solution, design, case.actuators, title=case.title, out=files["png"])
    summary = {"case": case.name, **design.to_dict(), "files": {k: str(v) for k, v in files.items()}}
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"case: {case.title}")
    print(f"status: {design.status} ({design.iterations} iterations; optimal: {design.optimal})")
    print(f"criterion {design.criterion}: high fidelity {design.criteria_hifi[design.criterion]:.6g}, "
          f"NLP {design.criteria_nlp[design.criterion]:.6g}")
    for name in design.criteria_hifi:
        print(f"  {name:<7} hifi {_fmt(design.criteria_hifi[name])}   nlp {_fmt(design.criteria_nlp[name])}")
    spread = design.info.get("spread")
    if spread:
        print(f"starts: {spread['optimal_starts']}/{spread['starts']} optimal; best {spread['best']:.6g}, "
              f"worst {spread['worst']:.6g}")
    for a, b, gap in design.coinciding():
        print(f"sensors {a} and {b} share a trajectory (never more than {gap:.2g} apart)")
    sharing = [r for r in design.starts if r.get("optimal") and r.get("shared_trajectories")]
    if sharing and not design.coinciding():
        print(f"no two sensors share the best trajectories; {len(sharing)} other optimal start(s) have a shared "
              f"trajectory, best of them {min(r['criterion_hifi'] for r in sharing):.6g}")
    info = design.info
    if "surrogate" in info:
        sur = info["surrogate"]
        print(f"surrogate of g: Chebyshev degree {sur['degree']}, rank {sur['rank']}, max relative error {sur['max_rel_error']:.2e} "
              f"against the PDE solution ({sur['check_points']} check points)")
    if "collocation" in info:
        col = info["collocation"]
        print(f"collocation: {col['scheme']}, {col['nfe']} elements x {col['ncp']} points")
    if "nlp_size" in info:
        print(f"NLP: {info['nlp_size']['variables']} variables, {info['nlp_size']['constraints']} constraints "
              f"({info.get('solver', '?')})")
    for key, value in info.items():
        if key not in ("surrogate", "collocation", "nlp_size", "solver", "spread"):
            _print_info(key, value)
    print("timings [s]: " + ", ".join(f"{k} {v:.2f}" for k, v in design.timings.items()))
    print("wrote " + ", ".join(str(v) for v in files.values()))
    return 0


def cmd_study(args) -> int:
    from oed.study import main as study_main

    return study_main(args)


def _print_info(key: str, value) -> None:
    """A plugin's extra report, one line per table; lists inside tables are left to design.json."""
    if not isinstance(value, dict):
        print(f"{key}: {value}")
        return
    scalars = [f"{k} {_fmt(float(v)) if isinstance(v, (float, np.floating)) else v}" for k, v in value.items()
               if v is None or isinstance(v, (str, int, float, bool, np.generic))]
    if scalars:
        print(f"{key}: " + ", ".join(scalars))
    for k, v in value.items():
        if isinstance(v, dict):
            _print_info(f"{key}.{k}", v)


def _fmt(value) -> str:
    return "n/a" if value is None else f"{value:.6g}"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="oed", description="Optimal experiment design for PDE systems")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("plugins", help="list every model, criterion, vehicle, transcription and solver")
    p.set_defaults(func=cmd_plugins)
    p = sub.add_parser("evaluate", help="FIM and criteria of the sensors in a case file")
    p.add_argument("case")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_evaluate)
    p = sub.add_parser("plot", help="draw the field with the sensor and actuator paths")
    p.add_argument("case")
    p.add_argument("-o", "--output", default="oed-plot.png")
    p.add_argument("--time", type=float, default=None, help="time of the field shown (default: final)")
    p.set_defaults(func=cmd_plot)
    p = sub.add_parser("run", help="optimize the design of a case file and re-check it at high fidelity")
    p.add_argument("case")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("-o", "--output", default=None, help="output folder (default results/CASE)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress messages")
    p.add_argument("--criterion", default=None, help="override design.criterion (D, A, E, turing, or a plugin's)")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("study", help="run a sweep of cases on Dask and gather their results in one table")
    from oed.study import add_arguments as add_study_arguments

    add_study_arguments(p)
    p.set_defaults(func=cmd_study)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except InputError as exc:
        print(f"oed: error: {exc}", file=sys.stderr)
        return 2
    except OedError as exc:
        print(f"oed: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("oed: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
