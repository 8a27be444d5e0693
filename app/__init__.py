"""ellipsafe's application layer, on top of :mod:`planner` (which never imports it).

* :mod:`app.cli`: the ``ellipsafe`` command, one module per sub-command;
* :mod:`app.web`: the browser demo (``ellipsafe serve``) on viser;
* :mod:`app.bench`: ``ellipsafe bench`` (and ``--scaling``);
* :mod:`app.sweep`: ``ellipsafe sweep``, Monte-Carlo noise sweeps on Dask;
* :mod:`app.headless`, :mod:`app.report`, :mod:`app.plots`, :mod:`app.output`: a headless run,
  its log.json / summary.json, its figures and the output folders.
"""
