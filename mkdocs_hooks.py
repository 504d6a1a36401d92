"""mkdocs hooks of the documentation site (mkdocs.yml, `hooks:`).

mkdocs-jupyter renders the notebooks with nbconvert, whose HTML templates live
in `<prefix>/share/jupyter/nbconvert/templates`. In a virtual environment
created over an interpreter that already has nbconvert (system site packages),
they sit under the base interpreter's prefix, where jupyter_core does not look
from inside the environment, and the build stops with "No template
sub-directory with name 'lab'". Adding that folder to JUPYTER_PATH lets
nbconvert find them; nothing changes where the templates are in the
environment itself.
"""

import os
import sys
from pathlib import Path


def on_config(config):
    base = Path(sys.base_prefix) / "share" / "jupyter"
    if sys.prefix != sys.base_prefix and (base / "nbconvert" / "templates").is_dir():
        paths = [p for p in os.environ.get("JUPYTER_PATH", "").split(os.pathsep) if p]
        if str(base) not in paths:
            os.environ["JUPYTER_PATH"] = os.pathsep.join(paths + [str(base)])
    return config
