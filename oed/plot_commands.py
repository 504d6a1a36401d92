"""The command line's `oed plot` (the case's field and paths, `--top`, `--certificate`, `--robust`): its options
and its body, a thin layer over `oed.plot_case` and the figures of `oed.plotting` and `oed.certificate.picture`."""

from __future__ import annotations

from pathlib import Path

import oed
from oed import robust_commands
from oed.certificate.picture import plot_certificate
from oed.errors import InputError
from oed.plotting import FORMATS, plot_landscape

DEFAULT_PLOT = "oed-plot.png"


def add_plot_arguments(p) -> None:
    p.add_argument("case")
    p.add_argument("-o", "--output", default=None,
                   help=f"figure file (.png, .pdf or .svg; default {DEFAULT_PLOT} in the current folder)")
    p.add_argument("--time", type=float, default=None, help="time of the field shown (default: final)")
    p.add_argument("--top", type=int, default=None, metavar="K",
                   help="the K best distinct designs of the result's global phase (oed run) side by side")
    p.add_argument("--certificate", action="store_true",
                   help="the result's design beside the occupation density of its certificate's relaxed optimum "
                        "(oed run --certify)")
    p.add_argument("--robust", action="store_true",
                   help="a robust design's paths beside the nominal design's, and their per-sample scores")
    p.add_argument("--result", default=None, metavar="DIR",
                   help="the result folder for --top, --certificate and --robust (default results/CASE)")


def cmd_plot(args) -> int:
    case = oed.load_case(args.case)
    if args.time is not None and not 0 <= args.time <= case.horizon:
        raise InputError("--time", f"must lie in [0, {case.horizon}] (the horizon), got {args.time}")
    out = _figure_file(args.output or DEFAULT_PLOT)
    if args.top is not None and args.certificate:
        raise InputError("--certificate", "draws the certificate of a result; --top its landscape: give one of them")
    if args.top is not None:
        return _plot_top(args, case, out)
    if args.certificate:
        return _plot_certificate(args, case, out)
    if args.robust:
        return robust_commands.plot(args, case, out)
    oed.plot_case(case, out, time=args.time)
    print(f"wrote {out}" if args.output else f"wrote {out.resolve()} (no -o given: the current folder)")
    return 0


def _figure_file(path: str):
    out = Path(path)
    if out.is_dir():
        raise InputError("--output", f"{path} is a folder; give a file name such as {out / 'plot.png'}")
    blocking = next((p for p in out.parents if p.exists() and not p.is_dir()), None)
    if blocking is not None:
        raise InputError("--output", f"cannot write {path}: {blocking} is a file, not a folder")
    suffix = out.suffix.lstrip(".").lower()
    if not suffix:
        out = out.with_suffix(".png")
    elif suffix not in FORMATS:
        raise InputError("--output", f"{path}: a figure is written as {', '.join('.' + f for f in FORMATS)}, "
                         f"not .{suffix}")
    return out


def _plot_top(args, case, out) -> int:
    """`oed plot CASE --top K`: the K best distinct designs of the global phase of the case's result."""
    if args.top < 1:
        raise InputError("--top", f"must be an integer >= 1, got {args.top}")
    folder = Path(args.result or Path("results") / case.name)
    result = oed.load_result(folder)
    if result.landscape is None:
        raise InputError("--top", f"the result in {folder} has no landscape: run the case with `oed run` (without --no-search)")
    shown = min(args.top, len(result.landscape.optima))
    plot_landscape(result, shown, title=f"{case.title}: the {shown} best distinct designs of the global phase",
                   out=out)
    print(f"wrote {out} ({shown} of {len(result.landscape.optima)} distinct optima)")
    return 0


def _plot_certificate(args, case, out) -> int:
    """`oed plot CASE --certificate`: the design's paths beside the relaxed optimum of its certificate."""
    folder = Path(args.result or Path("results") / case.name)
    result = oed.load_result(folder)
    if result.certificate is None or result.certificate.density is None:
        raise InputError("--certificate", f"the result in {folder} has no certificate: run the case with "
                         "`oed run --certify`")
    plot_certificate(result, out, title=f"{case.title}: the design and where the relaxation puts sensors")
    print(f"wrote {out}")
    return 0
