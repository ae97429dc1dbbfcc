"""Logging like a library: every module logs through ``logging.getLogger(__name__)`` and adds no
handler; long work (the identification's steps and iterations, the MHE's and the filters' frames)
goes to logging and, where a person watches, to a ``tqdm.auto`` bar; the command line's ``--quiet``
and ``-v`` set the levels. And the verbs take paths as well as loaded objects."""

import ast
import logging
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from conftest import drawn_rig

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pendulum_rig", "identification", "mhe", "pendulum_mhe")
MODULES = sorted(p for pkg in PACKAGES for p in (ROOT / pkg).glob("*.py"))


def _records(caplog, name_prefix: str) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name.startswith(name_prefix)]


#: The command line's modules: the application, which prints the package's log lines.
APPLICATION = ("cli.py", "_console.py")


@pytest.mark.parametrize("module", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_modules_log_through_their_own_logger_and_add_no_handler(module):
    tree = ast.parse(module.read_text())
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call) or not isinstance(node.func, ast.Attribute):
            continue
        owner = node.func.value
        if (isinstance(owner, ast.Name) and owner.id == "logging" and node.func.attr == "getLogger"
                and module.name not in APPLICATION):
            # the logger of the module itself, never the root's or another of ours (the command line,
            # the application, configures the package's loggers); Dask's own loggers may be given a
            # filter (mhe.batch._runner drops the local cluster's shut-down noise), never a handler
            args = [ast.unparse(a) for a in node.args]
            assert args == ["__name__"] or (len(args) == 1 and args[0].startswith("'distributed.")), \
                f"{module}: {ast.unparse(node)}"
        if node.func.attr in ("basicConfig", "addHandler") and module.name not in APPLICATION:
            # only the application (the command line) prints log lines; a library adds no handler
            pytest.fail(f"{module}: {ast.unparse(node)}")


def test_the_library_adds_no_handler_and_logs_an_estimate(caplog, sample_calibration):
    import mhe
    from pendulum_rig import read_trial

    log = read_trial(ROOT / "data" / "sample" / "coupled_holdout.c3d")
    before = list(logging.getLogger().handlers)
    with caplog.at_level(logging.INFO):
        res = mhe.estimate(log, sample_calibration, method="ekf")
    assert len(res.time_s) == 6001
    for name in PACKAGES:
        assert logging.getLogger(name).handlers == [], name
    assert logging.getLogger().handlers == before
    # the filter's last progress line, from its own module's logger (no terminal here: no bar)
    lines = [r.getMessage() for r in _records(caplog, "pendulum_rig.kalman")]
    assert lines[-1].startswith("ekf: 100 % (6,001 of 6,001 frames) in ")
    assert all(r.levelno == logging.INFO for r in _records(caplog, "pendulum_rig.kalman"))


def test_identify_logs_its_steps_and_iterations_once_and_hands_them_to_a_callable(caplog, short_rig):
    from identification import identify

    lines: list[str] = []
    with caplog.at_level(logging.INFO):
        cal = identify(short_rig.manifest, progress=lines.append)      # a path: read here
    assert cal.fit.success
    logged = [r.getMessage() for r in _records(caplog, "identification")]
    by = {r.name for r in _records(caplog, "identification")}
    # each step from the module that does it: the steps, the fit's iterations, the noise search
    assert {"identification.identify", "identification._shooting_solve", "identification.noise"} <= by
    assert any(m.startswith("geometric calibration: pivot") for m in logged)
    assert any(" iter " in m and "cost" in m for m in logged)
    assert any("process noise: sweep 2/2" in m for m in logged)
    assert logged == lines     # the callable gets every line, and logging has each once
    caplog.clear()
    with caplog.at_level(logging.DEBUG):
        identify(short_rig.manifest, progress=False, process_noise=False)
    assert _records(caplog, "identification") == []       # False: silent


def test_progress_true_shows_a_bar_and_moves_the_lines_to_debug(capsys, caplog, sample_calibration):
    import mhe
    from pendulum_rig import read_trial

    log = read_trial(ROOT / "data" / "sample" / "coupled_holdout.c3d")
    with caplog.at_level(logging.DEBUG):
        mhe.estimate(log, sample_calibration, method="ekf", progress=True)
    err = capsys.readouterr().err
    assert "ekf: 100%" in err and "6001/6001" in err      # tqdm's bar, on stderr
    levels = {r.levelno for r in _records(caplog, "pendulum_rig.kalman")}
    assert levels == {logging.DEBUG}                        # the bar says it: the lines are debug


def test_a_bar_where_a_person_watches_a_terminal_or_a_notebook(monkeypatch):
    from pendulum_rig.progress import wants_bar, watching

    class Stream:
        def __init__(self, tty):
            self.tty = tty

        def isatty(self):
            return self.tty

        def write(self, text):
            return len(text)

        def flush(self):
            pass

    monkeypatch.setattr(sys, "stderr", Stream(False))
    monkeypatch.delitem(sys.modules, "IPython", raising=False)
    assert not watching() and not wants_bar(None) and wants_bar(True) and not wants_bar(False)
    assert not wants_bar(print)                         # a callable takes the lines instead
    monkeypatch.setattr(sys, "stderr", Stream(True))
    assert watching() and wants_bar(None)
    monkeypatch.setattr(sys, "stderr", Stream(False))

    class ZMQInteractiveShell:                          # what a Jupyter kernel's get_ipython() returns
        pass

    ipython = types.ModuleType("IPython")
    ipython.get_ipython = ZMQInteractiveShell           # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "IPython", ipython)
    assert watching()


def test_identify_shows_a_bar_over_its_steps(capsys, short_rig):
    from identification import identify
    from pendulum_rig import read_rig

    identify(read_rig(short_rig.manifest), progress=True)
    err = capsys.readouterr().err
    # tqdm's bar over the four steps, named by the running one, ending at 4/4
    assert "identify: process noise" in err and "4/4" in err and "100%" in err


def test_the_command_line_sets_the_levels(capsys, sample_calibration_json, tmp_path):
    from mhe.cli import LOGGERS, main

    trial = str(ROOT / "data" / "sample" / "coupled_holdout.c3d")
    argv = ["estimate", trial, "--calibration", str(sample_calibration_json), "--method", "ekf"]
    assert main([*argv, "--out", str(tmp_path / "a.csv")]) == 0
    out = capsys.readouterr().out
    assert "ekf: 100 % (6,001 of 6,001 frames)" in out        # INFO: the progress line on stdout
    assert main([*argv, "--out", str(tmp_path / "b.csv"), "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    for name in LOGGERS:                                        # the handler is gone after the command
        assert logging.getLogger(name).handlers == [] and logging.getLogger(name).level == logging.NOTSET

def test_on_a_terminal_the_bar_replaces_the_lines_and_v_shows_them(capsys, monkeypatch, sample_calibration_json,
                                                                    tmp_path):
    import pendulum_rig.progress
    from mhe.cli import main

    monkeypatch.setattr(pendulum_rig.progress, "watching", lambda: True)    # stderr a terminal
    trial = str(ROOT / "data" / "sample" / "coupled_holdout.c3d")
    argv = ["estimate", trial, "--calibration", str(sample_calibration_json), "--method", "ekf"]
    assert main([*argv, "--out", str(tmp_path / "a.csv")]) == 0
    out, err = capsys.readouterr()
    assert "6001/6001" in err and "ekf: 100 %" not in out         # the bar; its lines are debug
    assert main([*argv, "--out", str(tmp_path / "b.csv"), "-v"]) == 0
    out, err = capsys.readouterr()
    assert "6001/6001" in err and "ekf: 100 % (6,001 of 6,001 frames)" in out


@pytest.mark.parametrize("seed", [61])
def test_estimate_takes_paths_as_it_takes_objects_on_a_drawn_rig(seed, tmp_path):
    # a rig drawn from wide ranges (geometry, yaw, friction, rate, noise): the log, the calibration
    # and the rig given as paths give the same estimate as the loaded objects, bit for bit
    import mhe
    from pendulum_rig import read_rig

    rr, cal, holdout = drawn_rig(seed, tmp_path / "rig")
    cal_path = cal.write_json(tmp_path / "calibration.json")
    by_object = mhe.estimate(holdout, cal, method="ekf", rig=read_rig(tmp_path / "rig" / "rig.toml"))
    by_path = mhe.estimate(str(tmp_path / "rig" / "coupled_holdout.c3d"), cal_path, method="ekf",
                           rig=tmp_path / "rig" / "rig.toml")
    np.testing.assert_array_equal(by_path.x, by_object.x)    # the same inputs: the same arithmetic


def test_a_wrong_type_is_a_type_error_naming_the_argument(sample_calibration):
    import mhe
    from identification import identify
    from pendulum_rig import read_trial

    log = read_trial(ROOT / "data" / "sample" / "coupled_holdout.c3d")
    with pytest.raises(TypeError, match=r"^estimate: calibration: expected an identification.Calibration or "
                                        r"the path of a calibration.json, found dict$"):
        mhe.estimate(log, {"alpha": 0.07})
    with pytest.raises(TypeError, match=r"^estimate: trial: expected a pendulum_rig.Trial or the path"):
        mhe.estimate(np.zeros((10, 3)), sample_calibration)
    with pytest.raises(TypeError, match=r"^estimate: rig: expected a pendulum_rig.Rig"):
        mhe.estimate(log, sample_calibration, rig=3)
    with pytest.raises(TypeError, match=r"^identify: rig: expected a pendulum_rig.Rig or the path of a rig "
                                        r"manifest \(.toml\), found list$"):
        identify([1, 2])
    # a path that is not a file is the readers' one-line DataError, naming it
    from pendulum_rig import DataError

    with pytest.raises(DataError, match=r"nope\.json"):
        mhe.estimate(log, "nope.json")
