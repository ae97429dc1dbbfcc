"""The coverage study's rig families and its interval columns, fast (no rig simulated or identified).

* ``mhe.synthetic._parameter_table``'s ``low``, ``high``, ``inside`` on a hand-made calibration-like
  object whose 95 % intervals are chosen to hold or miss the truth (known answers);
* ``scripts/coverage_study.py``'s families have the ranges its docstring states, the rigs drawn from
  them lie in those ranges, and ``--family all`` mixes them by ``seed % 3``;
* ``scripts/_bench_hard.py``'s hard rigs are the families its docstring states.
"""

import importlib
import math
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from mhe.synthetic import _parameter_table
from pendulum_rig import NondimensionalParameters
from pendulum_rig.random_rig import RigRanges

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
TRUTH = NondimensionalParameters(alpha=0.1, beta=0.12, gamma=4.0, delta1=0.01, delta2=1e-3, eta=0.02, mu=0.05,
                                 omega_s=4.5, L=0.4)


@pytest.fixture(scope="module")
def scripts():
    """The scripts folder on the path (as the scripts put it themselves) and the two modules."""
    sys.path.insert(0, str(SCRIPTS))
    try:
        yield importlib.import_module("coverage_study"), importlib.import_module("_bench_hard")
    finally:
        sys.path.remove(str(SCRIPTS))


def _calibration_like(intervals=None):
    """Values = the truth, std 1 % of it; ``interval_95`` only if given (as before the field landed)."""
    values = TRUTH.to_dict()
    cal = SimpleNamespace(parameters=TRUTH, derived=TRUTH.derived(), std={k: 0.01 * v for k, v in values.items()},
                          derived_std={}, fit=SimpleNamespace(details={}), status_of={})
    if intervals is not None:
        cal.interval_95 = intervals
    return cal


def test_inside_is_the_truth_within_the_closed_interval():
    a, b, mu = TRUTH.alpha, TRUTH.beta, TRUTH.mu
    intervals = {"alpha": (a - 0.01, a + 0.01),    # around the truth: inside
                 "beta": [b + 0.001, b + 0.01],    # above it (a list, as read from JSON): outside
                 "mu": (mu - 0.02, mu)}            # the truth on its upper end: inside (closed)
    table = _parameter_table(_calibration_like(intervals), TRUTH).set_index("name")
    assert table.loc["alpha", "inside"] is True and table.loc["beta", "inside"] is False
    assert table.loc["mu", "inside"] is True
    # the interval's ends as given (exact: copied, not computed)
    assert (table.loc["beta", "low"], table.loc["beta", "high"]) == (b + 0.001, b + 0.01)
    # no interval given: NaN ends and no verdict, for the other parameters and every derived quantity
    for name in ("gamma", "L", "zeta_theta", "omega_q_over_omega_theta"):
        assert math.isnan(table.loc[name, "low"]) and math.isnan(table.loc[name, "high"])
        assert table.loc[name, "inside"] is None


def test_no_interval_95_attribute_gives_nan_and_none():
    table = _parameter_table(_calibration_like(), TRUTH)
    assert table["low"].isna().all() and table["high"].isna().all()
    assert all(v is None for v in table["inside"])


def test_the_families_have_the_docstring_s_ranges(scripts):
    cov, _ = scripts
    fam = cov.FAMILIES
    assert set(fam) == {"default", "heavy-friction", "slow-slider"}
    assert fam["default"].ranges == RigRanges() and fam["default"].overrides == {}
    assert fam["heavy-friction"].ranges == RigRanges(mu=(0.08, 0.15))
    assert fam["heavy-friction"].overrides == {"rate_hz": 60.0, "noise_mm": 0.5}
    assert fam["slow-slider"].ranges == RigRanges(frequency_ratio=(1.5, 2.0), mu=(0.0, 0.15))
    assert fam["slow-slider"].overrides == {"rate_hz": 60.0}
    for text in ("Coulomb mu 0.08-0.15, at 60 Hz with 0.5 mm noise", "frequency ratio 1.5-2.0",
                 "mu 0-0.15, at 60 Hz", "seed % 3: 0 default, 1\n  heavy-friction, 2 slow-slider"):
        assert text in cov.__doc__, text
    assert [cov.family_of("all", s) for s in range(6)] == ["default", "heavy-friction", "slow-slider"] * 2
    assert cov.family_of("slow-slider", 4) == "slow-slider"


@pytest.mark.parametrize("seed", range(5))
def test_the_drawn_rigs_lie_in_their_family_s_ranges(scripts, seed):
    cov, _ = scripts
    # drawing only (no simulation): the values are the draws themselves, so the bounds are exact
    heavy = cov.FAMILIES["heavy-friction"].rig(seed, (30.0, 4.0, 30.0, 20.0))
    assert 0.08 <= heavy.nondimensional.mu <= 0.15
    assert heavy.options.rate_hz == 60.0 and heavy.options.noise_mm == 0.5
    slow = cov.FAMILIES["slow-slider"].rig(seed, (30.0, 4.0, 30.0, 20.0))
    # the ratio comes back from gamma, alpha, beta through a square root: 1e-9 of rounding
    assert 1.5 - 1e-9 <= slow.nondimensional.omega_q_over_omega_theta <= 2.0 + 1e-9
    assert 0.0 <= slow.nondimensional.mu <= 0.15 and slow.options.rate_hz == 60.0


def test_the_hard_bench_rigs(scripts):
    _, hard = scripts
    rigs = hard.hard_rigs()
    by = {f: [r for r in rigs if r.family == f] for f in ("200 Hz", "heavy friction", "slow slider")}
    assert [len(v) for v in by.values()] == [3, 3, 2]
    assert all(r.draw.overrides["rate_hz"] == 200.0 for r in by["200 Hz"])
    # 90 s locked and coupled trials; a 10 s slider decay (a 90 s one is refused: the module docstring)
    assert hard.DURATIONS["200 Hz"][:3] == (90.0, 10.0, 90.0)
    assert [r.draw.ranges.frequency_ratio for r in by["200 Hz"]] == [(1.8, 15.0), (1.8, 15.0), (2.0, 2.0)]
    assert not any(r.encoder for r in by["heavy friction"]) and all(r.encoder for r in by["slow slider"])
    assert len({(r.family, r.seed) for r in rigs}) == len(rigs)
    assert [r.family for r in hard.hard_rigs(quick=True)] == ["200 Hz", "heavy friction", "slow slider"]


def test_the_reference_table_is_dropped_and_nothing_else(scripts):
    _, hard = scripts
    text = ('name = "r"\n\n[markers]\npendulum = "PEND"\n\n[reference]\nchannel = "ENCODER"\nunit = "rad"\n\n'
            '[known]\ng = 9.81\n')
    assert hard._REFERENCE.sub("", text) == 'name = "r"\n\n[markers]\npendulum = "PEND"\n\n[known]\ng = 9.81\n'
