"""Whole-process time of `oed run cases/fig2a.toml`, first run (cold NLP cache) and second run (warm), as a
multiple of `oed evaluate cases/fig2a.toml` measured in the same run.

    python benchmarks/bench_startup.py [--rounds 2] [--case cases/fig2a.toml]

Each round, in this order: `oed evaluate CASE` (the baseline: interpreter, imports, case, one PDE solve);
`oed run CASE` with OED_CACHE_DIR an empty folder (cold: an NLP the polish needs is written and
built, then stored); and the same run again with the same folder (warm: the NLP file comes from the cache).
The run has the global phase on (its defaults: 200 seeded starts), as `oed run` has by default;
for a sensor design such as Fig. 2a it polishes without an NLP (`result.info["polish"]`, printed), so cold and
warm differ only by the noise. Every command is a new
process, timed from its start to its exit (wall time), and its CPU time (user + system of the child) is
printed beside it, since on a shared machine the wall time carries other processes' load. The ratios of
each round are printed and the medians over rounds. Goal: warm <= 5x evaluate, cold <= 10x.

The run's Psi_D at high fidelity is checked to be the same in both runs (the cached NLP gives the same plan).
The stages of the last run (its `timings`: the global phase, the PDE solves, the NLP's set-up if any) are
printed after the table, and when each run's first progress line reached stderr (goal: within 2 s).

Then, in this process, the planner's set-up twice on the same case, as two tasks of a study on one worker
(what a polish by the planner costs): the first builds the NLP, the second reuses it from the process's NLP
cache (wall and CPU seconds of each).

Set OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 for reproducible timings.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OED = [sys.executable, "-m", "oed.cli"]
RUN_FLAGS: list[str] = []  # `oed run` as a user types it: the global phase on, by default


def timed(args: list[str], env: dict) -> tuple[float, float, str, float | None]:
    """(wall seconds, CPU seconds of the child, stdout, seconds to its first progress line on stderr or None)
    of one process."""
    import threading

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    child = subprocess.Popen(args, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first, errors = [], []

    def read_stderr():  # the progress lines, with the time the first one arrived
        for line in child.stderr:
            if not first:
                first.append(time.perf_counter() - start)
            errors.append(line)

    reader = threading.Thread(target=read_stderr)
    reader.start()
    stdout = child.stdout.read()
    child.wait()
    reader.join()
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if child.returncode != 0:
        sys.exit(f"{' '.join(args)} failed ({child.returncode}):\n{''.join(errors)[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, stdout, first[0] if first else None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--case", default="cases/fig2a.toml")
    args = parser.parse_args(argv)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    print(f"case {args.case}; {args.rounds} rounds; load average before: {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores")
    print(f"{'round':>5} {'evaluate':>16} {'run, cold cache':>22} {'run, warm cache':>22} "
          f"{'cold/eval':>10} {'warm/eval':>10}")
    ratios = {"cold": [], "warm": []}
    first_lines = []
    psi = set()
    for k in range(args.rounds):
        with tempfile.TemporaryDirectory(prefix="oed_bench_cache_") as cache, \
                tempfile.TemporaryDirectory(prefix="oed_bench_out_") as out:
            run_env = {**env, "OED_CACHE_DIR": cache}
            evaluate = timed([*OED, "evaluate", args.case], env)
            runs = {}
            for name in ("cold", "warm"):
                runs[name] = timed([*OED, "run", args.case, *RUN_FLAGS, "--json", "-o", str(Path(out) / name)],
                                   run_env)
                summary = json.loads(runs[name][2])
                first_lines.append(runs[name][3])
                psi.add(round(summary["criteria_hifi"][summary["criterion"]], 9))
            row = [f"{k + 1:>5}", f"{evaluate[0]:6.2f} s (cpu {evaluate[1]:5.2f})"]
            for name in ("cold", "warm"):
                row.append(f"{runs[name][0]:8.2f} s (cpu {runs[name][1]:5.2f})")
            for name in ("cold", "warm"):
                ratios[name].append(runs[name][0] / evaluate[0])
                row.append(f"{ratios[name][-1]:9.1f}x")
            print(" ".join(row), flush=True)
            shutil.rmtree(cache, ignore_errors=True)
    print(f"median over rounds: cold {statistics.median(ratios['cold']):.1f}x, warm "
          f"{statistics.median(ratios['warm']):.1f}x of `oed evaluate` (goal: warm <= 5x, cold <= 10x); "
          f"load average after: {os.getloadavg()[0]:.1f}")
    shown = [f"{t:.2f} s" if t is not None else "none" for t in first_lines]
    print(f"first progress line of each run after: {', '.join(shown)} (goal: within 2 s)")
    polish = summary["info"].get("polish", {})
    print("last run: " + ", ".join(f"{k} {v:.2f} s" for k, v in summary["timings"].items()
                                   if not k.startswith("setup.")))
    print(f"last run's polish: {polish.get('by', 'planner')}"
          + (f" ({polish['method']}, {polish['segments']} segments, {polish['iterations']} iterations; no NLP built)"
             if polish.get("by") == "global phase" else f" ({polish.get('why', 'its NLP')})"))
    in_process(args.case)
    if len(psi) != 1:
        print(f"the runs disagree: Psi at high fidelity {sorted(psi)}")
        return 1
    print(f"Psi at high fidelity, every run: {psi.pop():.6f}")
    return 0


def in_process(case_path: str) -> None:
    os.environ.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    import oed

    with tempfile.TemporaryDirectory(prefix="oed_bench_cache_") as cache:
        os.environ["OED_CACHE_DIR"] = cache
        case = oed.load_case(ROOT / case_path)
        seconds = []
        for task in ("first task", "second task"):
            problem, planner = oed.design_problem(case), oed.build_planner(case)
            wall, cpu = time.perf_counter(), time.process_time()
            planner.setup(problem)
            seconds.append((time.perf_counter() - wall, time.process_time() - cpu))
            print(f"in one process, {task}: planner set-up {seconds[-1][0]:.2f} s (cpu {seconds[-1][1]:.2f}), NLP "
                  f"{planner.solver.cache}")
        print(f"set-up of the second task / the first: {seconds[1][0] / seconds[0][0]:.2f} (wall), "
              f"{seconds[1][1] / seconds[0][1]:.2f} (cpu)")


if __name__ == "__main__":
    sys.exit(main())
