"""The one study runner: many runs on Dask (``dask.distributed``), with progress and a journal.

Every study (the comparison, the Monte Carlo, the trade-off, the fault catalogue) maps a
picklable function over its tasks with :func:`map_runs` (or several maps on one
:func:`engine`). A run that fails with one of the project's own errors (:data:`RUN_ERRORS`:
a loop that cannot close, a refused assumption, a singular Jacobian, an impossible model or
scenario) is a data point, recorded with its one-line reason by :func:`failure_text`; any
other exception is a bug: it propagates from the worker with its traceback and the study's
remaining tasks are cancelled.

Where the tasks run:

- ``scheduler="tcp://host:8786"``: on an existing Dask cluster, reached with
  ``distributed.Client(address, timeout=CONNECT_TIMEOUT_S)``; an address that does not answer
  in time is a :class:`SchedulerUnreachable` (the CLI prints one line and exits 2).
- otherwise, ``processes > 1`` (default: one per core): an embedded
  ``distributed.LocalCluster`` of that many worker processes, one thread each (Drake and the
  numba kernels hold the GIL; real processes are what parallelizes them).
- ``processes=1`` and no scheduler: in this process, in order. This stays as the trivial path
  on purpose: no cluster start-up (2-3 s) for a one-core run, tracebacks and debuggers work
  in-process, and it is the reference the Dask path is tested against bit for bit
  (``tests/test_dask.py``). It builds every diagram in this process, so it leaks as below.

Workers are recycled: drake 1.51.1 never frees a Diagram that holds a Python LeafSystem
(about 2 MB per diagram built; drake issues #22515, #23161, #23930), so a worker that runs
thousands of simulations grows by gigabytes. ``RecycleWorker``, a worker plugin
(:mod:`mami_drake.studies.workers`) registered on every cluster the runner uses (embedded
or not), makes a worker whose resident
memory has passed ``rss_limit`` after a task retire gracefully (its results are moved to
another worker first) and its nanny start a fresh process in its place.

The kernels are compiled once per machine: before it starts an embedded cluster the runner
calls :func:`mami_drake.warmup.warm_up` here, so that the workers load numba's on-disk cache
instead of each compiling. A worker of an external cluster with a cold cache compiles the
kernels on its first task (about a minute) and caches them for its machine.

Results can be journaled (:class:`Journal`): one JSON line per finished task, flushed as it
finishes, so a killed study keeps what finished and ``resume=True`` runs only the rest.
"""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from mami_drake.control.common import AssumptionViolation, SingularJacobianError
from mami_drake.mechanisms.base import ClosureError, MechanismError
from mami_drake.plants.exact import JointLimitExceeded
from mami_drake.simulation import SimulationDiverged

__all__ = [
    "CONNECT_TIMEOUT_S",
    "DASHBOARD_ADDRESS",
    "RUN_ERRORS",
    "WORKER_RSS_LIMIT",
    "Journal",
    "SchedulerUnreachable",
    "default_processes",
    "engine",
    "interrupted_message",
    "local_cluster",
    "failure_text",
    "map_journaled",
    "map_runs",
]

RUN_ERRORS = (
    ClosureError,
    AssumptionViolation,
    SingularJacobianError,
    MechanismError,
    SimulationDiverged,
    JointLimitExceeded,
)
"""The errors a run may legitimately end with: the project's own, each with a message."""

CONNECT_TIMEOUT_S = 10.0
"""How long :func:`engine` waits for a ``scheduler`` address to answer [s]."""

LOCAL_HOST = "127.0.0.1"
"""Where an embedded cluster listens: its scheduler, its workers and every HTTP server of theirs."""

DASHBOARD_ADDRESS = f"{LOCAL_HOST}:0"
"""The embedded scheduler's HTTP server (its dashboard, the workers page, the identity JSON):
on the loopback interface only, on a free port. Dask always starts this server; a bare port
(``":0"``) would make it answer on every interface of the machine."""

WORKER_RSS_LIMIT = 2 * 1024**3
"""A worker whose resident memory exceeds this after a task is recycled [bytes]
(:class:`~mami_drake.studies.workers.RecycleWorker`)."""


class SchedulerUnreachable(Exception):
    """The Dask scheduler named by ``scheduler`` did not answer (a one-line message)."""


def failure_text(exc: BaseException) -> str:
    """The first line of an error's message (its type's name when it has none)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def default_processes() -> int:
    """The number of cores this process may run on (the default number of local workers)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


PIPED_INTERVAL_S = 10.0
"""How often a study's progress is written as a line when stderr is not a terminal [s]."""


class Progress:
    """A study's progress on stderr when enabled: tqdm's bar on a terminal; when stderr is a pipe
    or a file, a line every :data:`PIPED_INTERVAL_S` seconds (done / total, the time so far and an
    estimate of the rest) and one at the end. A counter on a terminal if tqdm is missing."""

    def __init__(self, total: int, *, enabled: bool, desc: str, unit: str = "run", initial: int = 0,
                 stream=None, interval: float | None = None):
        self._bar = None
        self._n = initial
        self._initial = initial
        self._total = total
        self._enabled = enabled
        self._desc = desc
        self._unit = unit
        self._stream = sys.stderr if stream is None else stream
        self._started = time.perf_counter()
        self._stop = None
        isatty = getattr(self._stream, "isatty", None)
        self._piped = enabled and not (callable(isatty) and isatty())
        if enabled and not self._piped:
            try:
                from tqdm import tqdm

                self._bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, file=self._stream)
            except ImportError:
                self._bar = None
        elif self._piped:
            self._stop = threading.Event()
            period = PIPED_INTERVAL_S if interval is None else interval
            self._ticker = threading.Thread(target=self._tick, args=(period,), daemon=True,
                                            name=f"progress-{desc}")
            self._ticker.start()

    def line(self) -> str:
        """The piped progress line: ``desc: 3/8 runs, 42 s, about 70 s left``."""
        elapsed = time.perf_counter() - self._started
        text = f"{self._desc}: {self._n}/{self._total} {self._unit}s, {elapsed:.0f} s"
        done = self._n - self._initial
        if 0 < done and self._n < self._total:
            text += f", about {elapsed / done * (self._total - self._n):.0f} s left"
        return text

    def _tick(self, period: float) -> None:
        while not self._stop.wait(period):
            print(self.line(), file=self._stream, flush=True)

    def update(self, n: int = 1) -> None:
        self._n += n
        if self._bar is not None:
            self._bar.update(n)
        elif self._enabled and not self._piped:
            print(f"\r{self._desc}: {self._n}/{self._total} {self._unit}s", end="", file=self._stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        elif self._piped:
            self._stop.set()
            self._ticker.join()
            print(f"{self.line()} (done)" if self._n >= self._total else self.line(), file=self._stream,
                  flush=True)
        elif self._enabled:
            print(file=self._stream)


@contextmanager
def engine(*, processes: int | None = None, scheduler: str | None = None,
           rss_limit: int = WORKER_RSS_LIMIT) -> Iterator[_Engine]:
    """Where a study's tasks run (see the module docstring): an :class:`_Engine` to ``map`` on.

    Args:
        processes: local worker processes (None: :func:`default_processes`); ignored with
            ``scheduler``.
        scheduler: the address of an existing Dask scheduler (``tcp://host:8786``), or None.
        rss_limit: the workers' recycling threshold [bytes] (``RecycleWorker``).

    Raises:
        ValueError: processes not a positive integer.
        SchedulerUnreachable: ``scheduler`` did not answer within :data:`CONNECT_TIMEOUT_S`.
    """
    processes = _check_processes(processes)
    if scheduler is None and processes == 1:
        yield _Engine(None)
        return
    from distributed import Client

    from mami_drake.studies.workers import IgnoreInterrupt, RecycleWorker

    if scheduler is not None:
        try:
            # A bare connection first: a Client whose constructor failed complains again when
            # it is collected at exit.
            asyncio.run(_probe(str(scheduler)))
            client = Client(str(scheduler), timeout=CONNECT_TIMEOUT_S, set_as_default=False)
        except (OSError, TimeoutError, ValueError, TypeError) as exc:
            raise SchedulerUnreachable(
                f"cannot reach the Dask scheduler at {scheduler!r} within {CONNECT_TIMEOUT_S:g} s: "
                f"{failure_text(exc)}"
            ) from None
        with client:
            client.register_plugin(RecycleWorker(rss_limit), name=RecycleWorker.name)
            yield _Engine(client)
        return
    # Compile (or load) the kernels here, so the workers load them from numba's cache
    # instead of each compiling them.
    from mami_drake.warmup import warm_up, warmed_laws

    warm_up(laws=warmed_laws())  # what this process warmed already (a command's own laws), else every law
    nanny = logging.getLogger("distributed.nanny")
    level = nanny.level
    try:
        with (
            local_cluster(processes) as cluster,
            Client(cluster, set_as_default=False) as client,
        ):
            client.register_plugin(RecycleWorker(rss_limit), name=RecycleWorker.name)
            client.register_plugin(IgnoreInterrupt(), name=IgnoreInterrupt.name)
            try:
                yield _Engine(client)
            except KeyboardInterrupt:
                # Ctrl-C: the cluster closes as it leaves this block, killing the workers that are
                # busy with a run; that is the point, so Dask's warnings about it are not shown.
                _quiet_dask()
                raise
            # Every result is in. On a loaded machine a worker's exit can outlast the nanny's
            # grace of a few seconds; the nanny then kills it and says so as a WARNING ("Worker
            # process still alive after 4.0 seconds, killing"), harmless after the last result,
            # so the teardown's warnings are not shown (errors are).
            nanny.setLevel(logging.ERROR)
    finally:
        nanny.setLevel(level)


def _quiet_dask() -> None:
    for name in ("distributed", "tornado", "asyncio"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


def interrupted_message(journal: str | Path | None) -> str:
    """The one line a study stopped by Ctrl-C ends with: what it kept and how to finish it."""
    if journal is None or not Path(journal).is_file():
        return "interrupted"
    lines = Path(journal).read_text().splitlines()[1:]
    kept = 0
    for line in lines:
        try:
            json.loads(line)
        except json.JSONDecodeError:
            break  # cut by the interrupt; --resume drops it too
        kept += 1
    return (f"interrupted: {kept} finished run{'s' if kept != 1 else ''} kept in {journal}; "
            "the same command with --resume runs only the rest")


def local_cluster(n_workers: int):
    """The embedded ``LocalCluster``: ``n_workers`` processes of one thread, all on localhost.

    Its scheduler, its workers and their HTTP servers bind :data:`LOCAL_HOST` only
    (:data:`DASHBOARD_ADDRESS`), so nothing of it answers on the machine's network address
    (``tests/test_dask.py``). A cluster other machines join is started by hand and secured
    as ``docs/cluster.md`` says.
    """
    from distributed import LocalCluster

    return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host=LOCAL_HOST,
                        dashboard_address=DASHBOARD_ADDRESS)


async def _probe(address: str) -> None:
    from distributed.comm import connect
    from distributed.security import Security

    # Security() reads Dask's configuration (distributed.comm.tls.*), as the Client does, so
    # that a tls:// scheduler is probed with the client's certificate (docs/cluster.md).
    comm = await connect(address, timeout=CONNECT_TIMEOUT_S, **Security().get_connection_args("client"))
    await comm.close()


def _check_processes(processes) -> int:
    if processes is None:
        return default_processes()
    if isinstance(processes, bool) or not (isinstance(processes, int) and processes >= 1):
        raise ValueError(f"processes must be a positive integer, got {processes!r}")
    return processes


class _Engine:
    """A Dask client, or None for the in-process path; :meth:`map` runs tasks on it."""

    def __init__(self, client):
        self.client = client

    @property
    def workers(self) -> int:
        """How many tasks run at once: the cluster's worker threads now (1 in-process)."""
        if self.client is None:
            return 1
        return max(1, sum(self.client.nthreads().values()))

    def map(
        self,
        fn: Callable,
        tasks: Sequence,
        *,
        progress: bool = False,
        desc: str = "runs",
        unit: str = "run",
        weight: Callable | None = None,
        count: Callable | None = None,
        on_result: Callable | None = None,
        total: int | None = None,
        initial: int = 0,
    ) -> list:
        """``[fn(task) for task in tasks]``, in the tasks' order whatever finishes first.

        ``weight`` (task -> number) orders the submissions, heaviest first, so the workers
        finish together; ``count`` (task -> runs) is what the progress bar advances by (over
        ``total`` runs, ``initial`` of them already done); ``on_result(i, result)`` is called
        here as each task finishes (the journal's hook).
        """
        order = list(range(len(tasks)))
        if weight is not None:
            order.sort(key=lambda i: -weight(tasks[i]))
        count = count or (lambda _task: 1)
        if total is None:
            total = initial + sum(count(t) for t in tasks)
        results: dict[int, object] = {}
        bar = Progress(total, enabled=progress, desc=desc, unit=unit, initial=initial)

        def finished(i, res):
            results[i] = res
            if on_result is not None:
                on_result(i, res)
            bar.update(count(tasks[i]))

        try:
            if self.client is None or not tasks:
                for i in order:
                    finished(i, fn(tasks[i]))
            else:
                self._map_on_dask(fn, tasks, order, finished)
        finally:
            bar.close()
        return [results[i] for i in range(len(tasks))]

    def _map_on_dask(self, fn, tasks, order, finished) -> None:
        from distributed import as_completed

        futures = {}
        for rank, i in enumerate(order):
            # pure=False: every task is its own key; priority keeps the submission order
            fut = self.client.submit(fn, tasks[i], pure=False, priority=len(order) - rank)
            futures[fut] = i
        try:
            for fut in as_completed(list(futures), loop=self.client.loop):
                i = futures.pop(fut)
                res = fut.result()  # a worker's exception is raised here, with its traceback
                fut.release()
                finished(i, res)
        finally:
            if futures:
                self.client.cancel(list(futures))


def map_runs(
    fn: Callable,
    tasks: Sequence,
    *,
    processes: int | None = 1,
    scheduler: str | None = None,
    progress: bool = False,
    desc: str = "runs",
    unit: str = "run",
    weight: Callable | None = None,
    count: Callable | None = None,
    initial: int = 0,
    on_result: Callable | None = None,
) -> list:
    """``[fn(task) for task in tasks]`` on one :func:`engine` (see there and :meth:`_Engine.map`).

    The results are in the tasks' order whatever the engine and number of workers. ``fn``
    must catch the run errors it wants as data (see :data:`RUN_ERRORS`). Without a scheduler,
    at most one task runs in this process (no cluster is started for it).
    """
    processes = _check_processes(processes)
    if scheduler is None and len(tasks) <= 1:
        processes = 1
    with engine(processes=processes, scheduler=scheduler) as eng:
        return eng.map(fn, tasks, progress=progress, desc=desc, unit=unit, weight=weight, count=count,
                       initial=initial, on_result=on_result)


# ----------------------------------------------------------------------------- journal


def _encode(obj):
    """JSON-ready data with numpy arrays kept bit-exact (base64 of their bytes)."""
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        return {"__ndarray__": base64.b64encode(a.tobytes()).decode("ascii"), "dtype": a.dtype.str,
                "shape": list(a.shape)}
    if isinstance(obj, dict):
        return {str(k): _encode(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_encode(v) for v in obj]
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    return obj


def _decode(obj):
    if isinstance(obj, dict):
        if "__ndarray__" in obj:
            raw = base64.b64decode(obj["__ndarray__"])
            return np.frombuffer(raw, dtype=np.dtype(obj["dtype"])).reshape(obj["shape"]).copy()
        return {k: _decode(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_decode(v) for v in obj]
    return obj


def _canonical(params) -> str:
    return json.dumps(_encode(params), sort_keys=True, default=str)


class Journal:
    """A study's finished tasks on disk: ``PATH`` is JSON lines, flushed as each task finishes.

    The first line is ``{"study": ..., "params": ...}``; every other line is
    ``{"index": i, "result": ...}`` (numpy arrays stored bit-exact). A study killed part-way
    keeps every line written; ``resume=True`` reads them into :attr:`done` (a last line cut
    by the kill is dropped) after checking that the stored parameters are the requested ones,
    and says on stderr how many it reused (one line; 0 when there is no journal yet).

    Raises:
        ValueError: a resume whose stored study or parameters differ (one line), or a file
            that is not a journal.
    """

    def __init__(self, path: str | Path, study: str, params: dict, *, resume: bool = False):
        self.path = Path(path)
        self.study = study
        self.params = json.loads(_canonical(params))
        self.done: dict[int, object] = {}
        header = json.dumps({"study": study, "params": self.params}, sort_keys=True)
        lines: list[str] = []
        if resume and self.path.is_file():
            lines = self._read(header)
        if resume:
            n = len(self.done)
            print(f"resuming {self.study} from {self.path}: {n} finished run{'s' if n != 1 else ''} reused",
                  file=sys.stderr, flush=True)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text("".join(line + "\n" for line in [header, *lines]))
        tmp.replace(self.path)
        self._fh = open(self.path, "a")  # noqa: SIM115 - closed by close()

    def _read(self, header: str) -> list[str]:
        raw = self.path.read_text().splitlines()
        try:
            stored = json.loads(raw[0]) if raw else None
        except json.JSONDecodeError:
            stored = None
        if not isinstance(stored, dict) or "params" not in stored:
            raise ValueError(f"{self.path}: not a study journal; cannot resume from it")
        if stored.get("study") != self.study:
            raise ValueError(f"{self.path}: a {stored.get('study')} journal, not a {self.study} one; cannot resume")
        if _canonical(stored["params"]) != _canonical(self.params):
            old, new = stored["params"], self.params
            keys = sorted(k for k in set(old) | set(new) if _canonical(old.get(k)) != _canonical(new.get(k)))
            raise ValueError(
                f"{self.path}: cannot resume: the stored study has other parameters ({', '.join(keys)} differ); "
                "drop --resume to start again or use another --out"
            )
        kept = []
        for line in raw[1:]:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                break  # the line being written when the study was killed
            self.done[int(rec["index"])] = _decode(rec["result"])
            kept.append(line)
        return kept

    def record(self, index: int, result) -> None:
        """Appends one finished task and flushes it to the file."""
        self.done[int(index)] = result
        self._fh.write(json.dumps({"index": int(index), "result": _encode(result)}) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def map_journaled(fn: Callable, tasks: Sequence, journal: Journal | None, **kwargs) -> list:
    """:func:`map_runs` of the tasks the journal does not hold yet; every result in order.

    Each finished task is recorded under its index in ``tasks`` as it finishes.
    """
    if journal is None:
        return map_runs(fn, tasks, **kwargs)
    todo = [i for i in range(len(tasks)) if i not in journal.done]
    map_runs(fn, [tasks[i] for i in todo], on_result=lambda k, res: journal.record(todo[k], res),
             initial=len(tasks) - len(todo), **kwargs)
    return [journal.done[i] for i in range(len(tasks))]
