"""Analyses in worker processes: fits, suggestions and diagnoses run beside the API's event loop.

A 20,000-point fit or a diagnosis with its plots takes tens to hundreds of milliseconds of CPU.
Run in a thread of the API process, it holds the interpreter lock between its numerical steps,
so the event loop that answers ``/status`` and forwards a stop waits for it, and converting its
result to JSON runs on the event loop itself.  Run in a worker process, it shares nothing with
the event loop; the worker hands back the finished JSON body (bytes), which the route sends as
it is.

The workers run at nice ``api.analysis_nice`` (default 0, the API's own), with one linear
algebra thread each (``api.analysis_blas_threads``).  A higher nice value looks as if it would
give the command cycle the CPU sooner, but the benchmark's runs found the cycle *later* with
the workers at nice 10 or 19 than at 0 (docs/service.md), so the default leaves them ordinary.

What does help is where they run (``api.analysis_cpus``): by default on every CPU but the
controller's (``cycle.cpu``, by default the highest-numbered one).  A fit is pure computation,
and the kernel, asked to run a woken controller, lets it finish its time slice first when it is
owed CPU time; on the controller's own CPU that was up to one scheduler tick (4 ms at 250 Hz),
the largest single cause of late cycles in the benchmark's scenario c (docs/service.md).

``api.analysis_workers`` processes (default 1, so a second core stays for the cycle and the drive
link) are started from a *forkserver*: a clean process that has imported the analysis code once,
so a worker starts in milliseconds and inherits none of the API's threads or sockets.  The pool
is started with the API and warmed up at once (from a thread: the event loop never waits for a
worker to start), so the first request does not wait for imports.
``api.analysis_workers: 0`` runs the analyses in threads of the API process, as before.

A worker that dies (killed, out of memory) fails only the request it was running, with a 503
that says so (:class:`~service.errors.AnalysisWorkerError`); the next request starts a new pool.
Errors an analysis raises on purpose (bad input, a singular term set) reach the route unchanged:
the project's errors survive the trip between processes (``XymountError.__reduce__``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import multiprocessing
import os
import select
import signal
import threading
import time
from concurrent.futures.process import BrokenProcessPool

from service.errors import AnalysisWorkerError

log = logging.getLogger(__name__)

#: Modules the forkserver imports once, so that every worker starts with them loaded.
PRELOAD = ["service.api.analysis_workers", "service.api.workbench", "service.pointing.fit",
           "service.pointing.diagnose", "service.pointing.suggest", "service.plots", "service.api.web"]

_SHUTTING_DOWN = "the service is shutting down: no new analysis is started"
_preload_lock = threading.Lock()
_preload_set = False


def _init_worker(api_pid: int, nice: int, blas_threads: int, cpus: frozenset[int] | None = None) -> None:
    """Runs first in every worker process."""
    # A Ctrl-C in the terminal reaches every process of ``serve``'s process group; ``serve``
    # itself stops the pool in order, so a worker must not die of it half-way.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _exit_with(api_pid)
    from service.control.scheduling import keep_to_cpus, limit_blas_threads, lower_priority

    lower_priority(nice)
    limit_blas_threads(blas_threads)
    if cpus:
        keep_to_cpus(cpus, "analysis worker")


def _exit_with(api_pid: int) -> None:
    """End this worker when the API process ends, however it ends (``kill -9`` included).

    A pool's worker does not notice on its own: it waits for its next job on a queue whose
    write end it holds itself, and it is the forkserver's child, not the API's, so no
    parent-death signal reaches it either.  Left behind it would keep its files open (the API's
    standard output among them, so whoever reads that would never see its end) and the
    forkserver alive.  A thread waits on a pidfd of the API process, which becomes readable
    when that process exits.
    """
    try:
        pidfd = os.pidfd_open(api_pid)
    except (AttributeError, OSError):  # no pidfd (Linux before 5.3): poll the process instead
        pidfd = None
    if pidfd is None and not _alive(api_pid):
        os._exit(0)

    def wait() -> None:
        if pidfd is not None:
            select.select([pidfd], [], [])
        else:
            while _alive(api_pid):
                time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=wait, name="xymount-exit-with-api", daemon=True).start()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # there, but another user's (the pid was reused): not the API
        return False
    return True


def _warm_up() -> int:
    """The first job of a new pool: imports what the analyses need (before a request waits for it)."""
    import service.api.workbench  # noqa: F401
    import service.plots  # noqa: F401
    import service.pointing.diagnose  # noqa: F401
    import service.pointing.suggest  # noqa: F401

    return os.getpid()


class AnalysisWorkers:
    """The worker processes of one API process (``app.state.analysis``)."""

    def __init__(self, workers: int = 1, nice: int = 0, blas_threads: int = 1,
                 cpus: set[int] | None = None) -> None:
        self.workers = int(workers)
        self.nice = int(nice)
        self.blas_threads = int(blas_threads)
        #: The CPUs the workers may run on (None: any), ``api.analysis_cpus`` resolved.
        self.cpus = frozenset(cpus) if cpus else None
        self._executor: concurrent.futures.ProcessPoolExecutor | None = None
        self._lock = threading.Lock()
        self._closed = False
        self.restarts = 0

    @property
    def in_process(self) -> bool:
        """True when analyses run in threads of the API process (``api.analysis_workers: 0``)."""
        return self.workers == 0

    def start(self) -> None:
        """Start the pool and warm it up (no-op with ``workers == 0``); does not wait for it.

        Starting a worker waits for the forkserver to import the analysis code (seconds on a
        loaded machine), so it happens in a thread, never on the event loop.
        """
        self._closed = False
        if not self.in_process:
            threading.Thread(target=self._warm_up_in_background, name="xymount-analysis-warm-up", daemon=True).start()

    def _warm_up_in_background(self) -> None:
        try:
            self._submit(_warm_up)
        except Exception as exc:  # noqa: BLE001 - a request will meet the same problem and report it
            log.warning("the analysis worker could not be started ahead of the first request: %s", exc)

    def _pool(self) -> concurrent.futures.ProcessPoolExecutor:
        with self._lock:
            if self._closed:
                raise AnalysisWorkerError(_SHUTTING_DOWN)
            if self._executor is None:
                global _preload_set
                context = multiprocessing.get_context("forkserver")
                with _preload_lock:
                    if not _preload_set:  # one forkserver per API process, so one preload list
                        context.set_forkserver_preload(PRELOAD)
                        _preload_set = True
                self._executor = concurrent.futures.ProcessPoolExecutor(
                    max_workers=self.workers, mp_context=context, initializer=_init_worker,
                    initargs=(os.getpid(), self.nice, self.blas_threads, self.cpus))
            return self._executor

    def _submit(self, fn, *args) -> tuple:
        """Hand ``fn(*args)`` to the pool (in a thread: it may start a worker); (executor, future)."""
        executor = self._pool()
        try:
            return executor, executor.submit(fn, *args)
        except BrokenProcessPool:  # the pool broke between two requests: start a new one
            self._discard(executor)
            executor = self._pool()
            return executor, executor.submit(fn, *args)
        except RuntimeError:  # shut down meanwhile (the service is stopping)
            raise AnalysisWorkerError(_SHUTTING_DOWN) from None

    async def run(self, fn, /, *args):
        """``fn(*args)`` in a worker process (or a thread, with ``workers == 0``); its result."""
        if self._closed:
            raise AnalysisWorkerError(_SHUTTING_DOWN)
        if self.in_process:
            return await asyncio.to_thread(fn, *args)
        executor, future = await asyncio.to_thread(self._submit, fn, *args)
        try:
            return await asyncio.wrap_future(future)
        except BrokenProcessPool as exc:
            self._discard(executor)
            raise AnalysisWorkerError(
                "the analysis worker process stopped while it ran this request (killed, or out of memory?); "
                "a new one is started: send the request again") from exc

    def _discard(self, executor) -> None:
        with self._lock:
            if self._executor is not executor:
                return  # already replaced (two requests saw the same broken pool)
            self._executor = None
            self.restarts += 1
        log.error("an analysis worker process stopped; the next analysis starts a new one")
        executor.shutdown(wait=False, cancel_futures=True)

    def worker_pids(self) -> list[int]:
        """The process ids of the running workers."""
        executor = self._executor
        processes = getattr(executor, "_processes", None) or {}
        return sorted(p.pid for p in list(processes.values()) if p.pid is not None)

    async def close(self) -> None:
        """Stop the workers; an analysis still running is waited for (it ends with its request)."""
        self._closed = True
        with self._lock:
            executor, self._executor = self._executor, None
        if executor is not None:
            await asyncio.to_thread(executor.shutdown, wait=True, cancel_futures=True)
