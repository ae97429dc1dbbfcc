"""The live CSV of :func:`mhe.online.stream`, written by a thread of its own (:class:`CsvWriter`).

The estimating thread must never wait for its output (issue 22): a batch of
rows formatted and written on it (0.25 s of frames, about 3 ms through
pandas) held the next frames in the inlet, and the late-frame policy solved
them short of convergence. So the estimating thread only hands the rows the
frame loop settled (:meth:`mhe.online.OnlineEstimator.pop_settled_rows`: the
row objects, no copy) to a bounded queue, one batch every ``flush_s``;
this module's thread makes their text and writes it, one write and a flush
per batch.

*The text* is estimate.csv's (:func:`mhe.estimate.write_estimate`: ``time_s``
exactly, the other numbers to 10 significant digits, NaN an empty cell, the
status text, the flags 0/1), made row by row from the rows (:class:`RowText`;
the same bytes as ``_csv_text(csv_frame(...))`` of the rows' result, tested)
rather than through a pandas table: pandas holds the interpreter for
milliseconds in one call, where a Python thread can be made to let go of it
often. The writer formats :data:`CHUNK_ROWS` rows (about 0.1 ms) and then
sleeps :data:`YIELD_S`, so a frame arriving on the estimating thread waits at
most one chunk for the interpreter (CPython's threads share it; a thread that
keeps it would otherwise be asked to let go only after the 5 ms switch
interval).

*Whole lines, whole batches.* The file is valid at any moment: a batch is
one write of whole lines and a flush, the header goes with the first. A
write the system refuses (a full disk, a quota, a file-size limit) is kept
as an :class:`~pendulum_rig.errors.OutputError` naming the file; the
estimating thread finds it at its next frame (:meth:`CsvWriter.check`) and
the stream ends in it; :meth:`CsvWriter.close` cuts the file back to its last
whole batch. The batches after a failure are dropped (they could not be
whole lines after a refused one).

*The end.* :meth:`CsvWriter.close` writes every batch handed over, then joins
the thread (whatever ended the stream: an exception too), closes the file,
and raises a failure not raised yet.
"""

from __future__ import annotations

import csv
import io
import logging
import os
import queue
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from pendulum_rig.errors import OutputError

from ..result import CSV_COLUMNS, STATE_NAMES, first_attempt, status_label

if TYPE_CHECKING:
    from pendulum_rig.status import Status

    from .._loop import Row
    from ._estimator import OnlineEstimator

log = logging.getLogger(__name__)

__all__ = ["CsvWriter", "RowText", "CHUNK_ROWS", "YIELD_S", "MAX_BATCHES"]

#: Rows formatted between two yields of the interpreter (about 8 us a row: 0.1 ms a chunk).
CHUNK_ROWS = 12
#: The writer's sleep between chunks, s (a sleep lets another thread take the interpreter at once).
YIELD_S = 5e-5
#: Batches waiting for the writer at most (0.25 s each: a minute): a disk slower than that makes
#: the estimating thread wait at the hand-over rather than hold rows without bound.
MAX_BATCHES = 240


class RowText:
    """estimate.csv's lines of the frame loop's rows (the columns of :data:`mhe.result.CSV_COLUMNS`,
    then ``<name>_estimate`` per parameter estimated with the states).

    Parameters
    ----------
    state_names : sequence of str
        The model's states (the rig's: :data:`mhe.result.STATE_NAMES` among them).
    estimate_names : sequence of str
        The parameters estimated with the states, in the rows' ``p`` order (none: no such column).
    """

    def __init__(self, state_names: Sequence[str], estimate_names: Sequence[str] = ()):
        names = list(state_names)
        self.columns: tuple[str, ...] = tuple(CSV_COLUMNS) + tuple(f"{n}_estimate" for n in estimate_names)
        self._ix = [names.index(n) for n in STATE_NAMES]
        self._i_std = names.index("theta_rad")
        self._n_est = len(estimate_names)
        self._labels: dict[Status, str] = {}

    @classmethod
    def of(cls, online: OnlineEstimator) -> RowText:
        """The columns of an online estimator's rows."""
        mhe = online.estimator
        n_est = mhe.problem.est_index.size
        return cls(mhe.model.state_names, tuple(mhe.options.window.estimate) if n_est else ())

    def fields(self, r: Row) -> list[str]:
        """One row's cells, as estimate.csv has them (before the CSV's quoting)."""
        x, std = r.x.tolist(), r.std.tolist()
        cells = [repr(float(r.time_s)), *(_number(x[i]) for i in self._ix), _number(std[self._i_std]),
                 self._label(r.status), "1" if r.outlier else "0", _number(float(r.nis)),
                 "1" if r.mismatch else "0"]
        if self._n_est:
            p = r.p.tolist() if r.p is not None else [float("nan")] * self._n_est
            cells.extend(_number(v) for v in p)
        return cells

    def _label(self, status: Status) -> str:
        text = self._labels.get(status)
        if text is None:
            text = self._labels[status] = "ok" if first_attempt(status) else status_label(status)
        return text

    def text(self, rows: Sequence[Row], *, header: bool, pause: float = 0.0) -> str:
        """The lines of ``rows`` (and the header first), sleeping ``pause`` s after every
        :data:`CHUNK_ROWS` rows (the writer thread's yield)."""
        buf = io.StringIO()
        # the writer pandas' to_csv uses: the same quoting and line ends
        w = csv.writer(buf, lineterminator=os.linesep, quoting=csv.QUOTE_MINIMAL)
        if header:
            w.writerow(self.columns)
        for i in range(0, len(rows), CHUNK_ROWS):
            w.writerows([self.fields(r) for r in rows[i:i + CHUNK_ROWS]])
            if pause > 0:
                time.sleep(pause)
        return buf.getvalue()


def _number(v: float) -> str:
    """A float cell of estimate.csv: 10 significant digits, NaN empty (pandas' float_format, na_rep)."""
    return "" if v != v else "%.10g" % v


class CsvWriter:
    """estimate.csv's rows appended by a thread of their own, in batches of whole lines (see the
    module docstring).

    Parameters
    ----------
    path : Path
        The CSV (created, or emptied; opened here, so a path that cannot be written raises here).
    text : RowText
        Its columns.

    Raises
    ------
    OutputError
        The file cannot be opened.
    """

    def __init__(self, path: Path, text: RowText, *, max_batches: int = MAX_BATCHES):
        self.path = path
        self._text = text
        try:
            self._f = open(path, "wb")
        except OSError as exc:
            raise OutputError.from_os_error(path, exc) from None
        self.rows = 0                  # rows in the file's whole batches
        self.size = 0                  # bytes of those batches, B
        self.error: BaseException | None = None     # the writer's failure (set on its thread)
        self._raised = False
        self._queue: queue.Queue[list[Row] | None] = queue.Queue(maxsize=max_batches)
        self._thread = threading.Thread(target=self._run, name=f"pendulum-mhe csv {path.name}", daemon=True)
        self._thread.start()

    # --- the estimating thread ------------------------------------------------------------
    def put(self, rows: list[Row]) -> None:
        """Hand over a batch of settled rows (the list is the writer's now); raise a failure first."""
        self.check()
        if rows:
            self._queue.put(rows)

    def check(self) -> None:
        """Raise the writer's failure (an :class:`OutputError` naming the file), once."""
        if self.error is not None and not self._raised:
            self._raised = True
            raise self.error

    def close(self) -> None:
        """Write every batch handed over, join the thread, close the file (cut back to its last whole
        batch after a failure); raise a failure not raised yet."""
        self._queue.put(None)
        self._thread.join()
        try:
            self._f.close()
        except OSError as exc:         # its buffer met the disk at the end
            if self.error is None:
                self.error = OutputError.from_os_error(self.path, exc)
        if self.error is not None:
            self._cut()
            self.check()

    def _cut(self) -> None:
        try:
            os.truncate(self.path, self.size)
        except OSError as exc:
            log.debug("could not cut %s back to %d bytes: %s", self.path, self.size, exc)

    # --- the writer thread ----------------------------------------------------------------
    def _run(self) -> None:
        while True:
            rows = self._queue.get()
            if rows is None:
                return
            if self.error is None:
                self._write(rows)

    def _write(self, rows: list[Row]) -> None:
        try:
            data = self._text.text(rows, header=self.size == 0, pause=YIELD_S).encode()
            self._f.write(data)
            self._f.flush()
        except OSError as exc:
            self.error = OutputError.from_os_error(self.path, exc)
            return
        except BaseException as exc:  # noqa: BLE001 - a bug in the text: ends the stream, on its thread
            self.error = exc
            return
        self.size += len(data)
        self.rows += len(rows)
