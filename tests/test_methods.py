"""The estimation methods as objects (issue 23): one protocol, the name -> class table that
estimate() and the command line hold, the same numbers through every class."""

import inspect

import numpy as np
import pytest

from mhe import METHODS, estimate
from mhe._methods import METHOD_CLASSES, EstimationMethod, MHEMethod
from mhe.cli import build_parser


def test_the_table_is_the_methods_and_every_class_is_named_by_its_key():
    # METHODS is the Literal's (what type checkers see); the run takes the class from the table
    assert tuple(METHOD_CLASSES) == METHODS
    for name, cls in METHOD_CLASSES.items():
        assert cls.name == name
        run = inspect.signature(cls.run)
        assert list(run.parameters) == list(inspect.signature(EstimationMethod.run).parameters), name
    # the command line's --method choices are the table's
    est = build_parser().commands["estimate"]
    choices = next(a.choices for a in est._actions if "--method" in a.option_strings)
    assert tuple(choices) == METHODS


def test_a_built_estimator_and_the_name_run_the_same_class_to_the_same_numbers(sample_calibration):
    # estimate(method=<a built MHE>) runs MHEMethod(estimator), estimate(method="mhe") the table's
    # MHEMethod(): the same compiled MHE on the same numbers, so equal to the last bit
    from pathlib import Path

    from mhe import MHEOptions
    from mhe.estimate import built_estimator
    from pendulum_rig import Trial, read_trial

    full = read_trial(Path(__file__).resolve().parents[1] / "data" / "sample" / "coupled_holdout.c3d")
    n = 300                                                   # 3 s at 100 Hz
    trial = Trial(time_s=full.time_s[:n].copy(), markers={m: np.asarray(full.marker(m))[:n].copy()
                                                          for m in full.markers},
                  rate_hz=full.rate_hz, source=full.source, name=full.name)
    by_name = estimate(trial, sample_calibration, check=False)
    by_object = estimate(trial, sample_calibration, method=built_estimator(sample_calibration, MHEOptions()),
                         check=False)
    np.testing.assert_array_equal(by_name.x, by_object.x)
    np.testing.assert_array_equal(by_name.frame_status, by_object.frame_status)
    with pytest.raises(TypeError):
        MHEMethod(None, None)                                  # one field: the estimator
