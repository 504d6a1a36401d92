"""The `oed` command line (plugins, evaluate, plot, run, online, study): a thin layer over `oed.api`.

Exit status: 0 done, 1 a solver or plugin failed (or a write failed), 2 bad
input (one line naming the field), 130 interrupted (what finished is kept).

(Over 400 lines: the parser, the text each command prints and the one place every error becomes its exit
status belong to the command; `oed plot` and the robust-design options are `oed.plot_commands` and
`oed.robust_commands`, `oed study` is `oed.study.cli`.)
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from contextlib import nullcontext
from pathlib import Path

from oed.io.interrupt import ignore_signals, interrupted_quietly, sigterm_as_interrupt, signals_ignored

# The modules below take seconds to load on a busy machine: a Ctrl-C meanwhile ends the command with one line
# ("oed: interrupted", exit 130; nothing is written yet) instead of a traceback, when this is the `oed` command
# (not a module another program imports).
AS_COMMAND = __name__ == "__main__" or Path(sys.argv[0]).name == "oed"
with interrupted_quietly() if AS_COMMAND else nullcontext():
    import numpy as np

    import oed
    from oed._version import __version__
    from oed.cases.case import read_case_text
    from oed.closedloop.experiment import FROM_CASE
    from oed.closedloop.online_run import run_online
    from oed import robust_commands
    from oed.design.robust import describe as describe_robust
    from oed.errors import InputError, Interrupted, OedError
    from oed.io.progress import ProgressBar
    from oed.io.storage import dumps
    from oed.plot_commands import DEFAULT_PLOT, add_plot_arguments, cmd_plot  # noqa: F401 (oed.cli.DEFAULT_PLOT)
    from oed.plotting import FigureWriter
    from oed.plugins import KINDS, discover
    from oed.study import client as dask_client
    from oed.study.cli import add_arguments as add_study_arguments
    from oed.study.cli import main as study_main

log = logging.getLogger("oed")


def _print_matrix(name: str, m: np.ndarray) -> None:
    print(f"{name} =")
    for row in m:
        print("  [" + "  ".join(f"{v: .6e}" for v in row) + "]")


def _json(obj) -> str:
    return dumps(obj, note=True)  # strict: non-finite numbers as null, listed under "non_finite"


def cmd_plugins(args) -> int:
    reg = discover()  # strict: the listing of plugins names a broken one instead of leaving it out
    for kind in KINDS:
        print(f"{kind}:")
        if not reg.entries[kind]:
            print("  (none)")
        for name, entry in sorted(reg.entries[kind].items()):
            print(f"  {name:<20} plugin '{entry.plugin}' from {entry.package}   {entry.summary}")
    return 0


def cmd_evaluate(args) -> int:
    case = oed.load_case(args.case)
    if args.robust_seed is not None or args.result is not None:
        return robust_commands.evaluate(args, case)
    evaluation = oed.evaluate(case)
    if args.json:
        print(_json({"case": case.name, **evaluation.to_dict()}))
        return 0
    print(f"case: {_safe(case.title)}")
    print(f"discretization: {evaluation.discretization}")
    print(f"theta: {case.theta.tolist()}   horizon: [0, {case.horizon}]   sensors: {len(case.sensors)}   "
          f"actuators: {len(case.actuators)}")
    _print_matrix("FIM", evaluation.fim)
    if evaluation.rank < evaluation.fim.shape[0]:
        print(f"FIM rank {evaluation.rank} of {evaluation.fim.shape[0]}: singular (these sensors cannot identify "
              f"every parameter)")
    _print_error(evaluation.error, evaluation.fim)
    for name, value in evaluation.criteria.items():
        print(f"  Psi_{name:<6} = {'singular FIM' if value is None else f'{value:.6g}'}"
              f"{_plus_minus(evaluation.error, name, value)}")
    print(f"({evaluation.seconds:.2f} s)")
    return 0


def _print_error(error, fim) -> None:
    """The estimated error of a FIM against the converged model's (`oed.core.fim_error`), in one line."""
    if error is None:
        print("error: not estimated (the model offers no estimate of its discretization error here)")
        return
    print(f"error against the converged model: FIM entries up to {float(np.max(error.relative(fim))):.2g} of "
          f"sqrt(M_ii M_jj) ({_safe(error.method)}; {error.seconds:.2f} s)")


def _plus_minus(error, name: str, value) -> str:
    bound = None if error is None or value is None else error.criteria.get(name)
    return "" if bound is None else f" +- {bound:.2g}"


def cmd_run(args) -> int:
    _check_run_flags(args)
    case, result, files = _run_case(args)
    code = 130 if result.interrupted else 0
    if args.json:
        print(_json(oed.summary(case, result, files)))
        return code
    _print_run(case, result, files)
    return code


def _check_run_flags(args) -> None:
    """The `oed run` flags that contradict each other, refused naming one of them."""
    if args.workers is not None and args.scheduler:
        raise InputError("--workers", "sizes the local cluster; with --scheduler the cluster has its own workers")
    if args.no_search and args.search:
        raise InputError("--no-search", "turns off the global phase that --search asks for: give one of them")
    if args.no_search and (args.starts is not None or args.seed is not None or args.workers is not None
                           or args.scheduler):
        flag = next(f for f, v in (("--starts", args.starts), ("--seed", args.seed), ("--workers", args.workers),
                                   ("--scheduler", args.scheduler)) if v is not None)
        raise InputError(flag, "sets the global phase, which --no-search turns off")


def _run_case(args):
    """`oed.run` of the case: (case, result, files), on a Dask cluster when --workers or --scheduler asks."""
    # the case's [design.search] (on by default) with the command line's --starts / --seed / --no-search over it
    search = {"starts": args.starts, "seed": args.seed, "enabled": False if args.no_search else None}
    with FigureWriter() as figures:  # first: its helper process imports matplotlib while the design runs
        run = dict(criterion=args.criterion, overwrite=args.overwrite, command=["oed", *args.argv], search=search,
                   figures=figures, certify=_certify_request(args))
        if not args.no_search and (args.workers is not None or args.scheduler):
            with dask_client(workers=args.workers, scheduler=args.scheduler) as client:
                return oed.run(args.case, args.output, **run, client=client)
        return oed.run(args.case, args.output, **run)


def _print_run(case, result, files) -> None:
    """`oed run`'s report: how the design was found, its criteria at both fidelities, the planner's extras."""
    plan = result.plan
    print(f"case: {_safe(case.title)}")
    if result.interrupted:
        print(f"interrupted: the best of {len(result.starts)} finished start(s) is kept")
    if result.landscape is not None:
        print(result.landscape.describe())
    if result.robust is not None:
        print(describe_robust(result.robust))
    print(f"status: {plan.status} ({plan.iterations} iterations; optimal: {plan.optimal})")
    _print_polish(result.polish)
    value = plan.criteria_hifi.get(plan.criterion)
    print(f"criterion {plan.criterion}: high fidelity Psi_{plan.criterion} = {_fmt(value)}"
          f"{_plus_minus(result.error, plan.criterion, value)}, model {_fmt(plan.criteria_model.get(plan.criterion))}")
    _print_error(result.error, plan.fim_hifi)
    for name in plan.criteria_hifi:
        print(f"  {name:<7} hifi {_fmt(plan.criteria_hifi[name])}{_plus_minus(result.error, name, plan.criteria_hifi[name])}"
              f"   model {_fmt(plan.criteria_model.get(name))}")
    _print_starts(result, plan)
    _print_plan_info(plan)
    if result.certificate is not None:
        print(result.certificate.describe())
    print("timings [s]: " + ", ".join(f"{k} {v:.2f}" for k, v in result.timings.items()))
    print("wrote " + ", ".join(str(v) for v in files.values()))


def _print_polish(polish) -> None:
    """Which polish the design had: the global phase's own (no NLP built), or why the planner's NLP."""
    if polish is not None and polish.by == "global phase":
        print(f"polish: {polish.method}, {polish.segments} segments, {polish.iterations} iterations "
              f"({polish.message}); no NLP built: the cheap model is the high-fidelity one and the knots express "
              "the whole problem")
    elif polish is not None and polish.why:
        print(f"polish: the planner's NLP ({polish.why})")


def _print_starts(result, plan) -> None:
    """The spread over the starts, and the vehicles that share a trajectory."""
    spread = result.info.get("spread")
    if spread and spread.get("best") is not None:
        distinct = f"; {spread['distinct_optima']} distinct local optima" if "distinct_optima" in spread else ""
        print(f"starts: {spread['optimal_starts']}/{spread['starts']} optimal; best {spread['best']:.6g}, "
              f"worst {spread['worst']:.6g}{distinct}")
    for a, b, gap in plan.coinciding():
        print(f"{_safe(a)} and {_safe(b)} share a trajectory (never more than {gap:.2g} apart)")
    sharing = [r for r in result.starts if r.optimal and r.shared_trajectories]
    if sharing and not plan.coinciding():
        print(f"no two vehicles share the best trajectories; {len(sharing)} other optimal start(s) have a shared "
              f"trajectory, best of them {min(r.criterion_hifi for r in sharing):.6g}")


def _print_plan_info(plan) -> None:
    """The planner's own lines on the plan (`Plan.details`: its model, discretization, NLP size), then every other
    table of its info as design.json keeps it (`Plan.stored_info`: a plan taken as found says so)."""
    for line in plan.details.lines:
        print(line)
    for key, value in plan.stored_info().items():
        if key not in plan.details.told:
            _print_info(key, value)


def _certify_request(args):
    """`oed run`'s certificate: --certify (on, with the case's [design.certify] options), --certify-refine K (on,
    refined K times), neither (as the case says)."""
    if args.certify_refine is not None:
        return {"refine": args.certify_refine}
    return True if args.certify else FROM_CASE


def cmd_online(args) -> int:
    shown = []  # segments printed as they finished (the summary prints the rest: those of a resumed run's past)

    def progress(segment) -> None:
        if args.json:  # stdout holds the JSON only: segments are progress on stderr
            log.info(_segment_line(segment))
        else:
            print(_segment_line(segment), flush=True)
            shown.append(segment.t)

    # the first plan: the case's [design.search] as `oed run` reads it, or the planner's own starts only
    result = run_online(args.case, args.output, seed=args.seed, resume=args.resume, overwrite=args.overwrite,
                        command=["oed", *sys.argv[1:]] if sys.argv[1:] else None, plot=not args.no_plot,
                        on_segment=progress, search=None if args.no_search else FROM_CASE)
    code = 130 if result.interrupted else 0
    summary = result.summary
    if args.json:
        print(_json(summary))
        return code
    print(f"case: {_safe(summary['title'])}   strategy: {summary['strategy']}   seed: {summary['seed']}")
    print(f"theta_true = {_vector(summary['theta_true'])}   theta^0 = {_vector(summary['theta0'])}")
    first = result.first_plan
    if first is not None:
        how = first.landscape.describe() if first.landscape is not None else "no global phase, the planner's own starts"
        print(f"first plan [{first.window[0]:g}, {first.window[1]:g}]: Psi_{first.criterion} "
              f"{_fmt(first.criterion_hifi)} at high fidelity; {_safe(how)}")
        if first.robust is not None:  # [design.robust]: the first plan against the nominal one, as `oed run` says
            print(describe_robust(first.robust))
    for segment in summary["segments"]:
        if segment["t"] not in shown:
            print(_segment_line(segment))
        for note in segment["notes"]:
            print(f"  note: {_safe(note)}")
    errors = summary["standard_errors"]
    print(f"theta_hat = {_vector(summary['theta_hat'])}" + (f" +- {_vector(errors, '.2g')}" if errors else "")
          + f"   ({summary['status']}; final estimate {'converged' if summary['converged'] else 'NOT converged'})")
    timing = summary["timing"]
    if timing.get("median_segment_seconds") is not None:
        stages = ", ".join(f"{k} {v:.3f}" for k, v in timing["median_seconds"].items() if k != "total")
        print(f"median per segment: {timing['median_segment_seconds']:.3f} s ({stages})")
    if result.already_complete:
        print("the run was complete: nothing resumed; its results are " + ", ".join(str(v) for v in result.files.values()))
    else:
        print("wrote " + ", ".join(str(v) for v in result.files.values()))
    return code


def _segment_line(segment) -> str:
    segment = segment if isinstance(segment, dict) else segment.to_dict()
    cov = segment["covariance"]
    errors = None if cov is None else np.sqrt(np.clip(np.diag(np.asarray(cov)), 0, None))
    line = f"t = {segment['t']:.3g}: {segment['samples']} samples, theta_hat = {_vector(segment['theta_hat'])}"
    if errors is not None:
        line += f" +- {_vector(errors, '.2g')}"
    estimate = segment["estimate"]
    if estimate is not None:
        line += f" [{estimate['status']}, {estimate['solves']} solves]"
    plan = segment["plan"]
    if plan is not None:
        line += f"; plan [{plan['window'][0]:g}, {plan['window'][1]:g}]: {plan['status']} ({plan['iterations']} it)"
    seconds = segment["seconds"]
    if "total" in seconds:
        parts = ", ".join(f"{k} {seconds[k]:.3f}" for k in ("pde", "least_squares", "refit", "ipopt") if k in seconds)
        line += f"; {seconds['total']:.3f} s ({parts})"
    return line


def _vector(values, spec: str = ".6g") -> str:
    return "(" + ", ".join(format(float(v), spec) for v in values) + ")"


def cmd_study(args) -> int:
    read_case_text(args.study, "study file")  # a FIFO, a device or a huge file is refused before it is read
    return study_main(args)


def _print_info(key: str, value) -> None:
    """A plugin's extra report, one line per table; lists inside tables are left to design.json."""
    if not isinstance(value, dict):
        print(f"{key}: {_safe(str(value))}")
        return
    scalars = [f"{k} {_fmt(float(v)) if isinstance(v, (float, np.floating)) else _safe(str(v))}"
               for k, v in value.items() if v is None or isinstance(v, (str, int, float, bool, np.generic))]
    if scalars:
        print(f"{key}: " + ", ".join(scalars))
    for k, v in value.items():
        if isinstance(v, dict):
            _print_info(f"{key}.{k}", v)


def _fmt(value) -> str:
    return "n/a" if value is None or not np.isfinite(value) else f"{value:.6g}"


def _safe(text: str) -> str:
    """Text from a case file without terminal control characters (escape sequences print as \\x1b...)."""
    return "".join(c if c.isprintable() or c in "\t" else repr(c)[1:-1] for c in str(text))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="oed", description="Optimal experiment design for PDE systems")
    parser.add_argument("--version", action="version", version=f"oed {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("plugins", help="list every model, criterion, vehicle, planner and solver")
    p.set_defaults(func=cmd_plugins)
    p = sub.add_parser("evaluate", help="FIM and criteria of the sensors in a case file")
    p.add_argument("case")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    robust_commands.add_evaluate_arguments(p)
    p.set_defaults(func=cmd_evaluate)
    p = sub.add_parser("plot", help="draw the field with the sensor and actuator paths")
    add_plot_arguments(p)
    p.set_defaults(func=cmd_plot)
    p = sub.add_parser("run", help="optimize the design of a case file and re-check it at high fidelity")
    _add_run_arguments(p)
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("online", help="run a case's online experiment: plan, measure, estimate, re-plan (section 5)")
    _add_online_arguments(p)
    p.set_defaults(func=cmd_online)
    p = sub.add_parser("study", help="run a sweep of cases on Dask and gather their results in one table")
    add_study_arguments(p)
    p.set_defaults(func=cmd_study)
    return parser


def _add_run_arguments(p) -> None:
    p.add_argument("case")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("-o", "--output", default=None, help="output folder (default results/CASE)")
    p.add_argument("--overwrite", action="store_true", help="replace the results of an earlier run in the folder")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress messages")
    p.add_argument("--criterion", default=None, help="override design.criterion (D, A, E, turing, or a plugin's)")
    p.add_argument("--search", action="store_true",
                   help="kept for old commands: the global phase runs by default (many seeded starts on a cheap "
                        "model, the planner polishing the best few)")
    p.add_argument("--no-search", action="store_true",
                   help="no global phase: the planner's own starts only (as [design.search] enabled = false)")
    p.add_argument("--starts", type=int, default=None,
                   help="seeded starts of the global phase (default: oed.design.search.SearchOptions, 200)")
    p.add_argument("--seed", type=int, default=None, help="the global phase's seed (default 0)")
    p.add_argument("--workers", type=int, default=None, help="the global phase's starts on a local Dask cluster")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS", help="... or on an existing Dask scheduler")
    p.add_argument("--certify", action="store_true",
                   help="a lower bound on the best Psi beside the design, and the gap (sensor designs; as [design] "
                        "certify = true)")
    p.add_argument("--certify-refine", type=int, default=None, metavar="K",
                   help="certify on the grid halved K times (each bound at least the coarser one's)")


def _add_online_arguments(p) -> None:
    p.add_argument("case", nargs="?", help="the case file (with an [online] table); not needed with --resume")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--seed", type=int, default=None, help="the noise's seed (overrides online.seed)")
    p.add_argument("-o", "--output", default=None, help="output folder (default results/CASE)")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the interrupted run in DIR")
    p.add_argument("--overwrite", action="store_true", help="replace the results of an earlier run in the folder")
    p.add_argument("--no-plot", action="store_true", help="write no online.png")
    p.add_argument("--no-search", action="store_true",
                   help="no global phase for the first plan: the planner's own starts only (as [design.search] "
                        "enabled = false)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress messages")


class _Stderr(logging.StreamHandler):
    """Progress lines on whatever sys.stderr is at the time (tests replace it), above an open progress bar."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass

    def emit(self, record):
        bar = ProgressBar.active
        if bar is not None and bar.stream is sys.stderr:
            bar.message(self.format(record))
        else:
            super().emit(record)


class _SafeFormatter(logging.Formatter):
    """Progress lines carry names from case files: no terminal control characters."""

    def format(self, record) -> str:
        return _safe(super().format(record))


def _configure_logging(quiet: bool) -> None:
    if not any(isinstance(h, _Stderr) for h in log.handlers):
        handler = _Stderr()
        handler.setFormatter(_SafeFormatter("[oed] %(message)s"))
        log.addHandler(handler)
        log.propagate = False
    log.setLevel(logging.WARNING if quiet else logging.INFO)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    args.argv = argv
    _configure_logging(getattr(args, "quiet", False))
    try:
        _check_output(args)
        with sigterm_as_interrupt():
            code = args.func(args)
            sys.stdout.flush()  # inside the try: a closed pipe is reported here, not at exit
            return code
    except BrokenPipeError:  # the reader went away (oed evaluate --json | head -1): stop quietly
        _silence_stdout()
        return 1
    except InputError as exc:
        print(f"oed: error: {_safe(exc)}", file=sys.stderr)
        return 2
    except Interrupted as exc:
        with signals_ignored():  # one more Ctrl-C does not cut the final line
            print(f"oed: {_safe(exc)}", file=sys.stderr)
        return 130
    except OedError as exc:
        print(f"oed: error: {_safe(exc)}", file=sys.stderr)
        return 1
    except MemoryError:
        print("oed: error: out of memory (the grid or the planner's sizes are too large for this machine)",
              file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        with signals_ignored():
            print("oed: interrupted", file=sys.stderr)
        return 130
    finally:
        if AS_COMMAND:  # its last line is out: a signal while the interpreter exits would only kill it unclean
            ignore_signals()


def _check_output(args) -> None:
    """An empty -o is refused (it would mean the default folder, or the current one, unasked)."""
    output = getattr(args, "output", None)
    if output is not None and not output.strip():
        raise InputError("--output", f"is empty ({output!r}); give a folder, or leave -o out for the default")


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's flush at exit meets no closed pipe (the recipe of the
    Python documentation's signal module notes)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # stdout replaced (tests) or already closed
        pass


if __name__ == "__main__":
    sys.exit(main())
