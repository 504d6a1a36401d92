"""PEP 517 build backend of the test plugin packages: setuptools, or the stdlib.

It hands everything to ``setuptools.build_meta`` where setuptools can build a
wheel (setuptools >= 70.1, or the ``wheel`` package installed). Older
setuptools without ``wheel`` cannot, not even the metadata ("invalid command
'bdist_wheel'"), and offline nothing can be fetched; then this module builds
the same pure-Python wheel with the standard library: the packages listed in
``[tool.setuptools] packages`` and a dist-info with METADATA, WHEEL,
entry_points.txt and RECORD. Used by tests/test_plugins.py with
``pip install --no-build-isolation``.
"""

from __future__ import annotations

import base64
import hashlib
import importlib.util
import os
import re
import tarfile
import zipfile

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib

import setuptools


def _setuptools_builds_wheels() -> bool:
    version = tuple(int(p) for p in re.findall(r"\d+", setuptools.__version__)[:2])
    return version >= (70, 1) or importlib.util.find_spec("wheel") is not None


if _setuptools_builds_wheels():
    from setuptools.build_meta import *  # noqa: F401,F403
else:
    def _project() -> dict:
        with open("pyproject.toml", "rb") as f:
            return tomllib.load(f)

    def _names(data: dict) -> tuple[str, str, str]:
        project = data["project"]
        name, version = project["name"], project["version"]
        return name, version, re.sub(r"[-_.]+", "_", name).lower()

    def _dist_info(data: dict) -> dict[str, str]:
        project = data["project"]
        name, version, _ = _names(data)
        metadata = f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n"
        if "description" in project:
            metadata += f"Summary: {project['description']}\n"
        if "requires-python" in project:
            metadata += f"Requires-Python: {project['requires-python']}\n"
        files = {
            "METADATA": metadata,
            "WHEEL": "Wheel-Version: 1.0\nGenerator: oed-test-fixture-backend\nRoot-Is-Purelib: true\nTag: py3-none-any\n",
        }
        groups = project.get("entry-points", {})
        if groups:
            files["entry_points.txt"] = "".join(
                f"[{group}]\n" + "".join(f"{k} = {v}\n" for k, v in eps.items()) + "\n" for group, eps in groups.items()
            )
        return files

    def get_requires_for_build_wheel(config_settings=None):
        return []

    def get_requires_for_build_sdist(config_settings=None):
        return []

    def prepare_metadata_for_build_wheel(metadata_directory, config_settings=None):
        data = _project()
        _, version, dist = _names(data)
        info = f"{dist}-{version}.dist-info"
        os.makedirs(os.path.join(metadata_directory, info), exist_ok=True)
        for fname, text in _dist_info(data).items():
            with open(os.path.join(metadata_directory, info, fname), "w") as f:
                f.write(text)
        return info

    def build_wheel(wheel_directory, config_settings=None, metadata_directory=None):
        data = _project()
        _, version, dist = _names(data)
        info = f"{dist}-{version}.dist-info"
        files: dict[str, bytes] = {}
        for package in data["tool"]["setuptools"]["packages"]:
            root = package.replace(".", "/")
            for dirpath, dirnames, filenames in os.walk(root):
                dirnames[:] = [d for d in dirnames if d != "__pycache__"]
                for fname in sorted(filenames):
                    if fname.endswith((".pyc", ".pyo")):
                        continue
                    path = os.path.join(dirpath, fname)
                    with open(path, "rb") as f:
                        files[path.replace(os.sep, "/")] = f.read()
        for fname, text in _dist_info(data).items():
            files[f"{info}/{fname}"] = text.encode()
        record = []
        for path, content in files.items():
            digest = base64.urlsafe_b64encode(hashlib.sha256(content).digest()).rstrip(b"=").decode()
            record.append(f"{path},sha256={digest},{len(content)}")
        record.append(f"{info}/RECORD,,")
        files[f"{info}/RECORD"] = ("\n".join(record) + "\n").encode()
        wheel_name = f"{dist}-{version}-py3-none-any.whl"
        with zipfile.ZipFile(os.path.join(wheel_directory, wheel_name), "w", zipfile.ZIP_DEFLATED) as zf:
            for path, content in files.items():
                zf.writestr(path, content)
        return wheel_name

    def build_sdist(sdist_directory, config_settings=None):
        data = _project()
        _, version, dist = _names(data)
        base = f"{dist}-{version}"
        with tarfile.open(os.path.join(sdist_directory, f"{base}.tar.gz"), "w:gz") as tf:
            for entry in ["pyproject.toml", os.path.basename(__file__), *data["tool"]["setuptools"]["packages"]]:
                tf.add(entry, arcname=f"{base}/{entry}",
                       filter=lambda info: None if "__pycache__" in info.name else info)
        return f"{base}.tar.gz"
