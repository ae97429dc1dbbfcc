"""The package as the ecosystem expects it: metadata, the users' one import, the sample in the
wheel, and the extras (a command whose extra is missing is one line naming the pip install).

The wheel itself, built and installed into a fresh virtual environment, is tests/test_wheel.py
(slow; .ci/run runs it as its last step)."""

import fnmatch
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
#: every module of both extras: blocked in a child process as if they were not installed
EXTRA_MODULES = ("dask", "distributed", "pyarrow", "jinja2", "pylsl")


def _without_extras(code: str, *, tmp_path: Path) -> subprocess.CompletedProcess:
    """Run `code` in a fresh interpreter in which the extras' modules cannot be imported
    (``sys.modules[name] = None`` makes ``import name`` raise ImportError, as when not installed)."""
    prelude = f"import sys\nsys.modules.update(dict.fromkeys({EXTRA_MODULES!r}))\n"
    return subprocess.run([sys.executable, "-c", prelude + code], cwd=tmp_path, capture_output=True, text=True,
                          env={"PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg", "PATH": "/usr/bin:/bin"}, timeout=300)


def test_metadata_is_what_the_ecosystem_expects():
    project = PYPROJECT["project"]
    assert project["license"] == "MIT" and project["license-files"] == ["LICENSE"]   # PEP 639
    assert "MIT License" in (ROOT / "LICENSE").read_text()
    # PEP 639: a license expression and a License :: classifier together are refused by setuptools
    assert not [c for c in project["classifiers"] if c.startswith("License ::")]
    assert "Typing :: Typed" in project["classifiers"] and project["requires-python"] == ">=3.11"
    assert project["readme"] == "README.md" and len(project["keywords"]) >= 5 and project["authors"]
    assert PYPROJECT["build-system"]["requires"] == ["setuptools>=77"]   # the first with PEP 639 license fields
    for package in ("pendulum_mhe", "pendulum_rig", "identification", "mhe"):
        assert (ROOT / package / "py.typed").is_file(), package
    assert PYPROJECT["tool"]["setuptools"]["package-data"]["*"] == ["py.typed"]


def test_the_core_dependencies_are_what_identify_and_estimate_need_and_the_rest_are_extras():
    from pendulum_rig.extras import EXTRAS

    names = {d.split(">")[0].split("[")[0].split("=")[0].strip().lower() for d in PYPROJECT["project"]["dependencies"]}
    assert names == {"casadi", "numpy", "scipy", "pandas", "matplotlib", "ezc3d", "tqdm"}
    extras = PYPROJECT["project"]["optional-dependencies"]
    batch = " ".join(extras["batch"])
    assert all(m in batch for m in ("dask[distributed", "pyarrow", "jinja2"))
    assert extras["lsl"] == ["pylsl>=1.16"] and extras["all"] == ["pendulum-mhe[batch,lsl]"]
    assert "pendulum-mhe[all]" in extras["test"]    # the README's test command installs everything
    # the check's modules are what the extras install (distributed comes with dask[distributed])
    assert EXTRAS == {"batch": ("dask", "distributed", "pyarrow", "jinja2"), "lsl": ("pylsl",)}


def test_every_file_of_the_sample_is_package_data_of_the_wheel():
    # a file added to data/sample but not matched here would be missing from the installed demo
    tool = PYPROJECT["tool"]["setuptools"]
    assert tool["package-dir"] == {"pendulum_rig.sample_data": "data/sample"}
    data = tool["package-data"]
    sample = ROOT / "data" / "sample"
    for path in sorted(p for p in sample.rglob("*") if p.is_file()):
        rel = path.relative_to(sample)
        package = ".".join(["pendulum_rig.sample_data", *rel.parts[:-1]])
        assert package in tool["packages"], f"{rel}: its folder is not a package of the wheel"
        assert any(fnmatch.fnmatch(rel.name, pattern) for pattern in data.get(package, [])), f"{rel}: not shipped"


def test_the_sample_is_found_from_the_package_and_names_a_missing_file():
    from pendulum_rig import DataError, read_rig
    from pendulum_rig.sample import SAMPLE_FILES, sample_dir, sample_path

    assert sample_dir() == (ROOT / "data" / "sample").resolve()   # a source checkout: the repository's
    for name in SAMPLE_FILES:
        assert sample_path(name).is_file(), name
    rig = read_rig(sample_path("rig.toml"))
    assert [t.kind for t in rig.trials] == ["locked", "slider", "coupled"]
    with pytest.raises(DataError, match=r"no_such\.c3d: sample data: expected a file of the sample rig"):
        sample_path("no_such.c3d")


def test_the_users_one_import_has_the_verbs_and_runs_as_the_command_line():
    import identification
    import mhe
    import pendulum_mhe as pm
    import pendulum_rig

    assert pm.identify is identification.identify and pm.estimate is mhe.estimate
    assert pm.read_trial is pendulum_rig.read_trial and pm.read_rig is pendulum_rig.read_rig
    for name in pm.__all__:
        assert hasattr(pm, name), name
    assert len(set(pm.__all__)) == len(pm.__all__)
    proc = subprocess.run([sys.executable, "-m", "pendulum_mhe", "inspect", str(pm.sample_path("rig.toml"))],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "coupled_decay.c3d" in proc.stdout, proc.stderr


@pytest.mark.parametrize("argv, extra", [
    (["batch", "rig.toml", "--out", "out"], "batch"),
    (["study", "--preset", "paper", "--vary", "noise_mm=0.1", "--seeds", "1", "--out", "out"], "batch"),
    (["stream", "--calibration", "cal.json", "--lsl-in", "X"], "lsl"),
    (["replay", "trial.c3d", "--lsl-out", "X"], "lsl"),
])
def test_a_command_whose_extra_is_missing_is_one_line_naming_the_pip_install(argv, extra, tmp_path, capsys,
                                                                              monkeypatch):
    # sys.modules[name] = None: what Python does for a package that cannot be imported (the extra's
    # modules are found without importing them, so none is loaded here)
    from mhe.cli import main

    for name in EXTRA_MODULES:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"pendulum-mhe: error: pendulum-mhe {argv[0]} needs the optional package")
    assert lines[0].endswith(f'pip install "pendulum-mhe[{extra}]"')
    assert not list(tmp_path.iterdir())   # found before anything was read or written


def test_without_the_extras_everything_else_works_and_the_library_calls_say_what_is_missing(
        tmp_path, sample_calibration_json):
    # estimation needs no extra: the sample's held-out log by the EKF (its identification is the
    # session's calibration, the same code); then the batch and LSL verbs raise MissingExtraError
    code = f"""
import numpy as np
import pendulum_mhe as pm

cal = pm.read_calibration({str(sample_calibration_json)!r})
log = pm.read_trial(pm.sample_path("coupled_holdout.c3d"))
res = pm.estimate(log, cal, method="ekf")
print("frames", len(res.time_s), "finite", int(np.isfinite(res["theta_rad"]).sum()))
for call in (lambda: pm.batch([pm.sample_path("rig.toml")], "out"), lambda: pm.replay(log, "X")):
    try:
        call()
    except pm.MissingExtraError as exc:
        print("missing:", exc)
print("loaded:", sorted(m for m in {EXTRA_MODULES!r} if sys.modules.get(m) is not None))
"""
    proc = _without_extras(code, tmp_path=tmp_path)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert lines[0] == "frames 6001 finite 6001"
    assert lines[1] == ('missing: a batch needs the optional packages dask, distributed, pyarrow, jinja2, '
                        'not installed: pip install "pendulum-mhe[batch]"')
    assert lines[2].startswith("missing: online estimation over LSL needs the optional package pylsl")
    assert lines[3] == "loaded: []"
    assert not (tmp_path / "out").exists()
