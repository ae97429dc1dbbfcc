"""Let Ctrl-C through CasADi's solvers.

IPOPT (and CasADi's other NLP solvers) check for a pending Ctrl-C while they
iterate: CasADi runs Python's SIGINT handler, catches the ``KeyboardInterrupt``
it raises, prints ``WARNING("KeyboardInterruptException")`` and returns as a
failed solve (status ``NonIpopt_Exception_Thrown``). The interruption is gone:
the joint fit reported it as a solver failure (exit 3), and the MHE took it
for one window that did not converge and carried on to the end of the log.

:func:`solver_interrupts` wraps a solver call: during it, SIGINT also sets a
flag (and still raises, so that the solver stops at once); after it, a set
flag raises ``KeyboardInterrupt`` in the caller, and CasADi's warning line is
dropped from stderr (the command line prints its own one line). Outside the
main thread, or when SIGINT is ignored or not handled by Python, it does
nothing.

Examples
--------
>>> with solver_interrupts():
...     pass                      # sol = solver(x0=..., p=...)
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["solver_interrupts"]

_CASADI_WARNING = "KeyboardInterruptException"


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


@contextmanager
def solver_interrupts() -> Iterator[None]:
    """Run a CasADi solver call so that Ctrl-C during it raises ``KeyboardInterrupt`` after it.

    Raises
    ------
    KeyboardInterrupt
        When SIGINT arrived during the block, even if the solver caught it.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGINT)
    if not callable(previous):
        # SIG_IGN (a background job) or SIG_DFL: Python never sees the signal; nothing to restore
        yield
        return
    hit = []

    def handler(signum, frame):
        hit.append(signum)
        previous(signum, frame)   # the default handler raises: the solver stops at its next check

    stderr = sys.stderr
    signal.signal(signal.SIGINT, handler)
    sys.stderr = _DropInterruptWarning(stderr)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        sys.stderr.flush()
        sys.stderr = stderr
    if hit:
        raise KeyboardInterrupt
