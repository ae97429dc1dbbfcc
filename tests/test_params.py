"""Parameters: conversions both ways, derived quantities, validation."""

import json
import math

import numpy as np
import pytest

from pendulum_rig import DataError, NondimensionalParameters, PhysicalParameters, load_parameters, paper_preset
from pendulum_rig.params import paper_nondimensional


def random_physical(rng) -> PhysicalParameters:
    return PhysicalParameters(
        M=rng.uniform(0.5, 3), Rc=rng.uniform(0.1, 0.4), Jc=rng.uniform(0.01, 0.1), m=rng.uniform(0.05, 0.3),
        Ic=rng.uniform(0, 1e-4), k1=rng.uniform(100, 500), k2=rng.uniform(100, 500), l1=rng.uniform(0.2, 0.4),
        b=rng.uniform(0.01, 0.05), c_theta=rng.uniform(0, 0.01), d=rng.uniform(0, 1e-3), c_r=rng.uniform(0, 0.05),
        mu=rng.uniform(0, 0.1), g=9.81)


def test_round_trip_physical_nondimensional_physical():
    rng = np.random.default_rng(1)
    for _ in range(20):
        p = random_physical(rng)
        nd = p.to_nondimensional()
        back = nd.to_physical(m=p.m, Rc=p.Rc, Ic=p.Ic, k2_fraction=p.k2 / p.k, b=p.b)
        # pure algebra: equal to rounding (1e-10 relative leaves room for a few ulps of cancellation)
        for name, value in p.to_dict().items():
            assert getattr(back, name) == pytest.approx(value, rel=1e-10, abs=1e-14), name
        assert nd.g_implied == pytest.approx(p.g, rel=1e-12)


def test_derived_quantities_match_their_definitions():
    p = paper_preset()
    nd = p.to_nondimensional()
    assert nd.Omega_r == pytest.approx(math.sqrt(p.k / p.m), rel=1e-12)
    assert nd.omega_q_over_omega_theta == pytest.approx(p.Omega_r / p.omega_s, rel=1e-12)
    assert nd.zeta_theta == pytest.approx(p.c_theta / (2 * p.It * p.omega_s), rel=1e-12)
    # zeta_q is the slider's own damping ratio c_r / (2 sqrt(k m))
    assert nd.zeta_q == pytest.approx(p.c_r / (2 * math.sqrt(p.k * p.m)), rel=1e-12)
    assert p.L == pytest.approx(p.l1 + (p.k2 * p.b + p.m * p.g) / p.k)


def test_paper_preset_matches_the_paper_table():
    nd = paper_preset().to_nondimensional()
    ref = paper_nondimensional()
    assert nd.alpha == pytest.approx(0.073) and nd.beta == pytest.approx(0.0985)
    assert nd.omega_q_over_omega_theta == pytest.approx(12.8)
    assert nd.omega_s / (2 * math.pi) == pytest.approx(0.763)
    assert paper_preset().It == pytest.approx(0.1554)
    assert nd.zeta_theta == pytest.approx(0.002) and nd.zeta_q == pytest.approx(0.0008)
    assert nd.mu == 0.0477 and nd.delta2 == 0.001
    # the paper rounds gamma to 121.76; 12.8^2 alpha / beta = 121.42 (0.3 % apart)
    assert nd.gamma == pytest.approx(121.76, rel=5e-3)
    for name, value in ref.to_dict().items():
        assert getattr(nd, name) == pytest.approx(value, rel=1e-12)


@pytest.mark.parametrize("field,value,expected", [
    ("alpha", 1.2, "(0, 1)"), ("alpha", 0.0, "(0, 1)"), ("beta", -0.1, "(0, 1)"), ("gamma", 0.5, "(1, inf)"),
    ("delta1", -1e-3, "[0, inf)"), ("mu", float("nan"), "finite"), ("omega_s", 0.0, "(0, inf)"),
])
def test_nondimensional_validation_names_the_field(field, value, expected):
    good = paper_nondimensional().to_dict()
    good[field] = value
    with pytest.raises(DataError) as err:
        NondimensionalParameters(**good)
    assert err.value.field == field and expected in str(err.value)


def test_physical_validation():
    good = paper_preset().to_dict()
    with pytest.raises(DataError, match="M: expected a value in"):
        PhysicalParameters(**{**good, "M": -1.0})
    with pytest.raises(DataError, match="k1 \\+ k2"):
        PhysicalParameters(**{**good, "k1": 0.0, "k2": 0.0})
    with pytest.raises(TypeError):  # unknown keyword arguments raise
        PhysicalParameters(**good, spring=1.0)


def test_impossible_split_is_reported():
    with pytest.raises(DataError, match="Jc"):
        paper_nondimensional().to_physical(m=0.1134, Rc=5.0)


def test_load_parameters_from_files(tmp_path):
    p = paper_preset()
    f = tmp_path / "phys.json"
    f.write_text(json.dumps(p.to_dict()))
    assert load_parameters(f) == p
    nd = p.to_nondimensional()
    f2 = tmp_path / "nd.toml"
    f2.write_text("\n".join(f"{k} = {v!r}" for k, v in nd.to_dict().items())
                  + f"\nm = {p.m!r}\nRc = {p.Rc!r}\nIc = {p.Ic!r}\nb = {p.b!r}\n")
    q = load_parameters(f2)
    assert q.to_nondimensional().alpha == pytest.approx(nd.alpha, rel=1e-12)
    assert q.M == pytest.approx(p.M, rel=1e-10)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**p.to_dict(), "spring": 3}))
    with pytest.raises(DataError, match="bad.json: spring"):
        load_parameters(bad)
    missing = tmp_path / "missing.toml"
    missing.write_text("alpha = 0.07\n")
    with pytest.raises(DataError, match="missing.toml: parameters"):
        load_parameters(missing)
    with pytest.raises(DataError, match="nothere.json: file"):
        load_parameters(tmp_path / "nothere.json")
    out_of_range = tmp_path / "range.json"
    out_of_range.write_text(json.dumps({**p.to_dict(), "mu": -0.5}))
    with pytest.raises(DataError, match="range.json: mu"):
        load_parameters(out_of_range)
