"""OpenSim motion and storage files (``.mot``, ``.sto``): read and write.

The layout :func:`write_mot` writes, which OpenSim 4.6 reads whole
(``opensim.Storage``, ``opensim.TimeSeriesTable``, the ``STOFileAdapter``;
tab-separated)::

    estimate                    the name (Storage.getName)
    version=3                   above 1: Storage reads through the STOFileAdapter
    nRows=6001                  the data rows
    nColumns=11                 the columns, time included
    inDegrees=yes
    DataType=double
    status_0=ok                 more key=value metadata
    Columns in degrees: ...     free text: no '=', not starting with a digit
    endheader
    time    theta   r_m ...
    0       -22.89  0.3162 ...

OpenSim's rules, found in its readers and checked against the 4.6 wheel:

* ``version`` 1 (what ``Storage.print`` itself writes) makes ``Storage`` read
  the rows with C++ streams, which stop at the first ``nan``: the rest of the
  file is lost with one ``[info]`` line. From version 2 on ``Storage`` reads
  through the ``STOFileAdapter``, which reads ``nan`` (and any other text) as
  NaN in its cell.
* Every header line with a ``=`` is a key and a value (the key up to the
  *last* ``=``); every other line is free text, joined into the table's
  ``header`` metadata. A header line of only digits, dots, spaces and tabs is
  taken for a data row (``Missing end of header block``). ``Storage`` also
  reads the first word of each line as a key (``name``, ``nRows``, ``units``,
  ``range``, ...): free text must not start with one.
* The first column is ``time``; a blank line ends the data; rows are read
  in order, and ``Storage`` merges rows of equal times into one.

:func:`read_mot` reads these files, OpenSim's own (``STOFileAdapter.write``,
version 3; ``Storage.print``, version 1 with space-padded cells) and older
version-1 files of this project.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from .atomic import write_text_atomic
from .errors import DataError
from ._textcells import _is_nan_text, _read_text, exact_texts
from ._trial_type import _time_problem

__all__ = ["read_mot", "write_mot"]

#: The keys write_mot writes itself.
_OWN_KEYS = ("version", "nRows", "nColumns", "inDegrees", "DataType")
#: Keys OpenSim's readers drop (OpenSimVersion) or use for the free text (header).
_DROPPED_KEYS = ("OpenSimVersion", "header")
#: Words Storage's header parser takes for a key at the start of a line (Storage::parseHeaders).
_STORAGE_WORDS = frozenset({"name", "nr", "nRows", "datarows", "nc", "nColumns", "datacolumns", "units",
                            "version", "inDegrees", "Angles", "endheader", "#", "range", "Range", "wrap",
                            "Wrap", "WRAP", "event", "enforce_loops", "enforce_constraints",
                            "calc_derivatives"})
#: A header line the STOFileAdapter takes for a data row.
_DATA_LIKE = re.compile(r"[0-9][0-9.\t -]+")
#: Header counts by their spellings in version-1 and SIMM files.
_COUNT_KEYS = {"nRows": "nRows", "nr": "nRows", "datarows": "nRows",
               "nColumns": "nColumns", "nc": "nColumns", "datacolumns": "nColumns"}


def _first_word(line: str) -> str:
    return re.split(r"[ \t=]", line.strip(), maxsplit=1)[0]


def _name_line(name: str) -> str:
    """The first line: the name, as ``Storage`` reads it (``name <name>`` when it could be taken for
    a key, a count or a data row)."""
    text = " ".join(name.replace("=", "_").split()) or "motion"
    if _first_word(text) in _STORAGE_WORDS or not text[0].isalpha():
        return f"name {text}"
    return text


def _check_header_text(path, metadata: Mapping[str, str], notes: Sequence[str]) -> None:
    for key, value in metadata.items():
        key, value = str(key), str(value)
        if (not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.]*", key) or key in _OWN_KEYS + _DROPPED_KEYS
                or key in _STORAGE_WORDS):
            raise DataError(path, f"metadata {key!r}", "a key of letters, digits and '_', not one written "
                            f"by write_mot ({', '.join(_OWN_KEYS)}) or read by OpenSim's Storage", repr(key))
        if not value.strip() or re.search(r"[=\r\n]", value):
            raise DataError(path, f"metadata {key!r}", "a value on one line, without '='", repr(value))
    for note in notes:
        if (not note[:1].isalpha() or re.search(r"[=\r\n]", note) or _first_word(note) in _STORAGE_WORDS):
            raise DataError(path, "notes", "lines of text that start with a letter, hold no '=' and do not "
                            "start with a word OpenSim's Storage reads as a key (name, units, range...)",
                            repr(note[:60]))


def write_mot(table: pd.DataFrame, path: str | os.PathLike, *, in_degrees: bool,
              metadata: Mapping[str, str] | None = None, notes: Sequence[str] = (), name: str | None = None,
              float_format: str = "%.9g") -> Path:
    """Write a table as an OpenSim ``.mot``/``.sto`` file (version 3) that OpenSim reads whole, atomically.

    Parameters
    ----------
    table : pandas.DataFrame
        Indexed by the time, s (strictly increasing, finite); numeric columns
        (NaN for a missing value; bool as 0/1), their names the column labels
        (no whitespace, unique, not ``time``). :func:`read_mot` returns this shape.
    path : str or PathLike
        The file; its directory must exist.
    in_degrees : bool
        Written ``inDegrees=yes``/``no``: whether the rotational columns are in degrees.
    metadata : mapping of str to str, optional
        More ``key=value`` header lines (keys of letters, digits and ``_``;
        values on one line without ``=``). OpenSim keeps them as table metadata.
    notes : sequence of str, optional
        Free-text header lines (each starts with a letter, holds no ``=``).
        OpenSim keeps them in the table's ``header`` metadata.
    name : str, optional
        The first line, which ``Storage`` reads as the name (default the file's stem).
    float_format : str, default "%.9g"
        The format of the numbers but the times. The times are written exactly (the shortest
        text that reads back as the same double: a Unix-epoch time keeps its microseconds).

    Returns
    -------
    Path

    Raises
    ------
    DataError
        A table, a key, a value or a note OpenSim would read differently (the
        field named); times that are not strictly increasing.
    """
    p = Path(path)
    metadata = dict(metadata or {})
    _check_header_text(p, metadata, notes)
    labels = [str(c) for c in table.columns]
    for c, dtype in zip(labels, table.dtypes, strict=True):
        if not c or re.search(r"\s", c) or c.lower() == "time" or labels.count(c) > 1:
            raise DataError(p, f"column {c!r}", "unique labels without whitespace, none named time", repr(c))
        if not (pd.api.types.is_numeric_dtype(dtype) or pd.api.types.is_bool_dtype(dtype)):
            raise DataError(p, f"column {c!r}", "numbers (a .mot holds numbers only)", f"dtype {dtype}")
    values = table.to_numpy(dtype=float, na_value=np.nan) if labels else np.zeros((len(table), 0))
    if np.isinf(values).any():
        j = int(np.flatnonzero(np.isinf(values).any(axis=0))[0])
        raise DataError(p, f"column {labels[j]!r}", "finite numbers or NaN (OpenSim reads inf as NaN)", "inf")
    if not pd.api.types.is_numeric_dtype(table.index.dtype):
        raise DataError(p, "time", "a numeric index: the time, s", f"dtype {table.index.dtype}")
    time_s = np.asarray(table.index, dtype=float)
    if not np.isfinite(time_s).all():
        raise DataError(p, "time", "finite times, s", "a time that is not finite")
    problem = _time_problem(time_s, lambda i: f"row {i + 1}")
    if problem:
        raise DataError(p, "time", "strictly increasing times", problem)
    head = [_name_line(p.stem if name is None else name), "version=3", f"nRows={len(table)}",
            f"nColumns={len(labels) + 1}", f"inDegrees={'yes' if in_degrees else 'no'}", "DataType=double",
            *(f"{k}={str(v).strip()}" for k, v in metadata.items()), *notes, "endheader"]
    # the times exactly: the shortest text that reads back as the same double (%.9g would keep
    # 10 s of a Unix-epoch time, 1.7e9 s, in 9 digits: every frame of a second on one time)
    body = pd.DataFrame(values, columns=labels, index=pd.Index(exact_texts(time_s), name="time"))
    text = body.to_csv(sep="\t", float_format=float_format, na_rep="nan", lineterminator="\n")
    write_text_atomic(p, "\n".join(head) + "\n" + text)
    return p


def _header(p: Path, lines: list[str]) -> tuple[int, dict, list[str]]:
    """The index of the ``endheader`` line, the key-value metadata and the free-text lines."""
    end = next((i for i, ln in enumerate(lines) if ln.strip() == "endheader"), None)
    if end is None:
        raise DataError(p, "endheader", "a header ending in a line 'endheader' (an OpenSim .mot or .sto file)",
                        f"no such line in {len(lines)} lines")
    meta, text = {}, []
    for ln in lines[:end]:
        key, sep, value = ln.rpartition("=")
        if sep and key.strip() and value.strip():
            meta[key.strip()] = value.strip()
            continue
        words = ln.split(None, 1)
        if len(words) == 2 and words[0] in set(_COUNT_KEYS) | {"version", "inDegrees"}:
            meta[words[0]] = words[1].strip()      # a version-1 or SIMM header: 'nRows 100'
        elif ln.strip():
            text.append(ln.strip())
    return end, meta, text


def _count(p: Path, meta: dict, which: str) -> int | None:
    found = [(k, v) for k, v in meta.items() if _COUNT_KEYS.get(k) == which]
    if not found:
        return None
    key, value = found[0]
    if not re.fullmatch(r"\d+", value):
        raise DataError(p, key, "a whole number", repr(value))
    return int(value)


def _numbers(p: Path, cells: np.ndarray, labels: list[str], line_no: np.ndarray) -> np.ndarray:
    """The cells as floats: an empty cell or a ``nan`` is NaN, anything else not a number a DataError."""
    out = np.empty(cells.shape)
    for j in range(cells.shape[1]):
        col = cells[:, j]
        vals = pd.to_numeric(pd.Series(col, dtype=object), errors="coerce").to_numpy(dtype=float)
        odd = np.flatnonzero(np.isnan(vals) & (col != ""))
        for i in odd[col[odd] != "nan"]:
            if not _is_nan_text(col[i]):
                raise DataError(p, f"column {labels[j]!r}", "a number, nan or an empty cell",
                                f"{str(col[i])[:40]!r} on line {line_no[i]}")
        out[:, j] = vals
    return out


def _split(line: str, tabs: bool) -> list[str]:
    return [c.strip() for c in line.split("\t")] if tabs else line.split()


def read_mot(path: str | os.PathLike) -> pd.DataFrame:
    """Read an OpenSim ``.mot`` or ``.sto`` file: version 3 (``STOFileAdapter``), version 1 and older.

    Parameters
    ----------
    path : str or PathLike

    Returns
    -------
    pandas.DataFrame
        Indexed by ``time_s`` (the file's ``time`` column, s); one float column
        per other column, labelled as in the file, values as written (a
        ``.mot`` with ``inDegrees=yes`` keeps its angles in degrees; NaN where
        the cell is empty or ``nan``). ``attrs`` holds the header as OpenSim's
        ``TimeSeriesTable`` does: each ``key=value`` line as a string
        (``attrs["inDegrees"] == "yes"``; ``version``, ``nRows``, ``nColumns``
        kept too), the other lines joined in ``attrs["header"]`` (the name first).
        The estimate ``.mot`` of :func:`mhe.write_estimate` names its status
        codes in ``attrs["status_<code>"]``.

    Raises
    ------
    DataError
        Naming the file and the field or line: no file, no ``endheader`` line,
        no ``time`` column, a row with the wrong number of cells, a blank line
        between rows, a cell that is not a number, times that do not increase,
        ``nRows`` or ``nColumns`` that do not match the data.

    Notes
    -----
    Cells are separated by tabs when the column-label line has one (an empty
    cell is NaN, as in OpenSim's ``TimeSeriesTable``; ``Storage.print`` pads
    the cells with spaces), else by white space (old SIMM files). ``nan``,
    ``NaN``, ``-nan`` are NaN, ``inf`` is infinite (OpenSim reads it as NaN;
    :func:`write_mot` does not write it).
    """
    p = Path(path)
    lines = _read_text(p).splitlines()
    end, meta, text = _header(p, lines)
    start = end + 1
    while start < len(lines) and not lines[start].strip():
        start += 1
    if start == len(lines):
        raise DataError(p, f"line {end + 2}", "the column labels after endheader", "the end of the file")
    tabs = "\t" in lines[start]
    labels = [c for c in _split(lines[start], tabs) if c]
    if not labels or labels[0].lower() != "time":
        raise DataError(p, f"line {start + 1}", "column labels starting with 'time'", repr(labels[:3]))
    dup = next((c for c in labels if labels.count(c) > 1), None)
    if dup is not None:
        raise DataError(p, f"column {dup!r}", "unique column labels", f"{dup!r} twice on line {start + 1}")
    stop = len(lines)
    while stop > start + 1 and not lines[stop - 1].strip():
        stop -= 1
    width, rows = len(labels), []
    for i in range(start + 1, stop):
        cells = _split(lines[i], tabs)
        if not any(cells):
            raise DataError(p, f"line {i + 1}", "a data row", "a blank line between data rows (OpenSim stops there)")
        if len(cells) > width and not any(cells[width:]):
            cells = cells[:width]                  # trailing tabs
        if len(cells) != width:
            raise DataError(p, f"line {i + 1}", f"{width} cells, one per column label on line {start + 1}",
                            f"{len(cells)} cells")
        rows.append(cells)
    line_no = np.arange(start + 1, stop) + 1
    data = _numbers(p, np.array(rows, dtype=str).reshape(len(rows), width), labels, line_no)
    for key, n, what in (("nRows", len(rows), "data rows"), ("nColumns", width, "columns (time included)")):
        said = _count(p, meta, key)
        if said is not None and said != n:
            raise DataError(p, key, f"{said} {what} as it says", f"{n}: is the file cut short or edited?")
    time_s = data[:, 0]
    if not np.isfinite(time_s).all():
        i = int(np.flatnonzero(~np.isfinite(time_s))[0])
        raise DataError(p, "column 'time'", "a time on every row, s", f"{rows[i][0]!r} on line {line_no[i]}")
    problem = _time_problem(time_s, lambda i: f"line {line_no[i]}")
    if problem:
        raise DataError(p, "column 'time'", "strictly increasing times", problem)
    df = pd.DataFrame(data[:, 1:], columns=labels[1:], index=pd.Index(time_s, name="time_s"))
    df.attrs.update(meta)
    df.attrs["header"] = "\n".join(text)
    return df
