"""The wheel is the product: built from a clean copy of the repository, installed into a fresh
virtual environment with no extras, it runs its own demo from an empty folder, answers ``python -m
pendulum_mhe --version``, names the extra a command needs, and a user's mypy sees its types.

Slow (a wheel build, a fresh environment with casadi, pandas, matplotlib and ezc3d from the package
index, and the demo: 3-6 minutes on 2 cores), so it is left out of the README's test command;
``.ci/run`` runs it as its last step (``python -m pytest -m slow tests/test_wheel.py``).
"""

import os
import shutil
import subprocess
import sys
import tomllib
import venv
from pathlib import Path

import pandas as pd
import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
#: what is not the source: a copy without them is what a clean clone holds
NOT_SOURCE = (".git", ".venv", "build", "dist", "out", "*.egg-info", "__pycache__", ".pytest_cache",
              ".mypy_cache", ".ruff_cache")

#: a user's code against the installed package, checked by the user's mypy (strict): every name
#: typed, no "missing library stubs or py.typed marker", results not Any
USER_SNIPPET = '''\
from pathlib import Path

import pendulum_mhe as pm


def run(out: Path) -> float:
    rig = pm.read_rig(pm.sample_path("rig.toml"))
    cal = pm.identify(rig)
    log = pm.read_trial(pm.sample_path("coupled_holdout.c3d"))
    res = pm.estimate(log, cal, rig=rig)
    reveal_type(rig)
    reveal_type(cal)
    reveal_type(log)
    reveal_type(res)
    pm.write_estimate(res, out / "estimate.mot")
    options = pm.MHEOptions(horizon=30)
    print(options.horizon, pm.__version__, res.summary())
    return cal.marker_sigma_mm
'''


def _run(cmd, *, cwd, timeout=900, env=None) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env=env)
    assert proc.returncode == 0, f"{cmd}: exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A wheel built from a clean copy and installed (no extras) in a fresh virtual environment."""
    work = tmp_path_factory.mktemp("wheel")
    clean = work / "src"
    shutil.copytree(ROOT, clean, ignore=shutil.ignore_patterns(*NOT_SOURCE))
    dist = work / "dist"
    _run([sys.executable, "-m", "build", "--wheel", "--outdir", dist, clean], cwd=work)
    (wheel,) = dist.glob("pendulum_mhe-*.whl")
    env_dir = work / "venv"
    venv.EnvBuilder(with_pip=True, clear=True).create(env_dir)
    bin_dir = env_dir / ("Scripts" if os.name == "nt" else "bin")
    _run([bin_dir / "python", "-m", "pip", "install", "--quiet", wheel], cwd=work, timeout=1800)
    return bin_dir, wheel


def test_the_installed_wheel_runs_its_demo_from_an_empty_folder(installed, tmp_path):
    bin_dir, _ = installed
    empty = tmp_path / "anywhere"
    empty.mkdir()
    env = {**os.environ, "MPLBACKEND": "Agg"}
    env.pop("PYTHONPATH", None)   # the installed copy, nothing of the repository
    proc = _run([bin_dir / "pendulum-mhe", "demo", "--out", "out"], cwd=empty, env=env, timeout=1800)
    assert "site-packages" in proc.stdout and "demo done in" in proc.stdout   # the sample from package data
    out = empty / "out"
    assert (out / "calibration.json").is_file() and (out / "estimates" / "mhe.csv").is_file()
    acc = pd.read_csv(out / "report" / "accuracy.csv").set_index("method")
    # the sample's known answer (README: MHE 0.0027 deg against the encoder; the encoder's own
    # quantisation is 0.0016 deg, so 0.005 is a real estimate and 0.0015 a floor no estimator beats)
    assert 0.0015 < acc.loc["mhe", "rmse_deg"] < 0.005
    assert sorted(p.name for p in empty.iterdir()) == ["out"]   # nothing written outside --out


def test_the_installed_package_runs_as_python_m_and_names_missing_extras(installed, tmp_path):
    bin_dir, _ = installed
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["dynamic"]["version"]
    assert version == {"attr": "pendulum_rig.version.__version__"}
    from pendulum_rig.version import __version__

    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = _run([bin_dir / "python", "-m", "pendulum_mhe", "--version"], cwd=tmp_path, env=env)
    assert proc.stdout.strip() == f"pendulum-mhe {__version__}"
    proc = subprocess.run([bin_dir / "pendulum-mhe", "batch", "rig.toml", "--out", "o"], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert proc.stderr.strip().endswith('pip install "pendulum-mhe[batch]"') and proc.stderr.count("\n") == 1


def test_a_users_mypy_sees_the_installed_packages_types(installed, tmp_path):
    # the user's mypy (this environment's) pointed at the fresh environment, as PEP 561 describes
    pytest.importorskip("mypy")
    bin_dir, _ = installed
    (tmp_path / "user.py").write_text(USER_SNIPPET)
    proc = subprocess.run([sys.executable, "-m", "mypy", "--strict", "--no-incremental", "--python-executable",
                           bin_dir / "python", "user.py"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    out = proc.stdout
    assert "py.typed" not in out and "missing library stubs" not in out, out
    errors = [line for line in out.splitlines() if ": error:" in line]
    assert errors == [], out
    revealed = [line.split("Revealed type is ", 1)[1] for line in out.splitlines() if "Revealed type is" in line]
    assert revealed == ['"pendulum_rig.manifest.Rig"', '"identification.result.Calibration"',
                        '"pendulum_rig._trial_type.Trial"', '"mhe.result.EstimateResult"'], out
