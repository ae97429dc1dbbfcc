"""Batch studies (issue 10): the pure parts of ``pendulum-mhe study`` (mhe/study.py): the ``--vary``
items, the study's rigs, a study rig's files and manifest, the truth in the estimates' convention and
the planning charts."""

import math
import pickle

import numpy as np
import pandas as pd
import pytest

from mhe.batch import (
    STUDY_MANIFEST,
    VARY_KEYS,
    parse_vary,
    plot_planning,
    simulate_study_rig,
    study_rigs,
    truth_angle,
)
from pendulum_rig import (
    PARAMETER_NAMES,
    DataError,
    SynthOptions,
    TrialSpec,
    paper_preset,
    read_rig,
)

SHORT = (
    TrialSpec("locked_decay", "locked", 3.0, theta0_rad=0.4),
    TrialSpec("slider_decay", "slider", 2.0, r0_offset_mm=10.0),
    TrialSpec("coupled_decay", "coupled", 3.0, theta0_rad=0.4, r0_offset_mm=5.0),
    TrialSpec("coupled_holdout", "coupled", 3.0, theta0_rad=-0.3, in_manifest=False),
)
PNG = b"\x89PNG\r\n\x1a\n"


def test_parse_vary_known_answers():
    assert parse_vary(["noise_mm=0.1,0.3,1.0", "rate_hz=60,100,200"]) == {
        "noise_mm": (0.1, 0.3, 1.0), "rate_hz": (60.0, 100.0, 200.0)}
    out = parse_vary(["gaps_per_marker=0,3.0", "encoder_ratio=1, 4", "mu=0.02"])
    assert out == {"gaps_per_marker": (0, 3), "encoder_ratio": (1, 4), "mu": (0.02,)}
    assert all(type(v) is int for v in out["gaps_per_marker"] + out["encoder_ratio"])
    assert type(parse_vary(["rate_hz=60"])["rate_hz"][0]) is float
    assert list(parse_vary(["rate_hz=60", "noise_mm=1"])) == ["rate_hz", "noise_mm"]   # the order given
    assert parse_vary([]) == {}


def test_parse_vary_unknown_key_names_the_key_and_the_valid_keys():
    with pytest.raises(DataError, match=r"--vary.*alpha.*rate_hz.*noise_mm.*log_duration_s.*unknown key 'noize_mm'"):
        parse_vary(["noize_mm=0.1"])


@pytest.mark.parametrize("items, found", [
    (["noise_mm=0.1,abc"], "'abc' in 'noise_mm=0.1,abc'"),
    (["noise_mm=0.1,"], "'' in 'noise_mm=0.1,'"),
    (["noise_mm=nan"], "'nan' in 'noise_mm=nan'"),
    (["gaps_per_marker=2.5"], "'2.5' in 'gaps_per_marker=2.5'"),
    (["noise_mm="], "none in 'noise_mm='"),
    (["noise_mm"], "'noise_mm'"),
    (["noise_mm=0.1", "noise_mm=0.3"], "'noise_mm' again in 'noise_mm=0.3'"),
    (["noise_mm=0.1,0.10"], "a repeated value in 'noise_mm=0.1,0.10'"),
])
def test_parse_vary_errors_name_vary_and_the_item(items, found):
    with pytest.raises(DataError) as info:
        parse_vary(items)
    assert info.value.field == "--vary" and info.value.found == found


def test_study_rigs_is_the_product_times_the_seeds_with_unique_names():
    vary = parse_vary(["noise_mm=0.1,0.3,1.0", "rate_hz=60,100", "yaw_rad=-0.3,0.6"])
    rigs = study_rigs("paper", vary, 3)
    assert len(rigs) == 3 * 2 * 2 * 3
    assert len({r.name for r in rigs}) == len(rigs)
    assert all(set(r.name) <= set("abcdefghijklmnopqrstuvwxyz0123456789_=.-") for r in rigs)
    assert rigs[0].name == "noise_mm=0.1_rate_hz=60_yaw_rad=-0.3_seed=0"
    # a stable order: the first key slowest, the seed fastest; the seed goes into the options
    assert [r.seed for r in rigs[:4]] == [0, 1, 2, 0] and [r.options.seed for r in rigs[:3]] == [0, 1, 2]
    assert rigs[3].settings == {"noise_mm": 0.1, "rate_hz": 60.0, "yaw_rad": 0.6}
    assert rigs[-1].settings == {"noise_mm": 1.0, "rate_hz": 100.0, "yaw_rad": 0.6}
    assert all(r.options.formats == ("c3d",) and r.preset == "paper" for r in rigs)
    assert pickle.loads(pickle.dumps(rigs[5])) == rigs[5]                       # shipped to workers
    assert [r.name for r in study_rigs("paper", {}, 2)] == ["seed=0", "seed=1"]


@pytest.mark.parametrize("key, values", [("mu", (0.02, 0.08)), ("gamma", (60.0, 300.0)),
                                         ("alpha", (0.03, 0.12)), ("L", (0.2, 0.5)), ("omega_s", (3.0, 8.0))])
def test_a_varied_nondimensional_group_holds_the_presets_others(key, values):
    preset = paper_preset()
    nd0 = preset.to_nondimensional()
    rigs = study_rigs("paper", {key: values}, 1)
    assert [r.settings[key] for r in rigs] == list(values)
    for rig in rigs:
        nd = rig.params.to_nondimensional()
        for name in PARAMETER_NAMES:
            want = rig.settings[key] if name == key else getattr(nd0, name)
            assert getattr(nd, name) == pytest.approx(want, rel=1e-12), name
        assert rig.params.It == pytest.approx(preset.It, rel=1e-12)     # the preset's mass scale
        assert rig.params.Ic == preset.Ic and rig.params.b == preset.b
        # gravity is the set's; the preset's unless alpha, beta, omega_s or L varies
        assert rig.params.g == pytest.approx(nd.g_implied, rel=1e-12)
        if key in ("mu", "gamma"):
            assert rig.params.g == pytest.approx(preset.g, rel=1e-12) and rig.params.Rc == pytest.approx(preset.Rc)
        assert rig.options == SynthOptions(formats=("c3d",))


def test_options_geometry_and_log_duration_land_where_they_belong():
    base = SynthOptions(formats=("c3d",))
    (rig,) = study_rigs("paper", parse_vary(["rate_hz=60", "noise_mm=0.4", "gaps_per_marker=1",
                                             "encoder_counts=4096", "gap_max_s=0.2", "slider_lateral_mm=5",
                                             "pendulum_along_mm=300", "log_duration_s=12.5"]), 1)
    o = rig.options
    assert (o.rate_hz, o.noise_mm, o.gaps_per_marker, o.encoder_counts) == (60.0, 0.4, 1, 4096)
    assert o.gap_s == (base.gap_s[0], 0.2)
    assert (o.geometry.slider_lateral_mm, o.geometry.pendulum_along_mm) == (5.0, 300.0)
    assert o.geometry.yaw_rad == base.geometry.yaw_rad and o.geometry.pivot_mm == base.geometry.pivot_mm
    # the held-out trial's duration only
    assert [t.duration_s for t in o.trials] == [t.duration_s if t.in_manifest else 12.5 for t in base.trials]
    assert [t.in_manifest for t in o.trials] == [t.in_manifest for t in base.trials]
    assert rig.params == paper_preset()
    assert {"noise_mm", "rate_hz", "log_duration_s", *PARAMETER_NAMES} <= set(VARY_KEYS)


@pytest.mark.parametrize("vary, field", [
    ({"noise_mm": (0.1, -1.0)}, "--vary noise_mm=-1"),
    ({"rate_hz": (0.0,)}, "--vary rate_hz=0"),
    ({"gamma": (0.5,)}, "--vary gamma=0.5"),
    ({"mu": (1.5,)}, "--vary mu=1.5"),
    ({"encoder_sign": (2,)}, "--vary encoder_sign=2"),
    ({"log_duration_s": (0.0,)}, "--vary log_duration_s=0"),
    ({"alpha": (0.001,)}, "--vary alpha=0.001"),                  # g = 716 m/s^2: no rig
    ({"gap_min_s": (0.3,), "gap_max_s": (0.2,)}, "--vary gap_min_s=0.3 gap_max_s=0.2"),   # only together
])
def test_study_rigs_errors_name_the_setting_and_value(vary, field):
    with pytest.raises(DataError) as info:
        study_rigs("paper", vary, 1)
    assert info.value.field == field


def test_study_rigs_refuses_bad_seeds_presets_and_keys():
    with pytest.raises(DataError, match="--seeds"):
        study_rigs("paper", {}, 0)
    with pytest.raises(DataError, match="--preset.*paper"):
        study_rigs("nope", {}, 1)
    with pytest.raises(DataError, match="unknown key 'foo'"):
        study_rigs("paper", {"foo": (1.0,)}, 1)
    with pytest.raises(DataError, match="held-out trial"):
        study_rigs("paper", {"log_duration_s": (5.0,)}, 1, base=SynthOptions(trials=SHORT[:3]))


@pytest.fixture(scope="module")
def study_rig(tmp_path_factory):
    base = SynthOptions(formats=("c3d",), trials=SHORT, rate_hz=50.0, encoder_sign=-1, encoder_offset_rad=0.2)
    (rig,) = study_rigs("paper", {"noise_mm": (0.2,), "log_duration_s": (2.0,)}, 1, base=base)
    return rig, simulate_study_rig(rig, tmp_path_factory.mktemp("study") / rig.name)


def test_study_manifest_lists_the_calibration_trials_and_the_holdout_as_a_log(study_rig):
    rig, manifest = study_rig
    assert manifest.name == STUDY_MANIFEST and manifest.parent.name == rig.name
    study, plain = read_rig(manifest), read_rig(manifest.parent / "rig.toml")
    assert [e.file.name for e in study.logs] == ["coupled_holdout.c3d"]
    assert [(e.file.name, e.kind) for e in study.calibration_rig().trials] == [
        (e.file.name, e.kind) for e in plain.trials]
    assert (study.pendulum_marker, study.slider_marker, study.encoder_channel, study.known) == (
        plain.pendulum_marker, plain.slider_marker, plain.encoder_channel, plain.known)
    assert study.name == rig.name
    assert study.logs[0].trial.time_s[-1] == pytest.approx(2.0)


def test_truth_angle_is_in_the_encoders_convention(study_rig):
    _, manifest = study_rig
    log = read_rig(manifest).logs[0]
    time_s, theta = truth_angle(manifest.parent, "coupled_holdout")
    assert np.array_equal(time_s, log.trial.time_s)
    enc_t, enc = read_rig(manifest).encoder_angle(log.trial)
    # the encoder reads -theta + 0.2, quantised to 65536 counts/rev: within half a count
    diff = np.interp(time_s, enc_t, enc) - theta
    assert np.max(np.abs(diff)) <= math.pi / 65536 + 1e-7
    assert np.array_equal(truth_angle(manifest.parent, "coupled_holdout.c3d")[1], theta)


def test_truth_angle_names_the_missing_file(study_rig, tmp_path):
    _, manifest = study_rig
    with pytest.raises(DataError, match=r"nope_states\.csv\.gz: file"):
        truth_angle(manifest.parent, "nope")
    with pytest.raises(DataError, match=r"truth\.json: file"):
        truth_angle(tmp_path, "coupled_holdout")


def _table() -> pd.DataFrame:
    rows = []
    for noise in (0.1, 0.3, 1.0, 3.0):
        for rate in (60.0, 200.0):
            for seed in range(3):
                common = {"rig": f"noise_mm={noise:g}_rate_hz={rate:g}_seed={seed}", "noise_mm": noise,
                          "rate_hz": rate, "gain": 1.0, "seed": seed, "status": "ok"}
                rows.append({**common, "log": "", "method": "shooting", "theta_rmse_deg": np.nan})   # a rig row
                for method, f in (("mhe", 1.0), ("ekf", 1.5)):
                    rows.append({**common, "log": "coupled_holdout", "method": method,
                                 "theta_rmse_deg": f * noise * (1 + 0.1 * seed) * (100 / rate) ** 0.5})
    rows[-1].update(status="error", theta_rmse_deg=np.nan)
    return pd.DataFrame(rows)


def test_plot_planning_writes_one_png_per_setting(tmp_path):
    paths = plot_planning(_table(), ["noise_mm", "rate_hz", "gain"], tmp_path / "plots")
    assert [p.name for p in paths] == ["rmse_vs_noise_mm.png", "rmse_vs_rate_hz.png", "rmse_vs_gain.png"]
    for p in paths:   # gain has a single value: still a chart
        assert p.is_file() and p.read_bytes()[:8] == PNG
    assert sorted(f.name for f in (tmp_path / "plots").iterdir()) == sorted(p.name for p in paths)  # no leftovers
    # no successful row at all: an empty chart, not an error; min-max band
    failed = _table().assign(status="error")
    (p,) = plot_planning(failed, {"noise_mm": (0.1,)}, tmp_path, band=(0, 100))
    assert p.read_bytes()[:8] == PNG


def test_plot_planning_refuses_a_missing_column(tmp_path):
    with pytest.raises(DataError, match="yaw_rad: expected a column of the results table"):
        plot_planning(_table(), ["yaw_rad"], tmp_path)
