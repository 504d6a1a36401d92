"""The command line's robust-design options (`oed evaluate --result`, `oed plot --robust`): a thin layer over
`oed.robust_score` and `oed.plotting.plot_robust` ([design.robust], docs/robust.md)."""

from __future__ import annotations

import math
from pathlib import Path

import oed
from oed.errors import InputError
from oed.io.storage import dumps
from oed.plotting import plot_robust


def add_evaluate_arguments(p) -> None:
    p.add_argument("--result", default=None, metavar="DIR",
                   help="score this saved design over the case's [design.robust] distribution on fresh samples")
    p.add_argument("--robust-seed", type=int, default=None, help="the fresh samples' seed (default 1)")
    p.add_argument("--samples", type=int, default=None, help="how many fresh samples (default: the case's)")
    p.add_argument("--losses", action="store_true", help="also the losses against Psi* (a global phase per sample)")


def evaluate(args, case) -> int:
    """A saved design over the case's [design.robust] distribution on fresh samples (oed.robust_score)."""
    if args.result is None:
        raise InputError("--robust-seed", "scores a saved design: give its folder with --result DIR (oed run's output)")
    seed = 1 if args.robust_seed is None else args.robust_seed
    score = oed.robust_score(case, oed.load_result(args.result), seed=seed, samples=args.samples,
                             losses=args.losses)
    if args.json:
        print(dumps({"case": case.name, "result": args.result, **score}, note=True))
        return 0
    line = (f"robust: Psi_{case.design.criterion} of {args.result} over {score['samples']} fresh samples "
            f"(seed {seed}): mean {fmt(score['mean'])}, worst {fmt(score['worst'])}, "
            f"CVaR_0.25 {fmt(score['cvar_0.25'])}")
    if args.losses:
        line += f"; loss against Psi*: mean {fmt(score['loss_mean'])}, worst {fmt(score['loss_worst'])}"
    print(line)
    return 0


def plot(args, case, out) -> int:
    """`oed plot CASE --robust`: the robust design's paths beside the nominal one's, and their per-sample scores."""
    folder = Path(args.result or Path("results") / case.name)
    result = oed.load_result(folder)
    if result.robust is None:
        raise InputError("--robust", f"the result in {folder} is not a robust design: run a case with [design.robust]")
    plot_robust(result, title=f"{case.title}: robust and nominal designs", out=out)
    print(f"wrote {out}")
    return 0


def fmt(value) -> str:
    return "n/a" if value is None or not math.isfinite(value) else f"{value:.6g}"
