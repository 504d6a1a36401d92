"""One run, one folder: a manifest says which run wrote the folder; a lock keeps concurrent runs out.

A run folder holds `manifest.json` (run id, case file and its SHA-256,
command, `oed` version, start and end time, status, files written) next to
the results. A folder that holds another run's results is refused unless
`overwrite`, which first removes that run's files (those its manifest lists,
oed's own result names, and temporary files of interrupted writes; nothing
else). While a run writes, it holds an exclusive lock on `.oed.lock` (an
flock, released by the operating system even if the process dies), so a
second run into the same folder is refused at once.

With `claim_on_write`, the folder is claimed (the earlier run's files
removed, the manifest written) only by `claim()`, which a run calls just
before its first result file: a run that ends before that (bad input found
while setting up, Ctrl-C) leaves the folder as it found it, the earlier
results included.

Statuses: running, done, not optimal, interrupted, failed. A manifest still
saying "running" whose lock nobody holds is a run that was killed.
"""

from __future__ import annotations

import datetime as _dt
import errno
import hashlib
import json
import os
import shutil
import uuid
from pathlib import Path

from oed._version import __version__
from oed.errors import InputError, Interrupted, OutputError
from oed.io import storage
from oed.io.interrupt import deferred

try:
    import fcntl
except ImportError:  # not POSIX: no lock, the manifest still refuses an occupied folder
    fcntl = None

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

    def __init__(self, path: str | os.PathLike, *, case_path: str, case_text: str | bytes, command: list[str],
                 overwrite: bool = False, option: str = "--output", resume: bool = False,
                 claim_on_write: bool = False):
        self.path = Path(path)
        self.case_path, self.case_sha256, self.command = case_path, sha256(case_text), command
        self.overwrite, self.option, self.resume = overwrite, option, resume
        self.claim_on_write = claim_on_write
        self.run_id = uuid.uuid4().hex[:12]
        self.files: list[str] = []
        self._lock = None
        self._created: list[Path] = []  # folders this run made (removed again if it writes nothing)
        self._earlier = ""
        self.started = ""
        self.manifest: dict = {}

    # -- entering: lock, refuse or clear, manifest ---------------------------------

    def __enter__(self) -> "RunFolder":
        self._check_links()
        if self.path.exists() and not self.path.is_dir():
            raise InputError(self.option, f"{self.path} is a file; give a folder for the results")
        self.started = _now()
        self._make_folder()
        try:
            self._acquire_lock()
            self._earlier = self._earlier_results()
            if self._earlier and not (self.overwrite or self.resume):
                raise InputError(self.option, f"{self.path} holds the results of an earlier run ({self._earlier}); "
                                 f"use --overwrite to replace them, or another folder")
            if self.resume:
                self.run_id = self.read_manifest().get("run_id", self.run_id)
            if not self.claim_on_write:
                self.claim()
        except BaseException:
            self._release_lock()
            raise
        return self

    def claim(self) -> None:
        """Make the folder this run's: remove the earlier run's files (with overwrite), write the manifest."""
        if self.manifest:
            return
        if self._earlier and self.overwrite:
            self._clear()
        manifest = {"run_id": self.run_id, "case": self.case_path, "case_sha256": self.case_sha256,
                    "command": self.command, "oed_version": __version__, "started": self.started, "status": "running",
                    "files": []}
        storage.write_json(self.path / MANIFEST, manifest)
        self.manifest = manifest

    def __exit__(self, kind, exc, tb):
        with deferred():  # a second Ctrl-C here waits the milliseconds until the manifest is closed
            try:
                if self.manifest.get("status") == "running":
                    stopped = kind is not None and issubclass(kind, (KeyboardInterrupt, Interrupted))
                    try:
                        self.finish("interrupted" if stopped else "failed",
                                    note=f"{kind.__name__}: {exc}" if kind else "")
                    except OutputError:  # e.g. the disk is full: the manifest keeps saying "running"
                        pass
            finally:
                self._release_lock()
        return False

    def finish(self, status: str, note: str = "") -> None:
        manifest = {**self.manifest, "status": status, "finished": _now(), "files": sorted(set(self.files))}
        if note:
            manifest["note"] = note
        storage.write_json(self.path / MANIFEST, manifest)
        self.manifest = manifest  # only once written: a failed write leaves it "running" for __exit__

    def wrote(self, *paths) -> None:
        for p in paths:
            self.files.append(Path(p).relative_to(self.path).as_posix())

    def stamp(self) -> dict:
        """What each result file records of its run: run id, case and its hash."""
        return {"run_id": self.run_id, "case": self.case_path, "case_sha256": self.case_sha256}

    def read_manifest(self) -> dict:
        try:
            data = json.loads((self.path / MANIFEST).read_text())
        except (OSError, ValueError):
            return {}
        return data if isinstance(data, dict) else {}

    # -- helpers -----------------------------------------------------------------------

    def _check_links(self) -> None:
        """A symbolic link on the way that leads nowhere (dangling, or a loop) refused in one line, not as
        mkdir's "File exists"."""
        for link in (self.path, *self.path.parents):
            if not link.is_symlink():
                continue
            try:
                os.stat(link)
            except OSError as exc:
                what = ("a symbolic link loop" if exc.errno == errno.ELOOP else
                        f"a symbolic link to {os.readlink(link)}, which does not exist")
                raise InputError(self.option, f"{link} is {what}; give a folder for the results") from None

    def _make_folder(self) -> None:
        missing = [p for p in (self.path, *self.path.parents) if not p.exists()]
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(str(self.path), f"cannot create the folder ({exc.strerror})") from None
        self._created = missing  # innermost first

    def _remove_created(self) -> None:
        for folder in self._created:
            try:
                folder.rmdir()  # only if empty
            except OSError:
                break
        self._created = []

    def _earlier_results(self) -> str:
        old = self.read_manifest()
        present = [n for n in RESULT_NAMES if n != MANIFEST and (self.path / n).exists()]
        if old and (old.get("files") or present):
            status = old.get("status", "?")
            if status == "running":
                status = "running when it ended: it was killed"
            return f"run {old.get('run_id', '?')} of {old.get('case', '?')}, {status}"
        return ", ".join(present)

    def _inside(self, target: Path) -> bool:
        root = self.path.resolve()
        return target.resolve() != root and root in target.resolve().parents

    def _clear(self) -> None:
        old = self.read_manifest()
        listed = [self.path / f for f in old.get("files", []) if isinstance(f, str)]
        temporary = [p for name in RESULT_NAMES for p in self.path.glob(storage.temporary_name(Path(name)) + "*"
                                                                                   + storage.TEMPORARY_SUFFIX)]
        for target in [self.path / n for n in RESULT_NAMES] + listed + temporary:
            if not self._inside(target) or not (target.exists() or target.is_symlink()):
                continue
            try:
                if target.is_dir() and not target.is_symlink():
                    if target.name in RESULT_NAMES and target.parent == self.path:  # oed's own folders only
                        shutil.rmtree(target)
                else:
                    target.unlink()
            except OSError as exc:
                raise OutputError(str(target), f"cannot remove the earlier result ({exc.strerror})") from None

    def _acquire_lock(self) -> None:
        if fcntl is None:
            return
        lock = self.path / LOCK
        for _ in range(10):
            try:
                fd = os.open(lock, os.O_CREAT | os.O_RDWR, 0o644)
            except OSError as exc:
                raise OutputError(str(lock), f"cannot create the run lock ({exc.strerror})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                raise InputError(self.option, f"{self.path} is being written by another run right now; wait for "
                                 f"it or choose another folder") from None
            try:  # the lock file may have been removed by the run that held it: then lock the new one
                if os.stat(lock).st_ino == os.fstat(fd).st_ino:
                    self._lock = fd
                    return
            except FileNotFoundError:
                pass
            os.close(fd)
        raise OutputError(str(lock), "cannot take the run lock (the lock file keeps changing)")

    def _release_lock(self) -> None:
        if self._lock is None:
            return
        try:
            try:
                os.unlink(self.path / LOCK)  # while still holding it: see _acquire_lock
            except OSError:
                pass
            fcntl.flock(self._lock, fcntl.LOCK_UN)
        finally:
            os.close(self._lock)
            self._lock = None
            self._remove_created()
