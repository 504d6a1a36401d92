"""A study's results on the client: one folder per task, written as the task finishes, checked on --resume.

out/<task id>/ holds `case.toml` (the task as a case file of its own),
`summary.json` (the command's summary), the command's small result files,
and last `complete.json`: the task's digest and the SHA-256 of every file
written with it. `completed_row` trusts a folder only when the digest is the
task's and every file's checksum matches, so a file damaged or cut short after
the task finished makes the task run again.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from oed.io import storage
from oed.study.commands import COMMANDS
from oed.study.tasks import Task, TaskOutcome

SUMMARY_FILE = "summary.json"  # the command's summary
CASE_FILE = "case.toml"  # the task as a case file of its own
MARKER_FILE = "complete.json"  # written last: the task's digest and the checksums of its files
ERROR_FILE = "error.txt"


def checksum(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _criterion_of(task: Task) -> str:
    design = tomllib.loads(task.case_text).get("design", {})
    return design.get("criterion", "D") if isinstance(design, dict) else "D"


def _published_of(task: Task) -> float | None:
    """The case's [published] value (docs/case-files.md), reported beside ours; None if it has none."""
    published = tomllib.loads(task.case_text).get("published", {})
    value = published.get("value") if isinstance(published, dict) else None
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def _row(task: Task, folder: Path, summary: dict | None, seconds: float, error: str | None = None,
         reused: bool = False) -> dict:
    """One line of the study's table."""
    command = COMMANDS[task.command]
    criteria = dict((summary or {}).get(command.criteria_key) or {})
    row = {
        "task": task.id,
        "values": task.values,
        "status": "failed" if summary is None else str(summary.get("status", "ok")),
        "criterion": (summary or {}).get("criterion") or _criterion_of(task),
        "criteria_hifi": criteria,
        "seconds": round(float(seconds), 3),
        "results": str(folder),
    }
    published = _published_of(task)
    if published is not None:
        row["published"] = published
    if error is not None:
        row["error"] = error
    if reused:
        row["reused"] = True
    return row


def store_result(out: Path, task: Task, outcome: TaskOutcome) -> tuple[dict, list[Path]]:
    """Write a finished task's files into out/<task id>/ (each atomically, the marker last): its row and the
    files written."""
    folder = out / task.id
    folder.mkdir(parents=True, exist_ok=True)
    (folder / MARKER_FILE).unlink(missing_ok=True)
    storage.write_text(folder / CASE_FILE, task.case_text)
    if not outcome.ok:
        for name in COMMANDS[task.command].files + (SUMMARY_FILE,):  # no stale results beside an error
            (folder / name).unlink(missing_ok=True)
        storage.write_text(folder / ERROR_FILE, outcome.error + "\n")
        return _row(task, folder, None, outcome.seconds, error=outcome.error), [folder / CASE_FILE,
                                                                                 folder / ERROR_FILE]
    (folder / ERROR_FILE).unlink(missing_ok=True)
    summary = dict(outcome.summary)
    if "files" in summary:  # the worker's temporary paths mean nothing here
        summary["files"] = {Path(p).suffix.lstrip("."): str(folder / Path(p).name) for p in summary["files"].values()}
    files = {SUMMARY_FILE: storage.dumps(summary, indent=1).encode(), **outcome.files}
    for name, data in files.items():
        storage.write_bytes(folder / name, data)
    marker = {"digest": task.digest, "seconds": outcome.seconds, "cpu_seconds": outcome.cpu_seconds,
              "worker": outcome.worker, "sha256": {n: checksum(d) for n, d in files.items()}}
    storage.write_text(folder / MARKER_FILE, storage.dumps(marker, indent=1))
    written = [folder / CASE_FILE, *(folder / n for n in files), folder / MARKER_FILE]
    return _row(task, folder, summary, outcome.seconds), written


def completed_row(out: Path, task: Task) -> tuple[dict, list[Path]] | None:
    """The row and files of a task whose results in out/<task id>/ are complete and intact for this very task,
    else None."""
    folder = out / task.id
    try:
        marker = json.loads((folder / MARKER_FILE).read_text())
        if marker.get("digest") != task.digest:
            return None
        for name, expected in marker["sha256"].items():
            if checksum((folder / name).read_bytes()) != expected:
                return None
        summary = json.loads((folder / SUMMARY_FILE).read_text())
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    files = [folder / CASE_FILE, *(folder / n for n in marker["sha256"]), folder / MARKER_FILE]
    return _row(task, folder, summary, marker.get("seconds", 0.0), reused=True), files
