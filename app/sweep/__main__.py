"""``python -m app.sweep …``: the same as ``ellipsafe sweep …`` (same messages and exit codes;
the runs go to Dask from the imported :mod:`app.sweep.worker`, so that Dask pickles ``run_one``
by reference, not from ``__main__``)."""

import sys

from app.cli.main import main

sys.exit(main(["sweep", *sys.argv[1:]]))
