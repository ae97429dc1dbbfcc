"""OpenSim in a child process, for tests/test_opensim.py: one JSON request a line on stdin, one JSON
answer a line on the answer pipe.

OpenSim's wheel carries its own CasADi library under the same name as CasADi's wheel
(``libcasadi.so.3.7``): whichever package a process loads first, the other then fails to load
(undefined symbols). The project imports CasADi, so OpenSim runs here, alone. Its log lines go
to stderr (stdout is moved there), so they cannot mix with the answers.

Requests (``op`` and its fields); every answer is ``{"ok": ...}`` or ``{"error": "..."}``:

* ``storage`` path: ``opensim.Storage`` -> rows, labels (time first), time, data, in_degrees, name
* ``table`` path: ``opensim.TimeSeriesTable`` -> rows, labels, time, data, meta
* ``adapter`` path: ``FileAdapter.createAdapterFromExtension(path).read(path)`` (the
  STOFileAdapter of .mot and .sto, the TRCFileAdapter of .trc) -> rows, labels, meta
* ``vec3`` path: ``opensim.TimeSeriesTableVec3`` -> rows, labels, time, data (x, y, z per marker), meta
* ``write_trc`` path, time, labels, data (rows x 3 per marker), meta, negative_nan:
  ``TRCFileAdapter().write`` (negative_nan: NaN with its sign bit set, which C++ writes ``-nan``)
* ``write_sto`` path, time, labels, data, meta, negative_nan: ``STOFileAdapter.write``
* ``print_storage`` source, path, in_degrees: ``Storage(source).printToFile`` (version 1)
"""

import json
import math
import os
import sys

_answers = os.fdopen(os.dup(1), "w")
os.dup2(2, 1)                      # OpenSim's log (C++ stdout) to stderr

import opensim as osim  # noqa: E402


def _strings(labels):
    return [labels.get(i) for i in range(labels.size())] if hasattr(labels, "size") else list(labels)


def _meta(table):
    return {k: table.getTableMetaDataString(k) for k in table.getTableMetaDataKeys()}


def storage(path):
    s = osim.Storage(path)
    labels = _strings(s.getColumnLabels())
    n = s.getSize()
    col = osim.ArrayDouble()
    s.getTimeColumn(col)
    time = [col.get(i) for i in range(n)]
    data = []
    for label in labels[1:]:
        col = osim.ArrayDouble()
        s.getDataColumn(label, col)
        data.append([col.get(i) for i in range(col.getSize())])
    rows = [list(r) for r in zip(*data, strict=True)] if data else [[] for _ in range(n)]
    return {"rows": n, "labels": labels, "time": time, "data": rows, "in_degrees": s.isInDegrees(),
            "name": s.getName()}


def table(path):
    t = osim.TimeSeriesTable(path)
    matrix = t.getMatrix()
    return {"rows": t.getNumRows(), "labels": ["time"] + list(t.getColumnLabels()),
            "time": list(t.getIndependentColumn()), "data": matrix.to_numpy().tolist(), "meta": _meta(t)}


def adapter(path):
    a = osim.FileAdapter.createAdapterFromExtension(path)
    tables = a.read(path)
    key = list(tables.keys())[0]
    t = a.getDataTable(tables, key)
    return {"rows": t.getNumRows(), "labels": list(t.getColumnLabels()), "meta": _meta(t), "key": key}


def vec3(path):
    t = osim.TimeSeriesTableVec3(path)
    flat = t.flatten()
    matrix = flat.getMatrix()
    return {"rows": t.getNumRows(), "labels": list(t.getColumnLabels()), "time": list(t.getIndependentColumn()),
            "data": matrix.to_numpy().tolist(), "meta": _meta(t)}


def _signed(data, negative_nan):
    # JSON has no negative NaN: a NaN with its sign bit set (OpenSim writes it "-nan") on request
    return [[math.copysign(v, -1.0) if negative_nan and v != v else v for v in row] for row in data]


def write_trc(path, time, labels, data, meta, negative_nan=False):
    data = _signed(data, negative_nan)
    t = osim.TimeSeriesTableVec3()
    t.setColumnLabels(labels)
    for k, row in zip(time, data, strict=True):
        t.appendRow(k, osim.RowVectorVec3([osim.Vec3(*row[3 * j:3 * j + 3]) for j in range(len(labels))]))
    for key, value in meta.items():
        t.addTableMetaDataString(key, value)
    osim.TRCFileAdapter().write(t, path)
    return {}


def write_sto(path, time, labels, data, meta, negative_nan=False):
    data = _signed(data, negative_nan)
    t = osim.TimeSeriesTable()
    t.setColumnLabels(labels)
    for k, row in zip(time, data, strict=True):
        t.appendRow(k, osim.RowVector(row))
    for key, value in meta.items():
        t.addTableMetaDataString(key, value)
    osim.STOFileAdapter.write(t, path)
    return {}


def print_storage(source, path, in_degrees):
    s = osim.Storage(source)
    s.setInDegrees(in_degrees)
    s.printToFile(path, "w")
    return {}


OPS = {f.__name__: f for f in (storage, table, adapter, vec3, write_trc, write_sto, print_storage)}

for line in sys.stdin:
    request = json.loads(line)
    try:
        answer = {"ok": OPS[request.pop("op")](**request)}
    except Exception as exc:  # an OpenSim error is the answer: the test names it
        answer = {"error": f"{type(exc).__name__}: {exc}"}
    _answers.write(json.dumps(answer) + "\n")
    _answers.flush()
