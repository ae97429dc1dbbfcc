"""Let Ctrl-C, SIGTERM and SIGHUP through CasADi's solvers, and treat the last two like the first.

IPOPT (and CasADi's other NLP solvers) check for a pending Ctrl-C while they
iterate: CasADi runs Python's signal handlers, catches the exception one
raises, prints ``WARNING("KeyboardInterruptException")`` and returns as a
failed solve (status ``NonIpopt_Exception_Thrown``). The interruption is gone:
the joint fit reported it as a solver failure (exit 3), and the MHE took it
for one window that did not converge and carried on to the end of the log.
Building a CasADi expression loses it too: SWIG's conversion of an argument
(``DM_from_array``) catches what a Python call raises and tries the next
overload, so a Ctrl-C that lands during the MHE's build vanished and the
batch ran to its end.

:func:`solver_interrupts` wraps a solver call: during it, the handlers of
SIGINT, SIGTERM and SIGHUP also keep the exception they raise (and still
raise it, so that the solver stops at once); after it, a kept exception is
raised again in the caller, and CasADi's warning line is dropped from stderr
(the command line prints its own one line). A handler that does not raise
(one that only sets a flag, as ``stream``'s) is left to its caller: the
solve goes on. Outside the main thread, or for a signal Python does not
handle, it does nothing. The estimators' builds (:mod:`mhe.estimate`'s cache)
and every task of a serial batch run inside one too.

:func:`terminate_as_interrupt` is the command line's: while it is active,
SIGTERM (``kill``, ``timeout``, SLURM, PBS, systemd) and SIGHUP (the terminal
closed) raise :class:`Terminated`, a ``KeyboardInterrupt``, in the main thread
where SIGINT raises ``KeyboardInterrupt``: every clean-up written for Ctrl-C
(the atomic writers, the solvers' interruption, the batch's cluster shut-down)
runs for them too. :func:`stop_on_signals` is ``stream``'s and ``replay``'s:
the first of the three sets an event (the loop ends at a frame boundary).

Examples
--------
>>> with solver_interrupts():
...     pass                      # sol = solver(x0=..., p=...)
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

__all__ = ["INTERRUPT_SIGNALS", "Terminated", "describe", "exit_status", "interrupt_signal", "solver_interrupts",
           "stop_on_signals", "terminate_as_interrupt"]

_CASADI_WARNING = "KeyboardInterruptException"

#: The signals a command takes as "stop now, keep what is complete": SIGINT (Ctrl-C), SIGTERM and
#: SIGHUP (absent on Windows).
INTERRUPT_SIGNALS: tuple[int, ...] = tuple(
    s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM", "SIGHUP")) if s is not None)
_TERMINATING = tuple(s for s in INTERRUPT_SIGNALS if s != signal.SIGINT)


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised where SIGINT raises ``KeyboardInterrupt`` (:func:`terminate_as_interrupt`).

    A ``KeyboardInterrupt``: whatever cleans up after Ctrl-C cleans up after it.

    Parameters
    ----------
    signum : int
        The signal's number (``signal.SIGTERM``, ``signal.SIGHUP``).
    """

    def __init__(self, signum: int):
        super().__init__(int(signum))
        self.signum = int(signum)

    def __str__(self) -> str:
        return describe(self.signum)


def _name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def interrupt_signal(exc: BaseException) -> int:
    """The signal behind an interruption: a :class:`Terminated`'s own, else SIGINT."""
    return exc.signum if isinstance(exc, Terminated) else int(signal.SIGINT)


def describe(signum: int) -> str:
    """The command line's word for it: ``interrupted`` (SIGINT), ``terminated (SIGTERM)``, ``terminated (SIGHUP)``."""
    return "interrupted" if signum == signal.SIGINT else f"terminated ({_name(signum)})"


def exit_status(signum: int) -> int:
    """128 + the signal's number, the shells' status of a command a signal ended: 130, 143, 129."""
    return 128 + int(signum)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """While the block runs, SIGTERM and SIGHUP raise :class:`Terminated` in the main thread.

    Only a signal at its default disposition is taken over: one ignored
    (``nohup`` ignores SIGHUP) stays ignored, one with a handler keeps it.
    One that arrives while an interruption is being cleaned up (in the
    ``finally`` and ``except`` blocks a ``KeyboardInterrupt`` runs through)
    is ignored, so that it does not cut that clean-up short (a half-written
    temporary file left behind); SIGKILL still ends the process. The previous
    dispositions are restored afterwards. Outside the main thread it does
    nothing.
    """
    if not _main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        if isinstance(sys.exc_info()[1], KeyboardInterrupt):
            return                     # the clean-up of an interruption runs: let it finish
        raise Terminated(signum)

    previous: dict[int, Any] = {}
    try:
        for s in _TERMINATING:
            if signal.getsignal(s) == signal.SIG_DFL:
                previous[s] = signal.signal(s, handler)
        yield
    finally:
        for s, old in previous.items():
            signal.signal(s, old)


@contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[list[int]]:
    """While the block runs, the first SIGINT, SIGTERM or SIGHUP sets `stop` instead of raising.

    Yields a list that then holds the signal's number. The previous handlers
    are put back at the first signal (a second one raises as before) and at
    the end. An ignored signal stays ignored; outside the main thread it does
    nothing.
    """
    came: list[int] = []
    if not _main_thread():
        yield came
        return
    previous: dict[int, Any] = {}

    def restore() -> None:
        for s, old in previous.items():
            signal.signal(s, old)

    def handler(signum: int, frame: FrameType | None) -> None:
        if not came:
            came.append(signum)
        stop.set()                        # the loop ends at the next frame boundary
        restore()

    try:
        for s in INTERRUPT_SIGNALS:
            old = signal.getsignal(s)
            if old != signal.SIG_IGN:
                if old is None:   # not installed from Python: put back as the default (Python's, for SIGINT)
                    old = signal.default_int_handler if s == signal.SIGINT else signal.SIG_DFL
                previous[s] = old
                signal.signal(s, handler)
        yield came
    finally:
        restore()


class _DropInterruptWarning:
    """A stderr that forwards every line but CasADi's "KeyboardInterruptException" warning.

    CasADi writes its warning in pieces, so text is held until its line ends.
    """

    def __init__(self, stream):
        self.stream = stream
        self.pending = ""

    def write(self, text: str) -> int:
        self.pending += text
        while "\n" in self.pending:
            line, self.pending = self.pending.split("\n", 1)
            if _CASADI_WARNING not in line:
                self.stream.write(line + "\n")
        return len(text)

    def flush(self) -> None:
        if self.pending and _CASADI_WARNING not in self.pending:
            self.stream.write(self.pending)
        self.pending = ""
        self.stream.flush()

    def __getattr__(self, name):  # fileno, encoding, isatty...: the real stream's
        return getattr(self.stream, name)


def _keeping(previous: Callable[[int, FrameType | None], Any], hit: list[BaseException]
             ) -> Callable[[int, FrameType | None], Any]:
    def handler(signum: int, frame: FrameType | None) -> Any:
        try:
            return previous(signum, frame)   # raises: the solver stops at its next check
        except BaseException as exc:
            if not hit:
                hit.append(exc)
            raise
    return handler


@contextmanager
def solver_interrupts(*, solver: bool = True) -> Iterator[None]:
    """Run a CasADi call so that an interruption during it is raised after it.

    Parameters
    ----------
    solver : bool, default True, keyword-only
        A solver's call: CasADi's "KeyboardInterruptException" warning line
        is dropped from stderr. False: a build (an expression graph, a task
        of them), stderr as it is.

    Raises
    ------
    KeyboardInterrupt
        When a handler of SIGINT, SIGTERM or SIGHUP raised during the block
        (``KeyboardInterrupt``, :class:`Terminated`), even if CasADi caught it.
    """
    if not _main_thread():
        yield
        return
    hit: list[BaseException] = []
    installed: dict[int, tuple[Any, Any]] = {}
    stderr = sys.stderr
    wrapped: _DropInterruptWarning | None = None
    # everything is set up inside the try: a signal landing between installing a handler and the block
    # (the handler raises at once) still finds the finally that takes it down again, and the stderr filter
    try:
        for s in INTERRUPT_SIGNALS:
            previous = signal.getsignal(s)
            if callable(previous):
                # not SIG_IGN (a background job), SIG_DFL or None: Python never sees the signal
                handler = _keeping(previous, hit)
                installed[s] = (previous, handler)     # recorded first: the finally restores what it finds
                signal.signal(s, handler)
        if installed and solver:
            wrapped = _DropInterruptWarning(stderr)
            sys.stderr = wrapped
        yield
    finally:
        for s, (previous, handler) in installed.items():
            if signal.getsignal(s) is handler:   # (a handler may have replaced itself: that change stays)
                signal.signal(s, previous)
        if wrapped is not None:
            sys.stderr.flush()
            sys.stderr = stderr
    if hit:
        raise hit[0].with_traceback(None)   # from here: the solver's frames are not the interruption's
