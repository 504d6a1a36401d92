"""The Monte Carlo table of online experiments: many noise seeds per setting, against the Cramer-Rao bound.

A study with ``command = "online"`` (docs/studies.md) runs one `oed online` per
task; `report` groups its tasks by noise level sigma and strategy (every axis
but the seed) and, over the seeds of a group, computes:

- the root-mean-square error of theta_hat per component, and the mean error
  (bias) in units of its own standard error of the mean, sd / sqrt(n);
- the Fisher information of the samples taken, at theta_true: log10 det M
  (mean over runs), and the Cramer-Rao bound inv(mean M) (the plans of open
  loop and oracle do not depend on the noise, so M is the same in every run;
  the interlaced strategy's plans do);
- the Monte Carlo covariance of theta_hat against that bound: per component
  the ratio RMSE / sqrt(CRB_ii), and the efficiency (det CRB / det MSE)^(1/m),
  where MSE is the mean of (theta_hat - theta_true) (theta_hat - theta_true)^T;
  at the bound n MSE is Wishart(n, CRB), so the efficiency of n runs is not 1
  but scattered about exp(-(m log 2 + sum_i psi((n - i + 1)/2) - m log n) / m)
  (1.11 for n = 20, m = 3), which `efficiency_at_the_bound` gives with its
  95% range;
- the coverage of the nominal 95% intervals theta_hat_i +- 1.96 se_i (each run's
  own Gauss-Newton standard errors) and of the 95% ellipsoid (chi^2, m degrees
  of freedom), with the binomial 95% range of a correct coverage over n runs;
- the median wall time per segment;
- paired with the open-loop run of the same sigma and seed (the noise of a
  sample depends on the seed, the sensor and the clock tick only, so paired
  runs see the same noise draws and their difference is mostly the plans'):
  the mean difference in log10 det M(theta_true) and in the squared error
  sum_i ((theta_hat_i - theta_true_i) / CRB sd_i)^2, with their standard errors.

It writes online_mc.json, online_mc.md (the table) and online_mc.png next to
the study's own table. `python -m oed.study.montecarlo STUDY_FOLDER` recomputes it.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
from pathlib import Path

import numpy as np

from oed.io import storage

COVERAGE = 0.95
Z = 1.959963984540054  # the standard normal's 97.5% quantile


def _chi2_95(m: int) -> float:
    from scipy import stats  # deferred: scipy.stats takes about a second to import

    return float(stats.chi2.ppf(COVERAGE, m))


def _binomial_range(n: int) -> tuple[float, float]:
    """The central 95% range of the fraction of n intervals that cover, if each covers with probability 0.95."""
    from scipy import stats  # deferred: scipy.stats takes about a second to import

    low, high = stats.binom.ppf([0.025, 0.975], n, COVERAGE)
    return float(low) / n, float(high) / n


def efficiency_at_the_bound(n: int, m: int) -> tuple[float, float, float]:
    """(centre, low, high) of (det CRB / det MSE)^(1/m) over n runs whose errors are N(0, CRB): n MSE ~
    Wishart(n, CRB), E log det(n MSE) = log det CRB + m log 2 + sum psi((n - i + 1)/2), with variance
    sum psi'((n - i + 1)/2) (log-normal to first order: the range is +-1.96 of its sd)."""
    from scipy.special import digamma, polygamma  # deferred: as scipy.stats above

    halves = [(n - i + 1) / 2 for i in range(1, m + 1)]
    mean = m * math.log(2) + sum(digamma(h) for h in halves) - m * math.log(n)
    sd = math.sqrt(sum(polygamma(1, h) for h in halves))
    return (math.exp(-mean / m), math.exp(-(mean + 1.96 * sd) / m), math.exp(-(mean - 1.96 * sd) / m))


def group_key(summary: dict) -> tuple[float, str, int]:
    """(sigma, the strategy and what of it was robust, latency): runs grouped over their seeds."""
    return (float(summary["sigma"][0]), str(summary["strategy"]) + robust_label(summary), int(summary.get("latency", 0)))


def robust_label(summary: dict) -> str:
    """", robust first plan", ", robust re-plans" or ", robust" (both): what of a run was planned robustly
    ([design.robust]'s first plan, online.replan_robust's re-plans); "" for a nominal run."""
    first = (summary.get("first_plan") or {}).get("robust") is not None
    replans = any((s.get("plan") or {}).get("robust") is not None for s in summary.get("segments", ()))
    return {(True, True): ", robust", (True, False): ", robust first plan", (False, True): ", robust re-plans",
            (False, False): ""}[(first, replans)]


def statistics_of(summaries: list[dict]) -> dict:
    """The Monte Carlo statistics of one group of runs (module docstring)."""
    done = [s for s in summaries if s.get("status") == "done"]
    ok = [s for s in done if s.get("converged") and s.get("covariance") is not None]
    n = len(ok)
    out = {"runs": len(summaries), "used": n, "not_converged": len(done) - n, "failed": len(summaries) - len(done)}
    if n == 0:
        return out
    truth = np.array(ok[0]["theta_true"], dtype=float)
    m = truth.size
    errors = np.array([np.array(s["theta_hat"]) - truth for s in ok])
    fims = np.array([np.array(s["fim_true"]) for s in ok])
    crb = np.linalg.inv(fims.mean(axis=0))
    crb_sd = np.sqrt(np.diag(crb))
    mse = errors.T @ errors / n
    rmse = np.sqrt(np.diag(mse))
    mean = errors.mean(axis=0)
    spread = errors.std(axis=0, ddof=1) if n > 1 else np.full(m, np.nan)
    se = np.array([np.sqrt(np.diag(np.array(s["covariance"]))) for s in ok])
    covered = np.abs(errors) <= Z * se
    inside = [float(e @ np.linalg.solve(np.array(s["covariance"]), e)) <= _chi2_95(m) for e, s in zip(errors, ok)]
    sign_mse, logdet_mse = np.linalg.slogdet(mse)
    _, logdet_crb = np.linalg.slogdet(crb)
    logdets = [s["log10_det_fim_true"] for s in ok if s.get("log10_det_fim_true") is not None]
    seconds = [s["timing"]["median_segment_seconds"] for s in ok
               if s.get("timing", {}).get("median_segment_seconds") is not None]
    out.update({
        "theta_true": truth.tolist(),
        "rmse": rmse.tolist(),
        "crb_sd": crb_sd.tolist(),
        "rmse_over_crb": (rmse / crb_sd).tolist(),
        "efficiency": float(math.exp((logdet_crb - logdet_mse) / m)) if sign_mse > 0 else None,
        "efficiency_at_the_bound": list(efficiency_at_the_bound(n, m)),
        "bias": mean.tolist(),
        "bias_in_standard_errors_of_the_mean": (mean / (spread / math.sqrt(n))).tolist() if n > 1 else None,
        "mc_sd": spread.tolist(),
        "mc_covariance": (np.cov(errors.T, ddof=1) if n > 1 else np.full((m, m), np.nan)).tolist(),
        "crb": crb.tolist(),
        "coverage": covered.mean(axis=0).tolist(),
        "coverage_ellipsoid": float(np.mean(inside)),
        "coverage_range": list(_binomial_range(n)),
        "log10_det_fim_true": float(np.mean(logdets)) if logdets else None,
        "log10_det_fim_true_sd": float(np.std(logdets, ddof=1)) if len(logdets) > 1 else None,
        "median_segment_seconds": statistics.median(seconds) if seconds else None,
        "seeds": sorted(int(s["seed"]) for s in ok),
    })
    return out


def paired(members: list[dict], baseline: list[dict]) -> dict | None:
    """Mean differences (and their standard errors) against the baseline's runs of the same seed."""
    usable = [s for s in baseline if s.get("converged") and s.get("status") == "done"]
    by_seed = {int(s["seed"]): s for s in usable}
    pairs = [(s, by_seed[int(s["seed"])]) for s in members
             if s.get("converged") and s.get("status") == "done" and int(s["seed"]) in by_seed and s is not
             by_seed[int(s["seed"])]]
    if len(pairs) < 2:
        return None
    truth = np.array(pairs[0][0]["theta_true"], dtype=float)
    scale = np.sqrt(np.diag(np.linalg.inv(np.mean([np.array(b["fim_true"]) for _, b in pairs], axis=0))))

    def squared_error(s):
        return float(np.sum(((np.array(s["theta_hat"]) - truth) / scale) ** 2))

    logdet = np.array([a["log10_det_fim_true"] - b["log10_det_fim_true"] for a, b in pairs])
    error = np.array([squared_error(a) - squared_error(b) for a, b in pairs])
    n = len(pairs)
    return {"pairs": n, "log10_det": [float(logdet.mean()), float(logdet.std(ddof=1) / math.sqrt(n))],
            "squared_error": [float(error.mean()), float(error.std(ddof=1) / math.sqrt(n))],
            "squared_error_baseline": float(np.mean([squared_error(b) for _, b in pairs]))}


def collect(out: Path, rows: list[dict]) -> list[dict]:
    """The summaries of the study's finished tasks (their summary.json)."""
    summaries = []
    for row in rows:
        path = Path(row["results"]) / "summary.json"
        if not path.is_absolute() and not path.exists():
            path = out / row["task"] / "summary.json"
        try:
            summaries.append(json.loads(path.read_text()))
        except (OSError, ValueError):
            continue
    return summaries


def report(study, rows: list[dict], out: Path) -> list[Path]:
    """online_mc.json, .md and .png of a study of `oed online` tasks (the `report` of COMMANDS["online"])."""
    summaries = collect(Path(out), rows)
    groups: dict = {}
    for summary in summaries:
        groups.setdefault(group_key(summary), []).append(summary)
    table = [{"sigma": sigma, "strategy": strategy, "latency": latency, **statistics_of(members),
              "paired_vs_open_loop": paired(members, groups.get((sigma, "open_loop", 0), []))}
             for (sigma, strategy, latency), members in sorted(groups.items(), key=lambda kv: (kv[0][0], _order(kv[0][1]),
                                                                                              kv[0][2]))]
    out = Path(out)
    paths = [out / "online_mc.json", out / "online_mc.md"]
    storage.write_json(paths[0], {"study": getattr(study, "name", ""), "groups": table})
    storage.write_text(paths[1], markdown(table))
    picture = plot(table, out / "online_mc.png", getattr(study, "title", ""))
    return paths + ([picture] if picture is not None else [])


def _order(strategy: str) -> tuple[int, str]:
    name, _, robust = strategy.partition(", ")
    return {"interlaced": 0, "open_loop": 1, "oracle": 2}.get(name, 3), robust


def _cells(values, spec: str) -> str:
    return ", ".join(format(v, spec) for v in values) if values is not None else "n/a"


def markdown(table: list[dict]) -> str:
    """The table for reading: one row per sigma and strategy."""
    head = ("| sigma | strategy | runs | log10 det M(theta_true) | RMSE (theta1, theta2, theta3) | "
            "CRB sd | RMSE / CRB sd | efficiency | bias / se(mean) | coverage of 95% intervals | ellipsoid | "
            "paired with open loop: d log10 det M, d error^2 / CRB |")
    lines = [head, "|" + "---|" * 12]
    for g in table:
        name = g["strategy"] + (f" (latency {g['latency']})" if g.get("latency") else "")
        if not g.get("used"):
            lines.append(f"| {g['sigma']:g} | {name} | 0 of {g['runs']} | | | | | | | | | |")
            continue
        runs = f"{g['used']}" + (f" of {g['runs']}" if g["used"] != g["runs"] else "")
        spread = g.get("log10_det_fim_true_sd") or 0.0
        logdet = f"{g['log10_det_fim_true']:.4f}" + (f" +- {spread:.2g}" if spread > 1e-9 else "")
        low, high = g["coverage_range"]
        lines.append(
            f"| {g['sigma']:g} | {name} | {runs} | {logdet} | {_cells(g['rmse'], '.2e')} | {_cells(g['crb_sd'], '.2e')} "
            f"| {_cells(g['rmse_over_crb'], '.2f')} | {g['efficiency']:.2f} ({_bound(g)}) | "
            f"{_cells(g['bias_in_standard_errors_of_the_mean'], '+.1f')} | "
            f"{_cells([100 * c for c in g['coverage']], '.0f')}% (95% if within {100 * low:.0f}-{100 * high:.0f}%) | "
            f"{100 * g['coverage_ellipsoid']:.0f}% | {_paired(g.get('paired_vs_open_loop'))} |")
    return "\n".join(lines) + "\n"


def _paired(p: dict | None) -> str:
    if not p:
        return ""
    (d, d_se), (e, e_se) = p["log10_det"], p["squared_error"]
    return f"{d:+.4f} +- {d_se:.1g}; {e:+.2f} +- {e_se:.2f} (of {p['squared_error_baseline']:.2f})"


def _bound(g: dict) -> str:
    centre, low, high = g["efficiency_at_the_bound"]
    return f"{centre:.2f} at the bound, 95%: {low:.2f}-{high:.2f}"


def plot(table: list[dict], out: Path, title: str = "") -> Path | None:
    """log10 det M(theta_true) relative to the oracle's, and RMSE / CRB sd, against sigma, per strategy."""
    from matplotlib.figure import Figure  # deferred: matplotlib, for the plot only

    used = [g for g in table if g.get("used")]
    if not used:
        return None
    fig = Figure(figsize=(12, 4.2), layout="constrained")
    ax_det, ax_rmse, ax_cover = fig.subplots(1, 3)
    sigmas = sorted({g["sigma"] for g in used})
    oracle = {g["sigma"]: g["log10_det_fim_true"] for g in used if g["strategy"] == "oracle" and not g.get("latency")}
    for k, strategy in enumerate(sorted({(g["strategy"], g.get("latency", 0)) for g in used},
                                        key=lambda s: (_order(s[0]), s[1]))):
        mine = sorted((g for g in used if (g["strategy"], g.get("latency", 0)) == strategy), key=lambda g: g["sigma"])
        label = strategy[0] + (f", latency {strategy[1]}" if strategy[1] else "")
        x = [g["sigma"] * (1.08 ** (k - 1)) for g in mine]  # side by side
        if oracle:
            ax_det.plot(x, [g["log10_det_fim_true"] - oracle.get(g["sigma"], np.nan) for g in mine], "o-", label=label)
        ratios = np.array([g["rmse_over_crb"] for g in mine])
        ax_rmse.plot(x, np.exp(np.log(ratios).mean(axis=1)), "o-", label=label)
        ax_cover.plot(x, [100 * np.mean(g["coverage"]) for g in mine], "o-", label=label)
    low, high = used[0]["coverage_range"]
    n = used[0]["used"]
    ax_cover.axhspan(100 * low, 100 * high, color="0.85", label=f"95% +- binomial range (n = {n})")
    from scipy import stats  # deferred: scipy.stats takes about a second to import

    chi = np.sqrt(stats.chi2.ppf([0.025, 0.975], n) / n)  # an sd ratio of n draws at the bound
    ax_rmse.axhspan(chi[0], chi[1], color="0.85", label=f"one ratio at the bound, 95% (n = {n})")
    ax_det.set(xscale="log", xlabel="sigma", ylabel="log10 det M(theta_true) - oracle's",
               title="information at the truth")
    ax_rmse.axhline(1.0, color="k", lw=0.8)
    ax_rmse.set(xscale="log", xlabel="sigma", ylabel="RMSE / CRB sd (geometric mean of 3)",
                title="error against the Cramer-Rao bound")
    ax_cover.set(xscale="log", xlabel="sigma", ylabel="coverage of 95% intervals [%] (mean of 3)",
                 title="coverage", ylim=(0, 102))
    for ax in (ax_det, ax_rmse, ax_cover):
        ax.set_xticks(sigmas, [f"{s:g}" for s in sigmas])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    storage.write_figure(out, fig, dpi=110)
    return out


USAGE = """usage: python -m oed.study.montecarlo STUDY_FOLDER

Writes the Monte Carlo table (online_mc.json, .md, .png) again from the study.json of a finished study of
online experiments. The study itself runs with `oed study STUDY.toml` (command = "online"), which writes
the table too; see docs/studies.md."""


def main(argv=None) -> int:
    """python -m oed.study.montecarlo STUDY_FOLDER: the table again from a finished study's study.json."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0
    if len(argv) != 1 or argv[0].startswith("-"):
        print(USAGE.splitlines()[0] + "  (--help says more; a study runs with `oed study STUDY.toml`)",
              file=sys.stderr)
        return 2
    out = Path(argv[0])
    try:
        document = json.loads((out / "study.json").read_text())
        rows, name, title = document["rows"], document.get("study", ""), document.get("title", "")
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else f"{type(exc).__name__}: {exc}"
        print(f"oed: error: {out / 'study.json'}: cannot read the table of a finished study ({why}); give the "
              "folder of an `oed study` of online experiments", file=sys.stderr)
        return 2

    class _Study:
        pass

    _Study.name, _Study.title = name, title
    for path in report(_Study, rows, out):
        print(f"wrote {path}")
    print((out / "online_mc.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
