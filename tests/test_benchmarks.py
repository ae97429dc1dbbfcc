"""Every ``scripts/bench_*.py`` runs with ``--quick`` to its table, in a fresh process and folder.

Each benchmark is run as a user would (``python scripts/bench_X.py --quick``, in a temporary working
folder, the repository on ``PYTHONPATH``); the checks: exit status 0, its table's header printed, no
traceback and no row that crashed, and a row that does not apply says "skipped" and why. The
benchmarks that would identify the sample rig first are given its calibration (the session's
``sample_calibration_json``, shared with the other tests) so that each run takes seconds.

All slow: the scripts, not the library, and their quick runs total 80-135 s on 2 cores (bench_batch's
alone about 30 s: three pools of worker processes), so .ci/run runs them in its slow step after the
README's test command.
"""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"

#: a benchmark's table header (a regular expression matched against each line of its output)
HEADERS = {
    "bench_batch": r"^run\s+wall s\s+ratio$",
    "bench_identify": r"^rig \| solver \| runs \| build s \| solve s \|",
    "bench_loss": r"^method\s+loss\s+log\s+med ms\s+p95 ms",
    "bench_mhe": r"^method\s+solver\s+N\s+med ms\s+p95 ms",
    "bench_resources": r"^\s+method\s+read s\s+estimate s\s+write s",
    "bench_stream": r"^\| run \| frames sent \| estimated \|",
}
#: bench_identify's line of a run that identified the rig
SOLVED = r"^  {name} +run 1/1 .*; (Solve_Succeeded|Solved_To_Acceptable_Level)"
#: what a row that crashed prints (a traceback goes to stdout inside the scripts' own handlers)
CRASHED = re.compile(r"Traceback|FAILED|baseline failed|failed \(exit")


def run_quick(name: str, folder: Path, *args: str, pythonpath: tuple = ()) -> subprocess.CompletedProcess:
    """``python scripts/<name>.py --quick *args`` in ``folder``; ``pythonpath`` goes before the repository."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([*map(str, pythonpath), str(ROOT)]), "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, str(SCRIPTS / f"{name}.py"), "--quick", *args], cwd=folder, env=env,
                          capture_output=True, text=True, timeout=900, check=False)


def check_ran(name: str, proc: subprocess.CompletedProcess) -> None:
    """Exit 0, the header printed, nothing crashed."""
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert any(re.search(HEADERS[name], line) for line in proc.stdout.splitlines()), proc.stdout[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert not CRASHED.search(proc.stdout), CRASHED.search(proc.stdout).group(0)


def test_every_benchmark_is_covered():
    assert sorted(p.stem for p in SCRIPTS.glob("bench_*.py")) == sorted(HEADERS)


@pytest.mark.parametrize("name", ["bench_loss", "bench_resources", "bench_stream"])
def test_quick_with_the_sample_calibration(name, sample_calibration_json, tmp_path):
    check_ran(name, run_quick(name, tmp_path, "--calibration", str(sample_calibration_json)))


def test_bench_mhe_quick_lists_do_mpc_as_skipped_with_the_reason(sample_calibration_json, tmp_path):
    # do-mpc hidden whether it is installed or not: a module of that name that refuses to import
    hide = tmp_path / "hide"
    hide.mkdir()
    (hide / "do_mpc.py").write_text("raise ImportError('hidden by the test')\n")
    proc = run_quick("bench_mhe", tmp_path, "--calibration", str(sample_calibration_json), pythonpath=(hide,))
    check_ran("bench_mhe", proc)
    lines = proc.stdout.splitlines()
    first = next(i for i, line in enumerate(lines) if re.search(HEADERS["bench_mhe"], line)) + 2  # past the ----
    last = next(i for i in range(first, len(lines)) if lines[i].startswith("med/p95"))
    rows = {" ".join(line.split()[:2]): line for line in lines[first:last]}       # method and solver
    assert rows["do-mpc ipopt"].endswith("skipped: do-mpc not importable (ImportError: hidden by the test; "
                                         "pip install '.[bench]')")
    # every window solver has its row, ipopt and sqpmethod on the Python engine (listed as mhe)
    assert {"mhe gauss-newton", "mhe-frame gauss-newton", "mhe-py gauss-newton", "mhe rti", "mhe ipopt",
            "mhe sqpmethod"} <= set(rows)
    assert all(line.endswith(" ok") for key, line in rows.items() if key != "do-mpc ipopt")
    assert "-> not measured" in proc.stdout


def test_bench_identify_quick_runs_the_baseline_revision_on_its_own_packages(tmp_path):
    has_rev = subprocess.run(["git", "-C", str(ROOT), "cat-file", "-e", "3b6803a^{commit}"], capture_output=True,
                             check=False).returncode == 0
    if not has_rev:
        pytest.skip("no git history here (revision 3b6803a)")
    proc = run_quick("bench_identify", tmp_path)
    check_ran("bench_identify", proc)
    assert "old: revision 3b6803a (IPOPT, built eagerly), its own packages in a child process" in proc.stdout
    assert re.search(SOLVED.format(name="old"), proc.stdout, re.M)
    assert re.search(r"^short 100 Hz \| old \| 1 \| \d", proc.stdout, re.M)
    assert "identified parameters, old vs new" in proc.stdout


def test_bench_identify_quick_without_the_baseline_revision_says_why(tmp_path):
    proc = run_quick("bench_identify", tmp_path, "--baseline", "0000000")
    check_ran("bench_identify", proc)
    assert "(git revision 0000000 not available: git archive 0000000: " in proc.stdout
    assert "'old' is the in-tree solver='ipopt')" in proc.stdout
    assert re.search(SOLVED.format(name="new"), proc.stdout, re.M)
    assert re.search(SOLVED.format(name="old"), proc.stdout, re.M)
    assert re.search(r"^short 100 Hz \| old \| 1 \| \d", proc.stdout, re.M)


#: bench_identify --hard's phase table header, with --quick (no --warm: one column of seconds)
HARD_HEADER = r"^rig \| what makes it hard \| phase \| cold s$"


# about 30 s unloaded (3.5 min at load 5): three short rigs, each identified by the CLI with a cold compile cache
def test_bench_identify_hard_quick_identifies_one_rig_of_each_family_in_a_child(tmp_path):
    proc = run_quick("bench_identify", tmp_path, "--hard")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr and not CRASHED.search(proc.stdout), proc.stdout[-3000:]
    assert re.search(HARD_HEADER, proc.stdout, re.M), proc.stdout[-3000:]
    for rig in ("200hz-s0", "heavy-s0", "slow-s0"):
        # its phases from the written calibration, the rest, and the total wall time with the load
        assert re.search(rf"^{rig} \| [^|]+ \| fit eps=1e-03 \| \d+\.\d\d$", proc.stdout, re.M), rig
        assert re.search(rf"^{rig} \| [^|]+ \| process start-up \+ rest \| -?\d+\.\d\d$", proc.stdout, re.M)
        total = rf"^{rig} \| [^|]+ \| total wall \| \d+\.\d\d \| goal < 60 s: .*; CPU \d.*; load before/after \d"
        assert re.search(total, proc.stdout, re.M), rig
    assert "sample: skipped (--quick" in proc.stdout
    assert "heavy-s0: " in proc.stdout and "no encoder" in proc.stdout


# 30-40 s: three pools of worker processes start (2 + 1 + 2), each importing the package
def test_bench_batch_quick(tmp_path):
    proc = run_quick("bench_batch", tmp_path)
    check_ran("bench_batch", proc)
    assert "tables of serial and LocalCluster equal (theta RMSE to 1e-9): True" in proc.stdout
