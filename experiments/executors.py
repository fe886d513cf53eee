"""Where the units run: local worker processes or a Dask cluster, behind one interface.

A :class:`Backend` is a :class:`concurrent.futures.Executor` that runs
:func:`experiments.unit_io.run_task` together with the *channel* that carries the units'
checkpoints back to the coordinator:

``local``
    A :class:`~concurrent.futures.ProcessPoolExecutor` of ``workers`` spawned processes
    (one torch thread each, SIGINT ignored: the coordinator stops them); the channel is a
    multiprocessing queue the workers receive when they start.
``dask``
    An existing Dask cluster at ``address`` (``HOST:PORT`` of its scheduler), through
    ``Client.get_executor()``; the channel is a ``distributed.Queue``. The workers need
    ``safempc`` and this repository's ``experiments`` importable (start them from the
    repository root, or install the package and put the root on ``PYTHONPATH``).
``dask-local``
    A ``distributed.LocalCluster`` of ``workers`` single-threaded worker processes,
    started (and closed) by the command.

Dask is optional (the ``dask`` extra): it is imported only when a Dask backend is opened.
An address that cannot be reached raises :class:`ExecutorError` after ``timeout`` seconds.
"""

from __future__ import annotations

import multiprocessing
import queue as _queue
import signal
import threading
import warnings
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

from experiments.config import ConfigError
from experiments.unit_io import UnitResult, UnitTask, run_task

__all__ = ["EXECUTORS", "ExecutorError", "Backend", "open_backend", "DEFAULT_TIMEOUT"]

#: The executor names of ``--executor``.
EXECUTORS = ("local", "dask", "dask-local")
#: Seconds to wait for a Dask scheduler before giving up.
DEFAULT_TIMEOUT = 5.0

#: The worker process's end of the local checkpoint queue (set by :func:`_init_worker`).
_WORKER_QUEUE: Any = None


class ExecutorError(ConfigError):
    """An executor cannot be used: an unknown name, a bad option, Dask missing, or a
    scheduler that cannot be reached."""


@dataclass
class Backend:
    """An executor of unit tasks and the channel of their checkpoints.

    Attributes
    ----------
    name : str
        One of :data:`EXECUTORS`.
    executor : concurrent.futures.Executor
    channel : object with ``put``
        Pickled into every task; :meth:`drain` reads what the tasks put.
    workers : int
        Worker processes (``local``, ``dask-local``); the cluster's threads (``dask``).
    """

    name: str
    executor: Executor
    channel: Any
    workers: int
    _drain: Callable[[], list[Any]] = field(repr=False)
    _abort: Callable[[], None] = field(repr=False)
    _one_thread: bool = True

    def submit(self, task: UnitTask) -> "Future[UnitResult]":
        """Run ``task`` on a worker."""
        return self.executor.submit(_worker_task, task, self.channel, self._one_thread)

    def drain(self) -> list[Any]:
        """Every checkpoint message that arrived since the last call (never blocks)."""
        return self._drain()

    def abort(self) -> None:
        """Stop at once: cancel queued tasks and stop the local workers (a Dask worker
        finishes the unit it runs; its result is dropped)."""
        self._abort()


def _worker_task(task: UnitTask, channel: Any, one_thread: bool) -> UnitResult:
    # A local worker's channel is the queue it received at start (_LocalChannel pickles
    # to a marker that resolves to it).
    return run_task(task, channel, one_thread=one_thread)


class _LocalChannel:
    """The checkpoint queue of a local process pool: the workers' end is the queue they
    received at start (a multiprocessing queue cannot travel inside a task)."""

    def __init__(self, queue: Any = None) -> None:
        self._queue = queue

    def put(self, message: Any) -> None:
        (self._queue if self._queue is not None else _WORKER_QUEUE).put(message)

    def __getstate__(self) -> dict[str, Any]:
        return {"_queue": None}

    def drain(self) -> list[Any]:
        messages = []
        while True:
            try:
                messages.append(self._queue.get_nowait())
            except _queue.Empty:
                return messages


def _init_worker(checkpoints: Any) -> None:
    import torch

    global _WORKER_QUEUE
    _WORKER_QUEUE = checkpoints
    # Ctrl-C reaches the whole process group; only the coordinator acts on it (it stops
    # the workers, and only it writes files), so no worker dies half-way on its own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)


@contextmanager
def open_backend(name: str, workers: int = 2, address: str | None = None,
                 timeout: float = DEFAULT_TIMEOUT) -> Iterator[Backend]:
    """Open an executor backend (closed when the block ends).

    Parameters
    ----------
    name : {"local", "dask", "dask-local"}
    workers : int, default 2
        Worker processes of ``local`` and ``dask-local`` (unused by ``dask``).
    address : str, optional
        The Dask scheduler, ``HOST:PORT`` or ``tcp://HOST:PORT`` (``dask`` only, needed).
    timeout : float, default 5
        Seconds to wait for the scheduler (``dask``) or for a worker (``dask-local``).

    Raises
    ------
    ExecutorError
        ``name`` is not in :data:`EXECUTORS`, ``address`` is missing or misplaced, Dask is
        not installed, or the scheduler cannot be reached within ``timeout``.
    """
    if name not in EXECUTORS:
        raise ExecutorError(f"executor {name!r} is unknown; choose from "
                            f"{', '.join(EXECUTORS)}")
    if (address is not None) != (name == "dask"):
        raise ExecutorError("--address is needed by --executor dask and used by no other "
                            "executor" if name == "dask" else
                            f"--address belongs to --executor dask, not {name!r}")
    if name != "dask" and workers < 1:
        raise ExecutorError(f"workers must be >= 1, got {workers}")
    opener = _local if name == "local" else _dask
    with opener(name, workers, address, timeout) as backend:
        yield backend


@contextmanager
def _local(name: str, workers: int, address: str | None, timeout: float
           ) -> Iterator[Backend]:
    context = multiprocessing.get_context("spawn")
    checkpoints = context.Queue()
    executor = ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker,
                                   initargs=(checkpoints,))
    channel = _LocalChannel(checkpoints)

    aborted = threading.Event()

    def abort() -> None:
        # Leaving a ProcessPoolExecutor waits for the units its workers run (measured: a
        # sweep hung on Ctrl-C); terminate them (the pool has no public way before 3.14;
        # its process table is gone after shutdown, so read it first).
        aborted.set()
        processes = list((getattr(executor, "_processes", None) or {}).values())
        for process in processes:
            process.terminate()
        executor.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            process.join(5)

    try:
        yield Backend(name, executor, channel, workers, channel.drain, abort)
    except BaseException:
        abort()
        raise
    finally:
        if not aborted.is_set():
            # A worker leaves only once its queue's pipe took its last (late, unused)
            # checkpoints, so keep reading while the pool shuts down. Not after an
            # abort: a worker terminated while writing left half a message, and reading
            # it would wait for the rest forever.
            closing = threading.Thread(target=executor.shutdown, daemon=True,
                                       kwargs={"wait": True, "cancel_futures": True})
            closing.start()
            while closing.is_alive():
                channel.drain()
                closing.join(0.05)
        checkpoints.close()
        checkpoints.cancel_join_thread()


@contextmanager
def _dask(name: str, workers: int, address: str | None, timeout: float
          ) -> Iterator[Backend]:
    try:
        import distributed
    except ImportError as error:  # pragma: no cover - depends on the installation
        raise ExecutorError(f"--executor {name} needs Dask: pip install -e '.[dask]' "
                            f"({error})") from error
    cluster = None
    try:
        if name == "dask-local":
            cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1,
                                               processes=True, dashboard_address=None)
            address = cluster.scheduler_address
        client = distributed.Client(address, timeout=timeout, set_as_default=False)
    except (OSError, ValueError) as error:  # OSError includes the connect timeout
        if cluster is not None:
            cluster.close()
        if isinstance(error, ValueError):
            raise ExecutorError(f"--address {address!r} is no Dask scheduler address "
                                f"(HOST:PORT or tcp://HOST:PORT): {error}") from error
        raise ExecutorError(f"cannot reach the Dask scheduler at {address} within "
                            f"{timeout:g} s ({error})") from error
    checkpoints = None
    try:
        checkpoints = distributed.Queue(client=client)
        executor = client.get_executor(pure=False)
        threads = client.nthreads()
        if any(n > 1 for n in threads.values()):
            warnings.warn(f"Dask workers at {address} run {max(threads.values())} threads "
                          "each: units in one process share Ipopt's linear solver MUMPS, "
                          "which is not thread-safe; start them with --nthreads 1",
                          RuntimeWarning, stacklevel=3)

        def abort() -> None:
            executor.shutdown(wait=False)

        yield Backend(name, executor, checkpoints, sum(threads.values()) or workers,
                      lambda: list(checkpoints.get(batch=True)), abort)
    finally:
        if checkpoints is not None:
            try:
                checkpoints.close()   # late checkpoints must not stay on the scheduler
            except Exception:  # pragma: no cover - a scheduler gone already
                pass
        client.close()
        if cluster is not None:
            cluster.close()
