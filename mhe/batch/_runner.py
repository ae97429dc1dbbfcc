"""Where a batch's tasks run: in this process one after the other, or on a Dask cluster.

Both runners take ``submit(fn, *args, key=...)``, where an argument may be an
earlier submission (a dependency: the task starts when it is done and gets
its result), and give the submissions back as they finish (:meth:`completed`,
which also yields tasks submitted while it runs). ``result(handle)`` returns
the task's value or raises its exception (a dependency's, for a task whose
dependency failed).

:class:`DaskRunner` is ``dask.distributed``: a :class:`~distributed.LocalCluster`
of worker processes (one thread each: CasADi's solvers hold the GIL and a
process per core is what scales), or an existing cluster's scheduler. Dask
retries a task whose worker died on another worker, then fails it with
``KilledWorker``.
"""

from __future__ import annotations

import collections
import logging
from collections.abc import Callable, Iterator
from typing import Any

from pendulum_rig.interrupt import solver_interrupts
from pendulum_rig.progress import Progress

log = logging.getLogger(__name__)

__all__ = ["SerialRunner", "DaskRunner", "TaskProgress", "LOCAL_CONFIG"]

#: Dask settings of the local cluster's workers (an existing cluster's are its own: see the README).
LOCAL_CONFIG = {"distributed.worker.profile.enabled": False}


class _Done:
    """A serial submission: its function and arguments, then its value or exception."""

    def __init__(self, fn: Callable[..., Any], args: tuple[Any, ...], key: str) -> None:
        self.fn, self.args, self.key = fn, args, key
        self.value: Any = None
        self.error: Exception | None = None
        self.ran = False

    def run(self) -> None:
        try:
            args = [a.get() if isinstance(a, _Done) else a for a in self.args]
            # a Ctrl-C that CasADi swallowed (in a graph build) raised at the task's end
            with solver_interrupts(solver=False):
                self.value = self.fn(*args)
        except Exception as exc:        # the task's failure is its result (KeyboardInterrupt is not)
            self.error = exc
        finally:
            self.ran = True

    def get(self) -> Any:
        if not self.ran:
            self.run()
        if self.error is not None:
            raise self.error
        return self.value


class SerialRunner:
    """Run each task in this process when :meth:`completed` reaches it, in submission order."""

    dashboard_link: str | None = None
    workers = 1

    def __init__(self) -> None:
        self._queue: collections.deque[_Done] = collections.deque()

    def submit(self, fn: Callable[..., Any], *args: Any, key: str) -> _Done:
        h = _Done(fn, args, key)
        self._queue.append(h)
        return h

    def completed(self) -> Iterator[_Done]:
        while self._queue:
            h = self._queue.popleft()
            if not h.ran:
                h.run()
            yield h

    def result(self, handle: _Done) -> Any:
        return handle.get()

    def in_flight(self) -> int:
        return len(self._queue)

    def close(self) -> None:
        self._queue.clear()


#: Where a local cluster's Dask dashboard listens by default: this machine only, a free port
#: (``:0`` listened on every interface: anyone on the network could read the tasks and the logs'
#: paths; a fixed 8787 collides with another user's cluster).
DASHBOARD_ADDRESS = "127.0.0.1:0"


def dashboard_address(text: str) -> str:
    """`text` checked as a dashboard address ``HOST:PORT`` (``127.0.0.1:0``: this machine, a free port;
    ``0.0.0.0:8787``: every interface, port 8787).

    Raises
    ------
    DataError
        Not ``HOST:PORT`` with a port 0-65535 (``--dashboard-address``).
    """
    host, sep, port = str(text).rpartition(":")
    if not (sep and host and port.isdigit() and int(port) <= 65535 and " " not in host):
        from pendulum_rig.errors import DataError

        raise DataError(None, "--dashboard-address", "HOST:PORT (e.g. 127.0.0.1:0: this machine, a free port)",
                        repr(text))
    return f"{host}:{int(port)}"


def _dashboard(dashboard: bool | str) -> str | None:
    if dashboard is True:
        return DASHBOARD_ADDRESS
    return dashboard_address(dashboard) if isinstance(dashboard, str) else None


class DaskRunner:
    """Run tasks on a Dask cluster: a new LocalCluster of ``workers`` processes, or ``scheduler``'s.

    Parameters
    ----------
    scheduler : str, optional, keyword-only
        An existing scheduler's address (``tcp://HOST:PORT``).
    workers : int, optional, keyword-only
        Worker processes of the local cluster (default: the number of cores).
    dashboard : bool or str, default True, keyword-only
        Serve the local cluster's dashboard: True on :data:`DASHBOARD_ADDRESS` (this machine only, a
        free port), a ``"HOST:PORT"`` there (:func:`dashboard_address`), False not at all.
    """

    def __init__(self, *, scheduler: str | None = None, workers: int | None = None,
                 dashboard: bool | str = True):
        import os

        from distributed import Client, LocalCluster, as_completed

        self.cluster = None
        if scheduler is None:
            import dask

            n = workers or os.cpu_count() or 1
            _start_resource_tracker()
            # Dask's statistical profiler samples the task thread's stack every 10 ms, holding the
            # GIL that the MHE's Python loop needs: off (the workers get this process's config)
            with dask.config.set(LOCAL_CONFIG):
                self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                            dashboard_address=_dashboard(dashboard))
            self.client = Client(self.cluster)
            self.client.register_plugin(_quiet_close_plugin())
        else:
            try:
                self.client = Client(scheduler, timeout="20s")
            except (OSError, TimeoutError, ValueError) as exc:
                from pendulum_rig.errors import DataError

                raise DataError(None, "--scheduler", "the address of a running Dask scheduler (tcp://HOST:PORT)",
                                f"{scheduler!r}: {type(exc).__name__}: {exc}") from None
        self.workers = len(self.client.scheduler_info().get("workers", {}))
        self.dashboard_link = self.client.dashboard_link if (scheduler or dashboard) else None
        bound = _dashboard(dashboard) if scheduler is None else None
        host = bound.rpartition(":")[0] if bound else ""
        if self.dashboard_link and host not in ("", "0.0.0.0", "[::]", "::"):
            # Dask's link names the scheduler's host: the dashboard's own when --dashboard-address names one
            scheme, _, rest = self.dashboard_link.partition("://")
            port_path = rest.partition(":")[2] if not rest.startswith("[") else rest.partition("]:")[2]
            self.dashboard_link = f"{scheme}://{host}:{port_path}"
        self._completed = as_completed()
        self._futures: set = set()

    def submit(self, fn: Callable[..., Any], *args: Any, key: str) -> Any:  # a distributed.Future
        fut = self.client.submit(fn, *args, key=key, pure=False)
        self._futures.add(fut)
        self._completed.add(fut)
        return fut

    def completed(self) -> Iterator[Any]:
        for fut in self._completed:
            self._futures.discard(fut)
            yield fut

    def result(self, handle: Any) -> Any:
        return handle.result()

    def in_flight(self) -> int:
        return len(self._futures)

    def close(self) -> None:
        """Cancel what is left, disconnect, and stop the local cluster (an existing one stays up)."""
        try:
            if self._futures:
                self.client.cancel(list(self._futures))
        finally:
            self.client.close()
            if self.cluster is not None:
                nanny = logging.getLogger("distributed.nanny")   # this process's: the local cluster's nannies
                nanny.addFilter(_CLOSING_NOISE)
                try:
                    self.cluster.close()
                finally:
                    nanny.removeFilter(_CLOSING_NOISE)


class _ClosingNoise(logging.Filter):
    """Drop Dask's warnings about a shut-down the batch asked for (on Ctrl-C, SIGTERM, SIGHUP).

    A task cancelled as its worker closes (``Async instruction ... ended with CancelledError``, which
    Dask logs only from ``Worker.close``) and a worker busy in a solve killed after the nanny's grace
    period (``Worker process still alive after 4.0 seconds, killing``): the command prints its own line.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        return not ("ended with CancelledError" in msg or "still alive after" in msg)


_CLOSING_NOISE = _ClosingNoise()


def _start_resource_tracker() -> None:
    """Start multiprocessing's resource tracker (the local cluster's workers use it) with SIGHUP ignored.

    It ignores SIGINT and SIGTERM itself, but a SIGHUP to the process group (the terminal closed)
    would kill it, and the workers' shut-down then prints its tracebacks.
    """
    import signal
    import threading

    hup = getattr(signal, "SIGHUP", None)
    if hup is None or threading.current_thread() is not threading.main_thread():
        return                                        # (Windows: no tracker, no SIGHUP) started when needed
    from multiprocessing import resource_tracker

    previous = signal.signal(hup, signal.SIG_IGN)     # inherited by the tracker (kept across exec)
    try:
        resource_tracker.ensure_running()
    finally:
        signal.signal(hup, previous)


def _quiet_close() -> None:
    """In a local cluster's worker: its shut-down's cancellation warning dropped (:class:`_ClosingNoise`)."""
    logging.getLogger("distributed.worker.state_machine").addFilter(_CLOSING_NOISE)


def _quiet_close_plugin() -> Any:
    from distributed.diagnostics.plugin import WorkerPlugin

    class QuietClose(WorkerPlugin):
        name = "pendulum-mhe-quiet-close"

        def setup(self, worker: Any) -> None:
            _quiet_close()

    return QuietClose()


class TaskProgress:
    """One progress bar over the tasks (tqdm, on stderr): done / failed / running, and lines above it."""

    def __init__(self, enabled: bool, say: Callable[[str], None] | None):
        self.total = self.done = self.failed = self.cached = 0
        self._say = say
        # the tasks done, to logging (a line at most every 5 s and at the end; DEBUG under the bar)
        self._lines = Progress(None, "batch", unit="tasks", logger=log,
                               level=logging.DEBUG if enabled else logging.INFO)
        self.bar = None
        if enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=0, unit="task", desc="batch", dynamic_ncols=True, leave=True)

    def plan(self) -> None:
        self.total += 1
        if self.bar is not None:
            self.bar.total = self.total
            self.bar.refresh()

    def finish(self, running: int, *, cached: bool = False) -> None:
        self.done += 1
        self.cached += cached
        if self.bar is not None:
            self.bar.set_postfix(done=self.done, failed=self.failed, running=running, cached=self.cached,
                                 refresh=False)
            self.bar.update(1)
        self._lines.update(self.done, self.total,
                           lambda: f"{self.failed} failed, {running} running, {self.cached} cached")

    def say(self, line: str) -> None:
        log.info(line)              # the command line prints it (above the bar)
        if self._say is None:
            return
        if self.bar is not None:
            self.bar.write(line)
        elif self._say is not None:
            self._say(line)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
