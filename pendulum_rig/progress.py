"""Progress lines for long frame loops: a percentage and the time left, a few lines a minute.

A fixed "every 1,000 frames" prints 360 lines on a one-hour log at 100 Hz and
says nothing about when the run ends. :class:`Progress` prints at most one line
every ``every_s`` seconds of wall time, with the share done and an estimate of
the time left from the mean rate so far, and always the last line::

    mhe: 45 % (162,000 of 360,000 frames), 1.2 min left
    mhe: 100 % (360,000 of 360,000 frames) in 2.6 min

Examples
--------
>>> lines, now = [], [0.0]
>>> p = Progress(lines.append, "ekf", clock=lambda: now[0])
>>> for k in range(1, 1001):
...     now[0] = k * 0.01           # 10 ms a frame: a line every 5 s
...     p.update(k, 1000)
>>> lines
['ekf: 50 % (500 of 1,000 frames), 5.0 s left', 'ekf: 100 % (1,000 of 1,000 frames) in 10 s']
"""

from __future__ import annotations

import time
from typing import Callable

from .errors import DataError

__all__ = ["Progress", "format_duration"]


def format_duration(seconds: float) -> str:
    """A duration in the unit a person reads at a glance: ``4.2 s``, ``35 s``, ``1.2 min``, ``1.5 h``."""
    if not seconds == seconds:  # nan
        return "? s"
    seconds = max(float(seconds), 0.0)
    if seconds < 10:
        return f"{seconds:.1f} s"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


class Progress:
    """Rate-limited progress of a loop over frames.

    Parameters
    ----------
    report : callable(str)
        Where each line goes (the command line's ``print``).
    label : str
        What runs (``"mhe"``, ``"ekf"``), the line's first word.
    unit : str, keyword-only, default "frames"
    every_s : float, keyword-only, default 5
        Least wall time between two lines (the last line is always printed).
    clock : callable, keyword-only
        Seconds, monotonic (default :func:`time.monotonic`; tests pass a fake one).

    Notes
    -----
    :meth:`update` costs a clock read and a comparison when it prints
    nothing (well under a microsecond), so a loop may call it every frame.
    The time left is ``elapsed * (total - done) / done``: the mean rate so
    far, which a warm-up (a first window's build) biases only early on.
    """

    def __init__(self, report: Callable[[str], None], label: str, *, unit: str = "frames", every_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic):
        if not callable(report):
            raise DataError(None, "report", "a callable(str)", type(report).__name__)
        if not every_s >= 0:
            raise DataError(None, "every_s", "a non-negative number of seconds", repr(every_s))
        self.report, self.label, self.unit, self.every_s, self.clock = report, label, unit, float(every_s), clock
        self.start = clock()
        self._last = self.start
        self._done_reported = False

    def update(self, done: int, total: int, detail: Callable[[], str] | None = None) -> None:
        """Report that `done` of `total` frames are done (prints only when a line is due).

        Parameters
        ----------
        done, total : int
        detail : callable() -> str, optional
            Extra text for the line (``"median 0.57 ms/frame"``), computed
            only when a line is printed.
        """
        last = done >= total
        now = self.clock()
        if not last and now - self._last < self.every_s:
            return
        if last and self._done_reported:
            return
        self._last = now
        elapsed = now - self.start
        pct = int(100 * done // total) if total > 0 else 100
        line = f"{self.label}: {pct} % ({done:,} of {total:,} {self.unit})"
        if last:
            self._done_reported = True
            line += f" in {format_duration(elapsed)}"
        else:
            line += f", {format_duration(elapsed * (total - done) / done) if done > 0 else '? s'} left"
        if detail is not None:
            line += f"; {detail()}"
        self.report(line)
