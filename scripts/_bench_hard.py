"""The ``--hard`` section of scripts/bench_identify.py: identification on hard randomised rigs, as a lab's
first run.

The rigs (:func:`hard_rigs`, seeded, drawn by :func:`pendulum_rig.random_rig.random_rig` and written
by :func:`pendulum_rig.simulate_rig` into a temporary folder):

* ``200 Hz``: 200 Hz, the locked and the coupled calibration trials 90 s long, the frequency
  ratio drawn over :class:`pendulum_rig.random_rig.RigRanges`' range (1.8-15; seeds 0 and 1) and
  one at the 2:1 internal resonance (ratio 2.0, seed 2). The slider decay on the horizontal rod is
  10 s, as a lab records it: Coulomb friction stops the slider within seconds, and a 90 s slider
  trial is refused by the trial-kind check (:func:`identification.identify`: its travel is taken
  between the 1st and 99th percentiles, so a slider at rest for 95 % of the trial "does not
  move"; seeds 0 and 1, mu 0.088 and 0.049);
* ``heavy friction``: Coulomb mu 0.08-0.15 at 60 Hz with 0.5 mm marker noise and no encoder (the
  ``[reference]`` table dropped from the written rig.toml; seeds 0-2; 60, 8 and 60 s trials);
* ``slow slider``: frequency ratio 1.5-2.0, mu 0-0.15, at 60 Hz (seeds 0 and 1; 60, 8, 60 s);
* and the sample rig (``data/sample/rig.toml``).

Each is identified in a child process exactly as the CLI does (``python -m mhe.cli identify RIG.toml
--out cal.json``), its wall time measured around it, with an empty compile cache
(``PENDULUM_MHE_CACHE`` a fresh temporary folder per rig: a lab's first run on a new rig); with
``--warm`` a second run keeps that cache. The phases are read from the written calibration's
``fit.details.phases_s``; "process start-up + rest" is the wall time less their sum (the
interpreter's and the packages' import, reading the rig, writing the calibration); the child's CPU time
(user + system over its threads: less sensitive to the other users of a shared machine than the wall
time) and the load average before and after each run are printed with it. The goals: every
randomised rig under 60 s on 2 cores, the sample under 10 s. ``--quick``: one rig of each family
with short trials (200 Hz: 3 x 8 s; the others 10, 2, 10 s), the sample rig skipped.
"""

from __future__ import annotations

import json
import math
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from coverage_study import FAMILIES, Family
from pendulum_rig import simulate_rig
from pendulum_rig.atomic import write_text_atomic
from pendulum_rig.random_rig import RigRanges

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "data" / "sample" / "rig.toml"
#: The goals, s of wall time on 2 cores: a randomised rig's, the sample rig's.
GOAL_S = {"random": 60.0, "sample": 10.0}
REST = "process start-up + rest"
#: The trial lengths, s (locked, slider, coupled, held out; the held-out log is not identified).
DURATIONS = {"200 Hz": (90.0, 10.0, 90.0, 2.0), "heavy friction": (60.0, 8.0, 60.0, 2.0),
             "slow slider": (60.0, 8.0, 60.0, 2.0)}
QUICK_DURATIONS = {"200 Hz": (8.0, 8.0, 8.0, 2.0), "heavy friction": (10.0, 2.0, 10.0, 2.0),
                   "slow slider": (10.0, 2.0, 10.0, 2.0)}
_REFERENCE = re.compile(r"^\[reference\]\n(?:(?!\[).*\n)*", re.M)


@dataclass(frozen=True)
class HardRig:
    """One hard rig of the benchmark.

    Attributes
    ----------
    label : str
        Its row's name.
    family : str
        A key of :data:`DURATIONS`.
    what : str
        What makes it hard.
    seed : int
    draw : Family
        Its ranges and the recording it fixes.
    encoder : bool
        False: the ``[reference]`` table is dropped from the written rig.toml.
    """

    label: str
    family: str
    what: str
    seed: int
    draw: Family = field(repr=False)
    encoder: bool = True


def hard_rigs(quick: bool = False) -> list[HardRig]:
    """The benchmark's hard rigs (``quick``: the first of each family)."""
    long_s = (QUICK_DURATIONS if quick else DURATIONS)["200 Hz"][0]
    at_200 = Family(f"200 Hz, 2 x {long_s:g} s trials", RigRanges(), {"rate_hz": 200.0})
    resonant = Family(f"200 Hz, 2 x {long_s:g} s trials, 2:1 resonance", RigRanges(frequency_ratio=(2.0, 2.0)),
                      {"rate_hz": 200.0})
    heavy, slow = FAMILIES["heavy-friction"], FAMILIES["slow-slider"]
    families = {
        "200 Hz": [HardRig("200hz-s0", "200 Hz", at_200.what + ", ratio drawn", 0, at_200),
                   HardRig("200hz-s1", "200 Hz", at_200.what + ", ratio drawn", 1, at_200),
                   HardRig("200hz-2to1", "200 Hz", resonant.what, 2, resonant)],
        "heavy friction": [HardRig(f"heavy-s{s}", "heavy friction", heavy.what + ", no encoder", s, heavy,
                                   encoder=False) for s in range(3)],
        "slow slider": [HardRig(f"slow-s{s}", "slow slider", slow.what, s, slow) for s in range(2)],
    }
    return [rigs[0] for rigs in families.values()] if quick else [r for rigs in families.values() for r in rigs]


def make_rig(rig: HardRig, folder: Path, quick: bool = False) -> tuple[Path, str]:
    """Simulate and write ``rig`` in ``folder``; its manifest and what was drawn (one line)."""
    durations = (QUICK_DURATIONS if quick else DURATIONS)[rig.family]
    rr = rig.draw.rig(rig.seed, durations)
    simulate_rig(rr.params, folder, options=rr.options, progress=False)
    manifest = folder / "rig.toml"
    if not rig.encoder:
        text, n = _REFERENCE.subn("", manifest.read_text())
        if n != 1:
            raise RuntimeError(f"{manifest}: expected one [reference] table to drop, found {n}")
        write_text_atomic(manifest, text)
    nd = rr.nondimensional
    drawn = (f"ratio {nd.omega_q_over_omega_theta:.2f}, mu {nd.mu:.3f}, {rr.options.rate_hz:g} Hz, noise "
             f"{rr.options.noise_mm:.2f} mm, trials {'/'.join(f'{d:g}' for d in durations[:3])} s, "
             f"{'encoder' if rig.encoder else 'no encoder'}")
    return manifest, drawn


def _load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def identify_child(manifest: Path, out: Path, cache: Path) -> dict:
    """``python -m mhe.cli identify manifest --out out`` with ``PENDULUM_MHE_CACHE=cache``: its wall
    time, its CPU time (user + system, of all its threads), exit status, the load average before and
    after it, and the written calibration's phases (s)."""
    env = {**os.environ, "PENDULUM_MHE_CACHE": str(cache),
           "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)}
    load = _load()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "mhe.cli", "identify", str(manifest), "--out", str(out)],
                          capture_output=True, text=True, env=env, cwd=out.parent, check=False)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    run = {"wall": wall, "cpu": cpu, "load": load, "load_after": _load(), "exit": proc.returncode, "phases": {},
           "status": ""}
    if proc.returncode != 0 or not out.exists():
        last = (proc.stderr.strip().splitlines() or proc.stdout.strip().splitlines() or ["no output"])[-1]
        run["status"] = f"failed (exit {proc.returncode}): {last}"
        return run
    fit = json.loads(out.read_text()).get("fit", {})
    run["phases"] = {k: float(v) for k, v in fit.get("details", {}).get("phases_s", {}).items()}
    run["status"] = f"{fit.get('status', '?')}, {fit.get('iterations', '?')} iterations"
    return run


def _runs(manifest: Path, work: Path, warm: bool) -> list[dict]:
    """The cold run (a fresh cache) and, with ``warm``, a second one on the cache it left."""
    cache = work / "cache"
    cache.mkdir()
    runs = [identify_child(manifest, work / "cal_cold.json", cache)]
    if warm:
        runs.append(identify_child(manifest, work / "cal_warm.json", cache))
    return runs


def _print_rows(label: str, what: str, runs: list[dict], goal: float) -> None:
    """The rig's rows of the phase table: every phase, the rest, the total wall, the load."""
    names = list(dict.fromkeys(k for r in runs for k in r["phases"]))
    for name in names:
        print(f"{label} | {what} | {name} | " + " | ".join(f"{r['phases'].get(name, math.nan):.2f}" for r in runs))
    rest = [r["wall"] - sum(r["phases"].values()) if r["phases"] else math.nan for r in runs]
    print(f"{label} | {what} | {REST} | " + " | ".join(f"{x:.2f}" for x in rest))
    print(f"{label} | {what} | total wall | " + " | ".join(f"{r['wall']:.2f}" for r in runs)
          + f" | goal < {goal:g} s: " + ("met" if runs[0]["wall"] < goal else "MISSED")
          + "; CPU " + ", ".join(f"{r['cpu']:.1f} s" for r in runs)
          + "; load before/after " + ", ".join(f"{r['load']} / {r['load_after']}" for r in runs) + "; "
          + "; ".join(r["status"] for r in runs))
    sys.stdout.flush()


def run_hard(quick: bool = False, warm: bool = False, only: tuple[str, ...] = ()) -> int:
    """Generate the hard rigs, identify each in a child process, print the tables (0; 1 if one failed).

    ``only``: the labels to run (``sample`` among them for the sample rig); empty: all.
    """
    rigs = [r for r in hard_rigs(quick) if not only or r.label in only]
    cols = ["rig", "what makes it hard", "phase", "cold s"] + (["warm s"] if warm else [])
    summary = []
    with tempfile.TemporaryDirectory(prefix="bench_hard_") as tmp:
        made = []
        for rig in rigs:
            t0 = time.perf_counter()
            manifest, drawn = make_rig(rig, Path(tmp) / rig.label / "rig", quick)
            print(f"  {rig.label}: {drawn} (generated in {time.perf_counter() - t0:.1f} s)")
            made.append((rig.label, rig.what, manifest, GOAL_S["random"]))
        if quick or (only and "sample" not in only):
            why = "--quick" if quick else "not in --hard-rigs"
            print(f"  sample: skipped ({why}: {SAMPLE.relative_to(ROOT)} is not identified)")
        else:
            made.append(("sample", "none (the sample rig, 100 Hz, 60/5/60 s)", SAMPLE, GOAL_S["sample"]))
        print("\nidentification in a child process (python -m mhe.cli identify), an empty compile cache per rig"
              + (", then a second run on the cache it left (warm)" if warm else ""))
        print(" | ".join(cols))
        print(" | ".join("---" for _ in cols))
        for label, what, manifest, goal in made:
            work = Path(tmp) / label / "work"
            work.mkdir(parents=True)
            runs = _runs(manifest, work, warm)
            _print_rows(label, what, runs, goal)
            summary.append((label, what, runs, goal))
    print("\nsummary (goal: every randomised rig < 60 s on 2 cores, the sample < 10 s)")
    print("rig | what makes it hard | cold wall s | phases s | " + REST + " s | " + ("warm wall s | " if warm else "")
          + "goal s | met | child CPU s | load (1, 5, 15 min) before / after the cold run")
    for label, what, runs, goal in summary:
        cold = runs[0]
        warm_text = (f"{runs[1]['wall']:.1f} | " if warm else "")
        phases = sum(cold["phases"].values()) if cold["phases"] else math.nan
        print(f"{label} | {what} | {cold['wall']:.1f} | {phases:.1f} | {cold['wall'] - phases:.1f} | {warm_text}"
              f"{goal:g} | {'yes' if cold['wall'] < goal and not cold['exit'] else 'NO'} | {cold['cpu']:.1f} | "
              f"{cold['load']} / {cold['load_after']}")
    return 1 if any(r["exit"] for _, _, runs, _ in summary for r in runs) else 0
