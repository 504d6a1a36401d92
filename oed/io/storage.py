"""Result files written atomically, and JSON that is strict.

Every file is written to a temporary file in the same folder (``.NAME.*.tmp``),
flushed to disk, and renamed over the target (`os.replace` is atomic on one
file system), so a reader sees the old file or the new one, never a part. A
failure (full disk, read-only folder) raises `OutputError` naming the path,
removes the temporary file and leaves any earlier file intact; so does an
interruption (KeyboardInterrupt) in the middle of a write.

Files that belong together (design.json and design.npz) are written as a
group: every temporary file first, then the renames, so a failed write leaves
none of the group's new files (`write_group`).

JSON is strict: NaN and infinities (which `json` would write as the invalid
tokens NaN and Infinity) are written as null, and `dumps(..., note=True)` says
where in a top-level ``"non_finite"`` list.
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from oed.errors import OutputError

TEMPORARY_SUFFIX = ".tmp"
_UMASK: int | None = None


def _file_mode() -> int:
    """0o666 less the process's umask: what `open` would have given (mkstemp gives 0o600)."""
    global _UMASK
    if _UMASK is None:
        _UMASK = os.umask(0)
        os.umask(_UMASK)
    return 0o666 & ~_UMASK


def temporary_name(path: Path) -> str:
    """The prefix of the temporary files of `path` (a run folder's cleanup looks for them)."""
    return f".{path.name}."


def _failed(path: Path, exc: OSError) -> OutputError:
    return OutputError(str(path), f"cannot write ({exc.strerror or exc}); any earlier file there is unchanged")


def _stage(path: Path, data: bytes) -> str:
    """`data` in a flushed temporary file beside `path`; returns its name (removed again on failure)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=temporary_name(path), suffix=TEMPORARY_SUFFIX, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), _file_mode())
            _write_data(f, data)
    except BaseException:
        _remove(tmp)
        raise
    return tmp


def _write_data(f, data: bytes) -> None:
    """Write, flush and sync (one function, so that tests can make it fail like a full disk)."""
    f.write(data)
    f.flush()
    os.fsync(f.fileno())


def _remove(name: str) -> None:
    try:
        os.unlink(name)
    except OSError:
        pass


def write_group(files: dict) -> list[Path]:
    """Write {path: bytes} atomically as a group: all temporary files, then all renames.

    If any temporary file cannot be written, none of the targets changes.
    """
    staged: list[tuple[Path, str]] = []
    current = None
    try:
        for path, data in files.items():
            current = Path(path)
            staged.append((current, _stage(current, data)))
        for path, tmp in staged:
            current = path
            os.replace(tmp, path)
        staged = []
    except OSError as exc:
        raise _failed(current, exc) from None
    finally:
        for _, tmp in staged:  # after a failure (or an interruption): nothing half done is left
            _remove(tmp)
    return [Path(p) for p in files]


def write_bytes(path, data: bytes) -> Path:
    return write_group({path: data})[0]


def write_text(path, text: str) -> Path:
    return write_bytes(path, text.encode("utf-8"))


def json_bytes(obj: Any, indent: int | None = 1) -> bytes:
    return (dumps(obj, indent=indent, note=True) + "\n").encode("utf-8")


def write_json(path, obj: Any, indent: int | None = 1) -> Path:
    return write_bytes(path, json_bytes(obj, indent))


def npz_bytes(**arrays) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def write_npz(path, **arrays) -> Path:
    return write_bytes(path, npz_bytes(**arrays))


def figure_bytes(figure, suffix: str, dpi: int = 120) -> bytes:
    buffer = io.BytesIO()
    figure.savefig(buffer, dpi=dpi, format=suffix.lstrip(".") or "png")
    return buffer.getvalue()


def write_figure(path, figure, dpi: int = 120) -> Path:
    """Save a matplotlib figure (format from the suffix) atomically."""
    return write_bytes(path, figure_bytes(figure, Path(path).suffix, dpi))


def finite(obj: Any, notes: list | None = None, where: str = "") -> Any:
    """A copy with every non-finite float replaced by None and numpy scalars/arrays made plain.

    With `notes`, the place of each replaced value (e.g. ``fim[0][1]``) is appended to it.
    """
    if isinstance(obj, dict):
        return {str(k): finite(v, notes, f"{where}.{k}" if where else str(k)) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    if isinstance(obj, (list, tuple)):
        return [finite(v, notes, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        if math.isfinite(value):
            return value
        if notes is not None:
            notes.append(f"{where or 'value'} = {value}")
        return None
    return obj


MAX_NOTES = 20


def dumps(obj: Any, indent: int | None = None, note: bool = False, **options) -> str:
    """Strict JSON (non-finite numbers as null; with `note`, listed in a top-level "non_finite").

    `options` go to `json.dumps` (e.g. sort_keys and separators for a canonical key).
    """
    notes: list[str] = []
    plain = finite(obj, notes)
    if note and notes and isinstance(plain, dict):
        shown = notes[:MAX_NOTES] + ([f"... and {len(notes) - MAX_NOTES} more"] if len(notes) > MAX_NOTES else [])
        plain["non_finite"] = {"note": "these values were not finite numbers and are written as null",
                               "values": shown}
    return json.dumps(plain, indent=indent, allow_nan=False, **options)
