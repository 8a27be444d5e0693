"""``ellipsafe sweep``: Monte-Carlo runs over seeds × σ × noise handling, in parallel on Dask.

* :mod:`app.sweep.worker`: one run (:func:`~app.sweep.worker.run_one`) and the list of runs;
* :mod:`app.sweep.cluster`: the runs on a Dask ``LocalCluster`` or an existing scheduler;
* :mod:`app.sweep.table`: one row per σ and handling, aggregated over the runs;
* :mod:`app.sweep.outputs`: runs.csv, sweep.csv, sweep.md and sweep.png;
* :mod:`app.sweep.campaign`: a whole sweep of the parsed options.

The command line is :mod:`app.cli.sweep`; ``python -m app.sweep …`` is the same as
``ellipsafe sweep …``.
"""
