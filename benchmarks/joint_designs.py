"""Joint sensor + actuator designs (cases/joint/) against one role at a time, at high fidelity.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/joint_designs.py [--cases wave_1act,...] [--quick]

For each joint case, with the reduced_space planner (exact Psi and adjoint
gradient; `--solver`, `--starts`, `--segments`):

- actuators only: the sensors kept at rest at their starts (Fig. 2a's), the
  actuators optimized (multi-start);
- sensors only: the actuators kept at rest where the case puts them, the sensors
  optimized (multi-start);
- alternation: from "actuators only", sensors for those actuators, actuators for
  those sensors, ... until a stage gains less than 1e-4 (oed_adjoint.alternation);
- joint: both roles in one problem (multi-start, and once more from the
  alternation's paths, so the joint optimum is never worse than it).

Written: OUT/joint.json, OUT/joint.md (the table of Psi_D and the gains) and
OUT/<case>/design.png (the joint design). All Psi are at high fidelity.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CASES = ("fig2a_sensors_1act", "fig2a_sensors_2act", "wave_1act")


def run_case(name: str, out: Path, options: dict, quick: bool, rounds: int = 8) -> dict:
    import oed
    from oed.cases.case import case_from_dict, parse_toml
    from oed.design.multistart import DesignResult, optimize
    from oed.core.geometry import Path as GeoPath
    from oed.plugins import default_registry
    from oed_adjoint.alternation import alternate, guess_from, paths_of, role_problem

    registry = default_registry()
    path = ROOT / "cases" / "joint" / f"{name}.toml"
    data = parse_toml(path.read_text(), str(path))
    if quick:
        data["model"].update(nx=12, nt=20)
    data["design"]["planner"] = {"name": "reduced_space", **options}
    case = case_from_dict(data, name=name)
    problem = oed.design_problem(case)

    def planner():
        return registry.create("planners", "reduced_space", "design.planner", dict(options), registry)

    clock = time.perf_counter()
    at_rest = {v.name: GeoPath.static(v.start()) for v in problem.designed}
    row = {"case": name, "title": case.title}
    # one role at a time, multi-start
    for role in ("actuator", "sensor"):
        sub = role_problem(problem, role, at_rest)
        result = optimize(sub, planner())
        row[f"{role}s_only"] = {"psi_hifi": result.value_hifi, "spread": result.info["spread"],
                                "projected_gradient_norm": result.plan.info.get("projected_gradient_norm")}
        if role == "actuator":
            start = {**at_rest, **paths_of(result.plan)}
    history, alternated = alternate(problem, planner, start, first="sensor", rounds=rounds)
    row["alternation"] = {"psi_hifi": min(h["psi_hifi"] for h in history), "stages": history}
    # joint: multi-start, then from the alternation's paths
    joint = optimize(problem, planner())
    polished = planner()
    polished.setup(problem)
    from_alternation = polished.make_step(problem.theta, problem.window, None, problem.prior_fim,
                                          guess_from(problem, alternated))
    best = from_alternation if from_alternation.value_hifi < joint.plan.value_hifi else joint.plan
    row["joint"] = {"psi_hifi": best.value_hifi, "multistart_best": joint.plan.value_hifi,
                    "from_alternation": from_alternation.value_hifi, "spread": joint.info["spread"],
                    "projected_gradient_norm": best.info.get("projected_gradient_norm"),
                    "relative_gradient": best.info["reduced_space"]["relative_gradient"], "status": best.status}
    for key in ("actuators_only", "sensors_only", "alternation"):
        row["joint"][f"gain_over_{key}"] = row[key]["psi_hifi"] - best.value_hifi
    row["wall_seconds"] = time.perf_counter() - clock
    row["pde_solves"] = problem.stats["pde_solves"]
    folder = out / name
    folder.mkdir(parents=True, exist_ok=True)
    result = DesignResult(best, [], {}, {}, False, {})
    result.save(folder)
    oed.plot_result(problem, result, folder / "design.png", title=case.title)
    return row


def markdown(rows: list[dict], command: str) -> str:
    lines = [f"`{command}`", "",
             "| case | actuators only | sensors only | alternation (stages) | joint | joint - alternation | "
             "joint pgn (rel.) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        j = r["joint"]
        lines.append(f"| {r['case']} | {r['actuators_only']['psi_hifi']:.4f} | {r['sensors_only']['psi_hifi']:.4f} | "
                     f"{r['alternation']['psi_hifi']:.4f} ({len(r['alternation']['stages'])}) | {j['psi_hifi']:.4f} | "
                     f"{-j['gain_over_alternation']:.4f} | {j['projected_gradient_norm']:.1e} "
                     f"({j['relative_gradient']:.1e}) |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--solver", default="slsqp")
    parser.add_argument("--starts", type=int, default=4)
    parser.add_argument("--segments", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=40, help="at most this many rounds (2 stages each) of alternation")
    parser.add_argument("--quick", action="store_true", help="coarse grid (a test)")
    parser.add_argument("-o", "--output", default=str(ROOT / "results" / "joint"))
    args = parser.parse_args(argv)
    logging.getLogger("oed").setLevel(logging.WARNING)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    options = {"solver": args.solver, "starts": args.starts, "segments": args.segments}
    rows = []
    for name in args.cases.split(","):
        row = run_case(name, out, options, args.quick, args.rounds)
        rows.append(row)
        j = row["joint"]
        print(f"{name:<20} actuators only {row['actuators_only']['psi_hifi']:.4f}  sensors only "
              f"{row['sensors_only']['psi_hifi']:.4f}  alternation {row['alternation']['psi_hifi']:.4f}  joint "
              f"{j['psi_hifi']:.4f} (pgn {j['projected_gradient_norm']:.1e})  {row['wall_seconds']:.0f} s", flush=True)
    command = "python benchmarks/joint_designs.py " + " ".join(argv if argv is not None else sys.argv[1:])
    (out / "joint.json").write_text(json.dumps({"command": command, "cases": rows}, indent=1, default=float))
    (out / "joint.md").write_text(markdown(rows, command))
    print(f"wrote {out / 'joint.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
