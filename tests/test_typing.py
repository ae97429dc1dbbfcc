"""Typed and linted (issue 20): ``python -m mypy`` (the configuration in pyproject.toml) finds
nothing; a user's ``mypy --strict`` code through ``pendulum_mhe`` sees the project's own types,
not ``Any``; ``python -m ruff check .`` finds nothing."""

import importlib.util
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: mypy's cache: the project's default folder, kept between runs. Cold, a whole run of the four
#: packages takes 35 s on an idle machine (two minutes on a loaded one); warm, about 1 s.
CACHE = ROOT / ".mypy_cache"

needs_mypy = pytest.mark.skipif(importlib.util.find_spec("mypy") is None, reason="mypy not installed")
#: the mypy runs are slow cold (35-120 s each); .ci/run runs them after its own `python -m mypy`
#: (the cache then warm), with the other slow checks
slow_mypy = pytest.mark.slow


def _env() -> dict:
    """This checkout's packages first (not another copy installed in the environment)."""
    path = os.environ.get("PYTHONPATH")
    return {**os.environ, "PYTHONPATH": str(ROOT) + (os.pathsep + path if path else "")}


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], cwd=cwd, env=_env(), capture_output=True, text=True,
                          timeout=900, check=False)


@slow_mypy
@needs_mypy
def test_mypy_with_the_project_s_configuration_finds_nothing():
    run = _run("mypy", cwd=ROOT)                      # no arguments: [tool.mypy] names the packages
    assert run.returncode == 0, run.stdout + run.stderr
    assert "Success: no issues found" in run.stdout, run.stdout


USER_CODE = """\
from pathlib import Path

import numpy as np
import pandas as pd

import pendulum_mhe as pm

rig = pm.read_rig(pm.sample_path("rig.toml"))
cal = pm.identify(rig, method="classical", process_noise=False)
log = pm.read_trial(pm.sample_path("coupled_holdout.c3d"))
res = pm.estimate(log, cal, rig=rig, options=pm.MHEOptions(horizon=10))
table: pd.DataFrame = res.to_frame()
written: Path = pm.write_estimate(res, Path("estimate.csv"))
theta: np.ndarray = res["theta_rad"]
omega_s: float = cal.parameters.omega_s
sigma_mm: float = cal.marker_sigma_mm
rate_hz: float = log.rate_hz
reveal_type(rig)
reveal_type(cal)
reveal_type(log)
reveal_type(res)
reveal_type(cal.geometry)
reveal_type(cal.fit)
reveal_type(res.to_frame())
reveal_type(res.outlier)
reveal_type(pm.write_estimate(res, "estimate.mot"))
"""

REVEALED = ["pendulum_rig.manifest.Rig", "identification.result.Calibration", "pendulum_rig._trial_type.Trial",
            "mhe.result.EstimateResult", "pendulum_rig.geometry.Geometry", "identification.result.FitInfo",
            "pandas.core.frame.DataFrame", "numpy.ndarray[", "pathlib."]


def _docstring_example() -> str:
    """The code block of ``pendulum_mhe``'s docstring (the three verbs)."""
    import pendulum_mhe

    lines = []
    for line in pendulum_mhe.__doc__.split("::\n\n", 1)[1].splitlines():
        if line.strip() and not line.startswith("    "):
            break
        lines.append(line)
    return textwrap.dedent("\n".join(lines)).strip() + "\n"


@slow_mypy
@needs_mypy
def test_a_user_s_strict_code_sees_the_project_s_types(tmp_path):
    # type-checked only (never run): every call and result of the users' one import is typed; the
    # docstring's example too (it once passed a path where estimate() takes a Trial)
    (tmp_path / "user.py").write_text(USER_CODE)
    (tmp_path / "example.py").write_text(_docstring_example())
    (tmp_path / "mypy.ini").write_text("[mypy]\n")     # this folder's: no other configuration applies
    run = _run("mypy", "--strict", "--cache-dir", str(CACHE / "user-strict"), "user.py", "example.py", cwd=tmp_path)
    out = run.stdout + run.stderr
    assert run.returncode == 0 and "error:" not in out, out
    revealed = [line.split('Revealed type is "', 1)[1].rstrip('"') for line in run.stdout.splitlines()
                if "Revealed type is" in line]
    assert len(revealed) == len(REVEALED), out
    for got, want in zip(revealed, REVEALED, strict=True):
        assert got.startswith(want), (got, want)           # (pathlib.Path: pathlib._local.Path on 3.13)
        assert "Any" not in got.split("[", 1)[0], got


@pytest.mark.skipif(importlib.util.find_spec("ruff") is None, reason="ruff not installed")
def test_ruff_finds_nothing():
    run = _run("ruff", "check", ".", cwd=ROOT)
    assert run.returncode == 0, run.stdout + run.stderr

