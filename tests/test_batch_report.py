"""The batch report (mhe.batch._report): one self-contained HTML page, parsed back with html.parser.

The table has 2 rigs x 2 logs x 2 methods plus one identification row per rig; rig ``beta`` failed
its identification and one estimation task failed. One log is called ``<b>&x`` to check that names
from files are escaped. The figures are small matplotlib PNGs of known pixel sizes.
"""

from __future__ import annotations

import base64
import io
import math
from html.parser import HTMLParser

import pandas as pd
import pytest
from matplotlib.figure import Figure
from matplotlib.image import imread

from mhe.batch import PARAMETER_NAMES, write_batch_report
from pendulum_rig import DataError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
RIGS = {"alpha rig": ("decay_01", "<b>&x"), "beta": ("decay_01", "swing")}
METHODS = ("mhe", "ekf")
FAILED_TASK = ("alpha rig", "<b>&x", "ekf")
VOID = {"meta", "img", "br", "hr", "link", "input"}


class Node:
    def __init__(self, tag, attrs, parent):
        self.tag, self.attrs, self.parent, self.children, self.text = tag, dict(attrs), parent, [], []

    def all_text(self) -> str:
        return "".join(t if isinstance(t, str) else t.all_text() for t in self.text)

    def iter(self, tag=None):
        for c in self.children:
            if tag is None or c.tag == tag:
                yield c
            yield from c.iter(tag)


class Tree(HTMLParser):
    """A small DOM; refuses mis-nested end tags."""

    def __init__(self, html: str):
        super().__init__(convert_charrefs=True)
        self.root = Node("#root", [], None)
        self.cur = self.root
        self.feed(html)
        self.close()
        assert self.cur is self.root, f"unclosed <{self.cur.tag}>"

    def handle_starttag(self, tag, attrs):
        node = Node(tag, attrs, self.cur)
        self.cur.children.append(node)
        self.cur.text.append(node)
        if tag not in VOID:
            self.cur = node

    def handle_endtag(self, tag):
        assert tag == self.cur.tag, f"</{tag}> closes <{self.cur.tag}>"
        self.cur = self.cur.parent

    def handle_data(self, data):
        self.cur.text.append(data)


def png(path, w_in, h_in, dpi=40):
    fig = Figure(figsize=(w_in, h_in), dpi=dpi)
    fig.add_subplot().plot([0, 1], [0, 1])
    fig.savefig(path, format="png", dpi=dpi)
    return path


def base_row():
    cols = ["rig", "log", "method", "noise_mm", "seed", "status", "message", "frames", "duration_s", "wall_s",
            "step_ms_median", "reference", "theta_rmse_deg", "theta_max_abs_deg", "theta_rmse_gap_deg",
            "theta_max_abs_gap_deg", "eq12_max_pct", "eq12_min_pct", "warnings"]
    cols += [c for n in PARAMETER_NAMES for c in (n, f"{n}_std")]
    return dict.fromkeys(cols, math.nan) | {"message": "", "warnings": "", "reference": ""}


def make_table() -> pd.DataFrame:
    rows, k = [], 0
    for rig, logs in RIGS.items():
        ident = base_row() | {"rig": rig, "log": "", "method": "shooting", "status": "ok", "wall_s": 12.5}
        if rig == "beta":
            ident |= {"status": "error", "message": "joint fit failed: IPOPT status Maximum_Iterations_Exceeded"}
        else:
            ident |= {"alpha": 1.23456789, "alpha_std": 0.000123456789, "mu": 0.25, "mu_std": 0.01,
                      "warnings": "mu and eta are correlated (0.97) | delta2 poorly determined"}
        rows.append(ident)
        for log in logs:
            for method in METHODS:
                k += 1
                row = base_row() | {"rig": rig, "log": log, "method": method, "status": "ok", "noise_mm": 0.5 * k,
                                    "seed": k, "frames": 1000.0 + k, "duration_s": 10.0, "wall_s": 1.5 + k,
                                    "step_ms_median": 2.0 + 0.1 * k, "reference": "encoder",
                                    "theta_rmse_deg": 0.123456 * k, "theta_max_abs_deg": 0.5 * k,
                                    "eq12_max_pct": 1.0 + k}
                if (rig, log, method) == FAILED_TASK:
                    row |= {"status": "error", "message": "ekf: failed (filter diverged)", "theta_rmse_deg": math.nan,
                            "theta_max_abs_deg": math.nan, "step_ms_median": math.nan}
                rows.append(row)
    return pd.DataFrame(rows, columns=list(base_row()))


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("batch_report")
    plots = {}
    for rig, logs in RIGS.items():
        for j, log in enumerate(logs):
            plots[(rig, log)] = [(f"{rig} {log}: theta over the reference", png(d / f"{rig}_{j}_a.png", 3, 2)),
                                 (f"{rig} {log}: error", png(d / f"{rig}_{j}_b.png", 2.5, 1.5))]
    charts = [("theta RMSE vs noise_mm", png(d / "chart.png", 4, 2))]
    return d, make_table(), plots, charts


@pytest.fixture(scope="module")
def report(inputs):
    d, table, plots, charts = inputs
    out = write_batch_report(d / "report.html", table, plots=plots, charts=charts, settings=("noise_mm",),
                             notes=["command: pendulum-mhe batch rigs/", "scheduler: 4 processes"])
    html = out.read_text(encoding="utf-8")
    return html, Tree(html).root


def accuracy_rows(root):
    return [tr for tr in root.iter("tr") if "data-rig" in tr.attrs]


def test_every_estimation_row_appears_exactly_once(inputs, report):
    _, table, _, _ = inputs
    _, root = report
    found = [(tr.attrs["data-rig"], tr.attrs["data-log"], tr.attrs["data-method"]) for tr in accuracy_rows(root)]
    est = table[table["log"] != ""]
    expected = list(zip(est["rig"], est["log"], est["method"], strict=True))
    assert sorted(found) == sorted(expected) and len(set(found)) == len(found) == 8
    header = [th.all_text() for th in next(t for t in root.iter("table") if "accuracy" in t.attrs["class"]).iter("th")]
    assert header[:5] == ["rig", "log", "method", "noise_mm", "seed"]
    assert header[5:] == ["status", "frames", "duration_s", "wall_s", "step_ms_median", "reference", "theta_rmse_deg",
                          "theta_max_abs_deg", "theta_rmse_gap_deg", "eq12_max_pct", "message"]


def test_numeric_cells_carry_the_raw_number_and_nan_is_a_dash(inputs, report):
    _, table, _, _ = inputs
    _, root = report
    header = [th.all_text() for th in next(t for t in root.iter("table") if "accuracy" in t.attrs["class"]).iter("th")]
    est = table[table["log"] != ""].set_index(["rig", "log", "method"])
    for tr in accuracy_rows(root):
        cells = dict(zip(header, tr.iter("td"), strict=True))
        want = est.loc[(tr.attrs["data-rig"], tr.attrs["data-log"], tr.attrs["data-method"])]
        rmse = cells["theta_rmse_deg"]
        if math.isnan(want["theta_rmse_deg"]):
            assert rmse.attrs["data-value"] == "" and rmse.all_text() == "\u2013"
        else:
            assert float(rmse.attrs["data-value"]) == want["theta_rmse_deg"]
            assert rmse.all_text() == f"{want['theta_rmse_deg']:.4g}"
        assert cells["frames"].all_text() == f"{want['frames']:.0f}"
        assert cells["status"].all_text() == want["status"] and cells["message"].all_text() == want["message"]


def test_every_rig_and_log_is_named_and_has_its_section(inputs, report):
    _, root = report
    ids = [n.attrs["id"] for n in root.iter() if "id" in n.attrs]
    assert len(ids) == len(set(ids))
    sections = {s.attrs["id"]: s for s in root.iter("section") if "log" in s.attrs.get("class", "")}
    assert len(sections) == 4
    for rig, logs in RIGS.items():
        assert any(h.all_text() == f"Rig {rig}" for h in root.iter("h3"))
        for log in logs:
            match = [s for s in sections.values() if next(s.iter("h3")).all_text() == f"Rig {rig} / log {log}"]
            assert len(match) == 1
            assert [i.attrs["alt"] for i in match[0].iter("img")] == [f"{rig} {log}: theta over the reference",
                                                                      f"{rig} {log}: error"]
    links = {a.attrs["href"] for tr in accuracy_rows(root) for a in tr.iter("a")}
    assert links == {f"#{i}" for i in sections}


def test_images_are_embedded_pngs_of_the_right_shape(inputs, report):
    _, _, plots, charts = inputs
    _, root = report
    imgs = list(root.iter("img"))
    captions = [c for figs in plots.values() for c, _ in figs] + [c for c, _ in charts]
    assert sorted(i.attrs["alt"] for i in imgs) == sorted(captions)
    sizes = {"theta over": (80, 120), "error": (60, 100), "RMSE vs": (80, 160)}  # (3 x 2 in, ...) at 40 dpi
    for img in imgs:
        prefix = "data:image/png;base64,"
        assert img.attrs["src"].startswith(prefix)
        data = base64.b64decode(img.attrs["src"][len(prefix):], validate=True)
        assert data.startswith(PNG_SIGNATURE)
        pixels = imread(io.BytesIO(data))
        (shape,) = [s for k, s in sizes.items() if k in img.attrs["alt"]]
        assert pixels.shape[:2] == shape and pixels.shape[2] in (3, 4)
    # the study chart comes before the first rig section
    assert report[0].index("theta RMSE vs noise_mm") < report[0].index('id="rigs"')


def test_the_summary_counts_and_lists_every_failure(report):
    _, root = report
    summary = next(s for s in root.iter("section") if s.attrs.get("id") == "summary")
    text = " ".join(summary.all_text().split())
    assert "2 rigs, 4 logs, 8 estimation tasks, 2 failures (1 identification, 1 estimation)" in text
    failures = next(t for t in summary.iter("table") if "failures" in t.attrs["class"])
    rows = [[td.all_text() for td in tr.iter("td")] for tr in failures.iter("tr")][1:]
    assert rows == [["alpha rig", "<b>&x", "ekf", "ekf: failed (filter diverged)"],
                    ["beta", "(identification)", "shooting",
                     "joint fit failed: IPOPT status Maximum_Iterations_Exceeded"]]
    assert [li.all_text() for li in summary.iter("li")] == ["command: pendulum-mhe batch rigs/",
                                                            "scheduler: 4 processes"]


def test_parameters_with_six_digits_warnings_and_the_failed_rig(report):
    _, root = report
    rigs = next(s for s in root.iter("section") if s.attrs.get("id") == "rigs")
    (params,) = [t for t in rigs.iter("table") if "params" in t.attrs["class"]]  # beta has none
    rows = [[td.all_text() for td in tr.iter("td")] for tr in params.iter("tr")][1:]
    assert rows == [["alpha", "1.23457", "0.000123457", "0.01"], ["mu", "0.25", "0.01", "4"]]  # NaN ones skipped
    assert float(next(params.iter("td")).parent.children[1].attrs["data-value"]) == 1.23456789
    warnings = [li.all_text() for ul in rigs.iter("ul") for li in ul.iter("li")]
    assert warnings == ["mu and eta are correlated (0.97)", "delta2 poorly determined"]
    failed = [p.all_text() for p in rigs.iter("p") if "failed" in p.attrs.get("class", "")]
    assert failed == ["identification failed (shooting): joint fit failed: IPOPT status Maximum_Iterations_Exceeded"]


def test_names_from_files_are_escaped(report):
    html, root = report
    assert not list(root.iter("b"))
    assert "<b>&x" not in html and "&lt;b&gt;&amp;x" in html
    assert any(tr.attrs["data-log"] == "<b>&x" for tr in accuracy_rows(root))
    assert any(h.all_text() == "Rig alpha rig / log <b>&x" for h in root.iter("h3"))


def test_the_page_is_self_contained_and_its_tables_sortable(report):
    html, root = report
    assert not list(root.iter("link"))
    (script,) = list(root.iter("script"))
    assert "src" not in script.attrs and "addEventListener" in script.all_text()
    assert all(i.attrs["src"].startswith("data:") for i in root.iter("img"))
    assert "http://" not in html and "https://" not in html and "@import" not in html
    classes = [t.attrs.get("class", "") for t in root.iter("table")]
    assert classes and all("sortable" in c for c in classes)


def test_a_csv_round_trip_and_a_table_without_settings(inputs, tmp_path):
    _, table, _, _ = inputs
    back = pd.read_csv(io.StringIO(table.to_csv(index=False)))  # "" comes back as NaN
    root = Tree(write_batch_report(tmp_path / "r.html", back).read_text(encoding="utf-8")).root
    found = sorted((tr.attrs["data-rig"], tr.attrs["data-log"], tr.attrs["data-method"]) for tr in accuracy_rows(root))
    assert found == sorted(zip(*(table.loc[table["log"] != "", c] for c in ("rig", "log", "method")), strict=True))
    first_log = next(s for s in root.iter("section") if "log" in s.attrs.get("class", ""))
    assert first_log.all_text().count("no figures") == 1


def test_a_missing_column_is_a_data_error_naming_it(inputs, tmp_path):
    _, table, _, _ = inputs
    with pytest.raises(DataError, match="theta_rmse_deg"):
        write_batch_report(tmp_path / "r.html", table.drop(columns="theta_rmse_deg"))
    with pytest.raises(DataError, match="rate_hz"):
        write_batch_report(tmp_path / "r.html", table, settings=("rate_hz",))
    assert not list(tmp_path.iterdir())


def test_a_missing_png_is_a_data_error_naming_it_and_leaves_the_old_file(inputs, tmp_path):
    _, table, plots, _ = inputs
    out = tmp_path / "r.html"
    out.write_text("old")
    bad = dict(plots) | {("beta", "swing"): [("error", tmp_path / "nowhere.png")]}
    with pytest.raises(DataError, match="nowhere.png"):
        write_batch_report(out, table, plots=bad)
    with pytest.raises(DataError, match="no_chart.png"):
        write_batch_report(out, table, charts=[("c", tmp_path / "no_chart.png")])
    with pytest.raises(DataError, match="plots"):
        write_batch_report(out, table, plots={("beta", "no such log"): []})
    assert out.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["r.html"]


def test_options_are_keyword_only(inputs, tmp_path):
    _, table, plots, _ = inputs
    with pytest.raises(TypeError):
        write_batch_report(tmp_path / "r.html", table, plots)
    with pytest.raises(TypeError, match="setings"):
        write_batch_report(tmp_path / "r.html", table, setings=())
