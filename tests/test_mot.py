"""OpenSim motion files (.mot, .sto) without OpenSim: write_mot and read_mot round trips, the header
rules OpenSim needs, version-1 files, and bad input as one DataError line. (tests/test_opensim.py
reads the same files with OpenSim itself.)"""

import numpy as np
import pandas as pd
import pytest

from pendulum_rig import DataError, read_mot, write_mot

# Storage.print's layout (version 1): the name, counts, cells padded with spaces around tabs, "nan"
STORAGE_PRINTED = (
    "walk\nversion=1\nnRows=3\nnColumns=3\ninDegrees=yes\nendheader\n"
    "time\tknee\thip\n"
    "      0.00000000\t      1.50000000\t             nan\n"
    "      0.01000000\t     -2.25000000\t      3.00000000\n"
    "      0.02000000\t             nan\t      4.00000000\n"
)


def _table(rng, n_rows=50, n_cols=4):
    time_s = np.round(np.arange(n_rows) * 0.01, 2)
    data = rng.normal(scale=10.0, size=(n_rows, n_cols))
    data[rng.random(data.shape) < 0.1] = np.nan
    return pd.DataFrame(data, columns=[f"c{j}" for j in range(n_cols)], index=pd.Index(time_s, name="time_s"))


def test_write_mot_reads_back_with_its_header(tmp_path):
    rng = np.random.default_rng(3)
    table = _table(rng)
    p = write_mot(table, tmp_path / "run.mot", in_degrees=True, metadata={"status_0": "ok"},
                  notes=["Columns c0 and c1 in degrees"])
    back = read_mot(p)
    assert list(back.columns) == list(table.columns) and back.index.name == "time_s"
    # %.9g written: relative 5e-9 (half a unit in the 9th significant digit); NaN where NaN was written
    np.testing.assert_allclose(back.to_numpy(), table.to_numpy(), rtol=5e-9, atol=0)
    np.testing.assert_array_equal(back.index, table.index)       # 0.01 steps: exact at 9 digits
    assert back.attrs["inDegrees"] == "yes" and back.attrs["version"] == "3" and back.attrs["status_0"] == "ok"
    assert back.attrs["nRows"] == "50" and back.attrs["nColumns"] == "5"
    assert back.attrs["header"] == "run\nColumns c0 and c1 in degrees"
    lines = p.read_text().splitlines()
    head = lines[:lines.index("endheader")]
    # OpenSim's key=value lines; the free text without '='; the version that makes Storage read NaN
    assert head[:6] == ["run", "version=3", "nRows=50", "nColumns=5", "inDegrees=yes", "DataType=double"]
    assert lines[lines.index("endheader") + 1] == "time\tc0\tc1\tc2\tc3"


def test_a_seeded_random_table_reads_back(tmp_path):
    rng = np.random.default_rng(20)
    for case in range(5):
        table = _table(rng, n_rows=int(rng.integers(2, 300)), n_cols=int(rng.integers(1, 12)))
        back = read_mot(write_mot(table, tmp_path / f"r{case}.sto", in_degrees=False))
        # %.9g written: relative 5e-9
        np.testing.assert_allclose(back.to_numpy(), table.to_numpy(), rtol=5e-9, atol=0)
        assert back.shape == table.shape and back.attrs["inDegrees"] == "no"


@pytest.mark.parametrize("name, first", [("walk", "walk"), ("2024-01-05", "name 2024-01-05"),
                                         ("a=b", "a_b"), ("range", "name range"), ("endheader", "name endheader")])
def test_the_name_line_is_never_a_key_a_data_row_or_the_end(tmp_path, name, first):
    table = pd.DataFrame({"x": [1.0, 2.0]}, index=pd.Index([0.0, 0.1], name="time_s"))
    p = write_mot(table, tmp_path / "n.mot", in_degrees=False, name=name)
    assert p.read_text().splitlines()[0] == first
    assert read_mot(p).attrs["header"] == first


def test_storage_print_version_1_reads(tmp_path):
    p = tmp_path / "walk.mot"
    p.write_text(STORAGE_PRINTED)
    df = read_mot(p)
    assert list(df.columns) == ["knee", "hip"] and df.attrs["version"] == "1" and df.attrs["inDegrees"] == "yes"
    np.testing.assert_array_equal(df.index, [0.0, 0.01, 0.02])
    np.testing.assert_array_equal(df["knee"], [1.5, -2.25, np.nan])   # exact decimals, NaN kept
    np.testing.assert_array_equal(df["hip"], [np.nan, 3.0, 4.0])


def test_an_estimate_mot_of_the_old_layout_reads(tmp_path):
    # what write_estimate wrote before version 3: version=1, legend lines with '=' and ':'
    p = tmp_path / "e.mot"
    p.write_text("e\nversion=1\nnRows=2\nnColumns=4\ninDegrees=yes\n"
                 "units: time s, theta deg (inDegrees applies to the angles only)\nstatus: 0 = ok; 1 = failed: x\n"
                 "endheader\ntime\ttheta\tstatus\tnis\n0\t-22.5\t0\tnan\n0.01\t-22.25\t1\t0.5\n")
    df = read_mot(p)
    assert list(df.columns) == ["theta", "status", "nis"] and df.attrs["inDegrees"] == "yes"
    np.testing.assert_array_equal(df.to_numpy(), [[-22.5, 0, np.nan], [-22.25, 1, 0.5]])


def test_an_old_simm_file_with_spaces_and_counts_without_equals(tmp_path):
    p = tmp_path / "old.mot"
    p.write_text("old\ndatacolumns 3\ndatarows 2\nendheader\ntime knee hip\n0.0 1 2\n0.5 3 -nan\n")
    df = read_mot(p)
    assert df.shape == (2, 2) and df.attrs["datarows"] == "2"
    np.testing.assert_array_equal(df.to_numpy(), [[1.0, 2.0], [3.0, np.nan]])


def test_empty_cells_and_nan_spellings_are_nan(tmp_path):
    p = tmp_path / "e.sto"
    p.write_text("version=3\nendheader\ntime\ta\tb\tc\n0\t\tNaN\t1\n1\t-nan\tnan(ind)\t2\t\n")
    df = read_mot(p)
    assert np.isnan(df[["a", "b"]].to_numpy()).all() and list(df["c"]) == [1.0, 2.0]


BASE = "t\nversion=3\nnRows=3\nnColumns=3\ninDegrees=no\nendheader\ntime\ta\tb\n0\t1\t2\n0.1\t3\t4\n0.2\t5\t6\n"


@pytest.mark.parametrize("edit, field", [
    (lambda s: s.replace("endheader\n", ""), "endheader"),
    (lambda s: s.replace("0.1\t3\t4", "0.1\t3"), "line 9"),
    (lambda s: s.replace("0.1\t3\t4", "0.1\t3\t4\t5"), "line 9"),
    (lambda s: s.replace("\t4\n", "\t4x\n"), "column 'b'"),
    (lambda s: s.replace("nRows=3", "nRows=6001"), "nRows"),
    (lambda s: s.replace("nRows=3", "nRows=three"), "nRows"),
    (lambda s: s.replace("nColumns=3", "nColumns=4"), "nColumns"),
    (lambda s: s.replace("0.2\t5", "0.05\t5"), "column 'time'"),
    (lambda s: s.replace("0.1\t3", "\t3"), "column 'time'"),
    (lambda s: s.replace("time\ta", "frame\ta"), "line 7"),
    (lambda s: s.replace("time\ta\tb", "time\ta\ta"), "column 'a'"),
    (lambda s: s.replace("0.1\t3\t4\n", "0.1\t3\t4\n\n"), "line 10"),
    (lambda s: s.split("time")[0], "line 7"),
])
def test_bad_mot_is_one_data_error_naming_the_field(tmp_path, edit, field):
    p = tmp_path / "bad.mot"
    p.write_text(edit(BASE))
    with pytest.raises(DataError) as info:
        read_mot(p)
    message = str(info.value)
    assert message.startswith(f"{p}: {field}") and "\n" not in message, message


@pytest.mark.parametrize("name, text", [("none.mot", None), (".", None), ("empty.mot", ""), ("blank.mot", "\n\n")])
def test_a_missing_or_empty_file_is_a_data_error(tmp_path, name, text):
    p = tmp_path / name
    if text is not None:
        p.write_text(text)
    with pytest.raises(DataError) as info:
        read_mot(p)
    assert str(info.value).startswith(f"{p}: file: expected "), str(info.value)


def test_the_base_file_reads(tmp_path):
    p = tmp_path / "ok.mot"
    p.write_text(BASE)
    np.testing.assert_array_equal(read_mot(p).to_numpy(), [[1, 2], [3, 4], [5, 6]])


@pytest.mark.parametrize("kwargs, field", [
    ({"metadata": {"a b": "x"}}, "metadata 'a b'"),
    ({"metadata": {"version": "9"}}, "metadata 'version'"),
    ({"metadata": {"units": "m"}}, "metadata 'units'"),
    ({"metadata": {"k": "x=y"}}, "metadata 'k'"),
    ({"notes": ["theta = 1"]}, "notes"),
    ({"notes": ["3 columns"]}, "notes"),
    ({"notes": ["units in m"]}, "notes"),
])
def test_write_mot_refuses_header_text_opensim_would_misread(tmp_path, kwargs, field):
    table = pd.DataFrame({"x": [1.0, 2.0]}, index=pd.Index([0.0, 0.1], name="time_s"))
    with pytest.raises(DataError, match=f": {field}: "):
        write_mot(table, tmp_path / "x.mot", in_degrees=False, **kwargs)
    assert not (tmp_path / "x.mot").exists()


@pytest.mark.parametrize("table, field", [
    (pd.DataFrame({"x": [1.0, np.inf]}, index=[0.0, 0.1]), "column 'x'"),
    (pd.DataFrame({"x": ["a", "b"]}, index=[0.0, 0.1]), "column 'x'"),
    (pd.DataFrame({"a b": [1.0, 2.0]}, index=[0.0, 0.1]), "column 'a b'"),
    (pd.DataFrame({"time": [1.0, 2.0]}, index=[0.0, 0.1]), "column 'time'"),
    (pd.DataFrame({"x": [1.0, 2.0]}, index=[1000.0, 1000.0]), "time"),   # (times are written exactly)
    (pd.DataFrame({"x": [1.0, 2.0]}, index=[0.0, np.nan]), "time"),
])
def test_write_mot_refuses_a_table_opensim_would_misread(tmp_path, table, field):
    with pytest.raises(DataError, match=f": {field}: "):
        write_mot(table, tmp_path / "x.mot", in_degrees=False)
