"""Result files written atomically, and JSON that is strict.

Every file is written to a temporary file in the same folder, flushed to
disk, and renamed over the target (`os.replace` is atomic on one file
system), so a reader sees the old file or the new one, never a part. A
failure (full disk, read-only folder) raises `OutputError` naming the path
and leaves any earlier file intact.

JSON is strict: NaN and infinities (which `json` would write as the invalid
tokens NaN and Infinity) are written as null.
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


def _atomic(path: str | os.PathLike, data: bytes) -> Path:
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        tmp = None
    except OSError as exc:
        raise OutputError(str(path), f"cannot write ({exc.strerror or exc}); any earlier file there is unchanged") from None
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
    return path


def write_bytes(path, data: bytes) -> Path:
    return _atomic(path, data)


def write_text(path, text: str) -> Path:
    return _atomic(path, text.encode("utf-8"))


def write_json(path, obj: Any, indent: int | None = 1) -> Path:
    return write_text(path, dumps(obj, indent=indent) + "\n")


def write_npz(path, **arrays) -> Path:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return _atomic(path, buffer.getvalue())


def write_figure(path, figure, dpi: int = 120) -> Path:
    """Save a matplotlib figure (format from the suffix) atomically."""
    buffer = io.BytesIO()
    figure.savefig(buffer, dpi=dpi, format=Path(path).suffix.lstrip(".") or "png")
    return _atomic(path, buffer.getvalue())


def finite(obj: Any) -> Any:
    """A copy with every non-finite float replaced by None and numpy scalars/arrays made plain."""
    if isinstance(obj, dict):
        return {str(k): finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite(obj.tolist())
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if math.isfinite(value) else None
    return obj


def dumps(obj: Any, indent: int | None = None) -> str:
    """Strict JSON (non-finite numbers as null)."""
    return json.dumps(finite(obj), indent=indent, allow_nan=False)
