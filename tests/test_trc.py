"""OpenSim marker files (.trc): read, write, simulate, inspect and estimate, and their bad input."""

import numpy as np
import pytest

from mhe import estimate
from mhe.cli import main
from pendulum_rig import DataError, SynthOptions, TrialSpec, paper_preset, read_rig, read_trial, simulate_rig
from pendulum_rig.trc import write_trc

# the form OpenSim writes (tabs; Frame# and Time; a name above each X column; a blank line; mm)
HAND = (
    "PathFileType\t4\t(X/Y/Z)\thand.trc\n"
    "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames\n"
    "100.00\t100.00\t4\t2\tmm\t100.00\t1\t4\n"
    "Frame#\tTime\tPEND\t\t\tSLIDER\t\t\n"
    "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n"
    "\n"
    "1\t0.000\t1.0\t2.0\t3.0\t4.0\t5.0\t6.0\n"
    "2\t0.010\t1.1\t2.1\t3.1\t\t\t\n"
    "3\t0.020\t1.2\t2.2\t3.2\t4.2\t5.2\t6.2\n"
    "4\t0.030\t1.3\t2.3\t3.3\n"
)


def test_a_hand_written_trc_in_opensims_form(tmp_path):
    p = tmp_path / "hand.trc"
    p.write_text(HAND)
    tr = read_trial(p)
    assert tr.marker_names == ("PEND", "SLIDER") and tr.rate_hz == 100.0 and tr.n_frames == 4
    np.testing.assert_array_equal(tr.marker("PEND")[:, 0], [1.0, 1.1, 1.2, 1.3])
    # empty cells and a row that ends early: missing samples
    assert np.isnan(tr.marker("SLIDER")[[1, 3]]).all() and tr.marker("SLIDER")[2, 2] == 6.2
    # metres: converted to mm
    (tmp_path / "m.trc").write_text(HAND.replace("\tmm\t", "\tm\t"))
    assert read_trial(tmp_path / "m.trc").marker("PEND")[0, 0] == pytest.approx(1000.0)


def test_a_gap_is_written_nan_in_a_row_as_wide_as_the_header(tmp_path):
    # OpenSim counts the cells of each row and loses trailing empty ones: a gap in the last marker
    # written as empty cells made it refuse the file ("Expected = 8. Received = 7")
    (tmp_path / "hand.trc").write_text(HAND)
    tr = read_trial(tmp_path / "hand.trc")
    lines = write_trc(tr, tmp_path / "out.trc").read_text().splitlines()
    rows = [ln.split("\t") for ln in lines[6:]]
    assert [len(r) for r in rows] == [8] * 4
    assert rows[1][5:] == ["NaN"] * 3 and rows[3][5:] == ["NaN"] * 3
    back = read_trial(tmp_path / "out.trc")
    for name in tr.marker_names:
        np.testing.assert_array_equal(back.marker(name), tr.marker(name))   # 1 decimal, written with 4: exact


@pytest.mark.parametrize("spelling", ["nan", "NaN", "-nan", "nan(ind)", "-nan(ind)"])
def test_nan_as_programs_write_it_is_a_gap(tmp_path, spelling):
    # C++ streams (OpenSim's writers) write a NaN with its sign bit set as -nan, MSVC as -nan(ind)
    text = HAND.replace("2\t0.010\t1.1\t2.1\t3.1\t\t\t", f"2\t0.010\t1.1\t2.1\t3.1\t{spelling}\t{spelling}\t{spelling}")
    assert text.count(spelling) == 3
    (tmp_path / "n.trc").write_text(text)
    tr = read_trial(tmp_path / "n.trc")
    assert np.isnan(tr.marker("SLIDER")[1]).all() and tr.marker("PEND")[1, 0] == 1.1


def test_the_project_trc_reads_back_and_estimates_like_the_c3d(tmp_path, sample_calibration):
    c3d = read_trial("data/sample/coupled_holdout.c3d").select(stop_s=4.0)
    back = read_trial(write_trc(c3d, tmp_path / "log.trc"))
    assert back.marker_names == c3d.marker_names and back.analog_names == ()
    # written with 4 decimals in mm: the same markers to 5e-5 mm
    for name in c3d.marker_names:
        np.testing.assert_allclose(back.marker(name), c3d.marker(name), atol=5.1e-5, equal_nan=True)
    a = estimate(c3d, sample_calibration, method="ekf")
    b = estimate(back, sample_calibration, method="ekf")
    # the same log: the same theta to 1e-6 rad (the rounding of the written markers)
    np.testing.assert_allclose(b["theta_rad"], a["theta_rad"], atol=1e-6)


def test_simulate_writes_trc_and_the_commands_read_it(tmp_path, capsys, sample_calibration_json):
    trials = (TrialSpec("locked_decay", "locked", 2.0, theta0_rad=0.3),
              TrialSpec("coupled_holdout", "coupled", 2.0, theta0_rad=0.3, in_manifest=False))
    rig = simulate_rig(paper_preset(), tmp_path / "rig", options=SynthOptions(trials=trials, formats=("c3d", "trc")))
    assert (tmp_path / "rig" / "rig_trc.toml").is_file() and (tmp_path / "rig" / "coupled_holdout.trc").is_file()
    r = read_rig(tmp_path / "rig" / "rig_trc.toml")      # no encoder channel in a TRC manifest
    assert r.encoder_channel is None and r.trials[0].file.suffix == ".trc"
    assert main(["inspect", str(tmp_path / "rig" / "coupled_holdout.trc")]) == 0
    assert "coupled_holdout" in capsys.readouterr().out
    out = tmp_path / "e.csv"
    assert main(["estimate", str(tmp_path / "rig" / "coupled_holdout.trc"), "--calibration",
                 str(sample_calibration_json), "--out", str(out), "--method", "ekf", "--quiet"]) == 0
    assert out.is_file()
    del rig


@pytest.mark.parametrize("edit, words", [
    (lambda s: s.replace("PathFileType", "PathType"), "line 1"),
    (lambda s: s.replace("\t4\t2\tmm", "\t4\t3\tmm"), "NumMarkers"),
    (lambda s: s.replace("\t4\t2\tmm", "\t9\t2\tmm"), "NumFrames"),
    (lambda s: s.replace("\tmm\t", "\tinch\t"), "Units"),
    (lambda s: s.replace("0.020", "0.005"), "Time"),
    (lambda s: s.replace("2.2", "2.2x"), "column 'PEND Y'"),
    (lambda s: s.replace("100.00\t100.00", "abc\t100.00"), "DataRate"),
    (lambda s: s.replace("Frame#", "Frame"), "line 4"),
    (lambda s: s.replace("1\t0.000\t1.0", "1\t0.000\t1.0\t9\t9\t9\t9\t9\t9"), "cells"),
    (lambda s: s.split("Frame#")[0], "header"),
])
def test_bad_trc_is_one_line_naming_the_field(tmp_path, capsys, edit, words):
    p = tmp_path / "bad.trc"
    p.write_text(edit(HAND))
    with pytest.raises(DataError) as info:
        read_trial(p)
    assert str(info.value).startswith(f"{p}: ") and words in str(info.value), str(info.value)
    assert main(["inspect", str(p)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0]
