"""The Python interface, one import away; the command line is a thin layer over it.

    import oed

    case = oed.load_case("cases/fig2a.toml")
    print(oed.evaluate(case).criteria)          # the sensors as given
    result = oed.optimize(case)                 # every start of the case's planner; the best kept
    result.save("out")                          # design.json + design.npz
    again = oed.load_result("out")
    oed.plot_result(case, result, "out/design.png")

`run` is what `oed run` does: the same, into a run folder with a manifest,
each start saved as it finishes, stopped cleanly by Ctrl-C. Plugins come from
`registry` (default: every installed one, `oed.plugins.default_registry()`).
Progress goes to `logging.getLogger("oed")`; `optimize` shows it on stderr
unless logging is configured or `progress=False`. Where a case is asked for,
the path of a case file will do.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import sys
from pathlib import Path
from typing import Callable

from oed.cases.case import Case, design_problem as _design_problem, load_case as _load_case, only_start, read_design
from oed.cases.run_options import FROM_CASE, resolve_certify, resolve_search
from oed.cases.case import case_from_dict, parse_toml, planner_from_case, planner_table, read_case_text
from oed.certificate import CertifyOptions, certify as _certify
from oed.certificate.bound import preflight
from oed.closedloop.online_run import run_online
from oed.core.evaluation import Evaluation, evaluate_case
from oed.core.problem import DesignProblem
from oed.design.multistart import DesignResult, load_result
from oed.design import robust as _robust
from oed.design.robust import optimize as _optimize  # the nominal driver without [design.robust]
from oed.design.search import SearchOptions
from oed.errors import InputError, Interrupted
from oed.io.interrupt import stop_requests
from oed.io.progress import ProgressBar
from oed.io.runs import RunFolder
from oed.plotting import design_picture, draw_field_picture, plot_field_and_paths
from oed.plugins import Registry, default_registry

log = logging.getLogger("oed")


__all__ = ["load_case", "parse_case", "evaluate", "design_problem", "build_planner", "optimize", "run", "load_result", "plot_case",
           "plot_result", "summary", "online", "certify", "robust_score"]


def _registry(registry: Registry | None) -> Registry:
    return default_registry() if registry is None else registry


def load_case(path: str | Path, registry: Registry | None = None, check_design: bool = True) -> Case:
    """A case file, validated (its [design] table's fleet and planner too, unless `check_design` is false)."""
    registry = _registry(registry)
    case = _load_case(path, registry)  # the case keeps the registry it was built with
    if check_design:
        _check_tables(case, registry)
    return case


def _check_tables(case: Case, registry: Registry) -> None:
    """The [design] table's fleet and planner checked against the case, though the command may not use them (the
    table's own parts and the [online] table were checked when the case was read)."""
    if case.design.given:
        read_design(case, registry)
        planner_from_case(case, registry)


def parse_case(text: str, name: str = "case", registry: Registry | None = None, check_design: bool = True) -> Case:
    """A case from TOML text (what a case file holds), validated like `load_case`."""
    if not isinstance(text, str):
        raise InputError("text", f"must be the TOML text of a case (a str), got {type(text).__name__}; a case file "
                         f"is read by oed.load_case(path)")
    registry = _registry(registry)
    case = case_from_dict(parse_toml(text, name), name=name, registry=registry)
    if check_design:
        _check_tables(case, registry)
    return case


def _as_case(case, registry: Registry | None, argument: str = "case") -> Case:
    """`case` if it is a Case; the case file it names if it is a path (str or Path); else InputError naming it."""
    if isinstance(case, Case):
        return case
    if isinstance(case, (str, Path)):
        return load_case(case, registry)
    raise InputError(argument, f"must be a Case (oed.load_case, oed.parse_case) or the path of a case file, got "
                     f"{type(case).__name__}")


def evaluate(case: Case | str | Path, registry: Registry | None = None) -> Evaluation:
    """FIM (eq. 8) and every installed criterion of the case's sensors on their given paths (`case`: a Case or
    the path of a case file)."""
    case = _as_case(case, registry)
    registry = _registry(registry or getattr(case, "registry", None))
    if not case.sensors:
        raise InputError("sensors", "no [[sensors]] given: the FIM needs at least one sensor")
    return evaluate_case(case, registry.criteria())[0]


def design_problem(case: Case | str | Path, registry: Registry | None = None) -> DesignProblem:
    """The design problem of the case's [design] table (validated, geometry included, before any solve)."""
    case = _as_case(case, registry)
    return _design_problem(case, _registry(registry or getattr(case, "registry", None)))


def build_planner(case: Case | str | Path, registry: Registry | None = None):
    """The case's planner ([design.planner], default pyomo_dae), not yet set up."""
    case = _as_case(case, registry)
    registry = _registry(registry or getattr(case, "registry", None))
    built = planner_from_case(case, registry)
    built.require_available(f"{planner_table(case)[0]}.solver")  # before any work
    return built


def optimize(case: Case | DesignProblem | str | Path, planner=None, registry: Registry | None = None,
             on_start: Callable | None = None, should_stop: Callable[[], bool] | None = None,
             search=FROM_CASE, client=None, progress: bool = True) -> DesignResult:
    """Every start of the planner over the problem's window; the best plan by its high-fidelity criterion.
    `case`: a Case, the path of a case file, or a DesignProblem (then with its `planner`).
    `search` (`oed.design.search.SearchOptions`): the global phase first, its best distinct optima as the starts; by
    default the case's `[design.search]` (on, 200 starts), and for a DesignProblem none (pass
    `oed.design.search.SearchOptions()` for one); None: the planner's own starts only.
    `progress`: lines "[oed] ..." on stderr as the command line shows them (unless logging of "oed" is configured
    already, which then has them); False: none."""
    with _progress_on_stderr(progress):
        if isinstance(case, DesignProblem):
            if planner is None:
                raise InputError("planner", "give the planner for a DesignProblem (or pass the case)")
            search = resolve_search(None, search)
            return _optimize(case, planner, on_start=on_start, should_stop=should_stop, search=search, client=client)
        case = _as_case(case, registry)
        search = resolve_search(case, search)
        design = design_problem(case, registry)
        return _optimize(design, planner or build_planner(case, registry), on_start=on_start,
                         should_stop=should_stop, only_start=only_start(case), search=search, client=client)


@contextlib.contextmanager
def _progress_on_stderr(enabled: bool):
    """Progress (logger "oed", INFO) on stderr while the block runs, unless off or logging is set up already."""
    configured = log.handlers or logging.getLogger().handlers or log.level != logging.NOTSET
    if not enabled or configured:
        yield
        return
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("[oed] %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    propagate, log.propagate = log.propagate, False
    try:
        yield
    finally:
        log.removeHandler(handler)
        log.setLevel(logging.NOTSET)
        log.propagate = propagate


def certify(problem: Case | DesignProblem, design, registry: Registry | None = None, options=None, **settings):
    """The certificate of a sensor trajectory design (`oed.certificate`): a rigorous lower bound on the best Psi any
    admissible design reaches, and the design's gap to it. `problem`: a case (its [design] table) or a DesignProblem;
    `design`: a DesignResult, Plan or Trajectories of it; `options` an `oed.certificate.CertifyOptions`, or its fields
    as keywords (cells, block, refine, iterations, tolerance). Raises InputError for what cannot be certified
    (designed actuators, a criterion not convex in M, a grid beyond the memory limit)."""
    if not isinstance(problem, DesignProblem):
        problem = design_problem(problem, registry)
    if options is None:
        options = CertifyOptions(**settings)
    elif settings:
        raise InputError("certify", "give the options either as CertifyOptions or as keywords, not both")
    return _certify(problem, design, options)


def robust_score(case: Case | DesignProblem, design, seed: int = 1, samples: int | None = None,
                 losses: bool = False, search=None, registry: Registry | None = None) -> dict:
    """A saved design (a DesignResult, Plan or Trajectories) scored over the case's [design.robust] distribution on
    fresh samples (scrambled Sobol of `seed`, not the planning seed; `samples` of them, default as many as the
    case plans with): Psi per sample, its mean, worst and CVaR_0.25; `losses`: also the losses against Psi*(theta)
    found by the global phase at each sample (`search`, default 20 starts: a search per sample)."""
    problem = case if isinstance(case, DesignProblem) else design_problem(case, registry)
    if problem.robust is None:
        raise InputError("design.robust", "the case has no [design.robust] table: no distribution to score over")
    trajectories = getattr(design, "plan", design)
    trajectories = getattr(trajectories, "trajectories", trajectories)
    drawn = _robust.fresh_samples(problem, seed, samples)
    reference = None
    if losses:
        reference = _robust.fresh_references(problem, drawn, search or SearchOptions(starts=20, followed=10))
    out = _robust.held_out(problem, trajectories, drawn, reference)
    return {"seed": seed, "distribution": problem.robust.to_dict(), **out, "thetas": drawn.thetas.tolist()}


def summary(case: Case, result: DesignResult, files: dict | None = None) -> dict:
    """The JSON summary `oed run --json` prints."""
    out = {"case": case.name, **result.to_dict()}
    if files:
        out["files"] = {k: str(v) for k, v in files.items()}
    return out


def run(case_path: str | Path, output: str | Path | None = None, *, criterion: str | None = None,
        overwrite: bool = False, registry: Registry | None = None, command: list[str] | None = None,
        plot: bool = True, search=FROM_CASE, client=None, figures=None, certify=FROM_CASE):
    """What `oed run` does: validate, solve every start into a run folder, save, plot.

    `certify`: a certificate beside the design (`oed.certificate`, saved in design.json); by default as the case's
    `[design] certify` says; True on (with the case's options, if any), False off, a dict: those options over the
    case's (`oed run --certify-refine`). What cannot be certified is refused before the design runs.

    `figures`: the `oed.plotting.FigureWriter` that draws design.png (`oed run` starts one first, so its
    matplotlib import overlaps the design); by default it is drawn here.

    `search`: the global phase's `oed.design.search.SearchOptions`; by default the case's `[design.search]` (on unless
    `enabled = false`); a dict: that table with these fields over it (`oed run --starts/--seed/--no-search`,
    None values ignored); None: the planner's own starts only.

    Returns (case, result, files). Stops cleanly on the first Ctrl-C/SIGTERM
    after the current solver call (the result is then marked interrupted); the
    second stops at once and raises `Interrupted` (the finished starts are kept).
    """
    registry = _registry(registry)
    case_text = read_case_text(case_path)  # for the manifest's hash; a FIFO or huge file is refused here
    out = Path(output or Path("results") / (Path(case_path).stem + (f"_{criterion}" if criterion else "")))
    saved = []  # the starts saved so far, then "design"
    try:
        # the folder's lock first: a second run into a busy folder is refused before its own setup
        with stop_requests() as stop, RunFolder(out, case_path=str(case_path), case_text=case_text,
                                                command=command or ["oed", "run", str(case_path)],
                                                overwrite=overwrite, claim_on_write=True, stage=True) as folder:
            case = load_case(case_path, registry, check_design=False)
            if criterion is not None:  # compare criteria on one case without editing it
                case = dataclasses.replace(case, design=dataclasses.replace(case.design, criterion=criterion),
                                           title=f"{case.title} [run with criterion {criterion}]")
            design, chosen, certificate = _run_setup(case, registry, certify)
            search = resolve_search(case, search)
            result = _run_starts(design, chosen, folder, stop, saved, only_start(case), search, client)
            if certificate is not None and not result.interrupted:
                log.info("certifying the design (a lower bound on Psi over every admissible design)")
                result.certificate = _certify(design, result, certificate, "design.certify")
            files = _run_save(case, design, result, folder, saved, plot, figures)
    except KeyboardInterrupt:  # the second Ctrl-C: stopped at once, the finished starts are kept
        raise _interrupted(out, saved) from None
    return case, result, files


def _run_setup(case: Case, registry: Registry, certify):
    """A run's design problem, planner and certificate options, all checked before any work (what cannot be
    certified is refused here)."""
    design = design_problem(case, registry)
    chosen = build_planner(case, registry)
    certificate = resolve_certify(case, certify)
    if certificate is not None:
        preflight(design, certificate, "design.certify")
    return design, chosen, certificate


def _run_starts(design: DesignProblem, chosen, folder: RunFolder, stop, saved: list, only, search, client):
    """Every start into the run folder's starts/ as it finishes (an interrupted run keeps them), a progress
    bar on a terminal; the design result, stamped with the run."""
    def save_start(plan, report):
        stop()  # raises at once after a second Ctrl-C that the solver swallowed (the start was cut short)
        folder.claim()  # from here on `folder.dir`: an overwrite writes beside the earlier results (oed.io.runs)
        start = DesignResult(plan, [report], dict(plan.timings), {"run": folder.stamp()})
        folder.wrote(*start.save(folder.dir / "starts", stem=f"start{report.start}").values())
        saved.append(report.start)

    bar = None

    def progress(optimal, other, total):  # a bar on a terminal, when progress is shown at all
        nonlocal bar
        if bar is None and sys.stderr.isatty() and log.isEnabledFor(logging.INFO):
            bar = ProgressBar(total, label="starts")
        if bar is not None:
            bar.update(done=optimal, failed=other, running=0 if optimal + other == total else 1)

    try:
        result = _optimize(design, chosen, on_start=save_start, should_stop=stop, progress=progress,
                           only_start=only, search=search, client=client)
    finally:
        if bar is not None:
            bar.close()
    result.info["run"] = folder.stamp()
    return result


def _run_save(case: Case, design: DesignProblem, result: DesignResult, folder: RunFolder, saved: list,
              plot: bool, figures) -> dict:
    """The design (and its picture) into the run folder, the folder finished with the run's status."""
    folder.claim()
    out = folder.dir  # an overwrite writes beside the earlier results (oed.io.runs), swapped in by finish()
    files = result.save(out)
    folder.wrote(*files.values())
    saved.append("design")
    if plot:
        files["png"] = out / "design.png"
        plot_result(design, result, files["png"], title=case.title, figures=figures)
        folder.wrote(files["png"])
    folder.finish("interrupted" if result.interrupted else ("done" if result.optimal else "not optimal"))
    files = {key: folder.final(path) for key, path in files.items()}
    files["manifest"] = folder.path / "manifest.json"
    return files


def _interrupted(out: Path, saved: list) -> Interrupted:
    """What a second Ctrl-C left: the finished starts, and whether design.json was written."""
    starts = [k for k in saved if k != "design"]
    kept = f"the {len(starts)} finished start(s) are in {out / 'starts'}" if starts else "no start had finished"
    design_file = f"{out / 'design.json'} was written" if "design" in saved else "no design.json was written"
    return Interrupted(f"interrupted: stopped at once; {kept}; {design_file}")


def online(case_path: str | Path | None = None, output: str | Path | None = None, **options):
    """What `oed online` does: the case's online experiment (section 5) into a run folder, checkpointed after
    every segment; `resume=DIR` continues one. Returns an `oed.closedloop.online_run.OnlineRun` (summary, arrays, files)."""
    return run_online(case_path, output, **options)


def plot_case(case: Case, out: str | Path, time: float | None = None):
    """The case's field with its sensors (red) and actuators (blue) on their given paths."""
    solution = case.solve()
    return plot_field_and_paths(solution, [s.path for s in case.sensors], [a.path for a in case.actuators],
                                time=time, title=case.title, out=out, domain=case.model.domain)


def plot_result(case_or_problem, result: DesignResult, out: str | Path | None = None, title: str = "",
                figures=None):
    """A design's trajectories over the field they produce (actuators moved as designed). `figures`: an
    `oed.plotting.FigureWriter` that writes `out` (then nothing is returned)."""
    design = case_or_problem if isinstance(case_or_problem, DesignProblem) else design_problem(case_or_problem)
    title = title or (getattr(case_or_problem, "title", "") if not isinstance(case_or_problem, DesignProblem) else "")
    picture = design_picture(design, result, title=title)
    if figures is not None and out is not None:
        return figures.write(picture, out)
    return draw_field_picture(picture, out)
