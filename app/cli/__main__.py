"""``python -m app.cli …``: the same as ``ellipsafe …``."""

import sys

from app.cli.main import main

sys.exit(main())
