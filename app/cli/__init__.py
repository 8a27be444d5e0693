"""The ``ellipsafe`` command line: :mod:`app.cli.main` builds the parser from one module per
sub-command (``run``, ``serve``, ``bench``, ``sweep``, ``fit-robot``) and :mod:`app.cli.argtypes`
holds their argument types."""
