"""Evidence counted once, references optional in fact, inputs named as what they are (issue 21, items 3, 4, 7).

Every case runs the real command (``mhe.cli.main`` in-process, a FIFO's cases in a child process with
a timeout: a FIFO opened would block) and checks its exit status and its one line. The estimates run
on a rig drawn at random with a fixed seed (:func:`conftest.drawn_rig`, its true calibration with the
process noise identified), the manifest cases on copies of the sample rig's trials (``data/sample``):
they fail before any identification work, so the module stays near a minute.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import drawn_rig
from mhe.cli import main
from pendulum_rig import write_c3d, write_csv

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data" / "sample"
CALIBRATION_TRIALS = (("locked_decay.c3d", "locked"), ("slider_decay.c3d", "slider"),
                      ("coupled_decay.c3d", "coupled"))
HEADER = '[markers]\npendulum = "PEND"\nslider = "SLIDER"\n[reference]\nchannel = "ENCODER"\nunit = "rad"\n'


def _manifest(folder: Path, trials, name: str = "rig.toml", header: str = HEADER) -> Path:
    text = f'name = "evidence"\n{header}' + "".join(f'[[trial]]\nfile = "{f}"\nkind = "{k}"\n' for f, k in trials)
    path = folder / name
    path.write_text(text)
    return path


def _run(argv, capsys) -> tuple[int, list[str], list[str]]:
    """Exit status, stdout lines, stderr lines of the real command."""
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out.splitlines(), cap.err.splitlines()


def _sample_copy(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for file, _ in CALIBRATION_TRIALS:
        shutil.copy(SAMPLE / file, folder / file)
    return folder


@pytest.fixture(scope="module")
def drawn(tmp_path_factory):
    """The rig drawn with seed 21: its folder, its calibration.json and its held-out trial (C3D)."""
    folder = tmp_path_factory.mktemp("drawn21")
    _, cal, holdout = drawn_rig(21, folder)
    return folder, cal.write_json(folder / "calibration.json"), holdout


def _with(trial, *, encoder=None, markers=None):
    return dataclasses.replace(trial, analogs={**trial.analogs, **({} if encoder is None else {"ENCODER": encoder})},
                               markers={**trial.markers, **(markers or {})})


# --- item 3: the reference channels are optional in fact -------------------------------------------------------


def test_an_empty_encoder_keeps_the_estimate_with_one_warning_naming_the_file_and_the_channel(drawn, tmp_path,
                                                                                              capsys):
    folder, cal, holdout = drawn
    log = write_c3d(_with(holdout, encoder=np.full_like(holdout.analogs["ENCODER"], np.nan)), tmp_path / "empty.c3d")
    out, report = tmp_path / "e.csv", tmp_path / "report"
    rc, lines, err = _run(["estimate", log, "--calibration", cal, "--rig", folder / "rig.toml", "--method", "ekf",
                           "--out", out, "--report", report], capsys)
    assert rc == 0, err
    assert err == [f"pendulum-mhe: warning: {log}: ENCODER: no finite sample: no accuracy against it "
                   "(the accuracy is against the pendulum marker 'PEND')"]
    assert len(pd.read_csv(out)) == holdout.n_frames            # the estimate kept, every frame
    tracked = int(np.isfinite(holdout.marker("PEND")).all(axis=1).sum())      # the drawn rig's dropouts
    assert f"accuracy against the pendulum marker: {tracked} of {holdout.n_frames} frames" in lines
    assert (report / "accuracy.csv").is_file()


def test_a_partly_empty_encoder_scores_the_frames_it_has_and_says_how_many(drawn, tmp_path, capsys):
    folder, cal, holdout = drawn
    enc = holdout.analogs["ENCODER"].copy()
    t_cut = holdout.duration_s / 2
    enc[holdout.analog_time_s < t_cut] = np.nan
    log = write_c3d(_with(holdout, encoder=enc), tmp_path / "half.c3d")
    rc, lines, err = _run(["estimate", log, "--calibration", cal, "--rig", folder / "rig.toml", "--method", "ekf",
                           "--out", tmp_path / "e.csv", "--report", tmp_path / "report", "--quiet"], capsys)
    assert rc == 0, err
    n = holdout.n_frames
    assert len(err) == 1, err
    m = re.fullmatch(rf"pendulum-mhe: warning: {re.escape(str(log))}: ENCODER: (\d+) of {n} frames without a "
                     r"finite sample: the accuracy is over the (\d+) it has", err[0])
    assert m is not None, err[0]
    # the frames before the first finite sample, give or take the one frame interpolated across the cut
    before = int((holdout.time_s < holdout.analog_time_s[np.isfinite(enc)][0]).sum())
    assert before <= int(m.group(1)) <= before + 1 and int(m.group(1)) + int(m.group(2)) == n
    assert pd.read_csv(tmp_path / "report" / "accuracy.csv").shape[0] == 1


def test_no_encoder_and_an_untracked_pendulum_marker_is_an_estimate_and_a_report_that_says_why(drawn, tmp_path,
                                                                                              capsys):
    folder, cal, holdout = drawn
    log = write_csv(holdout, tmp_path / "log.csv")
    d = pd.read_csv(log)
    d[["PEND_x", "PEND_y", "PEND_z", "ENCODER"]] = np.nan       # both reference channels empty
    d.to_csv(log, index=False)
    report = tmp_path / "report"
    report.mkdir()
    (report / "accuracy.csv").write_text("an earlier trial's report\n")
    rc, _, err = _run(["estimate", log, "--calibration", cal, "--rig", folder / "rig.toml", "--method", "ekf",
                       "--out", tmp_path / "e.csv", "--report", report, "--quiet"], capsys)
    assert rc == 0, err
    note = (f"{log}: ENCODER: no finite sample: no accuracy against it (nor against the pendulum marker 'PEND': "
            "tracked in no frame)")
    assert err == [f"pendulum-mhe: warning: {note}"]
    assert len(pd.read_csv(tmp_path / "e.csv")) == holdout.n_frames
    assert sorted(p.name for p in report.iterdir()) == ["accuracy.txt"]   # the earlier report's table removed
    assert (report / "accuracy.txt").read_text() == f"no accuracy report: {note}\n"


def test_a_batch_writes_rows_for_logs_without_a_reference_and_error_rows_for_special_files(drawn, tmp_path):
    folder, _, holdout = drawn
    rig = tmp_path / "rig"
    shutil.copytree(folder, rig, ignore=shutil.ignore_patterns("calibration.json", "truth*"))
    write_c3d(_with(holdout, encoder=np.full_like(holdout.analogs["ENCODER"], np.nan)), rig / "empty_encoder.c3d")
    os.mkfifo(rig / "fifo.c3d")
    (rig / "folder.c3d").mkdir()
    os.symlink("loop_b.c3d", rig / "loop_a.c3d")
    os.symlink("loop_a.c3d", rig / "loop_b.c3d")
    os.symlink("/dev/zero", rig / "zero.c3d")
    logs = ["coupled_holdout.c3d", "empty_encoder.c3d", "fifo.c3d", "folder.c3d", "loop_a.c3d", "zero.c3d"]
    manifest = rig / "rig.toml"
    manifest.write_text(manifest.read_text() + "".join(f'\n[[trial]]\nfile = "{f}"\nkind = "log"\n' for f in logs))
    # a second rig whose coupled trial is listed twice (a symlink): its rig row is the error, the batch goes on
    twice = tmp_path / "twice"
    twice.mkdir()
    for file, _ in CALIBRATION_TRIALS:
        os.symlink(rig / file, twice / file)
    os.symlink(rig / "coupled_decay.c3d", twice / "again.c3d")
    _manifest(twice, CALIBRATION_TRIALS + (("again.c3d", "coupled"), ("coupled_holdout.c3d", "log")))
    os.symlink(rig / "coupled_holdout.c3d", twice / "coupled_holdout.c3d")
    out = tmp_path / "out"
    rc = main(["batch", str(manifest), str(twice / "rig.toml"), "--out", str(out), "--workers", "1",
               "--identify-method", "classical", "--methods", "ekf", "--quiet", "--no-report"])
    assert rc == 1                                     # some tasks failed, each one a row
    table = pd.read_csv(out / "results.csv", keep_default_na=False).set_index(["rig", "log"])
    row = table.loc[("rig", "coupled_holdout")]
    assert (row["status"], row["reference"], row["warnings"]) == ("ok", "encoder", "")
    row = table.loc[("rig", "empty_encoder")]
    assert (row["status"], row["reference"]) == ("ok", "pendulum marker")
    assert row["warnings"] == (f"{rig / 'empty_encoder.c3d'}: ENCODER: no finite sample: no accuracy against it "
                               "(the accuracy is against the pendulum marker 'PEND')")
    assert (out / "rig" / "empty_encoder.ekf.csv").is_file()
    for log, what in (("fifo", "a FIFO"), ("folder", "a directory"), ("loop_a", "a symlink loop"),
                      ("zero", "a character device")):
        row = table.loc[("rig", log)]
        assert row["status"] == "error" and row["message"].endswith(f"found {what}"), (log, row["message"])
        assert str(rig / f"{log}.c3d") in row["message"]
    row = table.loc[("twice", "")]
    assert row["status"] == "error"
    assert row["message"] == (f"DataError: {twice / 'rig.toml'}: trial[3] again.c3d: expected each recording once, "
                              "found the same data as trial[2] coupled_decay.c3d (the same file by another path)")
    assert table.loc[("twice", "coupled_holdout"), "status"] == "error"


# --- item 4: one piece of evidence counts once; each identification method's trial kinds ------------------------


def _twin(folder: Path, how: str) -> str:
    """The coupled trial listed a second time, `how`; the second entry's file name."""
    src = folder / "coupled_decay.c3d"
    if how == "the same path":
        return "coupled_decay.c3d"
    if how == "another spelling":
        return "./coupled_decay.c3d"
    if how == "a symlink":
        os.symlink("coupled_decay.c3d", folder / "link.c3d")
        return "link.c3d"
    if how == "a hard link":
        os.link(src, folder / "hard.c3d")
        return "hard.c3d"
    shutil.copy(src, folder / "copy.c3d")
    return "copy.c3d"


@pytest.mark.parametrize(("how", "why"), [("the same path", "the same file"), ("another spelling", "the same file"),
                                          ("a symlink", "the same file by another path"),
                                          ("a hard link", "a hard link to the same file"),
                                          ("a copy", "identical content")])
def test_a_trial_listed_twice_is_refused_naming_both_entries(how, why, tmp_path, capsys):
    folder = _sample_copy(tmp_path / "rig")
    twin = _twin(folder, how)
    manifest = _manifest(folder, CALIBRATION_TRIALS + ((twin, "coupled"),))
    line = (f"pendulum-mhe: error: {manifest}: trial[3] {twin}: expected each recording once, found the same data "
            f"as trial[2] coupled_decay.c3d ({why})")
    before = sorted(os.listdir(folder))
    for argv in (["inspect", manifest], ["identify", manifest, "--out", folder / "calibration.json"]):
        rc, _, err = _run(argv, capsys)
        assert (rc, err) == (2, [line]), argv
    assert sorted(os.listdir(folder)) == before          # nothing written


def test_a_manifest_names_the_first_entry_with_a_problem(tmp_path, capsys):
    folder = _sample_copy(tmp_path / "rig")
    (folder / "gone.c3d").mkdir()
    os.link(folder / "locked_decay.c3d", folder / "hard.c3d")
    # entry 1 is a directory, entry 3 the same file as entry 0: entry 1 is named
    manifest = _manifest(folder, (("locked_decay.c3d", "locked"), ("gone.c3d", "slider"),
                                  ("coupled_decay.c3d", "coupled"), ("hard.c3d", "locked")))
    rc, _, err = _run(["inspect", manifest], capsys)
    assert (rc, err) == (2, [f"pendulum-mhe: error: {manifest}: trial[1].file: expected an existing trial file "
                             f"(relative to the manifest), found a directory: {folder / 'gone.c3d'}"])
    # entry 1 the same file as entry 0, entry 2 a directory: entry 1 is named
    manifest = _manifest(folder, (("locked_decay.c3d", "locked"), ("hard.c3d", "locked"), ("gone.c3d", "slider")))
    rc, _, err = _run(["inspect", manifest], capsys)
    assert (rc, err) == (2, [f"pendulum-mhe: error: {manifest}: trial[1] hard.c3d: expected each recording once, "
                             "found the same data as trial[0] locked_decay.c3d (a hard link to the same file)"])


@pytest.mark.parametrize(("method", "trials", "missing"), [
    ("shooting", CALIBRATION_TRIALS[:2], "no coupled trial (kinds: locked, slider)"),
    ("classical", CALIBRATION_TRIALS[:2], "no coupled trial (kinds: locked, slider)"),
    ("shooting", CALIBRATION_TRIALS[:1], "no slider and no coupled trial (kinds: locked)"),
])
def test_identify_refuses_a_rig_without_the_trial_kinds_its_method_needs(method, trials, missing, tmp_path, capsys):
    folder = _sample_copy(tmp_path / "rig")
    manifest = _manifest(folder, trials)
    coupled = ("alpha and beta, the coupling, unless [known] gives alpha; the estimators' process noise"
               if method == "shooting" else "the estimators' process noise")
    rc, _, err = _run(["identify", manifest, "--out", folder / "calibration.json", "--method", method], capsys)
    assert (rc, err) == (2, [f"pendulum-mhe: error: {manifest}: [[trial]]: expected the trial kinds the {method} "
                             "identification needs: locked (omega_s, delta1, delta2), slider (gamma, eta, mu), "
                             f"coupled ({coupled}), found {missing}"])
    assert not (folder / "calibration.json").exists()


def test_estimate_names_a_calibration_without_process_noise_and_a_rig_that_cannot_choose_it(drawn, tmp_path,
                                                                                         capsys):
    import json

    folder, cal, holdout = drawn
    doc = json.loads(Path(cal).read_text())
    del doc["noise"]["process_q"], doc["noise"]["process_q_rule"]
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps(doc))
    rig = _manifest(folder, CALIBRATION_TRIALS[:2], name="no_coupled.toml")
    log = folder / "coupled_holdout.c3d"
    expected = (f"pendulum-mhe: error: {bare}: noise.process_q: expected a process-noise level for mhe "
                "(`pendulum-mhe identify` chooses it on the rig's coupled trials), found none, and ")
    for extra, where in (([], "no --rig whose coupled trials would choose it"),
                         (["--rig", rig], f"--rig {rig} has no coupled trial to choose it from")):
        rc, _, err = _run(["estimate", log, "--calibration", bare, "--out", tmp_path / "e.csv", "--quiet", *extra],
                          capsys)
        assert (rc, err) == (2, [expected + where])
    assert not (tmp_path / "e.csv").exists()


# --- item 7: better hints ----------------------------------------------------------------------------------------


def test_swapped_slider_and_pendulum_labels_are_named_as_such(drawn, tmp_path, capsys):
    folder, cal, holdout = drawn
    swapped = _with(holdout, markers={"SLIDER": holdout.markers["PEND"], "PEND": holdout.markers["SLIDER"]})
    log = write_c3d(swapped, tmp_path / "swapped.c3d")
    rc, _, err = _run(["estimate", log, "--calibration", cal, "--out", tmp_path / "e.csv", "--quiet"], capsys)
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith(f"pendulum-mhe: error: {log}: marker 'SLIDER': expected the calibrated rig's slider")
    assert err[0].endswith("and 'PEND' as the slider does: are the labels swapped?"), err[0]
    assert "another rig" not in err[0] and not (tmp_path / "e.csv").exists()


SPECIAL = ("a FIFO", "a character device", "a directory", "a symlink loop")


def _special(folder: Path, what: str) -> Path:
    if what == "a FIFO":
        os.mkfifo(folder / "fifo")
        return folder / "fifo"
    if what == "a character device":
        return Path("/dev/zero")
    if what == "a directory":
        (folder / "folder").mkdir()
        return folder / "folder"
    os.symlink("loop_b", folder / "loop_a")
    os.symlink("loop_a", folder / "loop_b")
    return folder / "loop_a"


def _cases(folder: Path, bad: Path) -> list[tuple[list[str], str]]:
    """(argv, the one line) for `bad` as a trial, a rig, a calibration and a manifest entry."""
    trial, cal = SAMPLE / "coupled_holdout.c3d", folder / "calibration.json"
    cal.write_text("{}")                                    # checked as a path only: no work starts
    fmt = "a trial file (C3D, tidy CSV, Vicon Nexus CSV or OpenSim TRC)"
    (folder / "entry").mkdir()
    manifest = _manifest(folder / "entry", (("locked_decay.c3d", "locked"), (str(bad), "slider")))
    shutil.copy(SAMPLE / "locked_decay.c3d", folder / "entry")
    entry = (f"{manifest}: trial[1].file: expected an existing trial file (relative to the manifest), found "
             f"{{what}}: {bad}")
    return [
        (["estimate", bad, "--calibration", cal, "--out", folder / "e.csv"], f"{bad}: trial: expected {fmt}, found "
                                                                             "{what}"),
        (["estimate", trial, "--calibration", bad, "--out", folder / "e.csv"],
         f"{bad}: --calibration: expected a calibration.json from `pendulum-mhe identify`, found {{what}}"),
        (["estimate", trial, "--calibration", cal, "--rig", bad, "--out", folder / "e.csv"],
         f"{bad}: --rig: expected a rig manifest (.toml), found {{what}}"),
        (["identify", bad, "--out", folder / "c.json"], f"{bad}: rig: expected a rig manifest (.toml), found {{what}}"),
        (["inspect", bad], f"{bad}: file: expected a rig manifest (.toml) or {fmt}, found {{what}}"),
        (["inspect", manifest], entry),
        (["replay", bad, "--lsl-out", "evidence"], f"{bad}: trial: expected {fmt}, found {{what}}"),
        (["stream", "--calibration", bad, "--lsl-in", "evidence"],
         f"{bad}: --calibration: expected a calibration.json from `pendulum-mhe identify`, found {{what}}"),
        (["identify", manifest, "--out", folder / "c.json"], entry),
    ]


@pytest.mark.parametrize("what", SPECIAL[1:])
def test_a_device_a_directory_or_a_symlink_loop_is_named_as_what_it_is(what, tmp_path, capsys):
    bad = _special(tmp_path, what)
    for argv, line in _cases(tmp_path, bad):
        rc, _, err = _run(argv, capsys)
        assert (rc, err) == (2, [f"pendulum-mhe: error: {line.format(what=what)}"]), argv
    assert not (tmp_path / "e.csv").exists() and not (tmp_path / "c.json").exists()


def test_a_fifo_is_named_and_never_opened(tmp_path):
    """In a child process with a timeout: a FIFO opened for reading blocks until a writer comes."""
    bad = _special(tmp_path, "a FIFO")
    cases = _cases(tmp_path, bad)
    script = ("import sys\nfrom mhe.cli import main\n"
              "for argv in sys.argv[1:]:\n    print('rc', main(argv.split('\\x1f')), file=sys.stderr, flush=True)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "MPLBACKEND": "Agg"}
    # generous: the child's imports take a few seconds on a loaded machine; a blocked open never returns
    done = subprocess.run([sys.executable, "-c", script, *("\x1f".join(map(str, a)) for a, _ in cases)], env=env,
                          capture_output=True, text=True, timeout=120)
    expected = [x for _, line in cases for x in (f"pendulum-mhe: error: {line.format(what='a FIFO')}", "rc 2")]
    assert done.stderr.splitlines() == expected


@pytest.mark.slow
def test_the_demo_without_any_reference_writes_every_estimate_and_says_why_there_is_no_report(drawn, tmp_path,
                                                                                              capsys):
    """About two minutes: the demo identifies the drawn rig and runs every method."""
    folder, _, holdout = drawn
    log = write_csv(holdout, tmp_path / "log.csv")
    d = pd.read_csv(log)
    d[["PEND_x", "PEND_y", "PEND_z", "ENCODER"]] = np.nan
    d.to_csv(log, index=False)
    out = tmp_path / "demo"
    rc, _, err = _run(["demo", "--rig", folder / "rig.toml", "--trial", log, "--out", out, "--quiet"], capsys)
    note = (f"{log}: ENCODER: no finite sample: no accuracy against it (nor against the pendulum marker 'PEND': "
            "tracked in no frame)")
    assert rc == 0, err
    assert [line for line in err if "warning" in line] == [f"pendulum-mhe: warning: {note}"]
    estimates = sorted(p.name for p in (out / "estimates").iterdir())
    assert "mhe.csv" in estimates and "ekf.csv" in estimates
    assert all(len(pd.read_csv(out / "estimates" / f)) == holdout.n_frames for f in estimates)
    assert sorted(p.name for p in (out / "report").iterdir()) == ["accuracy.txt"]
    assert (out / "report" / "accuracy.txt").read_text() == f"no accuracy report: {note}\n"


@pytest.mark.parametrize("control", ["\n", "\r", "\t", "\x1b"])
def test_a_name_with_a_control_character_stays_one_line(control, tmp_path, capsys):
    """A file's name may hold a newline (legal on POSIX): the refusal that names it is still one line,
    the character shown as its escape (``pendulum_rig.errors.one_line``)."""
    bad = tmp_path / f"bad{control}name.csv"
    bad.write_text("time_s,A_x\n0,1\n")           # marker A without its y and z columns
    rc, _, err = _run(["inspect", bad], capsys)
    assert rc == 2 and len(err) == 1
    assert err[0].startswith("pendulum-mhe: error: ") and repr(control)[1:-1] + "name.csv" in err[0]
