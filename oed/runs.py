"""One run, one folder: a manifest says which run wrote the folder; a lock keeps concurrent runs out.

A run folder holds `manifest.json` (run id, case file and its SHA-256,
command, `oed` version, start and end time, status, files written) next to
the results. A folder that holds another run's results is refused unless
`overwrite`, which first removes that run's files (those its manifest lists,
and oed's own result names; nothing else). While a run writes, it holds an
exclusive lock on `.oed.lock` (released by the operating system even if the
process dies), so a second run into the same folder is refused at once.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import os
import shutil
import uuid
from pathlib import Path

from oed import __version__, storage
from oed.errors import InputError, OutputError

MANIFEST = "manifest.json"
LOCK = ".oed.lock"
RESULT_NAMES = ("design.json", "design.npz", "design.png", "starts", "online.json", "online.npz", "online.png",
                "checkpoint", MANIFEST)


def sha256(text: str | bytes) -> str:
    return hashlib.sha256(text.encode() if isinstance(text, str) else text).hexdigest()


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


class RunFolder:
    """Context manager around a run's output folder (see the module docstring)."""

    def __init__(self, path: str | os.PathLike, *, case_path: str, case_text: str, command: list[str],
                 overwrite: bool = False, option: str = "--output", resume: bool = False):
        self.path = Path(path)
        self.case_path, self.case_text, self.command = case_path, case_text, command
        self.overwrite, self.option, self.resume = overwrite, option, resume
        self.run_id = uuid.uuid4().hex[:12]
        self.files: list[str] = []
        self._lock = None
        self.manifest: dict = {}

    # -- entering: lock, refuse or clear, manifest ---------------------------------

    def __enter__(self) -> "RunFolder":
        if self.path.exists() and not self.path.is_dir():
            raise InputError(self.option, f"{self.path} is a file; give a folder for the results")
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(self.option, f"cannot create the folder {self.path} ({exc.strerror})") from None
        self._acquire_lock()
        try:
            earlier = self._earlier_results()
            if earlier and not (self.overwrite or self.resume):
                raise InputError(self.option, f"{self.path} holds the results of an earlier run ({earlier}); "
                                 f"use --overwrite to replace them, or another folder")
            if earlier and self.overwrite:
                self._clear()
            if self.resume:
                old = self.read_manifest()
                self.run_id = old.get("run_id", self.run_id)
            self.manifest = {
                "run_id": self.run_id, "case": self.case_path, "case_sha256": sha256(self.case_text),
                "command": self.command, "oed_version": __version__, "started": _now(), "status": "running",
                "files": [],
            }
            storage.write_json(self.path / MANIFEST, self.manifest)
        except BaseException:
            self._release_lock()
            raise
        return self

    def __exit__(self, kind, exc, tb):
        if self.manifest.get("status") == "running":
            status = "interrupted" if kind is KeyboardInterrupt else "failed"
            try:
                self.finish(status, note=f"{kind.__name__}: {exc}" if kind else "")
            except OutputError:
                pass
        self._release_lock()
        return False

    def finish(self, status: str, note: str = "") -> None:
        self.manifest.update(status=status, finished=_now(), files=sorted(set(self.files)))
        if note:
            self.manifest["note"] = note
        storage.write_json(self.path / MANIFEST, self.manifest)

    def wrote(self, *paths) -> None:
        for p in paths:
            self.files.append(str(Path(p).relative_to(self.path)))

    def stamp(self) -> dict:
        """What each result file records of its run: run id, case and its hash."""
        return {"run_id": self.run_id, "case": self.case_path, "case_sha256": self.manifest["case_sha256"]}

    def read_manifest(self) -> dict:
        import json

        try:
            return json.loads((self.path / MANIFEST).read_text())
        except (OSError, ValueError):
            return {}

    # -- helpers -----------------------------------------------------------------------

    def _earlier_results(self) -> str:
        old = self.read_manifest()
        if old:
            return f"run {old.get('run_id', '?')} of {old.get('case', '?')}, {old.get('status', '?')}"
        present = [n for n in RESULT_NAMES if (self.path / n).exists()]
        return ", ".join(present)

    def _clear(self) -> None:
        old = self.read_manifest()
        names = set(RESULT_NAMES) | {f.split("/")[0] for f in old.get("files", [])}
        for name in names:
            target = self.path / name
            if not str(target.resolve()).startswith(str(self.path.resolve())):
                continue
            try:
                if target.is_dir():
                    shutil.rmtree(target)
                elif target.exists():
                    target.unlink()
            except OSError as exc:
                raise OutputError(str(target), f"cannot remove the earlier result ({exc.strerror})") from None

    def _acquire_lock(self) -> None:
        try:
            import fcntl
        except ImportError:  # not POSIX: no lock, the manifest still refuses an occupied folder
            return
        try:
            fd = os.open(self.path / LOCK, os.O_CREAT | os.O_RDWR, 0o644)
        except OSError as exc:
            raise OutputError(str(self.path / LOCK), f"cannot create the run lock ({exc.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise InputError(self.option, f"{self.path} is being written by another run right now; wait for it or "
                             f"choose another folder") from None
        self._lock = fd

    def _release_lock(self) -> None:
        if self._lock is None:
            return
        try:
            import fcntl

            fcntl.flock(self._lock, fcntl.LOCK_UN)
        finally:
            os.close(self._lock)
            self._lock = None
