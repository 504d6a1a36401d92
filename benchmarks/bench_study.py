"""Studies on Dask: the speed-up of 2 workers over 1, and the cost of Dask per task.

    python benchmarks/bench_study.py [--tasks 8] [--repeats 1]

Speed-up: a study of 8 `oed run` tasks, Fig. 2a (cases/fig2a.toml) on a coarse
grid (nx = 20, nt = 40, 10 elements, 1 start), one task per speed bound
0.3..1.0, run by `oed.study.run_study` on a local cluster of 1 worker and then
of 2 workers (both made by `oed.study.cluster.client`, the cluster `oed study`
makes). The tasks are CPU-bound (PDE, NLP build, Ipopt) and take seconds each.
Before any timing every worker runs one tiny `oed run` task, so imports and the
first load of Ipopt are not counted. The wall time covers validation, the runs,
writing every task's files and the table (no plot).

Overhead per task: 40 trivial tasks (`oed evaluate` at nx = 6, nt = 6) through
Dask on 1 worker against the same tasks run in this process by the same
functions (`validate_tasks`, `execute_task`, `store_result`, `write_table`):
the difference over 40 is what Dask adds to each task (submit, pickling the case
text and the result, scheduling, gathering).

Set OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 for reproducible timings.
"""

from __future__ import annotations

import argparse
import copy
import datetime
import io
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

import dask

import tomli_w

from oed.study import Axis, Study, Task, client as dask_client, execute_task, expand, run_study, store_result
from oed.study import validate_tasks, write_table

ROOT = Path(__file__).resolve().parent.parent
FIG2A = ROOT / "cases" / "fig2a.toml"


def coarse_fig2a(nx: int, nt: int, nfe: int) -> dict:
    data = tomllib.loads(FIG2A.read_text())
    data["model"].update(nx=nx, nt=nt)
    data["design"]["transcription"] = {"nfe": nfe, "starts": 1}
    return data


def make_study(name: str, base: dict, command: str, axes: list[Axis]) -> Study:
    return Study(name=name, title=name, path=FIG2A, bases={"fig2a": (FIG2A, base)}, command=command, axes=axes,
                 plot=None)


def warm_up() -> None:
    """Imports, plugin discovery and the first Ipopt load, once per worker process."""
    tiny = coarse_fig2a(6, 6, 3)
    task = Task(id="warm-up", index=0, command="run", values={}, case_text=tomli_w.dumps(tiny))
    result = execute_task(task)
    if not result.ok:
        raise RuntimeError(f"warm-up task failed: {result.error}")


def timed_study(study: Study, workers: int) -> tuple[float, list[dict], float]:
    """Wall time of the study, its rows, and the tasks' CPU time over their wall time (1: a core each)."""
    with dask_client(workers=workers) as client, tempfile.TemporaryDirectory() as out:
        client.run(warm_up)
        start = time.perf_counter()
        result = run_study(study, output=out, client=client, progress=False)
        seconds = time.perf_counter() - start
        if result.failed:
            raise RuntimeError(f"{result.failed} tasks failed: {[r.get('error') for r in result.rows]}")
        markers = [json.loads((Path(r["results"]) / "complete.json").read_text()) for r in result.rows]
    share = sum(m["cpu_seconds"] for m in markers) / sum(m["seconds"] for m in markers)
    return seconds, result.rows, share


def in_process(study: Study) -> float:
    """The study's work without Dask: the same functions, one task after the other, in this process."""
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        tasks = expand(study)
        validate_tasks(tasks)
        rows = [store_result(Path(out), task, execute_task(task))[0] for task in tasks]
        write_table(study, rows, Path(out))
        seconds = time.perf_counter() - start
    if any(r["status"] == "failed" for r in rows):
        raise RuntimeError("a trivial task failed")
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", type=int, default=8, help="tasks of the speed-up study (default 8)")
    parser.add_argument("--repeats", type=int, default=1, help="best of this many timings of each (default 1)")
    parser.add_argument("--trivial", type=int, default=40, help="trivial tasks of the overhead measurement")
    args = parser.parse_args()

    print(f"oed study benchmark, {datetime.date.today()}, {platform.machine()}, Python {platform.python_version()}, "
          f"dask {dask.__version__}")
    speeds = [round(0.3 + 0.7 * i / max(args.tasks - 1, 1), 12) for i in range(args.tasks)]
    study = make_study("bench", coarse_fig2a(20, 40, 10), "run", [Axis("design.vehicle.max_speed", speeds)])
    print(f"{args.tasks} tasks `oed run`, Fig. 2a at nx=20, nt=40, nfe=10, 1 start, max_speed "
          f"{speeds[0]}..{speeds[-1]}")
    times, shares = {}, {}
    for workers in (1, 2):
        for _ in range(args.repeats):
            seconds, rows, share = timed_study(study, workers)
            if workers not in times or seconds < times[workers]:
                times[workers], shares[workers] = seconds, share
                task_seconds = [r["seconds"] for r in rows]
        print(f"  {workers} worker{'s' if workers > 1 else ' '}: {times[workers]:6.2f} s wall "
              f"(task times {min(task_seconds):.2f}-{max(task_seconds):.2f} s, sum {sum(task_seconds):.2f} s; "
              f"tasks' CPU time / wall time {shares[workers]:.2f})")
    print(f"speed-up of 2 workers over 1: {times[1] / times[2]:.2f}x (ideal 2.00x)")
    if min(shares.values()) < 0.9:
        print("  note: the tasks got less than 90% of a core each: other work shared the cores, so this "
              "speed-up is below that of an idle machine")

    base = copy.deepcopy(tomllib.loads(FIG2A.read_text()))
    base["model"].update(nx=6, nt=6)
    trivial = make_study("trivial", base, "evaluate",
                         [Axis("sensors[0].sigma", [1.0 + i / 100 for i in range(args.trivial)])])
    local = min(in_process(trivial) for _ in range(args.repeats))
    with dask_client(workers=1) as client, tempfile.TemporaryDirectory() as out:
        client.run(warm_up)
        dask_seconds = None
        for repeat in range(args.repeats):
            start = time.perf_counter()
            run_study(trivial, output=Path(out) / f"repeat{repeat}", client=client, progress=False,
                      stream=io.StringIO())
            elapsed = time.perf_counter() - start
            dask_seconds = elapsed if dask_seconds is None else min(dask_seconds, elapsed)
    n = args.trivial
    print(f"{n} trivial tasks (`oed evaluate`, nx=6, nt=6): in-process {local / n * 1e3:.1f} ms/task, "
          f"Dask with 1 worker {dask_seconds / n * 1e3:.1f} ms/task")
    print(f"overhead of Dask per task: {(dask_seconds - local) / n * 1e3:.1f} ms "
          f"({dask_seconds / local:.2f}x the in-process time of a trivial task)")


if __name__ == "__main__":
    main()
