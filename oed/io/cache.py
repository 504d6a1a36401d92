"""A user cache folder for things that are slow to build and quick to check (e.g. a planner's NLP).

Where: ``$OED_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/oed``, else
``~/.cache/oed``. Everything in it may be deleted at any time; it is rebuilt on
the next use.

An entry is one file ``KIND/KEY.entry``: a first line of JSON (the package
version, the key, a description, the payload's length and SHA-256) and the
payload after it. The key is the SHA-256 of the package version and of the
caller's description of what the payload was built from (`key`), so another
version or another structure never finds the entry. An entry is written
atomically (temporary file + rename); one that does not parse, was written by
another version, or whose payload is truncated or altered (length or checksum)
is not used: `load` logs why, removes it, and returns None, and the caller
builds anew. The caller stays responsible for checking that what it loads fits
what it asked for (an NLP checks its own values against the model's, say).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import oed._version as package_version
from oed.errors import OutputError
from oed.io import storage

ENVIRONMENT_VARIABLE = "OED_CACHE_DIR"
SUFFIX = ".entry"

log = logging.getLogger("oed")


def cache_dir() -> Path:
    """The cache folder (not created here)."""
    given = os.environ.get(ENVIRONMENT_VARIABLE)
    if given:
        return Path(given).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "oed"


def _version() -> str:
    return package_version.__version__  # read at each call


def key(description: Any) -> str:
    """The SHA-256 (hex) of the package version and `description` (anything JSON can write, in a stable order)."""
    text = storage.dumps([_version(), description], sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(text.encode()).hexdigest()


def source_digest(*modules) -> str:
    """The SHA-256 of the source files of `modules`: a key part that changes with the code that builds an entry
    (an editable install changes its code without changing its version)."""
    digest = hashlib.sha256()
    for module in modules:
        path = getattr(module, "__file__", None)
        digest.update(str(getattr(module, "__name__", module)).encode())
        if path:
            digest.update(Path(path).read_bytes())
    return digest.hexdigest()


@dataclass(frozen=True)
class Entry:
    meta: dict
    payload: bytes


def path_of(kind: str, entry_key: str) -> Path:
    return cache_dir() / kind / f"{entry_key}{SUFFIX}"


def load(kind: str, entry_key: str) -> Entry | None:
    """The entry `kind/entry_key`, or None if there is none or it cannot be trusted (then it is removed)."""
    path = path_of(kind, entry_key)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        log.info(f"cache: cannot read {path} ({exc.strerror or exc}); building anew")
        return None
    reason = None
    header, _, payload = data.partition(b"\n")
    try:
        meta = json.loads(header)
        if not isinstance(meta, dict):
            raise ValueError("not a JSON object")
    except ValueError:
        meta, reason = None, "its header does not parse"
    if meta is not None:
        if meta.get("version") != _version() or meta.get("key") != entry_key:
            reason = "it was written by another version or for another key"
        elif meta.get("length") != len(payload):
            reason = f"its payload has {len(payload)} bytes, not {meta.get('length')} (truncated?)"
        elif meta.get("sha256") != hashlib.sha256(payload).hexdigest():
            reason = "its payload's checksum does not match"
    if reason is not None:
        log.info(f"cache: ignoring {path}: {reason}; building anew")
        discard(kind, entry_key)
        return None
    return Entry(meta, payload)


def store(kind: str, entry_key: str, payload: bytes, **meta) -> Path | None:
    """Write the entry atomically; a cache that cannot be written is logged, never an error (returns None)."""
    header = {**meta, "version": _version(), "key": entry_key, "length": len(payload),
              "sha256": hashlib.sha256(payload).hexdigest()}
    path = path_of(kind, entry_key)
    try:
        return storage.write_bytes(path, storage.dumps(header, sort_keys=True).encode() + b"\n" + payload)
    except (OutputError, OSError) as exc:
        log.info(f"cache: not written ({exc})")
        return None


def discard(kind: str, entry_key: str) -> None:
    try:
        path_of(kind, entry_key).unlink()
    except OSError:
        pass
