"""Where the data folders live: ``robots/`` and ``static_scenarios/``.

In order:

1. ``ELLIPSAFE_ROOT``, if set: that folder's ``robots/`` and ``static_scenarios/`` (e.g. a mounted
   folder of your own files in the Docker image);
2. an installed wheel's copy, ``planner/_data/`` (pyproject.toml maps the top-level folders there);
3. the checkout beside the packages (a source tree, or the editable install of ``tasks.py``).

A file path (``ellipsafe run my.toml``) is always read as given; these folders only resolve names.
"""

from __future__ import annotations

import os
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent  # planner/
PACKAGE_DATA = PACKAGE / "_data"  # only in a built wheel
CHECKOUT = PACKAGE.parent


def data_root() -> Path:
    """The folder holding ``robots/`` and ``static_scenarios/`` (see the module docstring)."""
    override = os.environ.get("ELLIPSAFE_ROOT")
    if override:
        return Path(override)
    if (PACKAGE_DATA / "robots").is_dir():
        return PACKAGE_DATA
    return CHECKOUT


ROOT = data_root()
ROBOTS_DIR = ROOT / "robots"
SCENARIOS_DIR = ROOT / "static_scenarios"
