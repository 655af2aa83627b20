"""One way to fan out: Dask (``distributed``), an embedded ``LocalCluster`` by default or an existing cluster.

``dask_client(scheduler, workers)`` yields a ``distributed.Client``: with no
scheduler address it starts a ``LocalCluster`` of ``workers`` single-threaded
worker processes (no dashboard, quiet logs) and shuts it down afterwards;
with ``tcp://HOST:PORT`` it connects to a running ``dask scheduler`` (a
validated address, a one-line error if nothing answers). ``run_tasks``
submits one task per item and hands each result to a callback the moment it
arrives (``as_completed``), with a tqdm bar on stderr. A worker that dies
mid-task loses nothing: the scheduler re-runs its tasks on the surviving
workers (``distributed.scheduler.allowed-failures`` times), and callers store
every result as it arrives so that an interrupted job resumes from disk.
``twmr montecarlo`` (batches of runs) and ``twmr.report.sweep.run_jobs`` (the
comparison's sweeps) both go through here.
"""

from __future__ import annotations

import contextlib
import logging
import re
import sys
import uuid
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from tqdm import tqdm

from twmr.errors import TwmrError, UsageError

_ADDRESS = re.compile(r"^(tcp|tls)://[A-Za-z0-9._\-\[\]:]+:\d{1,5}$")


class EngineError(TwmrError):
    """The Dask cluster could not be reached or started."""

    exit_code = 4


def check_scheduler(address: str) -> str:
    """A scheduler address ``tcp://HOST:PORT`` (or ``tls://``), else a UsageError."""
    if not _ADDRESS.match(address):
        raise UsageError(f"--scheduler: expected tcp://HOST:PORT, got {address!r}")
    port = int(address.rsplit(":", 1)[1])
    if not 0 < port < 65536:
        raise UsageError(f"--scheduler: port {port} is out of range")
    return address


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int = 1, *, timeout_s: float = 10.0) -> Iterator[Any]:
    """A ``distributed.Client``: of an embedded ``LocalCluster`` (``workers`` processes) or of ``scheduler``."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        check_scheduler(scheduler)
        try:
            client = Client(scheduler, timeout=f"{timeout_s}s")
        except (OSError, TimeoutError) as exc:
            raise EngineError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        try:
            yield client
        finally:
            client.close()
        return
    if workers < 1:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    cluster = LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        silence_logs=logging.CRITICAL,  # a worker's heartbeat racing the shutdown is not news
    )
    client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()


def n_workers(client: Any) -> int:
    """Workers currently connected to the client's scheduler."""
    return len(client.scheduler_info().get("workers", {}))


def run_tasks(
    client: Any,
    fn: Callable[..., Any],
    items: Sequence[tuple[Any, ...]],
    on_result: Callable[[int, Any], None],
    *,
    desc: str = "tasks",
    unit: str = "task",
    weights: Sequence[int] | None = None,
    progress: bool | None = None,
    total: int | None = None,
    initial: int = 0,
) -> None:
    """Run ``fn(*items[i])`` for every i on the cluster; ``on_result(i, result)`` as each one completes.

    ``weights[i]`` is what item i adds to the progress bar (e.g. the runs in a batch); ``total`` and
    ``initial`` let the bar count work already done (a resumed job). An exception in a task is re-raised
    here after the other tasks are cancelled; Ctrl-C cancels what has not finished and re-raises.
    """
    from distributed import as_completed

    show = sys.stderr.isatty() if progress is None else progress
    w = list(weights) if weights is not None else [1] * len(items)
    token = uuid.uuid4().hex[:8]
    futures = [client.submit(fn, *args, key=f"{desc}-{token}-{i}", pure=False) for i, args in enumerate(items)]
    index = {f.key: i for i, f in enumerate(futures)}
    bar_total = total if total is not None else sum(w)
    with tqdm(total=bar_total, initial=initial, desc=desc, unit=unit, disable=not show, file=sys.stderr) as bar:
        try:
            for fut in as_completed(futures):
                i = index[fut.key]
                on_result(i, fut.result())
                bar.update(w[i])
                fut.release()
        except BaseException:
            client.cancel(futures)
            raise
