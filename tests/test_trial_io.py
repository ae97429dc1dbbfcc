"""Round trips and bad-input errors of pendulum_rig.trial.

No golden files: every trial is built here, written to tmp_path and read back.
"""

from __future__ import annotations

import pickle

import ezc3d
import numpy as np
import pytest

from pendulum_rig.atomic import atomic_path, write_text_atomic
from pendulum_rig.errors import DataError
from pendulum_rig.trial import (
    Trial,
    read_c3d,
    read_csv,
    read_trial,
    write_c3d,
    write_csv,
    write_nexus_csv,
)

RATE = 100.0

# C3D stores coordinates as float32: 24-bit mantissa, so |x| < 2048 mm is held
# to 2**-13 mm ~ 1.2e-4 mm. 1e-3 mm leaves margin and is far below anything a
# camera system resolves (~0.1 mm).
C3D_ATOL_MM = 1e-3
# tidy CSV writes "%.4f" mm: half a unit in the last place, plus float slack.
CSV_ATOL_MM = 0.5e-4 + 1e-9


def make_trial(rng, *, n=200, first_frame=0, ratio=None, gaps=True, rate=RATE):
    """Two markers swinging around (0, 0, 1000) mm, with gaps, and an encoder."""
    t = (first_frame + np.arange(n)) / rate
    theta = 0.4 * np.sin(2 * np.pi * 0.7 * t)
    pend = np.column_stack([600 * np.sin(theta), 20 + 0 * t, 1000 - 600 * np.cos(theta)])
    slider = pend * 0.5 + rng.normal(0, 0.3, (n, 3))
    pend = pend + rng.normal(0, 0.3, (n, 3))
    if gaps:
        pend[10:14] = np.nan  # a 4-frame dropout
        pend[n - 1] = np.nan  # a gap at the end
        slider[50] = np.nan
    kw = {}
    if ratio is not None:
        ta = t[0] + np.arange(n * ratio) / (rate * ratio)
        enc = np.degrees(0.4 * np.sin(2 * np.pi * 0.7 * ta)) + rng.normal(0, 0.01, ta.size)
        enc[7] = np.nan  # analog dropouts survive too
        kw = dict(analog_time_s=ta, analogs={"ENCODER": enc}, analog_rate_hz=rate * ratio,
                  analog_units={"ENCODER": "deg"})
    return Trial(time_s=t, markers={"PEND": pend, "SLIDER": slider}, rate_hz=rate, **kw)


def assert_markers_close(a: Trial, b: Trial, atol):
    assert a.marker_names == b.marker_names
    for name in a.marker_names:
        x, y = a.marker(name), b.marker(name)
        np.testing.assert_array_equal(np.isnan(x), np.isnan(y), err_msg=f"gaps of {name}")
        np.testing.assert_allclose(x, y, rtol=0, atol=atol, equal_nan=True, err_msg=name)


def assert_error(excinfo, path, field):
    msg = str(excinfo.value)
    assert path.name in msg, msg
    assert field in msg, msg
    return msg


# ---------------------------------------------------------------------------
# round trips
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("ratio", [2, 10])
def test_c3d_round_trip_with_gaps_and_analogs(tmp_path, ratio):
    rng = np.random.default_rng(1)
    trial = make_trial(rng, first_frame=7, ratio=ratio)
    path = write_c3d(trial, tmp_path / "swing.c3d")
    back = read_trial(path)

    assert back.name == "swing" and back.source == str(path)
    assert back.rate_hz == RATE
    # the first frame goes to the header: absolute times survive
    np.testing.assert_allclose(back.time_s, trial.time_s, rtol=0, atol=1e-12)
    assert_markers_close(back, trial, C3D_ATOL_MM)

    assert back.analog_rate_hz == RATE * ratio
    assert back.analog_units == {"ENCODER": "deg"}
    np.testing.assert_allclose(back.analog_time_s, trial.analog_time_s, rtol=0, atol=1e-12)
    # analogs are float32 in the file, written with SCALE 1 / OFFSET 0
    np.testing.assert_allclose(back.analog("ENCODER"), trial.analog("ENCODER"), rtol=1e-6, atol=1e-6, equal_nan=True)
    assert np.isnan(back.analog("ENCODER")[7])


def test_c3d_without_analogs_and_rewrite(tmp_path):
    trial = make_trial(np.random.default_rng(2))
    back = read_trial(write_c3d(trial, tmp_path / "a.C3D"))  # suffix in any case
    assert back.analogs == {} and back.analog_rate_hz is None and back.analog_time_s.size == 0
    again = read_trial(write_c3d(back, tmp_path / "b.c3d"))
    assert_markers_close(again, back, 0.0)  # float32 -> float32 is exact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.C3D", "b.c3d"]  # no temporary files left


def _raw_c3d(path, *, units="mm", labels=("PEND:TIP", "PEND:MID"), points=None, residuals=None):
    """A C3D written with ezc3d directly, as another program would."""
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = np.array([RATE])
    c["parameters"]["POINT"]["LABELS"]["value"] = list(labels)
    c.add_parameter("POINT", "UNITS", [units])
    if points is None:
        points = np.ones((4, len(labels), 5))
        points[:3] = np.arange(3 * len(labels) * 5).reshape(3, len(labels), 5) + 1.0
    c["data"]["points"] = points
    if residuals is not None:
        c["data"]["meta_points"] = {"residuals": residuals}
    c.write(str(path))
    return path


def test_c3d_metres_zero_gaps_and_subject_prefix(tmp_path):
    pts = np.ones((4, 2, 5))
    pts[:3] = 0.5
    pts[:3, 0, 1] = 0.0  # all-zero coordinates with a zero residual: a gap
    res = np.zeros((1, 2, 5))
    res[0, 1, 3] = -1.0  # negative residual: a gap
    path = _raw_c3d(tmp_path / "m.c3d", units="m", points=pts, residuals=res)
    trial = read_c3d(path)
    assert trial.marker_names == ("TIP", "MID")  # "PEND:" removed as in Nexus exports
    np.testing.assert_allclose(trial.marker("TIP")[0], [500.0, 500.0, 500.0])  # m -> mm
    assert np.isnan(trial.marker("TIP")[1]).all()
    assert np.isnan(trial.marker("MID")[3]).all()
    assert trial.missing_summary()["TIP"]["frames_missing"] == 1
    only = read_trial(path, markers=["MID"])
    assert only.marker_names == ("MID",)


def test_csv_round_trip_with_gaps(tmp_path):
    trial = make_trial(np.random.default_rng(3), first_frame=3, ratio=1)
    path = write_csv(trial, tmp_path / "swing.csv")
    back = read_trial(path)
    np.testing.assert_array_equal(back.time_s, trial.time_s)  # times are written exactly
    assert back.rate_hz == RATE
    assert_markers_close(back, trial, CSV_ATOL_MM)
    np.testing.assert_array_equal(back.analog("ENCODER"), trial.analog("ENCODER"))
    np.testing.assert_array_equal(back.analog_time_s, back.time_s)
    assert back.missing_summary() == trial.missing_summary()


def test_csv_writes_fast_analogs_at_marker_times(tmp_path):
    trial = make_trial(np.random.default_rng(4), ratio=10)
    back = read_trial(write_csv(trial, tmp_path / "a.csv"))
    # the analog sample at each frame start is the value at that marker time
    np.testing.assert_array_equal(back.analog("ENCODER"), trial.analog("ENCODER")[::10])
    assert back.analog_rate_hz == RATE


def test_csv_in_metres(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("time_s,A_x,A_y,A_z,volts\n0.00,0.1,0.2,1.0,3.3\n0.01,,,,3.4\n0.02,0.1005,0.2,1.25,\n")
    trial = read_trial(path, length_unit="m")
    np.testing.assert_allclose(trial.marker("A")[0], [100.0, 200.0, 1000.0])
    np.testing.assert_allclose(trial.marker("A")[2], [100.5, 200.0, 1250.0])
    assert np.isnan(trial.marker("A")[1]).all()
    np.testing.assert_array_equal(trial.analog("volts"), [3.3, 3.4, np.nan])
    # writing in metres keeps the same resolution and reads back in mm
    trial2 = make_trial(np.random.default_rng(5))
    back = read_csv(write_csv(trial2, tmp_path / "m2.csv", length_unit="m"), length_unit="m")
    assert_markers_close(back, trial2, CSV_ATOL_MM)


NEXUS = (
    "Devices,,\r\n"
    "1000,,\r\n"
    ",,Encoder - ENCODER,\r\n"
    "Frame,Sub Frame,ENCODER,\r\n"
    ",,deg,\r\n"
    + "".join(f"{1 + j // 10},{j % 10},{0.5 * j:.1f},\r\n" for j in range(30))
    + ",,\r\n"
    "Trajectories,,,,,,,\r\n"
    "100\r\n"
    ",,Subject:PEND,,,Subject:SLIDER,,\r\n"
    "Frame,Sub Frame,X,Y,Z,X,Y,Z\r\n"
    ",,mm,mm,mm,mm,mm,mm\r\n"
    "1,0,10.5,20.25,1000,5,6,7\r\n"
    "2,0,,,,5.5,6.5,7.5\r\n"
    "3,0,12.5,22.25,1002,6,7,8,\r\n"
)


def test_nexus_export(tmp_path):
    path = tmp_path / "nexus.csv"
    path.write_bytes(NEXUS.encode())
    trial = read_trial(path)
    assert trial.marker_names == ("PEND", "SLIDER")
    assert trial.rate_hz == 100.0
    np.testing.assert_allclose(trial.time_s, [0.0, 0.01, 0.02])
    np.testing.assert_allclose(trial.marker("PEND")[0], [10.5, 20.25, 1000.0])
    assert np.isnan(trial.marker("PEND")[1]).all()  # the empty-cell gap
    np.testing.assert_allclose(trial.marker("PEND")[2], [12.5, 22.25, 1002.0])
    np.testing.assert_allclose(trial.marker("SLIDER"), [[5, 6, 7], [5.5, 6.5, 7.5], [6, 7, 8]])
    assert trial.analog_names == ("ENCODER",)
    assert trial.analog_units == {"ENCODER": "deg"}
    assert trial.analog_rate_hz == 1000.0
    # (Frame - 1) / 100 + Sub Frame / 1000
    np.testing.assert_allclose(trial.analog_time_s, np.arange(30) / 1000, atol=1e-12)
    np.testing.assert_allclose(trial.analog("ENCODER"), 0.5 * np.arange(30))
    assert trial.analogs_aligned() is False
    assert list(trial.to_frame().columns) == ["time_s", "PEND_x", "PEND_y", "PEND_z", "SLIDER_x", "SLIDER_y",
                                              "SLIDER_z"]


def test_nexus_round_trip(tmp_path):
    trial = make_trial(np.random.default_rng(6), ratio=10)
    back = read_trial(write_nexus_csv(trial, tmp_path / "n.csv"))
    assert_markers_close(back, trial, 0.5e-6 + 1e-9)  # "%.6f"
    np.testing.assert_array_equal(back.analog("ENCODER"), trial.analog("ENCODER"))
    np.testing.assert_allclose(back.analog_time_s, trial.analog_time_s, atol=1e-12)


def test_trial_helpers(tmp_path):
    trial = make_trial(np.random.default_rng(7), ratio=10)
    s = trial.missing_summary()["PEND"]
    assert s == {"frames_missing": 5, "n_gaps": 2, "longest_gap_frames": 4, "longest_gap_s": pytest.approx(0.04)}
    assert trial.duration_s == pytest.approx(1.99)
    win = trial.select(start_s=0.5, stop_s=0.99)
    assert win.n_frames == 50 and win.analog_time_s.size == 500  # whole frames of analog samples
    write_c3d(win, tmp_path / "win.c3d")  # the window still fits C3D
    assert trial.with_markers(["SLIDER"]).marker_names == ("SLIDER",)
    with pytest.raises(ValueError):
        trial.marker("PEND")[0, 0] = 1.0  # read-only
    with pytest.raises(AttributeError):
        trial.rate_hz = 50.0  # frozen
    again = pickle.loads(pickle.dumps(trial))  # crosses process boundaries
    assert_markers_close(again, trial, 0.0)


def test_atomic_helpers(tmp_path):
    target = tmp_path / "out.json"
    write_text_atomic(target, "{}")
    assert target.read_text() == "{}"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert target.read_text() == "{}"
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]
    with pytest.raises(DataError) as e:
        write_text_atomic(tmp_path / "nodir" / "x.json", "{}")
    assert "nodir" in str(e.value)


# ---------------------------------------------------------------------------
# bad input: every case a DataError naming the file and the field
# ---------------------------------------------------------------------------


def test_missing_marker_and_channel(tmp_path):
    path = write_csv(make_trial(np.random.default_rng(8), ratio=1), tmp_path / "t.csv")
    trial = read_trial(path)
    with pytest.raises(DataError) as e:
        trial.marker("TIP")
    msg = assert_error(e, path, "marker 'TIP'")
    assert "PEND" in msg and "SLIDER" in msg  # lists what is there
    with pytest.raises(DataError) as e:
        trial.analog("LOAD")
    assert_error(e, path, "analog 'LOAD'")
    with pytest.raises(DataError) as e:
        read_trial(path, markers=["TIP"])
    assert_error(e, path, "marker 'TIP'")


BAD_CSV = {
    "missing_column": ("time_s,A_x,A_y\n0,1,2\n0.01,1,2\n", "column 'A_z'", "only A_x, A_y"),
    "time_back": ("time_s,A_x,A_y,A_z\n0,1,2,3\n0.02,1,2,3\n0.01,1,2,3\n", "time_s", "going back at line 4"),
    "time_duplicated": ("time_s,A_x,A_y,A_z\n0,1,2,3\n0.01,1,2,3\n0.01,1,2,3\n", "time_s", "duplicated timestamp"),
    "empty": ("", "file", "empty"),
    "blank_lines_only": ("\n\n \n", "file", "empty"),
    "header_only": ("time_s,A_x,A_y,A_z\n", "time_s", "at least 2"),
    "ragged_last_row": ("time_s,A_x,A_y,A_z\n0,1,2,3\n0.01,1,2,3\n0.02,1,2\n", "line 4", "truncated"),
    "garbage_number": ("time_s,A_x,A_y,A_z\n0,1,2,3\n0.01,1,2.5.1,3\n", "column 'A_y'", "line 3"),
    "all_missing": ("time_s,A_x,A_y,A_z,B_x,B_y,B_z\n0,1,2,3,,,\n0.01,1,2,3,,,\n", "marker 'B'",
                    "all 2 frames missing"),
    "no_time_column": ("t,A_x,A_y,A_z\n0,1,2,3\n", "header", "'time_s'"),
    "empty_time": ("time_s,A_x,A_y,A_z\n0,1,2,3\n,1,2,3\n", "column 'time_s'", "empty cell on line 3"),
}


@pytest.mark.parametrize("case", list(BAD_CSV))
def test_bad_tidy_csv(tmp_path, case):
    text, field, detail = BAD_CSV[case]
    path = tmp_path / f"{case}.csv"
    path.write_text(text)
    with pytest.raises(DataError) as e:
        read_trial(path)
    msg = assert_error(e, path, field)
    assert detail in msg, msg


NEXUS_TRAJ = ("Trajectories\n100\n,,Subject:PEND,,\nFrame,Sub Frame,X,Y,Z\n,,{unit},{unit},{unit}\n"
              "1,0,1,2,3\n2,0,1,2,3\n")


@pytest.mark.parametrize(
    "case, text, field, detail",
    [
        ("unit", NEXUS_TRAJ.format(unit="in"), "units of marker 'PEND' (line 5)", "'in'"),
        ("no_header", "Trajectories\n100\n,,Subject:PEND,,\n,,mm,mm,mm\n1,0,1,2,3\n", "line 4", "Frame,Sub Frame"),
        ("no_rate", "Trajectories\n,,Subject:PEND,,\n", "line 2", "rate"),
        ("no_rows", NEXUS_TRAJ.format(unit="mm").split("1,0")[0], "line 6", "data rows"),
        ("ragged", NEXUS_TRAJ.format(unit="mm") + "3,0,1,2\n", "line 8", "truncated"),
        ("only_devices", "Devices\n1000\n,,Enc - E\nFrame,Sub Frame,E\n,,V\n1,0,1\n", "Trajectories", "only Devices"),
        ("two_names", "Trajectories\n100\n,,Subject:PEND,Subject:X,\nFrame,Sub Frame,X,Y,Z\n,,mm,mm,mm\n1,0,1,2,3\n",
         "line 3", "one marker name"),
    ],
)
def test_bad_nexus_csv(tmp_path, case, text, field, detail):
    path = tmp_path / f"nexus_{case}.csv"
    path.write_text(text)
    with pytest.raises(DataError) as e:
        read_trial(path)
    msg = assert_error(e, path, field)
    assert detail in msg, msg


def test_unknown_units(tmp_path):
    path = tmp_path / "ok.csv"
    path.write_text("time_s,A_x,A_y,A_z\n0,1,2,3\n0.01,1,2,3\n")
    with pytest.raises(DataError) as e:
        read_trial(path, length_unit="cm")
    assert_error(e, path, "length_unit")
    c3d = _raw_c3d(tmp_path / "inch.c3d", units="in")
    with pytest.raises(DataError) as e:
        read_trial(c3d)
    assert_error(e, c3d, "POINT:UNITS")
    mm = _raw_c3d(tmp_path / "mm.c3d", units="mm")
    with pytest.raises(DataError) as e:
        read_trial(mm, length_unit="m")  # contradicts the file
    assert_error(e, mm, "POINT:UNITS")


def test_bad_files(tmp_path):
    missing = tmp_path / "nope.csv"
    with pytest.raises(DataError) as e:
        read_trial(missing)
    assert_error(e, missing, "no such file")

    txt = tmp_path / "trial.txt"
    txt.write_text("time_s\n")
    with pytest.raises(DataError) as e:
        read_trial(txt)
    assert_error(e, txt, "file suffix")

    empty = tmp_path / "empty.c3d"
    empty.write_bytes(b"")
    with pytest.raises(DataError) as e:
        read_trial(empty)
    assert_error(e, empty, "empty")

    junk = tmp_path / "junk.c3d"
    junk.write_bytes(b"not a c3d file " * 100)
    with pytest.raises(DataError) as e:
        read_trial(junk)
    assert_error(e, junk, "file")


@pytest.mark.parametrize("keep", [0.3, 0.6, 0.95])
def test_truncated_c3d(tmp_path, keep):
    # ezc3d alone crashes, hangs or silently drops frames on these
    full = write_c3d(make_trial(np.random.default_rng(9), ratio=10), tmp_path / "full.c3d").read_bytes()
    cut = tmp_path / "cut.c3d"
    cut.write_bytes(full[: int(len(full) * keep)])
    with pytest.raises(DataError) as e:
        read_trial(cut)
    assert_error(e, cut, "truncated")


def test_trial_validation():
    t = np.arange(5) / RATE
    ok = {"A": np.ones((5, 3))}
    cases = [
        (dict(time_s=t[:1], markers={"A": np.ones((1, 3))}), "time_s", "at least 2 frames"),
        (dict(time_s=t, markers={"A": np.ones((4, 3))}), "marker 'A'", "shape (5, 3)"),
        (dict(time_s=t[[0, 1, 1, 3, 4]], markers=ok), "time_s", "frame 1 and frame 2 are both at 0.01 s"),
        (dict(time_s=t[[0, 2, 1, 3, 4]], markers=ok), "time_s", "going back at frame 2"),
        (dict(time_s=t, markers={"A": np.full((5, 3), np.nan)}), "marker 'A'", "all 5 frames missing"),
        (dict(time_s=t, markers=ok, analog_time_s=t, analogs={"E": np.ones(4)}), "analog 'E'", "shape (5,)"),
    ]
    for kw, field, detail in cases:
        with pytest.raises(DataError) as e:
            Trial(source="mem.csv", **kw)
        msg = str(e.value)
        assert msg.startswith("mem.csv: ") and field in msg and detail in msg, msg
    # a frame with one missing coordinate is missing as a whole
    a = np.ones((5, 3))
    a[2, 1] = np.nan
    assert np.isnan(Trial(t, {"A": a}).marker("A")[2]).all()


# ---------------------------------------------------------------------------
# failed writes leave nothing behind
# ---------------------------------------------------------------------------


def test_failed_write_leaves_no_file(tmp_path):
    rng = np.random.default_rng(10)
    base = make_trial(rng)
    t = base.time_s
    ta = t[0] + np.arange(int(t.size * 1.5)) / 150.0
    odd = Trial(t, base.markers, ta, {"E": np.zeros(ta.size)}, rate_hz=RATE, analog_rate_hz=150.0)
    target = tmp_path / "odd.c3d"
    with pytest.raises(DataError) as e:
        write_c3d(odd, target)
    assert_error(e, target, "analog_rate_hz")
    assert list(tmp_path.iterdir()) == []

    # a target that is already there is left as it was
    target.write_bytes(b"previous result")
    with pytest.raises(DataError):
        write_c3d(odd, target)
    assert target.read_bytes() == b"previous result"
    assert [p.name for p in tmp_path.iterdir()] == ["odd.c3d"]

    shifted = Trial(t + 0.003, base.markers)  # between frames: C3D cannot hold it
    with pytest.raises(DataError) as e:
        write_c3d(shifted, target)
    assert_error(e, target, "time_s")
    assert target.read_bytes() == b"previous result"

    csv_target = tmp_path / "clash.csv"
    clash = Trial(t, base.markers, t, {"PEND_x": np.zeros(t.size)})  # would read back as a marker column
    with pytest.raises(DataError) as e:
        write_csv(clash, csv_target)
    assert_error(e, csv_target, "analog 'PEND_x'")
    assert not csv_target.exists()
