"""ellipsafe's application layer: CLI, viser server, plots and reports."""
