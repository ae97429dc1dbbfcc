"""Shared fixtures: small synthetic rigs with known parameters (seeded)."""

import pytest

from pendulum_rig import SynthOptions, TrialSpec, paper_preset, simulate_rig

SHORT_TRIALS = (
    TrialSpec("locked_decay", "locked", 10.0, theta0_rad=0.4),
    TrialSpec("slider_decay", "slider", 2.0, r0_offset_mm=10.0),
    TrialSpec("coupled_decay", "coupled", 6.0, theta0_rad=0.4, r0_offset_mm=5.0),
    TrialSpec("coupled_holdout", "coupled", 4.0, theta0_rad=-0.3, in_manifest=False),
)


@pytest.fixture(scope="session")
def short_rig(tmp_path_factory):
    """A paper-preset rig with short trials in C3D and CSV (about 2 s to make)."""
    out = tmp_path_factory.mktemp("short_rig")
    return simulate_rig(paper_preset(), out, options=SynthOptions(trials=SHORT_TRIALS, seed=7), preset="paper")


@pytest.fixture(scope="session")
def sample_calibration():
    """The sample rig's calibration (data/sample, identified once per session, about 6 s), with its
    process-noise level, as ``pendulum-mhe identify`` makes it."""
    from pathlib import Path

    from identification import identify
    from pendulum_rig import read_rig

    rig = read_rig(Path(__file__).resolve().parents[1] / "data" / "sample" / "rig.toml")
    return identify(rig)


@pytest.fixture(scope="session")
def sample_calibration_json(sample_calibration, tmp_path_factory):
    """``calibration.json`` of :func:`sample_calibration`, written once per session."""
    return sample_calibration.write_json(tmp_path_factory.mktemp("sample_calibration") / "calibration.json")


def drawn_rig(seed: int, folder, durations_s=(2.0, 1.0, 4.0, 6.0)):
    """A rig drawn from wide ranges (:func:`pendulum_rig.random_rig.random_rig`: geometry, yaw,
    friction, rate, noise), simulated by the non-smooth simulator into ``folder``.

    Returns ``(rr, cal, holdout)``: the draw, its true calibration with the process noise
    identified from its trials, and its held-out coupled trial (C3D) as read.
    """
    from identification import process_noise
    from mhe.synthetic import truth_calibration
    from pendulum_rig import read_rig, read_trial
    from pendulum_rig.random_rig import random_rig

    rr = random_rig(seed, durations_s=durations_s)
    simulate_rig(rr.params, folder, options=rr.options)
    cal = process_noise(truth_calibration(rr), read_rig(folder / "rig.toml"))
    return rr, cal, read_trial(folder / "coupled_holdout.c3d")


def sigint_default() -> None:
    """``preexec_fn`` of a child that must take Ctrl-C: SIGINT at its default and unblocked (a job
    started in the background inherits it ignored, a thread of the test process may have it blocked),
    so that Python installs its handler and a test of the interrupt tests it."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def stream_rows(result):
    """An :class:`~mhe.result.EstimateResult`'s frames as the rows ``stream --out`` hands its writer
    thread (:class:`mhe._loop.Row`; :class:`mhe.online._writer.RowText` makes estimate.csv's text of them)."""
    import math

    from mhe._loop import Row

    p = result.parameters
    return [Row(k=k, time_s=float(result.time_s[k]), x=result.x[k], std=result.x_std[k],
                p=None if p is None else p[k], step_s=math.nan, iterations=0,
                status=result.status_names[result.frame_status[k]], nis=float(result.nis[k]), m=3, gated=False,
                outlier=bool(result.outlier[k]), mismatch=bool(result.mismatch[k]))
            for k in range(len(result.time_s))]
