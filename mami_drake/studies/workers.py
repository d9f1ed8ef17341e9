"""What the study runner installs on Dask workers (imported on the workers, and only where
Dask is used, so that ``import mami_drake`` does not import ``distributed``)."""

from __future__ import annotations

from distributed.diagnostics.plugin import WorkerPlugin

__all__ = ["IgnoreInterrupt", "RecycleWorker", "worker_rss"]


def worker_rss() -> int:
    """This process's resident memory [bytes] (run on a worker with ``Client.run``)."""
    import psutil

    return int(psutil.Process().memory_info().rss)


class RecycleWorker(WorkerPlugin):
    """Retires and restarts a worker whose RSS passed ``rss_limit`` [bytes] after a task.

    The runner passes its limit (``studies.runner.WORKER_RSS_LIMIT`` by default): this module
    does not import the runner, which imports it.

    drake 1.51.1 never frees a Diagram that holds a Python LeafSystem (about 2 MB per diagram
    built; drake issues #22515, #23161, #23930), so a worker's memory grows with every run.
    The check runs when a task leaves the ``executing`` state (one ``psutil`` call). Past the
    limit the worker is closed with ``close_gracefully(restart=True)``: the scheduler stops
    sending it tasks and moves (or, measured, recomputes elsewhere) the results it holds, then
    its nanny starts a fresh process in its place (the mechanism of ``dask worker --lifetime
    ... --lifetime-restart``, triggered by memory instead of time). Tasks are pure, so a task
    caught on the worker as it closes is run again elsewhere, with the same result.
    """

    name = "mami-drake-recycle"

    def __init__(self, rss_limit: int):
        self.rss_limit = int(rss_limit)
        self.worker = None
        self.closing = False

    def setup(self, worker) -> None:
        self.worker = worker
        self.closing = False

    def transition(self, key, start, finish, **kwargs) -> None:
        if start != "executing" or self.closing or self.worker is None:
            return
        rss = worker_rss()
        if rss > self.rss_limit:
            self.closing = True
            self.worker.loop.add_callback(
                self.worker.close_gracefully, restart=True,
                reason=f"mami-drake: worker RSS {rss / 2**20:.0f} MiB > {self.rss_limit / 2**20:.0f} MiB",
            )


class IgnoreInterrupt(WorkerPlugin):
    """Makes a worker of the embedded cluster ignore SIGINT: Ctrl-C is the calling process's.

    A terminal's Ctrl-C reaches every process of its foreground group, the embedded cluster's
    workers included; left alone, each would print the traceback of its interrupted event
    loop. With this plugin only the calling process sees it: it stops the study (one line,
    ``cli.py``) and closes the cluster, which kills the workers (``tests/test_interrupt.py``).
    Registered on the embedded cluster only, never on one the user started.
    """

    name = "mami-drake-ignore-interrupt"

    def setup(self, worker) -> None:
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():  # a worker process's event loop
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        # Closing the cluster after Ctrl-C cancels the runs in progress, and each worker would
        # log one warning per cancelled run; that cancellation is the intent, so it is dropped.
        import logging

        logging.getLogger("distributed.worker.state_machine").addFilter(_drop_cancelled_run)
        # And a worker whose scheduler (the calling process) has stopped logs a traceback per
        # heartbeat until its nanny kills it: the end of the study, not an error of the worker.
        logging.getLogger("distributed.worker").addFilter(_drop_lost_scheduler)


def _drop_cancelled_run(record) -> bool:
    return "ended with CancelledError" not in record.getMessage()


def _drop_lost_scheduler(record) -> bool:
    return "Failed to communicate with scheduler during heartbeat" not in record.getMessage()
