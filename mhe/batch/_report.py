"""One self-contained HTML page for a batch or study run.

:func:`write_batch_report` turns the batch's results table (one row per
(rig, log, method) estimation task plus one row per rig for its
identification; columns in ``batch_spec``) and the figures already written to
disk into a single HTML file that reads offline: the PNGs are embedded as
``data:`` URIs, the CSS and the small script that sorts a table when its
header is clicked are inline, nothing is fetched from anywhere.

The page holds, in order: a summary (counts of rigs, logs, estimation tasks
and failures, every failed row, the caller's notes), the study-level charts,
each rig's identified parameters with its identifiability warnings, one
accuracy table over every estimation task, and one section per log with its
figures. Every name that comes from a file (rig, log, message) is escaped by
jinja2's autoescape.

Examples
--------
>>> import pandas as pd, tempfile, pathlib
>>> row = dict.fromkeys(REQUIRED_COLUMNS, "")
>>> t = pd.DataFrame([{**row, "rig": "r", "log": "l", "method": "mhe", "status": "ok"}])
>>> out = write_batch_report(pathlib.Path(tempfile.mkdtemp()) / "report.html", t)
>>> "data-method=\\"mhe\\"" in out.read_text()
True
"""

from __future__ import annotations

import base64
import hashlib
import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from pendulum_rig.atomic import write_text_atomic
from pendulum_rig.errors import DataError, name_list
from pendulum_rig.extras import require_extra
from pendulum_rig.params import DERIVED_NAMES
from pendulum_rig.params import PARAMETER_NAMES as _PARAMETERS

__all__ = ["ACCURACY_COLUMNS", "PARAMETER_NAMES", "REQUIRED_COLUMNS", "write_batch_report"]

#: Columns the results table must have (the rest of ``batch_spec``'s are optional here).
REQUIRED_COLUMNS = ("rig", "log", "method", "status", "message", "frames", "duration_s", "wall_s",
                    "step_ms_median", "reference", "theta_rmse_deg", "theta_max_abs_deg",
                    "theta_rmse_gap_deg", "eq12_max_pct", "warnings")

#: Identified parameters shown per rig (columns ``N`` and ``N_std`` of the rig rows; absent or NaN: skipped).
PARAMETER_NAMES = _PARAMETERS + DERIVED_NAMES

#: Columns of the accuracy table after rig, log, method and the varied settings.
ACCURACY_COLUMNS = ("status", "frames", "duration_s", "wall_s", "step_ms_median", "reference",
                    "theta_rmse_deg", "theta_max_abs_deg", "theta_rmse_gap_deg", "eq12_max_pct", "message")

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_DASH = "\u2013"

_TEMPLATE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{{ title }}</title>
<style>
body { font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: 1400px; padding: 0 1em; color: #222; }
h1 { margin-bottom: .2em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: .2em; margin-top: 1.6em; }
table { border-collapse: collapse; margin: .6em 0; font-size: 90%; }
th, td { border: 1px solid #ccc; padding: .2em .5em; vertical-align: top; }
th { background: #f0f0f0; position: sticky; top: 0; }
table.sortable th { cursor: pointer; user-select: none; }
th[aria-sort="ascending"]::after { content: " \\25B2"; } th[aria-sort="descending"]::after { content: " \\25BC"; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.error td { background: #fde8e8; } .failed { color: #a00; font-weight: bold; } .warn { color: #8a5a00; }
figure { display: inline-block; margin: .4em 1em .8em 0; vertical-align: top; }
figure img { max-width: 100%; border: 1px solid #ddd; } figcaption { font-size: 90%; color: #555; }
ul.notes { font-family: ui-monospace, monospace; font-size: 90%; }
</style>
</head>
<body>
<h1>{{ title }}</h1>
<section id="summary">
<h2>Summary</h2>
<p>{{ n_rigs }} rig{{ "" if n_rigs == 1 else "s" }}, {{ n_logs }} log{{ "" if n_logs == 1 else "s" }},
{{ n_tasks }} estimation task{{ "" if n_tasks == 1 else "s" }},
<span class="{{ 'failed' if failures else '' }}">{{ failures|length }} failure{{ "" if failures|length == 1 else "s" }}</span>
({{ n_failed_ident }} identification, {{ n_failed_tasks }} estimation).</p>
{% if failures %}
<table class="sortable failures">
<thead><tr><th>rig</th><th>log</th><th>method</th><th>message</th></tr></thead>
<tbody>
{% for f in failures %}
<tr class="error"><td>{{ f.rig }}</td><td>{{ f.log or "(identification)" }}</td><td>{{ f.method }}</td><td>{{ f.message }}</td></tr>
{% endfor %}
</tbody>
</table>
{% endif %}
{% if notes %}
<ul class="notes">
{% for line in notes %}<li>{{ line }}</li>
{% endfor %}
</ul>
{% endif %}
</section>
{% if charts %}
<section id="charts">
<h2>Study charts</h2>
{% for c in charts %}<figure><img src="{{ c.src }}" alt="{{ c.caption }}"><figcaption>{{ c.caption }}</figcaption></figure>
{% endfor %}
</section>
{% endif %}
<section id="rigs">
<h2>Identification</h2>
{% for r in rigs %}
<h3 id="{{ r.id }}">Rig {{ r.name }}</h3>
{% if r.failed %}
<p class="failed">identification failed ({{ r.method }}): {{ r.message }}</p>
{% elif not r.has_row %}
<p>no identification row in the table</p>
{% else %}
<p>status {{ r.status }} ({{ r.method }}{% if r.wall %}, {{ r.wall }} s{% endif %}){% if r.message %}: {{ r.message }}{% endif %}</p>
{% if r.params %}
<table class="sortable params">
<thead><tr><th>parameter</th><th>value</th><th>std</th><th>std / |value| %</th></tr></thead>
<tbody>
{% for p in r.params %}
<tr><td>{{ p.name }}</td>{% for c in p.cells %}<td class="num" data-value="{{ c.value }}">{{ c.text }}</td>{% endfor %}</tr>
{% endfor %}
</tbody>
</table>
{% else %}
<p>no identified parameters in the table</p>
{% endif %}
{% endif %}
{% if r.warnings %}
<p class="warn">identifiability warnings:</p><ul class="warn">
{% for w in r.warnings %}<li>{{ w }}</li>{% endfor %}</ul>
{% endif %}
{% if r.logs %}<p>logs: {% for lg in r.logs %}<a href="#{{ lg.id }}">{{ lg.name }}</a>{{ ", " if not loop.last }}{% endfor %}</p>
{% endif %}
{% endfor %}
</section>
<section id="accuracy">
<h2>Accuracy</h2>
<p>Click a header to sort (empty cells last). Angles in degrees, times in seconds.</p>
<table class="sortable accuracy">
<thead><tr>{% for h in acc_header %}<th>{{ h }}</th>{% endfor %}</tr></thead>
<tbody>
{% for row in acc_rows %}
<tr{% if row.failed %} class="error"{% endif %} data-rig="{{ row.rig }}" data-log="{{ row.log }}" data-method="{{ row.method }}">
<td>{{ row.rig }}</td><td><a href="#{{ row.log_id }}">{{ row.log }}</a></td><td>{{ row.method }}</td>
{% for c in row.cells %}{% if c.num %}<td class="num" data-value="{{ c.value }}">{{ c.text }}</td>{% else %}<td>{{ c.text }}</td>{% endif %}{% endfor %}
</tr>
{% endfor %}
</tbody>
</table>
</section>
<section id="logs">
<h2>Logs</h2>
{% for r in rigs %}{% for lg in r.logs %}
<section class="log" id="{{ lg.id }}">
<h3>Rig {{ r.name }} / log {{ lg.name }}</h3>
<p>{% for m in lg.methods %}{{ m }}{{ "; " if not loop.last }}{% endfor %}</p>
{% for p in lg.plots %}<figure><img src="{{ p.src }}" alt="{{ p.caption }}"><figcaption>{{ p.caption }}</figcaption></figure>
{% else %}<p>no figures</p>
{% endfor %}
</section>
{% endfor %}{% endfor %}
</section>
<script>
(function () {
  function key(td) {
    var v = td.hasAttribute("data-value") ? td.getAttribute("data-value") : td.textContent.trim();
    if (v === "" || v === "\\u2013" || v.toLowerCase() === "nan") return null;
    var x = Number(v);
    return isNaN(x) ? v : x;
  }
  function sortBy(table, th, col) {
    var asc = th.getAttribute("aria-sort") !== "ascending";
    table.querySelectorAll("th").forEach(function (h) { h.removeAttribute("aria-sort"); });
    th.setAttribute("aria-sort", asc ? "ascending" : "descending");
    var body = table.tBodies[0];
    var rows = Array.prototype.slice.call(body.rows);
    rows.sort(function (a, b) {
      var x = key(a.cells[col]), y = key(b.cells[col]);
      if (x === null || y === null) return (x === null) - (y === null);
      var c = (typeof x === "number" && typeof y === "number") ? x - y
        : String(x).localeCompare(String(y), undefined, {numeric: true});
      return asc ? c : -c;
    });
    rows.forEach(function (r) { body.appendChild(r); });
  }
  document.querySelectorAll("table.sortable").forEach(function (table) {
    table.querySelectorAll("thead th").forEach(function (th, col) {
      th.addEventListener("click", function () { sortBy(table, th, col); });
    });
  });
})();
</script>
</body>
</html>
"""

_COMPILED: Any = None   # the template, compiled at the first report (jinja2 is the batch extra's)


def _template() -> Any:
    """The page's template, compiled once (jinja2 imported here: ``import mhe`` does not need it)."""
    global _COMPILED
    if _COMPILED is None:
        require_extra("batch", what="the batch report")   # one line naming the pip install, not an ImportError
        import jinja2

        _COMPILED = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined, trim_blocks=True,
                                       lstrip_blocks=True).from_string(_TEMPLATE)
    return _COMPILED


def write_batch_report(path: str | os.PathLike, table: pd.DataFrame, *,
                       plots: Mapping[tuple[str, str], Sequence[tuple[str, str | os.PathLike]]] | None = None,
                       charts: Sequence[tuple[str, str | os.PathLike]] = (), title: str = "pendulum-mhe batch",
                       settings: Sequence[str] = (), notes: Iterable[str] = ()) -> Path:
    """Write the batch's results as one self-contained, offline HTML page (atomically).

    Parameters
    ----------
    path : str or PathLike
        The HTML file to write; its directory must exist.
    table : pandas.DataFrame
        The results table, one row per (rig, log, method) estimation task and
        one row per rig (``log == ""``) for its identification; at least the
        columns :data:`REQUIRED_COLUMNS`. Parameter columns ``N`` / ``N_std``
        (:data:`PARAMETER_NAMES`) are shown for the rig rows where present.
        Angles in deg, times in s, step times in ms.
    plots : mapping of (rig, log) -> sequence of (caption, png path), optional
        Each log's figures (estimate over reference, the error), shown in
        the log's section. Every key must be a (rig, log) of the table's
        estimation rows; every file must exist and be a PNG.
    charts : sequence of (caption, png path), default ()
        Study-level charts (e.g. theta RMSE against each varied setting),
        shown after the summary.
    title : str, default "pendulum-mhe batch"
        The page's title and heading.
    settings : sequence of str, default ()
        The study's varied-setting columns, shown in the accuracy table after
        ``method`` (a ``seed`` column, when the table has one, follows them).
    notes : iterable of str, default ()
        Extra summary lines (the command, the scheduler, wall time, ...).

    Returns
    -------
    Path
        `path`.

    Raises
    ------
    DataError
        If `table` is not a DataFrame or lacks a required or named setting
        column (the message names it), a plot or chart file does not exist or
        is not a PNG (naming the file), or a plot key matches no estimation
        row.

    Notes
    -----
    Floats in the accuracy table show 4 significant digits, parameters 6;
    NaN shows as an en dash. Numeric cells carry the full value in
    ``data-value`` so that the inline script sorts them as numbers (empty
    ones last, in either direction). Every accuracy row's ``<tr>`` carries
    ``data-rig``, ``data-log`` and ``data-method``.
    """
    table = _check_table(table, settings)
    plots = {} if plots is None else plots
    if not isinstance(plots, Mapping):
        raise DataError(None, "plots", "a mapping (rig, log) -> [(caption, png path), ...]", type(plots).__name__)
    rig_rows = table[table["log"] == ""]
    est = table[table["log"] != ""]
    known = set(zip(est["rig"], est["log"], strict=True))
    for key in plots:
        if tuple(key) not in known:
            raise DataError(None, "plots", "keys (rig, log) of the table's estimation rows", repr(key))
    plot_data = {tuple(k): [_figure(c, p) for c, p in v] for k, v in plots.items()}
    chart_data = [_figure(c, p) for c, p in charts]
    cols = [*settings, *(["seed"] if "seed" in table.columns and "seed" not in settings else [])]

    failed = table[table["status"] == "error"]
    failures = [{"rig": r["rig"], "log": r["log"], "method": r["method"], "message": r["message"]}
                for _, r in failed.iterrows()]
    rigs = []
    for rig in pd.unique(table["rig"]):
        rows = rig_rows[rig_rows["rig"] == rig]
        row = rows.iloc[0] if len(rows) else pd.Series(dict.fromkeys(table.columns, ""), dtype=object)
        logs = []
        for lg in pd.unique(est.loc[est["rig"] == rig, "log"]):
            mine = est[(est["rig"] == rig) & (est["log"] == lg)]
            logs.append({"name": lg, "id": _anchor("log", rig, lg), "plots": plot_data.get((rig, lg), []),
                         "methods": [_method_line(m) for _, m in mine.iterrows()]})
        rigs.append({"name": rig, "id": _anchor("rig", rig, ""), "logs": logs, "has_row": len(rows) > 0,
                     "failed": row["status"] == "error", "status": row["status"], "method": row["method"],
                     "message": row["message"], "wall": _fmt(row["wall_s"], 3, dash=""),
                     "warnings": [w.strip() for w in row["warnings"].split(" | ") if w.strip()],
                     "params": _parameters(row, table.columns) if len(rows) else []})

    acc_rows = []
    for _, r in est.iterrows():
        cells = [_cell(r[c], 6) for c in cols] + [_cell(r[c], 4, integer=c == "frames") for c in ACCURACY_COLUMNS]
        acc_rows.append({"rig": r["rig"], "log": r["log"], "method": r["method"], "cells": cells,
                         "log_id": _anchor("log", r["rig"], r["log"]), "failed": r["status"] == "error"})

    html = _template().render(
        title=str(title), notes=[str(n) for n in notes], charts=chart_data, rigs=rigs, failures=failures,
        n_rigs=len(rigs), n_logs=len(known), n_tasks=len(est),
        n_failed_ident=int((rig_rows["status"] == "error").sum()), n_failed_tasks=int((est["status"] == "error").sum()),
        acc_header=["rig", "log", "method", *cols, *ACCURACY_COLUMNS], acc_rows=acc_rows)
    return write_text_atomic(path, html)


# ------------------------------------------------------------------ helpers


_TEXT_COLUMNS = ("rig", "log", "method", "status", "message", "reference", "warnings")


def _check_table(table, settings: Sequence[str]) -> pd.DataFrame:
    if not isinstance(table, pd.DataFrame):
        raise DataError(None, "table", "a pandas DataFrame (the results table)", type(table).__name__)
    if isinstance(settings, str):
        raise DataError(None, "settings", "a sequence of column names", f"the string {settings!r}")
    missing = [c for c in (*REQUIRED_COLUMNS, *settings) if c not in table.columns]
    if missing:
        raise DataError(None, name_list(missing), "a column of the results table",
                        f"a table without it (columns: {name_list(table.columns)})")
    table = table.copy()
    for c in _TEXT_COLUMNS:  # a CSV round trip turns "" into NaN
        table[c] = [_text(v) for v in table[c]]
    return table


def _text(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)) or v is pd.NA:
        return ""
    return str(v)


def _figure(caption, png) -> dict:
    path = Path(png)
    if not path.is_file():
        raise DataError(path, "plots", "an existing PNG file", "no such file")
    data = path.read_bytes()
    if not data.startswith(_PNG_SIGNATURE):
        raise DataError(path, "plots", "a PNG file", f"a file starting with {data[:8]!r}")
    return {"caption": str(caption), "src": "data:image/png;base64," + base64.b64encode(data).decode("ascii")}


def _anchor(kind: str, rig: str, log: str) -> str:
    # readable and unique: a slug of the names plus a hash of the exact pair
    slug = re.sub(r"[^A-Za-z0-9_-]+", "_", f"{rig}--{log}" if log else rig).strip("_")[:60]
    digest = hashlib.sha1(f"{rig}\0{log}".encode()).hexdigest()[:8]
    return f"{kind}-{slug}-{digest}"


def _number(v) -> float | None:
    if isinstance(v, bool) or v is None:
        return None
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _fmt(v, digits: int, *, dash: str = _DASH) -> str:
    x = _number(v)
    return dash if x is None else f"{x:.{digits}g}"


def _cell(v, digits: int, *, integer: bool = False) -> dict:
    """A table cell: text, plus the raw number (``data-value``) when it is numeric or NaN."""
    if isinstance(v, str):
        return {"num": False, "text": v, "value": ""}
    x = _number(v)
    if x is None:
        try:
            is_nan = bool(pd.isna(v))
        except (TypeError, ValueError):
            is_nan = False
        return {"num": is_nan, "text": _DASH if is_nan else str(v), "value": ""}
    text = f"{x:.0f}" if integer and x.is_integer() else f"{x:.{digits}g}"
    return {"num": True, "text": text, "value": repr(x)}


def _parameters(row: pd.Series, columns) -> list[dict]:
    out = []
    for name in PARAMETER_NAMES:
        value = _number(row[name]) if name in columns else None
        if value is None:
            continue
        std = _number(row[f"{name}_std"]) if f"{name}_std" in columns else None
        rel = None if std is None or value == 0 else 100.0 * std / abs(value)
        cells = [_cell(x if x is not None else math.nan, d) for x, d in ((value, 6), (std, 6), (rel, 3))]
        out.append({"name": name, "cells": cells})
    return out


def _method_line(r: pd.Series) -> str:
    if r["status"] == "error":
        return f"{r['method']} failed: {r['message']}"
    ref = f" against the {r['reference']}" if r["reference"] else ""
    return f"{r['method']}: theta RMSE {_fmt(r['theta_rmse_deg'], 4)} deg{ref}"
