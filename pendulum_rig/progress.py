"""Progress of long work: lines through :mod:`logging`, a ``tqdm.auto`` bar where a person watches.

Every long task of the package (the identification's steps and solver
iterations, the MHE's and the filters' frames, a batch's tasks) reports in
the same three ways, chosen by one ``progress`` argument (:data:`ProgressOption`):

* **logging**, always: each line goes to the module's logger
  (``logging.getLogger(__name__)``) at INFO. The library adds no handler: a
  script or notebook that wants the lines configures logging
  (``logging.basicConfig(level=logging.INFO)``); the command line prints them.
* **a bar** (``tqdm.auto``: a text bar on a terminal, a widget in a notebook)
  when ``progress`` is ``None`` (the default) and a person watches (stderr is
  a terminal, or the code runs in a Jupyter kernel), or when it is ``True``.
  While a bar shows the share done, the rate-limited percentage lines go to
  logging at DEBUG instead of INFO (the bar says it already).
* **a callable** ``progress(line)``: each line is also handed to it (and no
  bar is shown). ``False``: nothing at all, neither lines nor bar (what the
  package's own inner runs pass: the EKF runs of the process-noise search, a
  batch's tasks in their workers).

A fixed "every 1,000 frames" prints 360 lines on a one-hour log at 100 Hz and
says nothing about when the run ends. :class:`Progress` writes at most one line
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

import logging
import sys
import time
from collections.abc import Sequence
from typing import Any, Callable, Union

from .errors import DataError

__all__ = ["Progress", "Steps", "ProgressOption", "check_progress", "wants_bar", "watching", "line_sink",
           "format_duration"]

log = logging.getLogger(__name__)

#: The ``progress`` argument of every long-running function: ``None`` (logging; a bar when a person
#: watches), ``True`` (logging and a bar always), ``False`` (nothing) or a callable taking each line.
ProgressOption = Union[Callable[[str], None], bool, None]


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


def check_progress(progress: object, field: str = "progress") -> ProgressOption:
    """`progress` if it is a :data:`ProgressOption`, else a :class:`DataError` naming `field`."""
    if progress is None or isinstance(progress, bool) or callable(progress):
        return progress
    raise DataError(None, field, "a callable(str), True, False or None", type(progress).__name__)


def watching() -> bool:
    """Whether a person watches this process: its stderr is a terminal, or it runs in a Jupyter kernel."""
    ipython = sys.modules.get("IPython")
    shell = getattr(ipython, "get_ipython", lambda: None)() if ipython is not None else None
    if shell is not None and type(shell).__name__ == "ZMQInteractiveShell":
        return True
    try:
        return bool(sys.stderr.isatty())
    except (AttributeError, ValueError):   # no stderr, or a closed one
        return False


def wants_bar(progress: ProgressOption) -> bool:
    """Whether `progress` asks for a bar: ``True``, or ``None`` where a person watches (:func:`watching`)."""
    return progress is True or (progress is None and watching())


def _bar(total: float | None, desc: str, unit: str) -> Any:
    from tqdm.auto import tqdm

    # stderr, as every progress bar; the lines of logging go where the application sends them
    return tqdm(total=total, desc=desc.strip(), unit=unit, dynamic_ncols=True, leave=True, file=sys.stderr,
                mininterval=0.2)


def line_sink(progress: ProgressOption, logger: logging.Logger) -> Callable[[str], None]:
    """Where a task's lines go: `logger` at INFO, and the callable `progress` if it is one (``False``: nowhere)."""
    callback = progress if callable(progress) and not isinstance(progress, bool) else None
    if progress is False:
        return _nowhere

    def say(line: str) -> None:
        logger.info(line)
        if callback is not None:
            callback(line)

    return say


def _nowhere(line: str) -> None:
    pass


class Progress:
    """Rate-limited progress of a loop over frames: lines to logging and a callable, and a bar.

    Parameters
    ----------
    report : callable(str) or None
        Where each line goes besides logging (the command line's ``print``
        before it printed logging; a test's ``list.append``).
    label : str
        What runs (``"mhe"``, ``"ekf"``), the line's first word and the bar's name.
    unit : str, keyword-only, default "frames"
    every_s : float, keyword-only, default 5
        Least wall time between two lines (the last line is always written).
    clock : callable, keyword-only
        Seconds, monotonic (default :func:`time.monotonic`; tests pass a fake one).
    logger : logging.Logger, keyword-only, optional
        The logger of the module whose loop this is (default this module's).
    bar : bool, keyword-only, default False
        Show a ``tqdm.auto`` bar of the frames done (see :func:`wants_bar`);
        the lines then go to logging at DEBUG.
    level : int, keyword-only, optional
        The lines' logging level (default INFO, DEBUG with a bar; DEBUG where
        the caller shows a bar of its own).

    Notes
    -----
    :meth:`update` costs a clock read and a comparison when it writes
    nothing (well under a microsecond; the bar's own update about as much),
    so a loop may call it every frame. The time left is
    ``elapsed * (total - done) / done``: the mean rate so far, which a
    warm-up (a first window's build) biases only early on.
    """

    def __init__(self, report: Callable[[str], None] | None, label: str, *, unit: str = "frames",
                 every_s: float = 5.0, clock: Callable[[], float] = time.monotonic,
                 logger: logging.Logger | None = None, bar: bool = False, level: int | None = None):
        if report is not None and not callable(report):
            raise DataError(None, "report", "a callable(str) or None", type(report).__name__)
        if not every_s >= 0:
            raise DataError(None, "every_s", "a non-negative number of seconds", repr(every_s))
        self.report, self.label, self.unit, self.every_s, self.clock = report, label, unit, float(every_s), clock
        self.logger = logger if logger is not None else log
        self._want_bar = bool(bar)
        self.level = level if level is not None else logging.DEBUG if bar else logging.INFO
        self.bar: Any = None      # made at the first update, when the total is known
        self.start = clock()
        self._last = self.start
        self._done_reported = False

    @classmethod
    def of(cls, progress: ProgressOption, label: str, logger: logging.Logger, **kw: Any) -> Progress | None:
        """The :class:`Progress` a function's ``progress`` argument asks for (:data:`ProgressOption`;
        ``None`` for ``False``: no progress at all)."""
        progress = check_progress(progress)
        if progress is False:
            return None
        report = progress if callable(progress) and not isinstance(progress, bool) else None
        return cls(report, label, logger=logger, bar=wants_bar(progress), **kw)

    def update(self, done: int, total: int, detail: Callable[[], str] | None = None) -> None:
        """Report that `done` of `total` frames are done (writes only when a line is due).

        Parameters
        ----------
        done, total : int
        detail : callable() -> str, optional
            Extra text for the line (``"median 0.57 ms/frame"``), computed
            only when a line is written.
        """
        last = done >= total
        if self._want_bar and self.bar is None:
            self.bar = _bar(total, self.label, self.unit.removesuffix("s") or self.unit)
        if self.bar is not None:
            if self.bar.total != total:
                self.bar.total = total
            self.bar.update(done - self.bar.n)
            if last:
                self.bar.close()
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
        self.logger.log(self.level, line)
        if self.report is not None:
            self.report(line)

    def close(self) -> None:
        """Close the bar (a loop that ends early: an error, an interrupt)."""
        if self.bar is not None:
            self.bar.close()


class Steps:
    """Progress of a task made of named steps (the identification): lines, and a bar over the steps.

    Each :meth:`say` line goes to the logger at INFO and to the callable
    `progress`; with a bar, its short form is also the bar's postfix (the
    running step's iteration and cost), and :meth:`step` moves the bar on.
    A context manager: the bar is closed at the end, however it ends.

    Parameters
    ----------
    progress : ProgressOption
    label : str
        The bar's name (``"identify"``).
    steps : sequence of str
        The steps, in order (the bar's total).
    logger : logging.Logger, keyword-only
    """

    def __init__(self, progress: ProgressOption, label: str, steps: Sequence[str], *, logger: logging.Logger):
        progress = check_progress(progress)
        self._sink = line_sink(progress, logger)
        self._callback = progress if callable(progress) and not isinstance(progress, bool) else None
        self.quiet = progress is False
        self.steps = list(steps)
        self._next = 0
        self.bar: Any = _bar(len(self.steps), label, "step") if wants_bar(progress) else None

    def say(self, line: str) -> None:
        """A line of the running step: to logging and the callable, and the bar's postfix."""
        self._sink(line)
        self._postfix(line)

    @property
    def relay(self) -> Callable[[str], None] | bool:
        """The ``progress`` argument for an inner step that logs its own lines (the fit, the
        process-noise search): its lines reach the callable and the bar, not logging again
        (``False`` when this task is silent)."""
        if self.quiet:
            return False

        def relay(line: str) -> None:
            if self._callback is not None:
                self._callback(line)
            self._postfix(line)

        return relay

    def _postfix(self, line: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(" ".join(line.split())[:60], refresh=True)

    def step(self, name: str) -> None:
        """Step `name` begins: the bar counts the steps before it as done."""
        if name in self.steps[self._next:]:
            done = self.steps.index(name, self._next)
            if self.bar is not None:
                self.bar.update(done - self.bar.n)
                self.bar.set_description_str(f"{self.bar.desc.split(':')[0]}: {name}", refresh=True)
            self._next = done

    def close(self) -> None:
        if self.bar is not None:
            self.bar.update(len(self.steps) - self.bar.n)
            self.bar.close()

    def __enter__(self) -> Steps:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None and exc[0] is not None:
            self.bar.close()    # an error or an interrupt: the bar stops where it was
            self.bar = None
        self.close()
