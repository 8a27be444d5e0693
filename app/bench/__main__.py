"""``python -m app.bench [--quick] [--out DIR]``: the same as ``ellipsafe bench`` (same messages
and exit codes)."""

import sys

from app.cli.main import main

sys.exit(main(["bench", *sys.argv[1:]]))
