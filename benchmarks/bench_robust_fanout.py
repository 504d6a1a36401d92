"""The Psi*(theta_k) references of a robust case, one sample after the other against one Dask task per sample.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_robust_fanout.py [--workers 2] [--case PATH]

Default case: cases/robust/fig2a_worst.toml (K = 8 planning samples of the box, 50 global-phase starts per
sample). `oed.design.robust.references` runs the seeded global phase of the nominal problem at every sample:
here in this process, then on a local cluster of `--workers` single-threaded processes (`oed.study.client`),
each sample one task (`oed.design.robust.best_at_samples`). Reported: the wall seconds of each, their ratio, the
CPU seconds of this process and of the workers (`time.process_time` on each, before and after), and whether the
two give the same references (they must: each task is the same seeded global phase). The cluster is started
before the clock runs, and the fanned-out references are timed twice: on cold workers (the first task on each
imports oed, its plugin and scipy) and on warm ones. On a shared machine the wall ratio depends on what else runs
beside it: the load average is printed with each.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    import oed
    from oed.cases.run_options import FROM_CASE, resolve_search
    from oed.design import robust
    from oed.study import client as dask_client

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", default=str(ROOT / "cases" / "robust" / "fig2a_worst.toml"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", default=None, help="write the numbers as JSON here")
    args = parser.parse_args(argv)
    case = oed.load_case(args.case)
    search = resolve_search(case, FROM_CASE)
    problem = oed.design_problem(case)
    print(f"{args.case}: K = {len(problem.sample_problems())} samples, {problem.robust.reference_starts or search.starts} "
          f"starts per sample", flush=True)
    wall, cpu = time.perf_counter(), time.process_time()
    here = robust.references(problem, search)
    wall_here, cpu_here = time.perf_counter() - wall, time.process_time() - cpu
    print(f"sequential: {wall_here:.1f} s wall, {cpu_here:.1f} s CPU; load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} cores", flush=True)
    runs = []
    with dask_client(workers=args.workers) as client:
        client.submit(sum, [1], pure=False).result()  # the workers up and answering
        for label in ("cold workers", "warm workers"):  # the first imports oed, its plugin and scipy on each
            before = client.run(time.process_time)
            wall, cpu = time.perf_counter(), time.process_time()
            there = robust.references(oed.design_problem(case), search, client)
            wall_there, cpu_there = time.perf_counter() - wall, time.process_time() - cpu
            after = client.run(time.process_time)
            workers_cpu = sum(after[w] - before[w] for w in after)
            same = bool(np.array_equal(here, there))
            runs.append({"run": label, "wall": wall_there, "cpu_client": cpu_there, "cpu_workers": workers_cpu,
                         "wall_ratio": wall_here / wall_there, "same": same})
            print(f"{args.workers} workers, {label}: {wall_there:.1f} s wall, {cpu_there:.1f} s CPU here + "
                  f"{workers_cpu:.1f} s CPU on the workers; wall ratio sequential / fanned out "
                  f"{wall_here / wall_there:.2f}; same references: {same}; load average {os.getloadavg()[0]:.1f} "
                  f"on {os.cpu_count()} cores", flush=True)
    same = all(r["same"] for r in runs)
    if args.json:
        Path(args.json).write_text(json.dumps({
            "case": args.case, "samples": len(here), "workers": args.workers, "sequential_wall": wall_here,
            "sequential_cpu": cpu_here, "fanned": runs, "references": here.tolist()}, indent=1))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
