"""Full disks and file-system limits lose nothing (issue 21).

Every writer writes to a temporary file checked before its rename
(:mod:`pendulum_rig.atomic`); a full disk, a quota, a file-size limit, a name
too long, a read-only file system or a missing permission ends in one
:class:`OutputError` line naming the file and the cause (the command line:
exit 2), with nothing left behind and an existing file byte for byte as it was.
The systems' refusals are met three ways:

* fault injection (always runs): the raw file under every writer's buffer
  raises ``OSError(errno)`` at its opening, at the first write or half-way
  through the file; ezc3d (C++, its writes out of Python's reach) is made to
  stop short without a word, which is what it does on a full disk;
* ``RLIMIT_FSIZE`` in a child process: the kernel's EFBIG, for every writer;
* a real tmpfs (``mount -t tmpfs -o size=...``, skipped with the reason when it
  cannot be mounted, as in an unprivileged container): the kernel's ENOSPC and
  EROFS, the command-line runs of ``simulate --formats c3d,csv,trc``,
  ``estimate --report`` and ``identify``.

Names: a file name of 234-255 bytes (the temporary name is cut to NAME_MAX)
writes; one over NAME_MAX, or a path over PATH_MAX, is refused before any work.
"""

from __future__ import annotations

import builtins
import errno
import io
import json
import os
import pickle
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pendulum_rig import DataError, atomic
from pendulum_rig.errors import OutputError
from conftest import stream_rows

TESTS = Path(__file__).resolve().parent
REPORT_FILES = ("accuracy.csv", "accuracy.txt", "per_cycle.csv", "estimate_over_reference.png", "error.png",
                "error_per_cycle.png")
OLD = b"the file of an earlier run\n"
PAGE = 4096   # tmpfs allocates pages: the unit of its free space

#: The known words of each cause: errno name -> (expected, found), as OutputError writes them (found:
#: the C library's strerror on Linux).
CAUSES = {
    "ENOSPC": ("room to write it", "no space left on device"),
    "EDQUOT": ("room to write it", "disk quota exceeded"),
    "EFBIG": ("a file size the system allows (the file system's or the process's limit)", "file too large"),
    "ENAMETOOLONG": ("a name the file system accepts", "file name too long"),
    "EROFS": ("a writable file system", "read-only file system"),
    "EACCES": ("permission to write it", "permission denied"),
}


def line(target: Path, name: str) -> str:
    """The start of the one line of an output refused with errno `name`."""
    expected, found = CAUSES[name]
    return f"{target}: output: expected {expected}, found {found} ({name})"


def listing(folder: Path, skip: tuple[str, ...] = ()) -> dict[str, bytes | None]:
    """Every file (with its bytes) and folder (None) under `folder`, hidden ones included."""
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None)
            for p in sorted(folder.rglob("*")) if p.name not in skip}


# --------------------------------------------------------------------------- the data every writer writes

@dataclass
class World:
    """A seeded random rig (pendulum_rig.random_rig, seed 21) and what each writer needs of it."""

    folder: Path
    trial: object
    cal: object
    result: object
    states: pd.DataFrame
    truth: dict
    table: pd.DataFrame

    @property
    def rig(self) -> Path:
        return self.folder / "rig.toml"

    @property
    def holdout(self) -> Path:
        return self.folder / "coupled_holdout.c3d"

    @property
    def calibration(self) -> Path:
        return self.folder / "calibration.json"


def make_world(folder: Path) -> World:
    from identification.noise_level import ProcessNoise
    from mhe import estimate
    from mhe.synthetic import truth_calibration
    from pendulum_rig import read_rig, read_trial, simulate_rig
    from pendulum_rig.random_rig import random_rig

    rr = random_rig(21, durations_s=(1.5, 1.0, 3.0, 3.0))
    simulate_rig(rr.params, folder, options=rr.options)
    # a fixed process-noise level (not identified: 6 s saved); only the files matter here
    cal = replace(truth_calibration(rr), process_noise=ProcessNoise(q=(0.05, 0.005), rule="fixed for the test"))
    cal.write_json(folder / "calibration.json")
    trial = read_trial(folder / "coupled_holdout.c3d")
    result = estimate(trial, cal, method="ekf", rig=read_rig(folder / "rig.toml"))
    states = pd.read_csv(folder / "truth" / "coupled_holdout_states.csv.gz")
    table = batch_table()
    return World(folder, trial, cal, result, states, json.loads((folder / "truth.json").read_text()), table)


def batch_table() -> pd.DataFrame:
    """A batch's results table: one rig, its identification row and two estimates."""
    from mhe.batch import PARAMETER_NAMES, REQUIRED_COLUMNS

    cols = list(REQUIRED_COLUMNS) + [c for n in PARAMETER_NAMES for c in (n, f"{n}_std")]
    base = dict.fromkeys(cols, np.nan) | {"message": "", "warnings": "", "reference": ""}
    rows = [base | {"rig": "r1", "log": "", "method": "shooting", "status": "ok", "wall_s": 2.0, "alpha": 1.25}]
    rows += [base | {"rig": "r1", "log": "holdout", "method": m, "status": "ok", "frames": 496.0, "duration_s": 4.95,
                     "wall_s": 0.5, "reference": "encoder", "theta_rmse_deg": 0.1 * k}
             for k, m in enumerate(("mhe", "ekf"))]
    return pd.DataFrame(rows, columns=cols)


def figure():
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4, 3))
    ax = fig.add_subplot()
    x = np.linspace(0, 6, 400)
    ax.plot(x, np.sin(3 * x) * np.exp(-0.2 * x))
    ax.set_title("a decay")
    return fig


def _write_csv(w, p):
    from pendulum_rig import write_csv
    return write_csv(w.trial, p)


def _write_c3d(w, p):
    from pendulum_rig import write_c3d
    return write_c3d(w.trial, p)


def _write_trc(w, p):
    from pendulum_rig import write_trc
    return write_trc(w.trial, p)


def _write_nexus(w, p):
    from pendulum_rig.nexus import write_nexus_csv
    return write_nexus_csv(w.trial, p)


def _write_estimate(w, p):
    from mhe import write_estimate
    return write_estimate(w.result, p)


def _write_truth(w, p):   # how simulate_rig writes truth.json
    return atomic.write_text_atomic(p, json.dumps(w.truth, indent=2) + "\n")


def _write_states(w, p):
    from pendulum_rig.synth import write_states
    return write_states(w.states, p)


def _write_png(w, p):
    return atomic.save_png(figure(), p)


def _write_html(w, p):
    from mhe.batch import write_batch_report
    return write_batch_report(p, w.table)


def _write_parquet(w, p):   # results.parquet, then results.csv: the first one fails here
    from mhe.batch._run import _write_table
    return _write_table(w.table, p.parent)


#: writer -> (the file it writes, how)
WRITERS = {
    "trial-csv": ("trial.csv", _write_csv),
    "c3d": ("trial.c3d", _write_c3d),
    "trc": ("trial.trc", _write_trc),
    "nexus-csv": ("nexus.csv", _write_nexus),
    "estimate-csv": ("estimate.csv", _write_estimate),
    "estimate-mot": ("estimate.mot", _write_estimate),
    "calibration-json": ("calibration.json", lambda w, p: w.cal.write_json(p)),
    "truth-json": ("truth.json", _write_truth),
    "states-gz": ("coupled_holdout_states.csv.gz", _write_states),
    "png": ("plot.png", _write_png),
    "html": ("report.html", _write_html),
    "parquet": ("results.parquet", _write_parquet),
}


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> World:
    return make_world(tmp_path_factory.mktemp("world"))


@pytest.fixture(scope="module")
def sizes(world, tmp_path_factory) -> dict[str, int]:
    """Each writer's file written whole (bytes): where half-way is."""
    d = tmp_path_factory.mktemp("whole")
    out = {}
    for key, (name, write) in WRITERS.items():
        write(world, d / name)
        out[key] = (d / name).stat().st_size
    return out


# --------------------------------------------------------------------------- fault injection

class _FailingFile(io.FileIO):
    """A raw file that takes ``state["left"]`` more bytes (the last write short, as the kernel does), then raises."""

    def __init__(self, file, mode, code, state):
        super().__init__(file, mode)
        self.code, self.state = code, state

    def write(self, b):
        view = memoryview(b).cast("B")
        left = self.state["left"]
        if left <= 0:
            raise OSError(self.code, os.strerror(self.code))
        view = view[:left]
        self.state["left"] -= len(view)
        return super().write(view)


def inject(monkeypatch, code: int, stage: str, size: int) -> None:
    """Make the system refuse the output with `code`: at its opening (``open``), at its first byte
    (``first``) or after half of its `size` bytes (``middle``), or after `stage` bytes when it is an int.

    The lowest Python layer: the raw files :mod:`pendulum_rig.atomic` opens under every writer's
    buffer (pandas, gzip, pyarrow, matplotlib, json all write through them). ezc3d writes its file
    itself (C++): it is made to stop at the same byte and return as if all was well (what it does on
    a full disk); the atomic layer's check finds the short file and its probe meets `code`.
    """
    import ezc3d

    left = {"open": 0, "first": 0, "middle": size // 2}.get(stage, stage)
    state = {"left": left}
    real_open = builtins.open

    def failing_open(file, mode="r", buffering=-1, *args, **kwargs):
        if any(c in mode for c in "wxa+"):
            if stage == "open":
                raise OSError(code, os.strerror(code), str(file))
            if "b" in mode and buffering == 0:
                return _FailingFile(file, mode.replace("b", ""), code, state)
        return real_open(file, mode, buffering, *args, **kwargs)

    real_write = ezc3d.c3d.write

    def short_write(self, path, *args, **kwargs):
        if stage == "open":
            return                   # ezc3d cannot open the file: no file, no error
        real_write(self, path, *args, **kwargs)
        os.truncate(path, min(state["left"], os.path.getsize(path)))
        state["left"] = 0

    monkeypatch.setattr(atomic, "open", failing_open, raising=False)
    monkeypatch.setattr(ezc3d.c3d, "write", short_write)


STAGES = ("open", "first", "middle")
#: Every writer at every stage, every cause at every stage on two writers (the causes cycled) and on
#: the CSV writer: the words of a cause do not depend on the writer (OutputError.from_os_error), the
#: path to them does; the whole product (216 cases) adds none.
MATRIX = [(w, list(CAUSES)[(i + j) % len(CAUSES)], st) for i, w in enumerate(WRITERS) for j, st in enumerate(STAGES)]
MATRIX += [("trial-csv", n, st) for n in CAUSES for st in STAGES if ("trial-csv", n, st) not in MATRIX]


@pytest.mark.parametrize("writer, name, stage", MATRIX)
def test_a_writer_the_system_refuses_names_the_file_and_the_cause_and_leaves_the_folder_as_it_was(
        world, sizes, tmp_path, monkeypatch, writer, name, stage):
    fname, write = WRITERS[writer]
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / "other.txt").write_bytes(b"another file, never touched\n")
    target = folder / fname
    if stage != "open":          # an earlier run's file: kept byte for byte
        target.write_bytes(OLD)
    before = listing(folder)
    code = getattr(errno, name)
    inject(monkeypatch, code, stage, sizes[writer])
    with pytest.raises(OutputError) as info:
        write(world, target)
    monkeypatch.undo()
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(line(target, name)), msg
    assert info.value.errno == code and info.value.field == "output"
    assert listing(folder) == before          # no temporary file, nothing partial, the old file intact


@pytest.mark.parametrize("seed", range(6))
def test_a_random_byte_of_a_random_writer(world, sizes, tmp_path, monkeypatch, seed):
    """Seeded: the system refuses at a byte drawn uniformly in the file, for a drawn writer and cause."""
    rng = np.random.default_rng(seed)
    writer = list(WRITERS)[rng.integers(len(WRITERS))]
    name = list(CAUSES)[rng.integers(len(CAUSES))]
    at = int(rng.integers(sizes[writer]))
    fname, write = WRITERS[writer]
    target = tmp_path / fname
    target.write_bytes(OLD)
    inject(monkeypatch, getattr(errno, name), at, sizes[writer])
    with pytest.raises(OutputError) as info:
        write(world, target)
    monkeypatch.undo()
    assert str(info.value).startswith(line(target, name)), (writer, at, str(info.value))
    assert listing(tmp_path) == {fname: OLD}


def test_bytes_lost_without_an_error_are_found_by_the_size_check(tmp_path, monkeypatch):
    """A file system that takes the bytes and drops half (no errno): the size check refuses the file."""
    real_open = builtins.open

    class Lying(io.FileIO):
        def write(self, b):
            view = memoryview(b).cast("B")
            super().write(view[:len(view) // 2])
            return len(view)

    def lying_open(file, mode="r", buffering=-1, *args, **kwargs):
        if mode == "xb":
            return Lying(file, "x")
        return real_open(file, mode, buffering, *args, **kwargs)

    monkeypatch.setattr(atomic, "open", lying_open, raising=False)
    target = tmp_path / "x.bin"
    target.write_bytes(OLD)
    with pytest.raises(OutputError) as info:
        atomic.write_bytes_atomic(target, b"x" * 10000)   # one raw write of 10,000 bytes (over the 8 KiB buffer)
    assert str(info.value) == (f"{target}: output: expected the whole file written, found 5,000 of the 10,000 bytes "
                               f"written are in the file")
    assert info.value.errno is None
    assert listing(tmp_path) == {"x.bin": OLD}


def test_a_c3d_file_ezc3d_left_short_with_room_on_the_disk_is_refused(world, tmp_path, monkeypatch):
    """ezc3d stopping short for no reason the system gives: the read-back of its header finds it."""
    import ezc3d

    from pendulum_rig import write_c3d

    real_write = ezc3d.c3d.write

    def short_write(self, path, *args, **kwargs):
        real_write(self, path, *args, **kwargs)
        os.truncate(path, 4096)

    monkeypatch.setattr(ezc3d.c3d, "write", short_write)
    target = tmp_path / "t.c3d"
    with pytest.raises(OutputError) as info:
        write_c3d(world.trial, target)
    assert str(info.value).startswith(f"{target}: output: expected the whole file written, found ezc3d's file ends "
                                      f"at 4,096 bytes, short of what its header and parameters announce")
    assert listing(tmp_path) == {}


def test_make_dirs_turns_the_system_refusal_into_one_line(tmp_path, monkeypatch):
    def refuse(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(self))

    monkeypatch.setattr(Path, "mkdir", refuse)
    with pytest.raises(OutputError) as info:
        atomic.make_dirs(tmp_path / "plots")
    assert str(info.value) == line(tmp_path / "plots", "ENOSPC")


# --------------------------------------------------------------------------- EFBIG from the kernel

CHILD = """
import json, os, pickle, resource, sys
sys.path.insert(0, sys.argv[1])
import test_full_disk as t
world = pickle.loads(open(sys.argv[2], "rb").read())
out = t.Path(sys.argv[3])
for key, (name, _) in t.WRITERS.items():
    (out / key).mkdir()
    (out / key / name).write_bytes(t.OLD)
t.figure()   # matplotlib's caches before the limit
resource.setrlimit(resource.RLIMIT_FSIZE, (1024, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
found = {}
for key, (name, write) in t.WRITERS.items():
    try:
        write(world, out / key / name)
        found[key] = [None, "written"]
    except Exception as exc:
        found[key] = [getattr(exc, "errno", None), type(exc).__name__ + ": " + str(exc)]
print(json.dumps(found))
"""


@pytest.mark.skipif(sys.platform == "win32", reason="RLIMIT_FSIZE is POSIX")
def test_every_writer_past_the_file_size_limit_is_efbig(world, tmp_path):
    """A child process limited to files of 1 KiB (RLIMIT_FSIZE; Python ignores SIGXFSZ, so writes
    fail with EFBIG): every writer, ezc3d included, ends in the one line, the old files intact."""
    (tmp_path / "world.pkl").write_bytes(pickle.dumps(world))
    out = tmp_path / "out"
    out.mkdir()
    env = {**os.environ, "MPLBACKEND": "Agg"}
    r = subprocess.run([sys.executable, "-c", CHILD, str(TESTS), str(tmp_path / "world.pkl"), str(out)],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    found = json.loads(r.stdout.strip().splitlines()[-1])
    for key, (name, _) in WRITERS.items():
        code, msg = found[key]
        assert code == errno.EFBIG and msg.startswith("OutputError: " + line(out / key / name, "EFBIG")), (key, msg)
        assert listing(out / key) == {name: OLD}, key


# --------------------------------------------------------------------------- a real small disk (tmpfs)

@pytest.fixture
def disk(tmp_path):
    """``disk(size, ro=False, files={})``: a tmpfs of `size` mounted in tmp_path (skipped when this
    process may not mount), with `files` written before a read-only remount."""
    mounted = []

    def mount(size: str = "64k", *, ro: bool = False, files: dict[str, bytes] | None = None) -> Path:
        if sys.platform != "linux" or shutil.which("mount") is None:
            pytest.skip("a tmpfs needs Linux and mount(8)")
        d = tmp_path / f"disk{len(mounted)}"
        d.mkdir()
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0777", "tmpfs", str(d)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs (needs root or CAP_SYS_ADMIN): {r.stderr.strip() or r.returncode}")
        mounted.append(d)
        for rel, data in (files or {}).items():
            (d / rel).parent.mkdir(parents=True, exist_ok=True)
            (d / rel).write_bytes(data)
        if ro:
            subprocess.run(["mount", "-o", "remount,ro", str(d)], check=True, capture_output=True)
        return d

    yield mount
    for d in mounted:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


def fill(disk: Path, leave: int = 0) -> None:
    """Fill the tmpfs `disk`, then free `leave` bytes (rounded up to pages) again."""
    filler = disk / ".filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        chunk = bytes(1 << 16)
        while True:
            try:
                os.write(fd, chunk)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
                break
    finally:
        os.close(fd)
    size = filler.stat().st_size
    keep = max(0, size - -(-leave // PAGE) * PAGE)
    os.truncate(filler, keep - keep % PAGE)


def run(argv, capsys) -> tuple[int, str, str]:
    from mhe.cli import main

    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("writer", list(WRITERS))
def test_every_writer_on_a_full_disk(world, sizes, disk, writer):
    """A real tmpfs with one page free (none for a file that would fit in it): each file meets the
    kernel's ENOSPC, the C3D one too (ezc3d returns as if all was written: the read-back finds it
    short); the old file stays."""
    fname, write = WRITERS[writer]
    d = disk("256k", files={fname: OLD, "other.txt": b"x"})
    fill(d, leave=PAGE if sizes[writer] > 2 * PAGE else 0)
    before = listing(d)
    with pytest.raises(OutputError) as info:
        write(world, d / fname)
    assert str(info.value).startswith(line(d / fname, "ENOSPC")), str(info.value)
    assert listing(d) == before


@pytest.mark.parametrize("writer", list(WRITERS))
def test_every_writer_on_a_read_only_file_system(world, disk, writer):
    """A tmpfs mounted read-only (root writes past chmod 555, not past -o ro): EROFS, nothing changed."""
    fname, write = WRITERS[writer]
    d = disk(ro=True, files={fname: OLD})
    with pytest.raises(OutputError) as info:
        write(world, d / fname)
    assert str(info.value).startswith(line(d / fname, "EROFS")), str(info.value)
    assert listing(d) == {fname: OLD}


def test_simulate_on_a_full_disk_writes_nothing_and_keeps_the_old_files(disk, capsys):
    """The user's report: ``simulate --formats c3d,csv,trc`` on a 64 KiB disk. The first C3D file
    (241 KB) does not fit; ezc3d returns as if written, the read-back finds it short: one line, exit
    2, the folder as it was (an earlier file of the same name byte for byte, no truth/ folder)."""
    d = disk("64k", files={"rig/locked_decay.c3d": OLD, "rig/notes.txt": b"mine\n"})
    before = listing(d)
    code, out, err = run(["simulate", "--out", d / "rig", "--formats", "c3d,csv,trc", "--quiet"], capsys)
    assert code == 2
    assert err.splitlines() == [err.rstrip("\n")]
    assert err.startswith("pendulum-mhe: error: " + line(d / "rig" / "locked_decay.c3d", "ENOSPC")), err
    assert listing(d) == before


def test_a_full_disk_is_refused_before_any_work(world, disk, capsys):
    """No room at all: the output check's one-byte probe finds it at once (nothing estimated)."""
    d = disk("64k")
    fill(d)
    t0 = time.perf_counter()
    code, out, err = run(["estimate", world.holdout, "--calibration", world.calibration, "--out", d / "e.csv",
                          "--method", "ekf", "--quiet"], capsys)
    assert code == 2 and time.perf_counter() - t0 < 2.0     # the estimate would take longer; the check, ms
    assert err == (f"pendulum-mhe: error: {d / 'e.csv'}: --out: expected a writable directory with room for the "
                   f"output, found '{d}' is not writable (no space left on device (ENOSPC))\n")
    assert listing(d, skip=(".filler",)) == {}


def test_a_read_only_folder_is_refused_before_any_work(world, disk, capsys):
    d = disk(ro=True, files={"e.csv": OLD})
    code, out, err = run(["estimate", world.holdout, "--calibration", world.calibration, "--out", d / "e.csv",
                          "--method", "ekf", "--quiet"], capsys)
    assert code == 2
    assert err == (f"pendulum-mhe: error: {d / 'e.csv'}: --out: expected a writable directory, found '{d}' is not "
                   f"writable (read-only file system (EROFS))\n")
    assert listing(d) == {"e.csv": OLD}


def _filling(monkeypatch, module, name, disk: Path, room):
    """Wrap ``module.name`` so that, once it has worked, the disk is full but for ``room(result)`` bytes:
    another program filled it during the run."""
    real = getattr(module, name)

    def wrapper(*args, **kwargs):
        result = real(*args, **kwargs)
        fill(disk, leave=room(result))
        return result

    monkeypatch.setattr(module, name, wrapper)


@pytest.mark.parametrize("where", ["estimate", "report"])
def test_estimate_with_a_report_on_a_disk_that_fills_up(world, disk, monkeypatch, capsys, tmp_path, where):
    """``estimate --report``: the disk fills during the estimation, leaving no room for the estimate
    (``estimate``) or room for it and no more than one page (``report``: a report file fails). One
    line naming the file and ENOSPC, exit 2; the files of an earlier run (the estimate, a report
    file) byte for byte as they were, nothing new."""
    import mhe
    from mhe import write_estimate

    d = disk("1m", files={"e.csv": OLD, "report/accuracy.csv": OLD})

    def room(res):
        if where == "estimate":
            return 0
        write_estimate(res, tmp_path / "e.csv")
        return (tmp_path / "e.csv").stat().st_size + PAGE

    _filling(monkeypatch, mhe, "estimate", d, room)
    before = listing(d)
    code, out, err = run(["estimate", world.holdout, "--calibration", world.calibration, "--rig", world.rig,
                          "--out", d / "e.csv", "--report", d / "report", "--method", "ekf", "--quiet"], capsys)
    assert code == 2 and len(err.splitlines()) == 1
    failed = Path(err.split(": output: ")[0].removeprefix("pendulum-mhe: error: "))
    if where == "estimate":
        assert failed == d / "e.csv"
    else:
        assert failed.parent == d / "report" and failed.name in REPORT_FILES
    assert err.startswith("pendulum-mhe: error: " + line(failed, "ENOSPC")), err
    assert listing(d, skip=(".filler",)) == {k: v for k, v in before.items() if k != ".filler"}


def test_identify_on_a_disk_that_fills_up_writes_no_calibration(world, disk, monkeypatch, capsys):
    """``identify``: the disk fills during the fit (the fit is the drawn rig's truth, not run here);
    calibration.json meets ENOSPC: one line, exit 2, an earlier calibration.json intact."""
    import identification

    d = disk("64k", files={"calibration.json": OLD})
    monkeypatch.setattr(identification, "identify", lambda *a, **k: world.cal)
    _filling(monkeypatch, identification, "identify", d, lambda _: 0)
    code, out, err = run(["identify", world.rig, "--out", d / "calibration.json", "--quiet"], capsys)
    assert (code, err) == (2, f"pendulum-mhe: error: {line(d / 'calibration.json', 'ENOSPC')}\n")
    assert listing(d, skip=(".filler",)) == {"calibration.json": OLD}


@pytest.mark.parametrize("name", ["EDQUOT", "EACCES"])
def test_identify_refused_at_its_output_by_the_quota_or_the_permissions(world, tmp_path, monkeypatch, capsys, name):
    import identification

    monkeypatch.setattr(identification, "identify", lambda *a, **k: world.cal)
    (tmp_path / "calibration.json").write_bytes(OLD)
    inject(monkeypatch, getattr(errno, name), "first", 0)
    code, out, err = run(["identify", world.rig, "--out", tmp_path / "calibration.json", "--quiet"], capsys)
    assert (code, err) == (2, f"pendulum-mhe: error: {line(tmp_path / 'calibration.json', name)}\n")
    assert listing(tmp_path) == {"calibration.json": OLD}


# --------------------------------------------------------------------------- names and paths

def test_the_temporary_name_fits_name_max_and_keeps_the_suffix():
    tok = "0123456789ab"
    assert atomic.temp_name("e.csv", ".csv", token=tok) == ".e.csv.0123456789ab.tmp.csv"
    name = "x" * 251 + ".c3d"
    t = atomic.temp_name(name, ".c3d", 255, token=tok)
    assert len(t) == 255 and t.endswith(".0123456789ab.tmp.c3d") and t.startswith(".xxx")
    # bytes, not characters: 'é' is 2 bytes in UTF-8, never cut in half
    t = atomic.temp_name("é" * 120 + ".csv", ".csv", 255, token=tok)
    assert len(os.fsencode(t)) <= 255 and t.endswith(".tmp.csv")
    assert atomic.temp_name("a." + "b" * 40, ".bbbb" * 8, token=tok) == ".a." + "b" * 40 + ".0123456789ab.tmp"


@pytest.mark.parametrize("length", [234, 245, 255])
def test_a_name_up_to_name_max_is_written(world, tmp_path, capsys, length):
    """``--out`` of 234-255 bytes (legal on ext4; the temporary name used to be 22 bytes longer)."""
    from pendulum_rig import read_trial, write_c3d

    name = "e" * (length - 4) + ".csv"
    code, out, err = run(["estimate", world.holdout, "--calibration", world.calibration, "--out", tmp_path / name,
                          "--method", "ekf", "--quiet"], capsys)
    assert (code, err) == (0, "")
    assert [p.name for p in tmp_path.iterdir()] == [name]
    assert len(pd.read_csv(tmp_path / name)) == world.trial.n_frames
    c3d = tmp_path / ("t" * (length - 4) + ".c3d")
    write_c3d(world.trial, c3d)
    np.testing.assert_allclose(read_trial(c3d).time_s, world.trial.time_s, rtol=0, atol=1e-9)   # float times


def test_a_random_name_length_up_to_name_max_is_written(world, tmp_path):
    """Seeded: names of a drawn length in 200..255 bytes, of 1- and 2-byte characters, every writer."""
    rng = np.random.default_rng(5)
    for key, (fname, write) in WRITERS.items():
        if key == "parquet":
            continue                 # writes results.parquet under its own name
        suffix = "".join(Path(fname).suffixes)
        length = int(rng.integers(200, 256))
        stem = ""
        while len(os.fsencode(stem + suffix)) < length - 1:
            stem += rng.choice(["a", "é"])
        target = tmp_path / key / (stem + suffix)
        target.parent.mkdir()
        write(world, target)
        assert [p.name for p in target.parent.iterdir()] == [target.name], key


@pytest.mark.parametrize("length", [256, 300])
def test_a_name_over_name_max_is_refused_at_once(world, tmp_path, capsys, length):
    name = "e" * (length - 4) + ".csv"
    code, out, err = run(["estimate", world.holdout, "--calibration", world.calibration, "--out", tmp_path / name,
                          "--method", "ekf", "--quiet"], capsys)
    assert (code, out) == (2, "")
    assert err == (f"pendulum-mhe: error: {tmp_path / name}: --out: expected names of at most 255 bytes (the file "
                   f"system's NAME_MAX), found a name of {length} bytes\n")
    assert list(tmp_path.iterdir()) == []


def test_a_folder_name_over_name_max_and_a_path_over_path_max_are_refused_at_once(world, tmp_path, capsys):
    long_dir = tmp_path / ("r" * 256)
    code, out, err = run(["simulate", "--out", long_dir, "--quiet"], capsys)
    assert (code, err) == (2, f"pendulum-mhe: error: {long_dir}: --out: expected names of at most 255 bytes (the "
                              f"file system's NAME_MAX), found a name of 256 bytes\n")
    deep = tmp_path.joinpath(*["d" * 200] * 21)     # 21 legal names, over 4096 bytes in all
    code, out, err = run(["estimate", world.holdout, "--calibration", world.calibration, "--out", deep / "e.csv",
                          "--quiet"], capsys)
    n = len(os.fsencode(str(deep / atomic.temp_name("e.csv", ".csv"))))
    assert (code, err) == (2, f"pendulum-mhe: error: {deep / 'e.csv'}: --out: expected a path shorter than 4096 "
                              f"bytes with its temporary file's name (the system's PATH_MAX), found {n} bytes\n")
    assert list(tmp_path.iterdir()) == []


def test_an_input_name_over_name_max_is_one_line(world, tmp_path, capsys):
    trial = tmp_path / ("t" * 300 + ".c3d")
    code, out, err = run(["estimate", trial, "--calibration", world.calibration, "--out", tmp_path / "e.csv"], capsys)
    assert code == 2
    assert err == (f"pendulum-mhe: error: {trial}: trial: expected a trial file (C3D, tidy CSV, Vicon Nexus CSV or "
                   f"OpenSim TRC), found file name too long (ENAMETOOLONG)\n")


def test_output_error_pickles_and_is_a_data_error():
    exc = OutputError.from_os_error("out/e.csv", OSError(errno.EDQUOT, "Disk quota exceeded"), detail=": at 3 bytes")
    back = pickle.loads(pickle.dumps(exc))
    assert isinstance(back, DataError) and str(back) == str(exc) == (
        "out/e.csv: output: expected room to write it, found disk quota exceeded (EDQUOT): at 3 bytes")
    assert back.errno == errno.EDQUOT


# --------------------------------------------------------------------------- every command, refused at its k-th file

#: Short trials for the commands' runs (the paper preset's full ones take 90 s to simulate).
SHORT = (("locked_decay", "locked", 1.0, 0.4, 0.0), ("slider_decay", "slider", 0.5, 0.0, 10.0),
         ("coupled_decay", "coupled", 1.0, 0.4, 5.0), ("coupled_holdout", "coupled", 1.0, -0.3, 0.0))


def refuse_nth(monkeypatch, code: int | None, at: int | None) -> list[Path]:
    """Count the output files a run opens (their temporary paths, in order); the `at`-th (0-based)
    meets errno `code` at its first byte (a C3D file: ezc3d returns with an empty file and the
    atomic layer's probe meets `code`). ``at=None``: none refused, only counted."""
    import ezc3d

    opened: list[Path] = []
    real_open = builtins.open
    state = {"left": 0}

    def refused() -> bool:
        return at is not None and len(opened) - 1 == at

    def counting_open(file, mode="r", buffering=-1, *args, **kwargs):
        if mode == "xb" and buffering == 0:
            opened.append(Path(file))
            if refused():
                return _FailingFile(file, "x", code, state)
        elif mode == "ab" and buffering == 0 and refused():   # the probe of the short C3D file
            return _FailingFile(file, "a", code, state)
        return real_open(file, mode, buffering, *args, **kwargs)

    real_write = ezc3d.c3d.write

    def c3d_write(self, path, *args, **kwargs):
        opened.append(Path(path))
        real_write(self, path, *args, **kwargs)
        if refused():
            os.truncate(path, 0)

    monkeypatch.setattr(atomic, "open", counting_open, raising=False)
    monkeypatch.setattr(ezc3d.c3d, "write", c3d_write)
    return opened


def target_of(tmp: Path) -> Path:
    """The output a temporary file ``.<name>.<12 hex>.tmp<suffix>`` is written for."""
    import re

    m = re.fullmatch(r"\.(.+)\.[0-9a-f]{12}\.tmp.*", tmp.name)
    assert m is not None, tmp
    return tmp.parent / m.group(1)


def mark(folder: Path) -> dict[str, bytes | None]:
    """Make every file of a finished run under `folder` an "earlier run's" (its bytes changed, so that a
    file put back is told from one written again), but the task store's; returns the listing."""
    for p in folder.rglob("*"):
        if p.is_file() and ".tasks" not in p.parts:
            p.write_bytes(OLD + str(p.relative_to(folder)).encode())
    return listing(folder)


def refused_run(argv, out: Path, monkeypatch, capsys, seed: int, *, quick=None, make: bool = False, status: int = 0,
                earlier: tuple[str, ...] = ()) -> None:
    """Run the command `argv` (``{out}`` its output folder, made first if `make`): once whole, counting
    its files; then refused by a drawn cause (seeded) at a drawn file into a new folder, and at its last
    file over the marked first run. Each time: exit 2, one line naming that file and the cause, the
    folders as they were. `status`: the whole run's exit status; `earlier`: files (relative to `out`)
    of an earlier run the whole run did not write (made before the marked run)."""
    rng = np.random.default_rng(seed)

    def once(folder: Path, code: int | None, at: int | None) -> tuple[int, str, list[Path]]:
        if make:
            folder.mkdir(exist_ok=True)
        with monkeypatch.context() as m:
            if quick is not None:
                quick(m)
            opened = refuse_nth(m, code, at)
            rc, _, err = run([a.format(out=folder) if isinstance(a, str) else a for a in argv], capsys)
        return rc, err, opened

    code, err, opened = once(out, None, None)
    assert code == status and (err == "") == (status == 0), err
    assert len(opened) >= 3, opened
    # a new folder refused at a drawn file; the first run's folder at its last file (every other one
    # replaced by then, and put back)
    for folder, k in ((out.parent / "fresh", int(rng.integers(len(opened)))), (out, len(opened) - 1)):
        if make:
            folder.mkdir(exist_ok=True)
        if folder == out:
            for rel in earlier:
                (out / rel).write_bytes(OLD)
        before = listing(out.parent) if folder != out else mark(out.parent)
        name = list(CAUSES)[rng.integers(len(CAUSES))]
        code, err, now = once(folder, getattr(errno, name), k)
        failed = target_of(now[k])
        assert code == 2 and err.count("\n") == 1, (k, err)
        assert failed.is_relative_to(folder) and err.startswith("pendulum-mhe: error: " + line(failed, name)), (
            k, now[k], err)
        assert listing(out.parent) == before, (k, now[k])


def _small_plots(m) -> None:
    """The accuracy report's plots as small figures: the same files through the same writer (matplotlib
    draws the real ones in seconds each on a loaded machine; only the files matter here)."""
    import mhe.plots
    from matplotlib.figure import Figure

    def plot_accuracy(time_s, reference, estimates, report, folder, *, gap_mask=None):
        folder = atomic.make_dirs(folder)
        return [atomic.save_png(Figure(figsize=(1, 1)), folder / n, dpi=20, layout=False)
                for n in REPORT_FILES if n.endswith(".png")]

    m.setattr(mhe.plots, "plot_accuracy", plot_accuracy)


def _short_synth(m) -> None:
    import pendulum_rig
    from pendulum_rig import SynthOptions, TrialSpec

    trials = tuple(TrialSpec(n, k, d, theta0_rad=t, r0_offset_mm=r, in_manifest=n != "coupled_holdout")
                   for n, k, d, t, r in SHORT)
    m.setattr(pendulum_rig, "SynthOptions", lambda **kw: SynthOptions(**{"trials": trials, **kw}))


def test_simulate_refused_at_any_file(tmp_path, monkeypatch, capsys):
    """``simulate --formats c3d,csv,trc`` (short smooth-model trials at 50 Hz): C3D, CSV, TRC, the
    true states, truth.json, the manifests; any one refused leaves the folder as it was."""
    refused_run(["simulate", "--out", "{out}", "--formats", "c3d,csv,trc", "--rate-hz", "50",
                 "--simulator", "smooth", "--quiet"], tmp_path / "rig", monkeypatch, capsys, seed=1,
                quick=_short_synth)


def test_estimate_with_a_report_refused_at_any_file(world, tmp_path, monkeypatch, capsys):
    """``estimate --report``: est.csv, then the report's three tables and three plots (small ones)."""
    refused_run(["estimate", world.holdout, "--calibration", world.calibration, "--rig", world.rig,
                 "--out", "{out}/e.csv", "--report", "{out}/report", "--method", "ekf", "--quiet"],
                tmp_path / "run", monkeypatch, capsys, seed=2, make=True, quick=_small_plots)


def _fixed_noise(m) -> None:
    """The process noise fixed, not fitted (its maximum likelihood is most of the classical method's time)."""
    from identification.noise_level import ProcessNoise

    noise = ProcessNoise(q=(0.05, 0.005), rule="fixed for the test")
    m.setattr(sys.modules["identification.identify"], "fit_process_noise",
              lambda cal, rig, progress=None: replace(cal, process_noise=noise))


def test_identify_with_plots_refused_at_any_file(short_rig, tmp_path, monkeypatch, capsys):
    """``identify --plots`` (the classical fit of conftest's short rig): the backbone plots, then calibration.json."""
    refused_run(["identify", short_rig.manifest, "--method", "classical", "--plots", "{out}/plots",
                 "--out", "{out}/calibration.json", "--quiet"], tmp_path / "run", monkeypatch, capsys, seed=3,
                make=True, quick=_fixed_noise)


def test_demo_refused_at_any_file(world, tmp_path, monkeypatch, capsys):
    """``demo``: calibration.json, the estimates, the report. The identification is the drawn rig's
    truth, every method's estimate the EKF's (only the files matter here) but the UKF's, which fails:
    its earlier ``estimates/ukf.csv`` is removed, and put back with the rest when the run then fails."""
    import identification
    import mhe
    from pendulum_rig.errors import EstimationError

    real = mhe.estimate

    def estimate(trial, cal, method, rig=None, **k):
        if method == "ukf":
            raise EstimationError("ukf", "diverged (for the test)")
        return real(trial, cal, method="ekf", rig=rig)

    def quick(m):
        _small_plots(m)
        m.setattr(identification, "identify", lambda *a, **k: world.cal)
        m.setattr(mhe, "estimate", estimate)

    refused_run(["demo", "--rig", world.rig, "--trial", world.holdout, "--out", "{out}", "--quiet"],
                tmp_path / "demo", monkeypatch, capsys, seed=4, quick=quick, status=3,
                earlier=("estimates/ukf.csv",))


def _batch_rig(world, folder: Path) -> Path:
    """A copy of the drawn rig with its held-out trial as a log."""
    shutil.copytree(world.folder, folder)
    manifest = folder / "rig.toml"
    manifest.write_text(manifest.read_text() + '\n[[trial]]\nfile = "coupled_holdout.c3d"\nkind = "log"\n')
    return manifest


def test_batch_refused_at_any_file(world, tmp_path, monkeypatch, capsys):
    """``batch`` (in this process): the task records, calibration.json, the estimates, the log's plots,
    results.parquet and .csv, report.html; the task store is put back too (a rerun resumes as before)."""
    import identification

    pytest.importorskip("pyarrow")
    manifest = _batch_rig(world, tmp_path / "rig")
    refused_run(["batch", manifest, "--out", "{out}", "--workers", "1", "--methods", "ekf,geometric", "--quiet"],
                tmp_path / "out" / "batch", monkeypatch, capsys, seed=5,
                quick=lambda m: (_small_plots(m), m.setattr(identification, "identify", lambda *a, **k: world.cal)))


def test_study_refused_at_any_file(tmp_path, monkeypatch, capsys):
    """``study`` (in this process; short smooth-model trials at 50 Hz, the classical fit): a simulated
    rig's files (written by its task), then the batch's; a full disk in the simulation is the run's
    error, not a task's."""
    from mhe.batch import _study
    from pendulum_rig.synth import SynthOptions, TrialSpec

    pytest.importorskip("pyarrow")
    base = SynthOptions(formats=("c3d",), rate_hz=50.0, simulator="smooth", trials=(
        TrialSpec("locked_decay", "locked", 6.0, theta0_rad=0.5),
        TrialSpec("slider_decay", "slider", 2.0, r0_offset_mm=15.0),
        TrialSpec("coupled_decay", "coupled", 2.0, theta0_rad=0.5, r0_offset_mm=6.0),
        TrialSpec("coupled_holdout", "coupled", 1.0, theta0_rad=-0.4, in_manifest=False)))
    real = _study.study_rigs

    def quick(m):
        _fixed_noise(m)
        m.setattr(_study, "study_rigs", lambda *a, **k: real(*a, **{**k, "base": base}))

    refused_run(["study", "--vary", "noise_mm=0.3", "--out", "{out}", "--workers", "1", "--methods", "geometric",
                 "--identify-method", "classical", "--no-report", "--quiet"], tmp_path / "out" / "study",
                monkeypatch, capsys, seed=6, quick=quick)


def test_a_batch_on_a_disk_that_fills_up_leaves_its_folder_as_it_was(world, disk, tmp_path, monkeypatch, capsys):
    """``batch`` on a real tmpfs filled while the rig is identified: its calibration.json meets the
    kernel's ENOSPC; one line, exit 2; the folder (an earlier results.csv, no task store) as it was."""
    import identification

    pytest.importorskip("pyarrow")
    manifest = _batch_rig(world, tmp_path / "rig")
    d = disk("1m", files={"batch/results.csv": OLD})
    monkeypatch.setattr(identification, "identify", lambda *a, **k: world.cal)
    _filling(monkeypatch, identification, "identify", d, lambda _: 0)
    before = listing(d)
    code, out, err = run(["batch", manifest, "--out", d / "batch", "--workers", "1", "--methods", "ekf", "--quiet"],
                         capsys)
    assert (code, err) == (2, f"pendulum-mhe: error: {line(d / 'batch' / 'rig' / 'calibration.json', 'ENOSPC')}\n")
    assert listing(d, skip=(".filler",)) == {k: v for k, v in before.items() if k != ".filler"}


def test_the_stream_csv_on_a_disk_that_fills_up_keeps_whole_rows(world, disk):
    """``stream --out`` appends batches of rows (from its writer thread): on a real tmpfs with room
    for one batch, the second meets ENOSPC: the one error line, and the file cut back to the whole
    batch before it."""
    from mhe.online._writer import CsvWriter, RowText

    text, rows = RowText(world.result.state_names), stream_rows(world.result)
    batch = len(text.text(rows, header=True).encode())   # the first batch, with its header
    d = disk("512k")
    fill(d, leave=batch)                  # rounded up to pages: less than a page more than one batch
    writer = CsvWriter(d / "e.csv", text)
    for _ in range(2):                    # (a failure shows at the hand-over after it, or at close)
        writer.put(rows)
    with pytest.raises(OutputError) as info:
        writer.close()
    assert str(info.value) == line(d / "e.csv", "ENOSPC")
    assert (d / "e.csv").stat().st_size == writer.size == batch and writer.rows == world.trial.n_frames
    table = pd.read_csv(d / "e.csv")
    assert len(table) == writer.rows and table["theta_rad"].notna().any()


@pytest.mark.parametrize("name", ["EDQUOT", "EFBIG"])
def test_the_stream_csv_refused_at_its_opening_or_a_write(world, tmp_path, monkeypatch, name):
    from mhe.online._writer import CsvWriter, RowText

    module = sys.modules["mhe.online._writer"]
    code = getattr(errno, name)
    real_open = builtins.open
    text = RowText(world.result.state_names)
    monkeypatch.setattr(module, "open", lambda *a, **k: (_ for _ in ()).throw(OSError(code, os.strerror(code))),
                        raising=False)
    with pytest.raises(OutputError) as info:
        CsvWriter(tmp_path / "e.csv", text)
    assert str(info.value) == line(tmp_path / "e.csv", name)
    state = {"left": 1000}
    monkeypatch.setattr(module, "open", lambda p, mode: io.BufferedWriter(_FailingFile(p, "w", code, state))
                        if mode == "wb" else real_open(p, mode), raising=False)
    writer = CsvWriter(tmp_path / "e.csv", text)
    writer.put([])
    writer.put(stream_rows(world.result))
    with pytest.raises(OutputError) as info:
        writer.close()
    assert str(info.value) == line(tmp_path / "e.csv", name)
    assert (tmp_path / "e.csv").read_bytes() == b"" and writer.rows == 0


# --------------------------------------------------------------------------- stdout itself on a full disk

def _cli(args, world, tmp_path, stdout):
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1]), "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, "-m", "mhe.cli", *map(str, args)], stdout=stdout,
                          stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path, timeout=300)


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs Linux's /dev/full")
def test_a_full_disk_under_stdout_costs_no_output(world, tmp_path):
    """``estimate ... > job.log`` with job.log on a full disk (/dev/full: every write ENOSPC): the estimate
    is written all the same, whole (the same bytes as a run with a working stdout), one warning line."""
    args = ["estimate", world.folder / "coupled_holdout.c3d", "--calibration", world.folder / "calibration.json",
            "--method", "ekf", "--out"]
    with open("/dev/full", "w") as full:
        r = _cli(args + ["full.csv"], world, tmp_path, full)
    assert r.returncode == 0, r.stderr
    assert r.stderr.splitlines() == [
        "pendulum-mhe: warning: standard output refused a line: no space left on device (ENOSPC); the lines "
        "after it are lost, the files are written as the exit status says"]
    ok = _cli(args + ["ok.csv"], world, tmp_path, subprocess.DEVNULL)
    assert ok.returncode == 0 and (tmp_path / "full.csv").read_bytes() == (tmp_path / "ok.csv").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full.csv", "ok.csv"]


def test_a_pipe_closed_by_its_reader_costs_no_output_and_prints_nothing(world, tmp_path):
    """``estimate ... | head -1``: the reader leaves after one line (EPIPE on the next): no traceback, no
    warning (the reader wanted no more), the estimate written, exit 0."""
    r_fd, w_fd = os.pipe()
    os.close(r_fd)                        # the reader already gone: the first line is EPIPE
    with os.fdopen(w_fd, "w") as pipe:
        r = _cli(["estimate", world.folder / "coupled_holdout.c3d", "--calibration",
                  world.folder / "calibration.json", "--method", "ekf", "--out", "e.csv"], world, tmp_path, pipe)
    assert r.returncode == 0 and r.stderr == ""
    assert (tmp_path / "e.csv").stat().st_size > 0
