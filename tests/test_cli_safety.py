"""The command line's input and output safety, signals, numbers and small things (issue 8, items 4, 6, 7).

The bad-input corpus is built at test time from the sample rig (``data/sample``): copies, edited
manifests and calibrations, a 3 s crop of the held-out trial. Every case runs the real command
(``mhe.cli.main``, in-process: a traceback would fail the test) and must exit 2 with exactly one
line on stderr that names the file and the field, and leave no file behind: the case's folder and
the corpus hold exactly what they held before. Most cases fail before any identification or
estimation work starts, which is the point: the whole corpus runs in seconds.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import re
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mhe.cli import main
from pendulum_rig import DataError, read_trial, write_c3d, write_csv
from pendulum_rig.paths import check_output_dir, check_output_file, remove_on_error
from pendulum_rig.progress import Progress, format_duration

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data" / "sample"
TRIALS = (("locked_decay.c3d", "locked"), ("slider_decay.c3d", "slider"), ("coupled_decay.c3d", "coupled"))


# --- the corpus ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def corpus(tmp_path_factory, sample_calibration_json):
    """Good inputs the bad cases start from: the sample rig's files, a 3 s trial, the calibration."""
    d = tmp_path_factory.mktemp("corpus")
    for name in [t for t, _ in TRIALS] + ["rig.toml", "truth.json"]:
        shutil.copy(SAMPLE / name, d / name)
    short = read_trial(SAMPLE / "coupled_holdout.c3d").select(stop_s=3.0)
    write_c3d(short, d / "short.c3d")
    write_csv(short, d / "short.csv")
    write_csv(short.select(["PEND"]), d / "no_slider.csv")   # a trial without the slider marker
    shutil.copy(sample_calibration_json, d / "calibration.json")
    return d


def manifest(corpus: Path, known: str = "g = 9.81", trials=TRIALS) -> str:
    """The sample manifest's text with a different [known] table, its trials by absolute path."""
    text = ('name = "bench"\n[markers]\npendulum = "PEND"\nslider = "SLIDER"\n'
            f'[reference]\nchannel = "ENCODER"\nunit = "rad"\n[known]\n{known}\n')
    for file, kind in trials:
        text += f'[[trial]]\nfile = "{corpus / file}"\nkind = "{kind}"\n'
    return text


def calibration(corpus: Path, edit) -> dict:
    """The corpus calibration as a dict, changed by ``edit(d)`` (which may also return a new document)."""
    d = json.loads((corpus / "calibration.json").read_text())
    out = edit(d)
    return d if out is None else out


def readonly_dir(base: Path) -> Path | None:
    """A directory nobody can write to: a chmod 555 folder, else /sys (root writes to any chmod 555 folder)."""
    ro = base / "readonly"
    ro.mkdir(exist_ok=True)
    ro.chmod(0o555)
    for d in (ro, Path("/sys")):
        if d.is_dir() and _unwritable(d):
            return d
    return None


def _unwritable(d: Path) -> bool:
    probe = d / ".pendulum-mhe-test-probe"
    try:
        probe.touch()
    except OSError:
        return True
    probe.unlink()
    return False


def snapshot(*folders: Path) -> dict:
    """Every file and folder under `folders` with its size and modification time."""
    out = {}
    for f in folders:
        for p in [f, *f.rglob("*")]:
            st = p.stat()
            out[p] = (p.is_dir(), st.st_size if p.is_file() else 0, st.st_mtime_ns if p.is_file() else 0)
    return out


def run(argv, capsys) -> tuple[int, str, str]:
    """``pendulum-mhe ARGV`` in-process: (exit status, stdout, stderr)."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse's exits (its one-line error, --help, --version)
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


# Each case: (id, build(T, C, RO) -> argv, words the stderr line must contain). T is the case's
# own folder (bad inputs are written there), C the corpus, RO a read-only directory. A word
# "{T}" or "{C}" is replaced by the folder. Every case expects exit 2.
def _w(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _json(path: Path, doc) -> Path:
    path.write_text(json.dumps(doc, indent=1))
    return path


def _dir(path: Path) -> Path:
    path.mkdir()
    return path


def _file(path: Path) -> Path:
    path.write_text("not a folder\n")
    return path


def _cal(T, C, edit, name="cal.json"):
    return _json(T / name, calibration(C, edit))


def _moved(C, path, f, time_factor=1.0):
    """The corpus's 3 s trial with its markers changed by ``f`` (and its times scaled), written to ``path``."""
    import dataclasses

    tr = read_trial(C / "short.c3d")
    tr = dataclasses.replace(tr, markers={k: f(v) for k, v in tr.markers.items()}, time_s=tr.time_s * time_factor,
                             analog_time_s=tr.analog_time_s * time_factor)
    return (write_csv if path.suffix == ".csv" else write_c3d)(tr, path)


def _plane_u(C):
    return json.loads((C / "calibration.json").read_text())["geometry"]["plane_u"]


def _est_trial(T, C, trial, *extra):
    return ["estimate", trial, "--calibration", C / "calibration.json", "--out", T / "e.csv", *extra]


def _est(T, C, cal, *extra):
    return ["estimate", C / "short.c3d", "--calibration", cal, "--out", T / "e.csv", *extra]


def _set(path: str, value):
    """An edit setting ``d[a][b]... = value`` for ``path = "a.b"``."""
    keys = path.split(".")

    def edit(d):
        node = d
        for k in keys[:-1]:
            node = node[int(k)] if isinstance(node, list) else node[k]
        last = keys[-1]
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    return edit


CASES = [
    # --- inspect -----------------------------------------------------------------------------
    ("inspect-directory", lambda T, C, RO: ["inspect", _dir(T / "adir")], ["adir", "file", "a directory"]),
    ("inspect-manifest-directory", lambda T, C, RO: ["inspect", _dir(T / "rig.toml")], ["rig.toml", "a directory"]),
    ("inspect-known-string", lambda T, C, RO: ["inspect", _w(T / "rig.toml", manifest(C, 'alpha = "0.073"'))],
     ["rig.toml", "known.alpha", "a number"]),
    ("inspect-known-1e300", lambda T, C, RO: ["inspect", _w(T / "rig.toml", manifest(C, "omega_s = 1e300"))],
     ["rig.toml", "known.omega_s"]),
    ("inspect-known-mu", lambda T, C, RO: ["inspect", _w(T / "rig.toml", manifest(C, "mu = 1.5"))],
     ["rig.toml", "known.mu", "[0, 1)"]),
    ("inspect-known-L-in-mm", lambda T, C, RO: ["inspect", _w(T / "rig.toml", manifest(C, "L = 316.3"))],
     ["rig.toml", "known.L"]),
    ("inspect-known-nan", lambda T, C, RO: ["inspect", _w(T / "rig.toml", manifest(C, "g = nan"))],
     ["rig.toml", "known.g", "finite"]),
    ("inspect-known-prior-string", lambda T, C, RO: ["inspect", _w(T / "rig.toml", manifest(
        C, 'delta1 = { value = "0.004", std = 0.001 }'))], ["rig.toml", "known.delta1.value"]),
    ("inspect-no-path", lambda T, C, RO: ["inspect"], ["inspect", "required", "--help"]),
    ("inspect-length-unit", lambda T, C, RO: ["inspect", C / "short.csv", "--length-unit", "km"],
     ["inspect", "--length-unit", "km"]),
    # --- simulate ----------------------------------------------------------------------------
    ("simulate-out-is-file", lambda T, C, RO: ["simulate", "--out", _file(T / "afile")], ["afile", "--out", "file"]),
    ("simulate-out-under-file", lambda T, C, RO: ["simulate", "--out", _file(T / "afile") / "rig"],
     ["afile", "--out"]),
    ("simulate-out-readonly", lambda T, C, RO: ["simulate", "--out", RO / "rig"], ["rig", "--out", "not writable"]),
    ("simulate-truth-is-file", lambda T, C, RO: ["simulate", "--out", _file(_dir(T / "rig") / "truth").parent],
     ["rig", "--out", "truth"]),
    ("simulate-params-string", lambda T, C, RO: ["simulate", "--params", _json(T / "p.json", {
        **json.loads((C / "truth.json").read_text())["physical"], "M": "1.2"}), "--out", T / "rig"],
     ["p.json", "M", "a real number"]),
    ("simulate-params-1e300", lambda T, C, RO: ["simulate", "--params", _json(T / "p.json", {
        **json.loads((C / "truth.json").read_text())["nondimensional"], "omega_s": 1e300, "m": 0.1, "Rc": 0.25}),
        "--out", T / "rig"], ["p.json", "omega_s"]),
    ("simulate-params-is-output", lambda T, C, RO: ["simulate", "--params",
                                                     shutil.copy(C / "truth.json", _dir(T / "rig") / "truth.json"),
                                                     "--out", T / "rig"], ["rig", "--out", "truth.json", "input"]),
    ("simulate-params-directory", lambda T, C, RO: ["simulate", "--params", _dir(T / "p.json"), "--out", T / "rig"],
     ["p.json", "--params", "a directory"]),
    ("simulate-formats", lambda T, C, RO: ["simulate", "--out", T / "rig", "--formats", "c3d,xyz"], ["formats", "xyz"]),
    ("simulate-rate-nan", lambda T, C, RO: ["simulate", "--out", T / "rig", "--rate-hz", "nan"], ["rate_hz", "nan"]),
    ("simulate-no-out", lambda T, C, RO: ["simulate"], ["simulate", "--out", "required"]),
    # --- identify ----------------------------------------------------------------------------
    ("identify-out-no-directory", lambda T, C, RO: ["identify", C / "rig.toml", "--out", T / "nodir" / "cal.json"],
     ["nodir", "--out", "existing directory"]),
    ("identify-out-is-manifest",
     lambda T, C, RO: ["identify", _w(T / "rig.json", manifest(C)), "--out", T / "rig.json"],
     ["rig.json", "--out", "input"]),
    ("identify-out-toml", lambda T, C, RO: ["identify", C / "rig.toml", "--out", C / "rig.toml"],
     ["rig.toml", "--out", ".json"]),
    ("identify-out-is-trial", lambda T, C, RO: ["identify", C / "rig.toml", "--out", C / "locked_decay.c3d"],
     ["locked_decay.c3d", "--out"]),
    ("identify-out-directory", lambda T, C, RO: ["identify", C / "rig.toml", "--out", _dir(T / "cal.json")],
     ["cal.json", "--out", "directory"]),
    ("identify-out-readonly", lambda T, C, RO: ["identify", C / "rig.toml", "--out", RO / "cal.json"],
     ["cal.json", "--out", "not writable"]),
    ("identify-plots-is-file", lambda T, C, RO: ["identify", C / "rig.toml", "--out", T / "cal.json",
                                                  "--plots", _file(T / "plots")], ["plots", "--plots", "file"]),
    ("identify-plots-readonly", lambda T, C, RO: ["identify", C / "rig.toml", "--out", T / "cal.json",
                                                   "--plots", RO / "plots"], ["plots", "--plots", "not writable"]),
    ("identify-manifest-directory", lambda T, C, RO: ["identify", _dir(T / "rig.toml"), "--out", T / "cal.json"],
     ["rig.toml", "a directory"]),
    ("identify-manifest-missing", lambda T, C, RO: ["identify", T / "none.toml", "--out", T / "cal.json"],
     ["none.toml", "no such file"]),
    ("identify-known-1e300", lambda T, C, RO: ["identify", _w(T / "rig.toml", manifest(C, "omega_s = 1e300")),
                                                "--out", T / "cal.json"], ["rig.toml", "known.omega_s"]),
    ("identify-known-string", lambda T, C, RO: ["identify", _w(T / "rig.toml", manifest(C, 'mu = "0.05"')),
                                                 "--out", T / "cal.json"], ["rig.toml", "known.mu"]),
    # found only after the backbone plots: they are taken away again (nothing left behind)
    ("identify-known-unmappable", lambda T, C, RO: ["identify", _w(T / "rig.toml", manifest(C, "k1 = 100.0")),
                                                     "--out", T / "cal.json", "--plots", T / "plots", "--quiet"],
     ["rig.toml", "known.k1"]),
    ("identify-substeps", lambda T, C, RO: ["identify", C / "rig.toml", "--out", T / "cal.json", "--substeps", "0"],
     ["substeps"]),
    ("identify-method", lambda T, C, RO: ["identify", C / "rig.toml", "--out", T / "cal.json", "--method", "magic"],
     ["identify", "--method", "magic", "--help"]),
    ("identify-no-out", lambda T, C, RO: ["identify", C / "rig.toml"], ["identify", "--out", "required"]),
    # --- estimate ----------------------------------------------------------------------------
    ("estimate-out-is-trial", lambda T, C, RO: ["estimate", shutil.copy(C / "short.csv", T / "short.csv"),
                                                 "--calibration", C / "calibration.json", "--out", T / "short.csv"],
     ["short.csv", "--out", "input"]),
    ("estimate-out-is-trial-by-another-path", lambda T, C, RO: [
        "estimate", shutil.copy(C / "short.csv", T / "short.csv"), "--calibration", C / "calibration.json",
        "--out", _dir(T / "sub") / ".." / "short.csv"], ["short.csv", "--out", "input"]),
    ("estimate-out-is-rig-trial", lambda T, C, RO: [
        "estimate", C / "short.c3d", "--calibration", C / "calibration.json",
        "--rig", _w(T / "rig.toml", manifest(C, trials=TRIALS[:2] + (("short.csv", "coupled"),))),
        "--out", C / "short.csv"], ["short.csv", "--out", "input"]),
    ("estimate-out-suffix", lambda T, C, RO: _est(T, C, C / "calibration.json")[:-1] + [T / "e.txt"],
     ["e.txt", "--out", ".csv or .mot"]),
    ("estimate-out-no-directory", lambda T, C, RO: _est(T, C, C / "calibration.json")[:-1] + [T / "no" / "e.csv"],
     ["e.csv", "--out", "no directory"]),
    ("estimate-out-directory", lambda T, C, RO: _est(T, C, C / "calibration.json")[:-1] + [_dir(T / "e.csv")],
     ["e.csv", "--out", "directory"]),
    ("estimate-out-readonly", lambda T, C, RO: _est(T, C, C / "calibration.json")[:-1] + [RO / "e.csv"],
     ["e.csv", "--out", "not writable"]),
    ("estimate-report-is-file", lambda T, C, RO: _est(T, C, C / "calibration.json", "--report", _file(T / "rep")),
     ["rep", "--report", "file"]),
    ("estimate-report-under-file", lambda T, C, RO: _est(T, C, C / "calibration.json", "--report",
                                                         _file(T / "rep") / "sub"), ["rep", "--report"]),
    ("estimate-report-readonly", lambda T, C, RO: _est(T, C, C / "calibration.json", "--report", RO / "rep"),
     ["rep", "--report", "not writable"]),
    ("estimate-calibration-directory", lambda T, C, RO: _est(T, C, _dir(T / "cal.json")),
     ["cal.json", "--calibration", "a directory"]),
    ("estimate-calibration-missing", lambda T, C, RO: _est(T, C, T / "none.json"), ["none.json", "no such file"]),
    ("estimate-calibration-string", lambda T, C, RO: _est(T, C, _cal(T, C, _set("parameters.alpha", "0.0737"))),
     ["cal.json", "parameters.alpha", "a number"]),
    ("estimate-calibration-1e300", lambda T, C, RO: _est(T, C, _cal(T, C, _set("parameters.omega_s", 1e300))),
     ["cal.json", "parameters.omega_s"]),
    ("estimate-calibration-mu", lambda T, C, RO: _est(T, C, _cal(T, C, _set("parameters.mu", 1.5))),
     ["cal.json", "parameters.mu"]),
    ("estimate-calibration-L-in-mm", lambda T, C, RO: _est(T, C, _cal(T, C, _set("parameters.L", 316.3))),
     ["cal.json", "parameters.L"]),
    ("estimate-calibration-damping", lambda T, C, RO: _est(T, C, _cal(T, C, _set("parameters.delta1", 2.5))),
     ["cal.json", "parameters.delta1", "damping"]),
    ("estimate-calibration-slider-damping", lambda T, C, RO: _est(T, C, _cal(T, C, _set("parameters.eta", 100.0))),
     ["cal.json", "parameters.eta", "zeta_q"]),
    ("estimate-calibration-bool", lambda T, C, RO: _est(T, C, _cal(T, C, _set("parameters.beta", True))),
     ["cal.json", "parameters.beta"]),
    ("estimate-calibration-sigma-string", lambda T, C, RO: _est(T, C, _cal(T, C, _set("noise.marker_sigma_mm",
                                                                                      "0.15"))),
     ["cal.json", "noise.marker_sigma_mm"]),
    ("estimate-calibration-sigma-inf", lambda T, C, RO: _est(T, C, _cal(T, C, _set("noise.marker_sigma_mm",
                                                                                   math.inf))),
     ["cal.json", "noise.marker_sigma_mm", "finite"]),
    ("estimate-calibration-pivot-string", lambda T, C, RO: _est(T, C, _cal(T, C, _set("geometry.pivot_mm.0", "412"))),
     ["cal.json", "geometry.pivot_mm[0]"]),
    ("estimate-calibration-offset-in-m", lambda T, C, RO: _est(T, C, _cal(T, C, _set("geometry.pivot_mm.2", 1.2e6))),
     ["cal.json", "geometry.pivot_mm[2]"]),
    ("estimate-calibration-encoder-bool", lambda T, C, RO: _est(T, C, _cal(T, C, _set("encoder.sign", True))),
     ["cal.json", "encoder"]),
    ("estimate-calibration-not-object", lambda T, C, RO: _est(T, C, _cal(T, C, lambda d: [d])),
     ["cal.json", "file", "JSON object"]),
    ("estimate-calibration-q-nan", lambda T, C, RO: _est(T, C, _cal(T, C, _set("noise.process_q.0", math.nan))),
     ["cal.json", "noise.process_q"]),
    ("estimate-calibration-iterations", lambda T, C, RO: _est(T, C, _cal(T, C, _set("fit.iterations", "21"))),
     ["cal.json", "fit.iterations"]),
    ("estimate-calibration-eps-string", lambda T, C, RO: _est(T, C, _cal(T, C, _set("model.eps", "0.001"))),
     ["cal.json", "model.eps"]),
    ("estimate-calibration-covariance-string", lambda T, C, RO: _est(T, C, _cal(
        T, C, _set("covariance.matrix.0.0", "1e-6"))), ["cal.json", "covariance.matrix", "not a number"]),
    ("estimate-calibration-rod", lambda T, C, RO: _est(T, C, _cal(T, C, _set("rods.slider_decay", {"yaw_rad": 0}))),
     ["cal.json", "rods.slider_decay.origin_mm"]),
    ("estimate-trial-missing", lambda T, C, RO: ["estimate", T / "none.c3d", "--calibration", C / "calibration.json",
                                                  "--out", T / "e.csv"], ["none.c3d", "trial", "no such file"]),
    ("estimate-trial-directory", lambda T, C, RO: ["estimate", _dir(T / "t.c3d"), "--calibration",
                                                    C / "calibration.json", "--out", T / "e.csv"],
     ["t.c3d", "trial", "a directory"]),
    ("estimate-horizon", lambda T, C, RO: _est(T, C, C / "calibration.json", "--horizon", "0"), ["horizon"]),
    ("estimate-method", lambda T, C, RO: _est(T, C, C / "calibration.json", "--method", "magic"),
     ["estimate", "--method", "magic"]),
    ("estimate-unknown-option", lambda T, C, RO: _est(T, C, C / "calibration.json", "--horizn", "10"),
     ["estimate", "unrecognized", "--horizn"]),
    ("estimate-no-out", lambda T, C, RO: ["estimate", C / "short.c3d", "--calibration", C / "calibration.json"],
     ["estimate", "the following arguments are required: --out", "pendulum-mhe estimate --help"]),
    # --- a trial that does not fit its calibration (mhe.preflight, mhe._monitor) -------------------
    ("estimate-trial-in-metres", lambda T, C, RO: _est_trial(T, C, _moved(C, T / "m.csv", lambda Y: Y / 1000.0)),
     ["m.csv", "marker 'SLIDER'", "is the trial in metres?", "csv.length_unit"]),
    ("estimate-mm-read-as-metres", lambda T, C, RO: _est_trial(
        T, C, _moved(C, T / "mm.csv", lambda Y: Y), "--rig",
        _w(T / "rig.toml", manifest(C, trials=(("short.csv", "coupled"),)) + '[csv]\nlength_unit = "m"\n')),
     ["mm.csv", "in mm while it is read as metres?"]),
    ("estimate-trial-in-inches", lambda T, C, RO: _est_trial(T, C, _moved(C, T / "in.c3d", lambda Y: Y / 25.4)),
     ["in.c3d", "is the trial in inches?"]),
    ("estimate-rig-moved-500mm",
     lambda T, C, RO: _est_trial(T, C, _moved(C, T / "mv.c3d", lambda Y: Y + [500.0, 0, 0])),
     ["mv.c3d", "expected about 317 mm", "was the rig moved since the calibration"]),
    ("estimate-columns-x-z-swapped", lambda T, C, RO: _est_trial(
        T, C, _moved(C, T / "xz.c3d", lambda Y: Y[:, [2, 1, 0]])), ["xz.c3d", "read as (z, y, x)"]),
    ("estimate-times-in-ms", lambda T, C, RO: _est_trial(T, C, _moved(C, T / "ms.csv", lambda Y: Y, time_factor=1e3)),
     ["ms.csv", "time_s", "are the times in ms?"]),
    ("estimate-calibration-of-another-rig", lambda T, C, RO: _est(T, C, _cal(T, C, _set("parameters.L", 0.20))),
     ["short.c3d", "another rig"]),
    ("estimate-rig-moved-in-its-plane", lambda T, C, RO: _est_trial(
        T, C, _moved(C, T / "ip.c3d", lambda Y: Y + 20.0 * np.asarray(_plane_u(C)))),
     ["ip.c3d", "median innovation", "was the rig moved, a marker re-attached", "--continue-on-mismatch"]),
    ("estimate-horizon-100000", lambda T, C, RO: _est(T, C, C / "calibration.json", "--horizon", "100000"),
     ["horizon", "400", "100000"]),
    # --- demo --------------------------------------------------------------------------------
    ("demo-trial-missing", lambda T, C, RO: ["demo", "--rig", C / "rig.toml", "--trial", T / "missing.c3d",
                                              "--out", T / "demo"], ["missing.c3d", "--trial", "no such file"]),
    ("demo-trial-without-slider", lambda T, C, RO: ["demo", "--rig", C / "rig.toml", "--trial", C / "no_slider.csv",
                                                     "--out", T / "demo"], ["no_slider.csv", "SLIDER"]),
    ("demo-out-is-file", lambda T, C, RO: ["demo", "--rig", C / "rig.toml", "--trial", C / "short.c3d",
                                            "--out", _file(T / "demo")], ["demo", "--out", "file"]),
    ("demo-out-readonly", lambda T, C, RO: ["demo", "--rig", C / "rig.toml", "--trial", C / "short.c3d",
                                             "--out", RO / "demo"], ["demo", "--out", "not writable"]),
    ("demo-estimates-is-file", lambda T, C, RO: ["demo", "--rig", C / "rig.toml", "--trial", C / "short.c3d",
                                                  "--out", _file(_dir(T / "demo") / "estimates").parent],
     ["demo", "--out", "estimates"]),
    ("demo-horizon", lambda T, C, RO: ["demo", "--rig", C / "rig.toml", "--trial", C / "short.c3d",
                                        "--out", T / "demo", "--horizon", "1"], ["horizon"]),
    ("demo-rig-missing", lambda T, C, RO: ["demo", "--rig", T / "none.toml", "--trial", C / "short.c3d",
                                            "--out", T / "demo"], ["none.toml", "--rig", "no such file"]),
    ("demo-rig-known", lambda T, C, RO: ["demo", "--rig", _w(T / "rig.toml", manifest(C, "mu = 2.0")),
                                          "--trial", C / "short.c3d", "--out", T / "demo"], ["rig.toml", "known.mu"]),
    # --- the top level -----------------------------------------------------------------------
    ("no-command", lambda T, C, RO: [], ["required", "COMMAND", "pendulum-mhe --help"]),
    ("unknown-command", lambda T, C, RO: ["frobnicate"], ["invalid choice", "frobnicate"]),
]


@pytest.fixture(scope="module")
def readonly(tmp_path_factory):
    return readonly_dir(tmp_path_factory.mktemp("ro"))


@pytest.mark.parametrize("name,build,words", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_exit_2_and_leaves_nothing(name, build, words, tmp_path, corpus, readonly, capsys):
    if "readonly" in name:
        if readonly is None:
            pytest.skip("no read-only directory here")
        words = words + [str(readonly)]
    argv = build(tmp_path, corpus, readonly)
    before = snapshot(tmp_path, corpus)
    code, out, err = run(argv, capsys)
    assert code == 2, (out, err)
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("pendulum-mhe: error: ") and "Traceback" not in err
    for w in words:
        assert w in lines[0], (w, lines[0])
    # nothing written, nothing replaced: the case's folder and the corpus are as they were
    assert snapshot(tmp_path, corpus) == before


def test_the_corpus_has_enough_cases():
    assert len(CASES) >= 35
    for command in ("inspect", "simulate", "identify", "estimate", "demo"):
        assert sum(c[0].startswith(command) for c in CASES) >= 5, command


def test_identify_out_equal_to_the_manifest_leaves_it_as_it_was(tmp_path, corpus, capsys):
    rig = tmp_path / "rig.json"  # a manifest with a .json name: only the input check stands in the way
    rig.write_text(manifest(corpus))
    text = rig.read_text()
    code, _, err = run(["identify", rig, "--out", rig], capsys)
    assert code == 2 and "input" in err and rig.read_text() == text


# --- what a good run does with existing outputs --------------------------------------------------
def test_existing_output_is_replaced_and_an_existing_report_folder_reused(tmp_path, corpus, capsys):
    out = tmp_path / "e.csv"
    out.write_text("old\n")
    rep = tmp_path / "rep"
    rep.mkdir()
    (rep / "notes.txt").write_text("mine\n")
    code, _, err = run(["estimate", corpus / "short.c3d", "--calibration", corpus / "calibration.json", "--out", out,
                        "--method", "geometric", "--report", rep, "--quiet"], capsys)
    assert code == 0, err
    df = pd.read_csv(out)
    assert len(df) == read_trial(corpus / "short.c3d").n_frames
    assert (rep / "notes.txt").read_text() == "mine\n" and (rep / "accuracy.csv").is_file()
    # atomic writes and the writability probe: no hidden temporary file is left next to the outputs
    assert not list(tmp_path.rglob(".*"))


def test_mot_header_and_columns_agree(tmp_path, corpus, capsys):
    csv, mot = tmp_path / "e.csv", tmp_path / "e.mot"
    for path in (csv, mot):
        code, _, err = run(["estimate", corpus / "short.c3d", "--calibration", corpus / "calibration.json",
                            "--out", path, "--method", "geometric", "--quiet"], capsys)
        assert code == 0, err
    lines = mot.read_text().splitlines()
    end = lines.index("endheader")
    assert "inDegrees=yes" in lines[:end]
    body = pd.read_csv(mot, sep="\t", skiprows=end + 1)
    assert list(body.columns) == ["time", "theta", "theta_dot", "r_m", "r_dot_m_s", "theta_std", "status", "outlier",
                                  "nis", "mismatch"]
    ref = pd.read_csv(csv)
    # the angles in degrees (inDegrees applies to them), the slider in metres, as its column names say
    np.testing.assert_allclose(body["theta"], np.degrees(ref["theta_rad"]), rtol=1e-8, equal_nan=True)
    np.testing.assert_allclose(body["r_m"], ref["r_m"], rtol=1e-8, equal_nan=True)
    assert 0.1 < np.nanmedian(body["r_m"]) < 1.0   # the sample's L = 0.316 m, not degrees or mm


def test_simulate_manifest_names_do_not_depend_on_the_order_of_formats(tmp_path):
    from pendulum_rig import SynthOptions, TrialSpec, paper_preset, simulate_rig
    from pendulum_rig.synth import manifest_name, output_files

    trials = (TrialSpec("locked_decay", "locked", 2.0, theta0_rad=0.3),
              TrialSpec("coupled_decay", "coupled", 2.0, theta0_rad=0.3))
    listed = {}
    for formats in (("c3d", "csv"), ("csv", "c3d")):
        out = tmp_path / "_".join(formats)
        opts = SynthOptions(trials=trials, formats=formats, gaps_per_marker=0, simulator="smooth")
        rig = simulate_rig(paper_preset(), out, options=opts)
        names = sorted(p.name for p in out.glob("*.toml"))
        listed[formats] = (names, (out / "rig.toml").read_text().count(".c3d"),
                           (out / "rig_csv.toml").read_text().count(".csv"))
        assert rig.manifest == out / "rig.toml"
        # output_files (what the command line checks before it runs) names every file written
        assert {str(p.relative_to(out)) for p in rig.files} == set(output_files(opts))
    assert listed[("c3d", "csv")] == listed[("csv", "c3d")] == (["rig.toml", "rig_csv.toml"], 2, 2)
    assert manifest_name("csv", ("csv",)) == "rig.toml"   # CSV alone: its manifest is rig.toml
    with pytest.raises(DataError, match="formats"):
        SynthOptions(formats=("c3d", "c3d"))


# --- signals ------------------------------------------------------------------------------------
def _popen(*args):
    # The child gets the default SIGINT disposition: a shell starts background jobs (and so maybe
    # this test run) with SIGINT ignored, which Python would keep, and Ctrl-C would never arrive.
    return subprocess.Popen([sys.executable, "-u", "-m", "mhe.cli", *map(str, args)], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _interrupt_when(proc, predicate, timeout_s=120.0):
    """Send SIGINT once a line of the child's stdout satisfies `predicate`; returns its stdout and stderr."""
    lines = []
    deadline = time.monotonic() + timeout_s
    for line in proc.stdout:
        lines.append(line)
        if predicate(line) or time.monotonic() > deadline:
            break
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    return "".join(lines) + out, err


def test_ctrl_c_during_identify_exits_130_without_a_calibration(tmp_path):
    out = tmp_path / "calibration.json"
    proc = _popen("identify", SAMPLE / "rig.toml", "--out", out)
    # at the first line (the geometric calibration): the command runs, its imports are done
    stdout, err = _interrupt_when(proc, lambda line: line.startswith("geometric calibration"))
    assert "geometric calibration" in stdout
    assert proc.returncode == 130, (stdout[-500:], err)
    assert err.strip().splitlines() == ["pendulum-mhe: interrupted"]
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_ctrl_c_inside_ipopt_is_an_interruption_not_a_solver_failure(tmp_path):
    # IPOPT catches Ctrl-C and returns NonIpopt_Exception_Thrown; before the fix the fit degraded
    # to its first stage, wrote a calibration and exited 0. SIGINT once IPOPT is iterating.
    out = tmp_path / "calibration.json"
    proc = _popen("identify", SAMPLE / "rig.toml", "--out", out, "--solver", "ipopt")
    stdout, err = _interrupt_when(proc, lambda line: " iter " in line)
    assert " iter " in stdout
    assert proc.returncode == 130, (stdout[-500:], err)
    assert err.strip().splitlines() == ["pendulum-mhe: interrupted"]   # no CasADi warning, no traceback
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_inside_the_mhe_windows_ipopt_exits_130_without_an_estimate(tmp_path, sample_calibration_json):
    out = tmp_path / "estimate.csv"
    proc = _popen("estimate", SAMPLE / "coupled_holdout.c3d", "--calibration", sample_calibration_json, "--out", out,
                  "--solver", "ipopt")
    # the first progress line (after 5 s of windows): the loop is in IPOPT nearly all the time
    stdout, err = _interrupt_when(proc, lambda line: line.startswith("  mhe: ") and " % (" in line)
    assert proc.returncode == 130, (stdout[-500:], err)
    assert err.strip().splitlines() == ["pendulum-mhe: interrupted"]
    assert list(tmp_path.iterdir()) == []


def test_solver_interrupts_raises_after_ipopt_swallowed_the_signal(capsys):
    import casadi as ca

    from pendulum_rig.interrupt import solver_interrupts

    # Python's own handler, whatever this process was started with (see _popen)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        n = 2000
        x = ca.MX.sym("x", n)
        solver = ca.nlpsol("s", "ipopt", {"x": x, "f": ca.sumsqr(x[1:] - x[:-1] ** 2) + ca.sumsqr(1 - x)},
                           {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-14,
                            "ipopt.max_iter": 100000})
        timer = threading.Timer(0.5, lambda: os.kill(os.getpid(), signal.SIGINT))
        timer.start()
        statuses = []
        with pytest.raises(KeyboardInterrupt) as caught:
            for k in range(10000):   # repeated solves until the signal lands in one
                with solver_interrupts():
                    solver(x0=np.linspace(-2, 2, n) * (1 + k % 3))
                statuses.append(solver.stats()["return_status"])
        timer.cancel()
        restored = signal.getsignal(signal.SIGINT)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert restored is signal.default_int_handler   # the solver's handler is gone again
    # raised by solver_interrupts (the solves take nearly all the time: the signal lands in one, which
    # IPOPT ends with NonIpopt_Exception_Thrown), and no interrupted solve passed as a result
    assert Path(str(caught.traceback[-1].path)).name == "interrupt.py"
    assert "NonIpopt_Exception_Thrown" not in statuses
    assert "KeyboardInterruptException" not in capsys.readouterr().err   # CasADi's warning line is dropped


def _swallowing(value):
    """A call that catches the KeyboardInterrupt a Ctrl-C raises in it, as CasADi's SWIG argument
    conversion does (DM_from_array: the next overload is tried) while an expression is built."""
    def build():
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt:
            pass
        return value
    return build


def test_a_ctrl_c_that_a_build_swallowed_is_raised_after_the_build_and_after_a_serial_task():
    # the batch's Ctrl-C test lost one in twenty runs on an empty compile cache: the signal landed
    # in the MHE's graph build, where SWIG swallowed it, and the batch ran to its end (exit 0)
    from mhe.batch._runner import SerialRunner
    from mhe._built import _Built

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        assert _swallowing("built")() == "built"                # unguarded: the interruption is lost
        cache = _Built()
        with pytest.raises(KeyboardInterrupt):
            cache.get("key", _swallowing("built"))
        assert cache.builds == 0 and cache.get("key", lambda: "again") == "again"   # nothing half-kept
        runner = SerialRunner()
        runner.submit(_swallowing(1), key="a")
        runner.submit(lambda: 2, key="b")
        done = []
        with pytest.raises(KeyboardInterrupt):
            for h in runner.completed():
                done.append(h.key)
        assert done == []                                       # raised at the first task's end
        restored = signal.getsignal(signal.SIGINT)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert restored is signal.default_int_handler


# --- the small things ---------------------------------------------------------------------------
def test_version(capsys):
    import identification
    import mhe
    import pendulum_mhe
    import pendulum_rig
    from pendulum_rig.version import __version__

    # one place: pyproject.toml reads the version from pendulum_rig/version.py; every package shows it
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" in pyproject["project"]["dynamic"] and "version" not in pyproject["project"]
    assert pyproject["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "pendulum_rig.version.__version__"}
    assert re.fullmatch(r"\d+\.\d+\.\d+", __version__)
    assert mhe.__version__ == pendulum_mhe.__version__ == pendulum_rig.__version__ == __version__
    assert not hasattr(identification, "__version__") or identification.__version__ == __version__
    code, out, _ = run(["--version"], capsys)
    assert code == 0 and out.strip() == f"pendulum-mhe {__version__}"
    for module in ("pendulum_mhe", "mhe.cli"):   # python -m pendulum_mhe is the command line
        proc = subprocess.run([sys.executable, "-m", module, "--version"], cwd=ROOT, capture_output=True, text=True)
        assert proc.returncode == 0 and proc.stdout.strip() == f"pendulum-mhe {__version__}", module


def test_help_describes_each_command_with_an_example(capsys):
    code, out, _ = run(["--help"], capsys)
    assert code == 0 and "The ``pendulum-mhe`` command line." not in out
    assert "moving-horizon" in out and "exit status" in out and "C3D, tidy CSV, Vicon Nexus CSV or OpenSim TRC" in out
    for command in ("inspect", "simulate", "identify", "estimate", "demo", "batch", "study"):
        code, out, _ = run([command, "--help"], capsys)
        assert code == 0
        assert f"example:\n  pendulum-mhe {command} " in out, command
        assert len(out.split("\n\n")[1]) > 150   # a description paragraph, not the one-line help
    code, out, _ = run(["estimate", "--help"], capsys)
    assert "C3D, tidy CSV, Vicon Nexus CSV or OpenSim TRC" in " ".join(out.split())


def test_argparse_error_through_the_entry_point_is_one_line():
    proc = subprocess.run([sys.executable, "-m", "mhe.cli", "estimate", "x.c3d", "--calibration", "c.json"],
                          cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.splitlines() == ["pendulum-mhe: error: estimate: the following arguments are required: --out "
                                        "(see pendulum-mhe estimate --help)"]


def test_progress_lines_are_rate_limited_with_percentage_and_time_left():
    lines, now = [], [0.0]
    p = Progress(lines.append, "mhe", clock=lambda: now[0])
    total = 360_000
    for k in range(1, total + 1):
        now[0] = k * 6e-4        # 0.6 ms a frame: a one-hour log at 100 Hz in 3.6 min
        p.update(k, total)
    assert len(lines) == 44      # one every 5 s of the 216 s, and the last
    assert lines[0] == "mhe: 2 % (8,334 of 360,000 frames), 3.5 min left"
    assert lines[-1] == "mhe: 100 % (360,000 of 360,000 frames) in 3.6 min"
    p.update(total, total)       # the last line once only
    assert len(lines) == 44
    assert [format_duration(s) for s in (4.24, 35, 72, 600, 7200)] == ["4.2 s", "35 s", "72 s", "10.0 min", "2.0 h"]


def test_progress_detail_and_the_filters_last_line():
    from pendulum_rig.kalman import ekf
    from pendulum_rig.statespace import linear_model

    lines, now = [], [0.0]
    p = Progress(lines.append, "x", every_s=1.0, clock=lambda: now[0])
    calls = []
    for k in range(1, 11):
        now[0] = k * 0.25
        p.update(k, 10, lambda k=k: calls.append(k) or f"median {k} ms")
    assert lines == ["x: 40 % (4 of 10 frames), 1.5 s left; median 4 ms",
                     "x: 80 % (8 of 10 frames), 0.5 s left; median 8 ms",
                     "x: 100 % (10 of 10 frames) in 2.5 s; median 10 ms"]
    assert calls == [4, 8, 10]   # the detail is computed only for the lines printed
    model = linear_model(np.eye(2), np.eye(2), np.eye(2), q=[0.1, 0.1], sigma=[1.0, 1.0])
    out = []
    ekf(model, np.arange(50) * 0.01, np.zeros((50, 2)), x0=np.zeros(2), P0=np.eye(2), progress=out.append)
    assert out == [out[-1]] and out[-1].startswith("ekf: 100 % (50 of 50 frames) in ")


def test_paths_checks_and_cleanup(tmp_path):
    existing = tmp_path / "out"
    existing.mkdir()
    (existing / "keep.txt").write_text("x")
    assert check_output_dir(existing, files=("report/a.csv",), what="--out") == existing   # reused
    assert check_output_file(tmp_path / "E.CSV", suffixes=(".csv",), what="--out").name == "E.CSV"
    # remove_on_error takes away what the failed body created, and only that
    with pytest.raises(DataError):
        with remove_on_error(existing, tmp_path / "new" / "deep", tmp_path / "f.json"):
            (existing / "sub").mkdir()
            (existing / "sub" / "a.csv").write_text("a")
            (tmp_path / "new" / "deep").mkdir(parents=True)
            (tmp_path / "f.json").write_text("{}")
            raise DataError(None, "x", "y", "z")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert [p.name for p in existing.iterdir()] == ["keep.txt"]
    # other failures (a solver's, Ctrl-C) keep what was completed
    with pytest.raises(KeyboardInterrupt):
        with remove_on_error(tmp_path / "kept"):
            (tmp_path / "kept").mkdir()
            raise KeyboardInterrupt
    assert (tmp_path / "kept").is_dir()


def test_unknown_keywords_raise(tmp_path):
    from pendulum_rig.params import check_parameter_value
    from pendulum_rig.synth import output_files

    with pytest.raises(TypeError):
        check_output_file(tmp_path / "e.csv", suffix=(".csv",), what="--out")
    with pytest.raises(TypeError):
        check_output_dir(tmp_path, file=("a",), what="--out")
    with pytest.raises(TypeError):
        Progress(print, "mhe", every=5)
    with pytest.raises(TypeError):
        check_parameter_value("mu", 0.1, path="x")
    with pytest.raises(TypeError):
        output_files(None, plots=True)


def test_a_signal_landing_while_the_handlers_are_set_up_leaves_nothing_installed(monkeypatch):
    """An interruption between installing solver_interrupts' handlers and its block (the handler raises
    at once) must still take them down and leave stderr as it was (it once left both behind: the next
    test on that worker then failed on a closed stream)."""
    import sys

    from pendulum_rig import interrupt

    def interrupted(stream):
        raise KeyboardInterrupt    # as if SIGINT arrived right after the handlers went in

    before = {s: signal.getsignal(s) for s in interrupt.INTERRUPT_SIGNALS}
    stderr = sys.stderr
    monkeypatch.setattr(interrupt, "_DropInterruptWarning", interrupted)
    with pytest.raises(KeyboardInterrupt):
        with interrupt.solver_interrupts():
            pytest.fail("the block must not run")
    assert {s: signal.getsignal(s) for s in interrupt.INTERRUPT_SIGNALS} == before
    assert sys.stderr is stderr
