"""The paper's three observations on Figs. 9-11 (section 6.3), measured on runs of `oed online`.

    python -m oed_online.observations results/fig9 results/fig10 results/fig11

For each run folder (its online.json and online.npz) it prints:

1. "the sensors follow the excitation wave along x1": per sensor the share of
   the horizon during which it moves in +x1, its mean x1 velocity (the wave
   20 exp(-50 (x1 - t)^2) moves at 1), and its mean and final distance in x1
   behind the wave's crest x1 = t;
2. "for low noise the experiment is long enough to obtain good estimates; for
   sigma = 1e-2 it is not": the first time from which the estimate stays
   converged, by a stated criterion: every component's 2-standard-deviation
   half-width below `RELATIVE` (1%) of its value and the truth within it; and
   at the end, each component's error and half-width relative to theta_true;
3. "the trajectories change as the estimates get closer to the real values":
   the largest distance between the path the vehicles drove and the first plan
   (made for theta^0), and between successive plans over their common window.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from oed.closedloop.online_run import read_checkpoint
from oed.design.planner import Plan

RELATIVE = 0.01  # a converged estimate: 2 sd within 1% of the value (our criterion; the paper gives none)


def observe(folder: Path) -> dict:
    summary = json.loads((folder / "online.json").read_text())
    arrays = np.load(folder / "online.npz")
    times, positions = arrays["path_times"], arrays["path_positions"]
    names = [str(n) for n in arrays["names"]]
    wave = {}
    for j, name in enumerate(names):
        x1 = positions[j, :, 0]
        dt = np.diff(times)
        moving = dt > 0
        velocity = np.diff(x1)[moving] / dt[moving]
        behind = times - x1
        wave[name] = {"share_moving_in_plus_x1": float(np.sum(dt[moving][velocity > 1e-6]) / np.sum(dt[moving])),
                      "mean_x1_velocity": float((x1[-1] - x1[0]) / (times[-1] - times[0])),
                      "mean_lag_behind_crest": float(np.mean(behind)), "final_x1": float(x1[-1]),
                      "final_lag_behind_crest": float(behind[-1])}
    truth = np.array(summary["theta_true"])
    converged_from = None
    for segment in summary["segments"]:
        if segment["covariance"] is None:
            converged_from = None
            continue
        half = 2 * np.sqrt(np.diag(np.array(segment["covariance"])))
        error = np.abs(np.array(segment["theta_hat"]) - truth)
        ok = bool(np.all(half < RELATIVE * np.abs(truth)) and np.all(error <= half))
        if ok and converged_from is None:
            converged_from = segment["t"]
        elif not ok:
            converged_from = None
    last = summary["segments"][-1]
    half = 2 * np.sqrt(np.diag(np.array(last["covariance"]))) if last["covariance"] is not None else None
    first_times, first = arrays["first_plan_times"], arrays["first_plan_positions"]
    from_first = 0.0
    for j in range(len(names)):
        planned = np.column_stack([np.interp(times, first_times, first[j, :, k]) for k in range(first.shape[2])])
        from_first = max(from_first, float(np.linalg.norm(positions[j] - planned, axis=1).max()))
    return {"case": summary["case"], "sigma": summary["sigma"][0], "wave": wave, "converged_from": converged_from,
            "final_relative_error": (np.abs(np.array(summary["theta_hat"]) - truth) / truth).tolist(),
            "final_relative_half_width": None if half is None else (half / truth).tolist(),
            "plans": len(summary["plans"]), "largest_departure_from_first_plan": from_first,
            "plan_changes": _plan_changes(summary, folder)}


def _plan_changes(summary: dict, folder: Path) -> list[float]:
    """Largest distance between each plan and the one before it, over the new plan's window."""
    _, state, arrays = read_checkpoint(folder)
    plans = [Plan.from_record(meta, arrays, f"plan{i}_") for i, meta in enumerate(state["plans"])]
    changes = []
    for before, after in zip(plans[:-1], plans[1:]):
        t = np.linspace(after.window.t0, after.window.tf, 50)
        changes.append(max(float(np.linalg.norm(after.path(n).position(t) - before.path(n).position(t), axis=1).max())
                           for n in after.names))
    return changes


def main(argv=None) -> int:
    folders = [Path(a) for a in (sys.argv[1:] if argv is None else argv)]
    if not folders:
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    for folder in folders:
        o = observe(folder)
        print(f"{o['case']} (sigma = {o['sigma']:g}):")
        for name, w in o["wave"].items():
            print(f"  {name}: moves in +x1 {100 * w['share_moving_in_plus_x1']:.0f}% of the time, mean x1 velocity "
                  f"{w['mean_x1_velocity']:.2f} (the wave: 1), behind the crest x1 = t by {w['mean_lag_behind_crest']:.2f} "
                  f"on average, {w['final_lag_behind_crest']:.2f} at the end (x1 = {w['final_x1']:.2f})")
        since = "never" if o["converged_from"] is None else f"from t = {o['converged_from']:g} on"
        print(f"  converged (2 sd < {100 * RELATIVE:g}% of each theta_i, truth inside): {since}")
        errors = ", ".join(f"{100 * e:.3f}%" for e in o["final_relative_error"])
        widths = ", ".join(f"{100 * e:.3f}%" for e in o["final_relative_half_width"] or [])
        print(f"  at t = 1: |theta_hat - theta_true| / theta_true = ({errors}), 2 sd / theta_true = ({widths})")
        changes = ", ".join(f"{c:.3f}" for c in o["plan_changes"])
        print(f"  {o['plans']} plans; the driven paths depart from the first plan (theta^0) by up to "
              f"{o['largest_departure_from_first_plan']:.3f}; each plan from the one before by ({changes})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
