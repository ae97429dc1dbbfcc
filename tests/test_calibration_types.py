"""The typed parts of a Calibration (ModelOptions, EncoderAlignment, ProcessNoise): checked when a
calibration is made, and calibration.json written and read back unchanged."""

import dataclasses
import json

import pytest

from identification import Calibration, EncoderAlignment, FitInfo, ProcessNoise, read_calibration
from pendulum_rig import DataError, Geometry, ModelOptions, RodGeometry, Status, paper_nondimensional
from pendulum_rig.params import PARAMETER_NAMES


def _calibration(**kw) -> Calibration:
    """A calibration made in memory (every field JSON can carry, no nan: nan != nan)."""
    nd = paper_nondimensional()
    base = dict(
        rig="typed", method="shooting", parameters=nd, std={k: 0.01 * abs(getattr(nd, k)) for k in PARAMETER_NAMES},
        derived=nd.derived(), derived_std={"zeta_theta": 1e-4, "zeta_q": 2e-3, "omega_q_over_omega_theta": 1e-3,
                                           "Omega_r": 0.02},
        geometry=Geometry(pivot_mm=(100.0, 200.0, 1500.0), yaw_rad=0.3, pendulum_along_mm=250.0,
                          slider_lateral_mm=8.0, slider_out_of_plane_mm=12.0),
        marker_sigma_mm=0.15,
        fit=FitInfo(status=Status.from_solver("Solve_Succeeded"), success=True, iterations=12, wall_s=3.5,
                    trials=("locked.c3d", "coupled.c3d"), cost=101.25, details={"stages": [1, 2]}),
        g=9.81, rods={"slider_decay": RodGeometry(origin_mm=(90.0, 210.0, 1200.0), yaw_rad=0.31)},
        status_of={k: "free" for k in PARAMETER_NAMES}, warnings=("a warning",),
        markers={"pendulum": "PEND", "slider": "SLIDER"},
    )
    return Calibration(**{**base, **kw})


WITH_ALL = dict(encoder=EncoderAlignment(sign=-1, offset_rad=0.0312, rms_rad=4e-4, channel="enc", unit="deg"),
                model=ModelOptions(normal_force="paper", smoothing="sqrt", eps=2e-3), substeps=8,
                process_noise=ProcessNoise(q=(0.02, 0.0015), rule="maximum likelihood", loglik=-12.5))
CASES = {
    "everything": WITH_ALL,
    "no-encoder-no-noise": dict(model=ModelOptions(eps=1e-3), substeps=4),
    "classical": dict(method="classical"),
    "noise-only": dict(process_noise=ProcessNoise(q=[0.1, 0.002])),
}


@pytest.mark.parametrize("case", CASES, ids=list(CASES))
def test_write_read_round_trip_is_equal(case, tmp_path):
    cal = _calibration(**CASES[case])
    path = cal.write_json(tmp_path / "calibration.json")
    back = read_calibration(path)
    assert back == cal
    for name in ("encoder", "model", "process_noise", "substeps"):
        assert getattr(back, name) == getattr(cal, name), name
    # and the file written again is the same file, byte for byte
    assert back.write_json(tmp_path / "again.json").read_text() == path.read_text()


def test_the_typed_fields_are_written_as_the_json_tables():
    d = json.loads(json.dumps(_calibration(**WITH_ALL).to_dict()))
    assert d["encoder"] == {"sign": -1, "offset_rad": 0.0312, "rms_rad": 4e-4, "channel": "enc", "unit": "deg"}
    assert d["model"] == {"normal_force": "paper", "smoothing": "sqrt", "eps": 2e-3, "substeps": 8}
    assert d["noise"] == {"marker_sigma_mm": 0.15, "process_q": [0.02, 0.0015], "process_q_rule": "maximum likelihood"}
    bare = _calibration(method="classical").to_dict()
    assert bare["encoder"] is None and bare["model"] == {} and bare["noise"] == {"marker_sigma_mm": 0.15}


def test_a_model_table_reads_as_model_options_with_defaults(tmp_path):
    d = _calibration(**WITH_ALL).to_dict()
    for table, model, substeps in (({}, None, None), ({"substeps": 4}, None, 4),
                                   ({"eps": 0.005}, ModelOptions(eps=0.005), None)):
        path = tmp_path / "cal.json"
        path.write_text(json.dumps({**d, "model": table}))
        back = read_calibration(path)
        assert (back.model, back.substeps) == (model, substeps)


WRONG = {
    "model": {"normal_force": "physical", "smoothing": "tanh", "eps": 1e-3},
    "encoder": {"sign": 1, "offset_rad": 0.0, "rms_rad": 0.0, "channel": "", "unit": "rad"},
    "process_noise": {"q": [0.02, 0.001], "rule": ""},
    "parameters": paper_nondimensional().to_dict(),
    "geometry": (100.0, 200.0, 1500.0),
    "fit": {"status": "ok", "success": True},
}


@pytest.mark.parametrize("field", WRONG, ids=list(WRONG))
def test_a_wrong_typed_field_raises_a_data_error_naming_it(field):
    with pytest.raises(DataError, match=field) as info:
        _calibration(**{field: WRONG[field]})
    assert info.value.field == field and type(WRONG[field]).__name__ in info.value.found
    # dataclasses.replace makes a calibration too: checked the same way
    with pytest.raises(DataError, match=field):
        dataclasses.replace(_calibration(), **{field: WRONG[field]})


@pytest.mark.parametrize("substeps", [0, True, 4.0, "4"])
def test_substeps_must_be_a_positive_integer(substeps):
    with pytest.raises(DataError, match="substeps"):
        _calibration(substeps=substeps)


@pytest.mark.parametrize("q", [(0.02,), (0.02, -1.0), (0.02, float("nan")), "ab", (True, 0.1), None])
def test_process_noise_needs_two_positive_finite_numbers(q):
    with pytest.raises(DataError, match=r"process_noise\.q"):
        ProcessNoise(q=q)


def test_process_noise_stores_floats_and_leaves_loglik_out_of_the_comparison():
    import numpy as np

    p = ProcessNoise(q=np.array([0.02, 0.001]), rule="r", loglik=-3.0)
    assert p.q == (0.02, 0.001) and all(type(v) is float for v in p.q)
    assert p == ProcessNoise(q=(0.02, 0.001), rule="r")
    with pytest.raises(DataError, match=r"process_noise\.rule"):
        ProcessNoise(q=(0.02, 0.001), rule=None)


@pytest.mark.parametrize("kw, field", [
    (dict(sign=True), "encoder.sign"), (dict(sign=2), "encoder.sign"),
    (dict(offset_rad=float("inf")), "encoder.offset_rad"), (dict(offset_rad="0.1"), "encoder.offset_rad"),
    (dict(channel=None), "encoder.channel"), (dict(unit=1), "encoder.unit"),
])
def test_encoder_alignment_checks_its_fields(kw, field):
    with pytest.raises(DataError) as info:
        EncoderAlignment(**{**dict(sign=1, offset_rad=0.0, rms_rad=0.0), **kw})
    assert info.value.field == field


@pytest.mark.parametrize("edit, field", [
    (lambda d: d["encoder"].update(channel=3), "encoder.channel"),
    (lambda d: d["encoder"].update(rms_rad="small"), "encoder.rms_rad"),
    (lambda d: d["encoder"].update(sign=True), "encoder"),
    (lambda d: d["model"].update(eps="0.001"), "model.eps"),
    (lambda d: d["noise"].update(process_q=[0.1]), "noise.process_q"),
])
def test_a_malformed_table_in_the_file_names_the_file_and_the_field(edit, field, tmp_path):
    d = _calibration(**WITH_ALL).to_dict()
    edit(d)
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(d))
    with pytest.raises(DataError) as info:
        read_calibration(path)
    assert info.value.field == field and info.value.file == str(path)
