"""Running the runs of a sweep on Dask distributed: a ``LocalCluster`` on this machine
(``--workers`` processes, one thread each) or an existing scheduler (``--scheduler``) whose
workers can import ellipsafe and read the scenario file."""

from __future__ import annotations

import logging
from typing import Any

from dask.distributed import Client, LocalCluster, as_completed
from tqdm import tqdm

from app.sweep.worker import run_one
from planner.exceptions import EllipsafeError

#: Seconds to wait for the scheduler given by ``--scheduler``.
SCHEDULER_TIMEOUT_S = 10.0


def run_specs(
    specs: list[dict[str, Any]],
    *,
    scheduler: str | None = None,
    workers: int = 2,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run every spec through :func:`run_one` on Dask distributed; results in spec order."""
    cluster = None
    if scheduler:
        try:
            client = Client(scheduler, timeout=SCHEDULER_TIMEOUT_S)
        except OSError as exc:  # refused, unknown host, timed out
            raise EllipsafeError(
                f"--scheduler {scheduler}: no Dask scheduler answered within "
                f"{SCHEDULER_TIMEOUT_S:g} s ({exc})"
            ) from None
    else:
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",  # any free port (never clash with a running cluster)
            silence_logs=logging.ERROR,
        )
        client = Client(cluster)
    try:
        futures = client.map(run_one, specs, pure=False)
        index = {f.key: k for k, f in enumerate(futures)}
        results: list[dict[str, Any] | None] = [None] * len(specs)
        bar = None
        if progress:
            bar = tqdm(total=len(specs), desc="sweep", unit="run")
        for fut in as_completed(futures):
            results[index[fut.key]] = fut.result()
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return [r for r in results if r is not None]
