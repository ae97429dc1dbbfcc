"""OpenSim 4.6 itself reads every row and column of the project's .mot and .trc files, and the project
reads OpenSim's own TRC, STO and MOT files.

OpenSim runs in a child process (tests/_opensim_child.py): its wheel carries a CasADi library of the
same name as CasADi's wheel, so a process that has imported CasADi (the project; this test process)
cannot load OpenSim, nor the other way round. The module is skipped when OpenSim is not installed
(``pip install ".[test]"`` installs it); an OpenSim that is installed but fails in the child fails
the tests, with its log.
"""

import dataclasses
import importlib.util
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

if importlib.util.find_spec("opensim") is None:   # importorskip's rule, without importing it here
    pytest.skip("opensim is not installed (pip install opensim)", allow_module_level=True)

from identification import ProcessNoise
from mhe import METHODS, MHEOptions, WindowOptions, estimate, parameter_prior_std, write_estimate
from mhe.estimate import csv_frame
from mhe.synthetic import truth_calibration
from pendulum_rig import Geometry, NondimensionalParameters, Trial, read_mot, read_trial, write_trc

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data" / "sample"


class OpenSim:
    """The child process: ``osim(op, **fields)`` -> its answer, or the test fails naming OpenSim's error."""

    def __init__(self, log: Path):
        self.log_path = log
        self.log = open(log, "w")
        # cwd: OpenSim writes its own opensim.log into the working directory
        self.proc = subprocess.Popen([sys.executable, str(ROOT / "tests" / "_opensim_child.py")], cwd=log.parent,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log, text=True)

    def __call__(self, op: str, **fields):
        self.proc.stdin.write(json.dumps({"op": op, **fields}) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            pytest.fail(f"the OpenSim child ended: {self.log_path.read_text()[-2000:]}")
        answer = json.loads(line)
        if "error" in answer:
            pytest.fail(f"OpenSim {op} {fields.get('path', '')}: {answer['error']}")
        return answer["ok"]

    def close(self):
        self.proc.stdin.close()        # the child's loop ends at the end of its input
        self.proc.wait(timeout=30)
        self.proc.stdout.close()
        self.log.close()


@pytest.fixture(scope="module")
def osim(tmp_path_factory):
    child = OpenSim(tmp_path_factory.mktemp("opensim") / "child.log")
    yield child
    child.close()


@pytest.fixture(scope="module")
def calibration():
    """The sample rig's truth as a calibration (no identification): truth.json's parameters and geometry,
    the process-noise level the sample's identification chooses (q about (1.06e-4, 1.05e-6))."""
    truth = json.loads((SAMPLE / "truth.json").read_text())
    g = truth["geometry"]
    geometry = Geometry(**{k: (tuple(v) if k == "pivot_mm" else v) for k, v in g.items()
                           if k not in ("plane_u", "plane_normal")})
    drawn = SimpleNamespace(seed=0, nondimensional=NondimensionalParameters(**truth["nondimensional"]),
                            options=SimpleNamespace(geometry=geometry, noise_mm=truth["noise"]["marker_sigma_mm"]))
    return dataclasses.replace(truth_calibration(drawn), process_noise=ProcessNoise(q=(1e-4, 1e-6)))


def _damaged(trial: Trial, gaps, spikes, absurd) -> Trial:
    """The trial with its slider marker missing on ``gaps`` (frame slices), ``spikes`` frames 40 mm
    off (outliers, about 270 noise std) and ``absurd`` frames at 2e7 mm (beyond ABSURD_MM)."""
    y = trial.marker("SLIDER").copy()
    for g in gaps:
        y[g] = np.nan
    y[list(spikes), 0] += 40.0
    y[list(absurd)] = 2e7
    return dataclasses.replace(trial, markers={**trial.markers, "SLIDER": y})


@pytest.fixture(scope="module")
def short_trial():
    """The sample's held-out trial, its first 2.5 s: dropouts at the start, in the middle and at the
    end, three outliers and one absurd frame."""
    trial = read_trial(SAMPLE / "coupled_holdout.c3d").select(stop_s=2.5)
    return _damaged(trial, gaps=[slice(0, 3), slice(80, 110), slice(245, 251)], spikes=[150, 151, 200], absurd=[60])


def _expected_mot(result):
    """What write_estimate's .mot holds: labels (time first) and values (angles in degrees, status by
    its label), from estimate.csv's table."""
    f = csv_frame(result)
    names = {"time_s": "time", "theta_rad": "theta", "theta_dot_rad_s": "theta_dot", "theta_std_rad": "theta_std"}
    labels = [names.get(c, c) for c in f.columns]
    numbers = f.drop(columns="status").astype(float)
    for c in ("theta_rad", "theta_dot_rad_s", "theta_std_rad"):
        numbers[c] = np.degrees(numbers[c])
    return labels, numbers, f["status"].to_numpy()


def _check_read_back(path, result, answer, meta):
    """OpenSim's ``answer`` (labels, time, data) is what was written: same rows, same columns, the
    same values to %.9g (relative 5e-9), NaN where NaN was written; the status codes name the statuses."""
    labels, numbers, status = _expected_mot(result)
    assert answer["rows"] == len(numbers) and answer["labels"] == labels
    got = np.column_stack([answer["time"], np.array(answer["data"], dtype=float).reshape(len(numbers), -1)])
    j = labels.index("status")
    expected = numbers.to_numpy()
    # %.9g written: relative 5e-9 (half a unit of the 9th significant digit), exact zeros and NaN
    np.testing.assert_allclose(np.delete(got, j, axis=1), expected, rtol=5e-9, atol=0)
    legend = {int(k.removeprefix("status_")): v for k, v in meta.items() if k.startswith("status_")}
    assert legend[0] == "ok" and [legend[int(c)] for c in got[:, j]] == list(status)
    # the project reads the same numbers OpenSim read, exactly (both parse the same decimal text)
    mine = read_mot(path)
    np.testing.assert_array_equal(np.column_stack([mine.index, mine.to_numpy()]), got)


CASES = [(m, None) for m in METHODS] + [("mhe", ("mu",))]


@pytest.mark.parametrize("method, params", CASES, ids=[m + ("+" + ",".join(p) if p else "") for m, p in CASES])
def test_every_estimate_mot_reads_whole_in_opensim(osim, tmp_path, short_trial, calibration, method, params):
    options = None if params is None else MHEOptions(
        window=WindowOptions(estimate=params, prior_std=parameter_prior_std(calibration, params)))
    result = estimate(short_trial, calibration, method=method, options=options)
    frame = csv_frame(result)
    # the case has what it claims: NaN cells, outliers, the parameter's column
    assert frame.isna().any(axis=None) and result.n_outliers >= 1
    assert [c for c in frame.columns if c.endswith("_estimate")] == [f"{n}_estimate" for n in params or ()]
    path = str(write_estimate(result, tmp_path / f"{method}.mot"))
    storage, table, adapter = osim("storage", path=path), osim("table", path=path), osim("adapter", path=path)
    _check_read_back(path, result, storage, table["meta"])
    _check_read_back(path, result, table, table["meta"])
    assert storage["in_degrees"] and storage["name"] == method and table["meta"]["inDegrees"] == "yes"
    # the STOFileAdapter (the one OpenSim registers for .mot): every row, every column, the same metadata
    assert adapter["rows"] == table["rows"] and adapter["labels"] == table["labels"][1:]
    assert adapter["meta"] == table["meta"]
    # the header as intended: the counts and the legend as keys, the free text in "header", no stray keys
    assert set(table["meta"]) == {"header", "inDegrees", "nRows", "nColumns"} | {
        f"status_{i}" for i in range(len(set(frame["status"])))}
    assert table["meta"]["nRows"] == str(len(frame)) and table["meta"]["header"].startswith(method + "\n")


def test_a_seeded_random_damaged_trial_reads_whole_in_opensim(osim, tmp_path, calibration):
    rng = np.random.default_rng(2026)
    trial = read_trial(SAMPLE / "coupled_holdout.c3d").select(start_s=3.0, stop_s=5.0)
    T = trial.n_frames
    for case in range(3):
        starts = rng.integers(0, T - 5, size=int(rng.integers(1, 5)))
        gaps = [slice(int(s), int(s + rng.integers(1, 25))) for s in starts]
        spikes = [int(k) for k in rng.choice(T, size=int(rng.integers(1, 4)), replace=False)]
        damaged = _damaged(trial, gaps, spikes, absurd=[int(rng.integers(0, T))])
        method = str(rng.choice(["ekf", "ukf", "geometric", "lowpass"]))
        result = estimate(damaged, calibration, method=method)
        path = str(write_estimate(result, tmp_path / f"random{case}.mot"))
        table = osim("table", path=path)
        _check_read_back(path, result, osim("storage", path=path), table["meta"])
        _check_read_back(path, result, table, table["meta"])


def _marker_trial(rng, n_markers, gaps, *, frames=300, rate_hz=100.0):
    """``n_markers`` markers of random coordinates (mm, about 1 m), missing on ``gaps``
    ({marker index: [frame slices]})."""
    markers = {}
    for j in range(n_markers):
        xyz = rng.uniform(-1500.0, 1500.0, size=(frames, 3))
        for g in gaps.get(j, []):
            xyz[g] = np.nan
        markers[f"M{j + 1}"] = xyz
    return Trial(time_s=np.arange(frames) / rate_hz, markers=markers, rate_hz=rate_hz, name="markers")


def _check_trc(osim, path, trial, unit):
    """OpenSim's TimeSeriesTableVec3 and TRCFileAdapter read every row and marker of ``path`` with the
    trial's values (mm to 4 decimals, m to 7: 5e-5 mm), NaN where the marker is missing."""
    scale = {"mm": 1.0, "m": 1e-3}[unit]
    vec3, adapter = osim("vec3", path=str(path)), osim("adapter", path=str(path))
    names = list(trial.marker_names)
    assert vec3["rows"] == adapter["rows"] == trial.n_frames
    assert vec3["labels"] == adapter["labels"] == names
    assert adapter["meta"]["Units"] == unit and float(adapter["meta"]["DataRate"]) == trial.rate_hz
    # times written with 6 decimals: 5e-7 s
    np.testing.assert_allclose(vec3["time"], trial.time_s, rtol=0, atol=5e-7)
    got = np.array(vec3["data"], dtype=float).reshape(trial.n_frames, 3 * len(names)) / scale
    want = np.column_stack([trial.marker(n) for n in names])
    # 4 decimals in mm (7 in m) written: 5e-5 mm, plus the float slack of values up to 1.5e3 mm (1e-9)
    np.testing.assert_allclose(got, want, rtol=0, atol=5e-5 + 1e-9)


TRC_CASES = {
    "one marker": (1, {0: [slice(100, 140)]}),
    "gap in the first marker": (3, {0: [slice(0, 10), slice(150, 160)]}),
    "gap in a middle marker": (3, {1: [slice(50, 80)]}),
    "gap in the last marker": (3, {2: [slice(120, 130), slice(290, 300)]}),
    "five markers": (5, {0: [slice(0, 5)], 2: [slice(10, 40)], 4: [slice(295, 300)]}),
}


@pytest.mark.parametrize("unit", ["mm", "m"])
@pytest.mark.parametrize("case", TRC_CASES)
def test_every_trc_reads_whole_in_opensim(osim, tmp_path, case, unit):
    n, gaps = TRC_CASES[case]
    trial = _marker_trial(np.random.default_rng(5), n, gaps)
    path = write_trc(trial, tmp_path / "m.trc", length_unit=unit)
    _check_trc(osim, path, trial, unit)
    back = read_trial(path)          # and the project reads what it wrote, to the same precision
    for name in trial.marker_names:
        np.testing.assert_allclose(back.marker(name), trial.marker(name), rtol=0, atol=5e-5 + 1e-9)


def test_a_seeded_random_trc_reads_whole_in_opensim(osim, tmp_path):
    rng = np.random.default_rng(44)
    for case in range(4):
        n, frames = int(rng.integers(1, 7)), int(rng.integers(20, 400))
        gaps = {int(j): [slice(int(s), int(s + rng.integers(1, 30)))
                         for s in rng.integers(0, frames, size=int(rng.integers(1, 4)))]
                for j in rng.choice(n, size=int(rng.integers(1, n + 1)), replace=False)}
        trial = _marker_trial(rng, n, gaps, frames=frames, rate_hz=float(rng.choice([50.0, 100.0, 250.0])))
        _check_trc(osim, write_trc(trial, tmp_path / f"r{case}.trc"), trial, "mm")


@pytest.mark.parametrize("unit, negative_nan", [("mm", False), ("m", True)])
def test_an_opensim_written_trc_reads_as_a_trial(osim, tmp_path, unit, negative_nan):
    trial = _marker_trial(np.random.default_rng(8), 3, {0: [slice(0, 4)], 2: [slice(200, 300)]})
    scale = {"mm": 1.0, "m": 1e-3}[unit]
    data = np.column_stack([trial.marker(n) * scale for n in trial.marker_names])
    path = tmp_path / "opensim.trc"
    osim("write_trc", path=str(path), time=trial.time_s.tolist(), labels=list(trial.marker_names),
         data=data.tolist(), meta={"DataRate": "100", "Units": unit}, negative_nan=negative_nan)
    assert ("-nan" in path.read_text()) == negative_nan
    back = read_trial(path)
    assert back.marker_names == trial.marker_names and back.rate_hz == 100.0 and back.n_frames == trial.n_frames
    # OpenSim writes 16 significant digits: times and values to relative 5e-16, 1e-15 with m -> mm
    np.testing.assert_allclose(back.time_s, trial.time_s, rtol=1e-15, atol=0)
    for name in trial.marker_names:
        np.testing.assert_allclose(back.marker(name), trial.marker(name), rtol=1e-15, atol=0)


def _random_table(rng, rows, cols):
    data = rng.normal(scale=50.0, size=(rows, cols))
    data[rng.random(data.shape) < 0.15] = np.nan
    return np.arange(rows) / 100.0, data


@pytest.mark.parametrize("suffix", [".sto", ".mot"])
def test_opensim_written_sto_and_mot_read_with_read_mot(osim, tmp_path, suffix):
    rng = np.random.default_rng(11)
    time_s, data = _random_table(rng, 120, 4)
    labels = ["knee_angle", "hip_flexion", "ankle", "force"]
    path = tmp_path / f"opensim{suffix}"
    osim("write_sto", path=str(path), time=time_s.tolist(), labels=labels, data=data.tolist(),
         meta={"inDegrees": "yes", "source": "a test"}, negative_nan=(suffix == ".mot"))
    df = read_mot(path)
    assert list(df.columns) == labels and df.index.name == "time_s" and len(df) == 120
    assert df.attrs["inDegrees"] == "yes" and df.attrs["source"] == "a test" and df.attrs["version"] == "3"
    # OpenSim writes 16 significant digits: relative 5e-16 (1e-15 with margin), NaN where NaN was written
    np.testing.assert_allclose(df.index, time_s, rtol=1e-15, atol=0)
    np.testing.assert_allclose(df.to_numpy(), data, rtol=1e-15, atol=0)

    # Storage.print (version 1, "%16.8f"-like cells, nan): read_mot reads what OpenSim's Storage cannot
    printed = tmp_path / f"printed{suffix}"
    osim("print_storage", source=str(path), path=str(printed), in_degrees=True)
    old = read_mot(printed)
    assert old.attrs["version"] == "1" and old.attrs["inDegrees"] == "yes" and list(old.columns) == labels
    # 8 decimals written: 5e-9 absolute (values below 1e3), NaN kept
    np.testing.assert_allclose(old.to_numpy(), data, rtol=0, atol=5e-9 + 1e-12)
    np.testing.assert_allclose(old.index, time_s, rtol=0, atol=5e-9)
