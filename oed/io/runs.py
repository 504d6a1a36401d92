"""One run, one folder: a manifest says which run wrote the folder; a lock keeps concurrent runs out.

A run folder holds `manifest.json` (run id, case file and its SHA-256,
command, `oed` version, start and end time, status, files written) next to
the results. A folder that holds another run's results is refused unless
`overwrite`, which first removes that run's files (those its manifest lists,
oed's own result names, and temporary files of interrupted writes; nothing
else). While a run writes, it holds an exclusive lock on `.oed.lock` (an
flock, released by the operating system even if the process dies), so a
second run into the same folder is refused at once.

With `stage` (what `oed run` asks for), an overwrite leaves the earlier
results in place while the new run writes: its files go to a hidden folder
inside, `.oed-new-RUNID` (`RunFolder.dir`), and only when the run closes its
manifest (done, not optimal, or interrupted with something kept) are the
earlier files moved aside and the new ones renamed in, and the earlier ones
then deleted. Renames need no free space, so a full disk (or any failure)
during the run leaves the earlier results whole, and the error says so; the
staging folder is removed (a killed run's is removed by the next run).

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
STAGING, ASIDE = ".oed-new-", ".oed-old-"  # a staged run's folder; the earlier files in it while replaced
RESULT_NAMES = ("design.json", "design.npz", "design.png", "starts", "online.json", "online.npz", "online.png",
                "checkpoint", MANIFEST)


def sha256(text: str | bytes) -> str:
    return hashlib.sha256(text.encode() if isinstance(text, str) else text).hexdigest()


def _as_final(exc: OutputError, staging: Path, folder: Path) -> OutputError:
    """A failed write in the staging folder said of the file it was for, and that the earlier results are whole."""
    path = exc.path.replace(str(staging) + os.sep, str(folder) + os.sep)
    reason = str(exc)[len(exc.path) + 2:].split("; any earlier file")[0]
    return OutputError(path, f"{reason}; the new results were not kept: the earlier run's results in {folder} are "
                             f"unchanged")


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


class RunFolder:
    """Context manager around a run's output folder (see the module docstring)."""

    def __init__(self, path: str | os.PathLike, *, case_path: str, case_text: str | bytes, command: list[str],
                 overwrite: bool = False, option: str = "--output", resume: bool = False,
                 claim_on_write: bool = False, stage: bool = False):
        self.path = Path(path)
        self.case_path, self.case_sha256, self.command = case_path, sha256(case_text), command
        self.overwrite, self.option, self.resume = overwrite, option, resume
        self.claim_on_write, self.stage = claim_on_write, stage
        self.dir = self.path  # where the run writes: the folder, or its staging folder (see the module docstring)
        self._swapped = False
        self._staging: Path | None = None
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
        """Make the folder this run's: remove the earlier run's files (with overwrite; with `stage`, write
        beside them instead), write the manifest."""
        if self.manifest:
            return
        self._remove_stale()
        if self._earlier and self.overwrite and self.stage:
            self.dir = self._staging = self.path / f"{STAGING}{self.run_id}"
            try:
                self.dir.mkdir()
            except OSError as exc:
                self.dir = self.path
                raise OutputError(str(self.path), f"cannot create the folder for the new results ({exc.strerror}); "
                                  f"the earlier results there are unchanged") from None
        elif self._earlier and self.overwrite:
            self._clear()
        manifest = {"run_id": self.run_id, "case": self.case_path, "case_sha256": self.case_sha256,
                    "command": self.command, "oed_version": __version__, "started": self.started, "status": "running",
                    "files": []}
        storage.write_json(self.dir / MANIFEST, manifest)
        self.manifest = manifest

    def __exit__(self, kind, exc, tb):
        with deferred():  # a second Ctrl-C here waits the milliseconds until the manifest is closed
            try:
                staged, staging = self.staged, self.dir
                if self.manifest.get("status") == "running":
                    stopped = kind is not None and issubclass(kind, (KeyboardInterrupt, Interrupted))
                    try:
                        if staged and not (stopped and self.files):
                            self._discard()  # nothing of this run is kept: the earlier results stay as they are
                        else:  # with staging: an interrupted run that kept something replaces the earlier results
                            self.finish("interrupted" if stopped else "failed",
                                        note=f"{kind.__name__}: {exc}" if kind else "")
                    except OutputError:  # e.g. the disk is full: the manifest keeps saying "running"
                        pass
                if self.staged:  # the swap did not happen (a failed write or rename): the earlier results stay
                    self._discard()
                if staged and not self._swapped and isinstance(exc, OutputError):
                    raise _as_final(exc, staging, self.path) from None
            finally:
                self._release_lock()
        return False

    @property
    def staged(self) -> bool:
        """True while the run writes beside the earlier results (until they are swapped)."""
        return self.dir != self.path

    def finish(self, status: str, note: str = "") -> None:
        manifest = {**self.manifest, "status": status, "finished": _now(), "files": sorted(set(self.files))}
        if note:
            manifest["note"] = note
        storage.write_json(self.dir / MANIFEST, manifest)
        self.manifest = manifest  # only once written: a failed write leaves it "running" for __exit__
        if self.staged:
            self._swap()

    def wrote(self, *paths) -> None:
        for p in paths:
            self.files.append(Path(p).relative_to(self.dir).as_posix())

    def final(self, path) -> Path:
        """Where a file the run wrote into `dir` lies once the run is done (the same path unless staged)."""
        path = Path(path)
        staging = self._staging
        return self.path / path.relative_to(staging) if staging and path.is_relative_to(staging) else path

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

    def _earlier_files(self) -> list[Path]:
        """The earlier run's files and folders in the folder: those its manifest lists, oed's own result names, and
        temporary files of interrupted writes (nothing else; no folder but oed's own)."""
        old = self.read_manifest()
        listed = [self.path / f for f in old.get("files", []) if isinstance(f, str)]
        temporary = [p for name in RESULT_NAMES for p in self.path.glob(storage.temporary_name(Path(name)) + "*"
                                                                                   + storage.TEMPORARY_SUFFIX)]
        found = []
        for target in [self.path / n for n in RESULT_NAMES] + listed + temporary:
            if not self._inside(target) or not (target.exists() or target.is_symlink()) or target in found:
                continue
            if target.is_dir() and not target.is_symlink() and not (target.name in RESULT_NAMES
                                                                    and target.parent == self.path):
                continue
            if any(p in found for p in target.parents):  # inside a folder already listed
                continue
            found.append(target)
        return found

    def _clear(self) -> None:
        for target in self._earlier_files():
            try:
                if target.is_dir() and not target.is_symlink():
                    shutil.rmtree(target)
                else:
                    target.unlink()
            except OSError as exc:
                raise OutputError(str(target), f"cannot remove the earlier result ({exc.strerror})") from None

    def _swap(self) -> None:
        """The staged results in place of the earlier ones, by renames only (no free space needed, not even for a
        folder): the earlier files into the staging folder under hidden names, the new ones out of it into their
        places (the manifest last), then the staging folder with the earlier files deleted. A failed rename puts
        everything back."""
        moved: list[tuple[Path, Path]] = []  # (from, to), undone in reverse on failure
        try:
            new = sorted((p for p in self.dir.iterdir() if not p.name.startswith(ASIDE)),
                         key=lambda p: p.name == MANIFEST)
            for k, target in enumerate(self._earlier_files()):
                moved.append((target, self.dir / f"{ASIDE}{k}-{target.name}"))
                os.rename(*moved[-1])
            for entry in new:
                moved.append((entry, self.path / entry.name))
                os.replace(*moved[-1])
        except OSError as exc:
            for source, target in reversed(moved):
                try:
                    os.rename(target, source)
                except OSError:
                    pass
            raise OutputError(str(self.path), f"cannot move the new results in ({exc.strerror})") from None
        self._swapped = True
        self._discard()

    def _discard(self) -> None:
        """The staging folder removed (with whatever it holds); the folder itself is never touched here."""
        if self.staged:
            shutil.rmtree(self.dir, ignore_errors=True)
            self.dir = self.path

    def _remove_stale(self) -> None:
        """Staging folders of runs that were killed (this run holds the lock: nobody else writes them)."""
        for stale in self.path.glob(f"{STAGING}*"):
            if stale.is_dir() and not stale.is_symlink():
                shutil.rmtree(stale, ignore_errors=True)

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
