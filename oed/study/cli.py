"""`oed study STUDY.toml`: its options, and the command (exit 0 every task succeeded, 1 some failed, 2 bad
input, 130 interrupted: the finished tasks are kept)."""

from __future__ import annotations

import sys

from oed.io import storage
from oed.io.interrupt import ctrl_c_raises
from oed.study.cluster import check_options
from oed.study.fields import label
from oed.study.report import markdown_table, table_json
from oed.study.runner import run_study
from oed.study.spec import load_study
from oed.study.tasks import expand, validate_tasks


def add_arguments(parser) -> None:
    """The options of `oed study`."""
    parser.add_argument("study", help="the study file (TOML, docs/studies.md)")
    parser.add_argument("--json", action="store_true", help='print {"rows": [...]} as one JSON object')
    parser.add_argument("-o", "--output", default=None, help="output folder (default results/STUDY)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="an existing Dask scheduler, e.g. tcp://127.0.0.1:8786 (default: a local cluster)")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes of the local cluster (default: one per core)")
    parser.add_argument("--resume", action="store_true",
                        help="keep the tasks whose results in the folder are complete and intact, run the rest")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the results of an earlier study in the folder (every task runs again)")
    parser.add_argument("--check", action="store_true", help="expand and validate the tasks, list them, run none")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def main(args) -> int:
    """`oed study` (the module docstring gives the exit statuses)."""
    check_options(args.workers, args.scheduler)
    study = load_study(args.study)
    tasks = expand(study)
    if args.check:
        validate_tasks(tasks)
        if args.json:
            print(storage.dumps({"tasks": [{"id": t.id, "values": t.values} for t in tasks]}))
        else:
            for task in tasks:
                print(f"{task.id}: " + ", ".join(f"{k} = {label(v)}" for k, v in task.values.items()))
            print(f"{len(tasks)} tasks ({study.command}), all valid")
        return 0
    with ctrl_c_raises():  # Ctrl-C keeps the finished tasks, even when started with SIGINT ignored
        result = run_study(study, output=args.output, scheduler=args.scheduler, workers=args.workers,
                           resume=args.resume, overwrite=args.overwrite, progress=not args.quiet, tasks=tasks,
                           command=["oed", *getattr(args, "argv", ["study", args.study])])
    if args.json:
        print(table_json(result.rows))
    else:
        print(markdown_table(study, result.rows, out=result.output), end="")
        print("wrote " + ", ".join(str(p) for p in result.files))
    if result.interrupted:
        print(f"oed: interrupted; the {len(result.rows)} finished tasks are in {result.output}", file=sys.stderr)
        return 130
    if result.failed:
        print(f"oed: {result.failed} of {len(result.rows)} tasks failed", file=sys.stderr)
        return 1
    return 0
