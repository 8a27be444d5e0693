"""Where the data folders live: ``robots/`` and ``static_scenarios/`` beside the packages.

``ELLIPSAFE_ROOT`` overrides the project root (e.g. for an installed copy elsewhere).
"""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(os.environ.get("ELLIPSAFE_ROOT", Path(__file__).resolve().parent.parent))
ROBOTS_DIR = ROOT / "robots"
SCENARIOS_DIR = ROOT / "static_scenarios"
