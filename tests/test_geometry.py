"""Marker geometry: forward maps and the inverse pieces (plane, projection, circle)."""

import numpy as np
import pytest

from pendulum_rig import DataError, Geometry, RodGeometry, angle_in_plane, fit_circle, fit_plane, project_to_plane

GEOM = Geometry(pivot_mm=(412.0, -233.0, 1187.0), yaw_rad=0.6, pendulum_along_mm=450.0,
                pendulum_out_of_plane_mm=12.0, slider_lateral_mm=18.0, slider_out_of_plane_mm=9.0)


def test_forward_map_distances_and_directions():
    th = np.array([0.0, 0.3, -0.5])
    P = GEOM.pendulum_marker(th)
    # at theta = 0 the pendulum marker hangs straight below the pivot (plus its out-of-plane offset)
    np.testing.assert_allclose(P[0], np.array(GEOM.pivot_mm) + [0, 0, -450.0] + 12.0 * GEOM.plane_normal, atol=1e-9)
    # distance from the pivot: sqrt(along^2 + out^2) for every angle
    np.testing.assert_allclose(np.linalg.norm(P - GEOM.pivot_mm, axis=1), np.hypot(450.0, 12.0), rtol=1e-12)
    S = GEOM.slider_marker(th, 0.316)
    np.testing.assert_allclose(np.linalg.norm(S - GEOM.pivot_mm, axis=1), np.sqrt(316.0**2 + 18.0**2 + 9.0**2),
                               rtol=1e-12)
    # theta > 0 moves the marker toward +u
    assert (P[1] - P[0]) @ GEOM.plane_u > 0


def test_plane_fit_projection_and_angle_recover_the_geometry():
    rng = np.random.default_rng(3)
    th = np.linspace(-0.5, 0.5, 400)
    P = GEOM.pendulum_marker(th) + rng.normal(0, 0.15, (400, 3))
    P[50:60] = np.nan  # gaps are ignored
    c, n = fit_plane(P)
    # The tilt about u is set by the arc's vertical spread (sag ~20 mm rms): 0.15 mm / (20 mm sqrt(390))
    # ~ 4e-4 rad; 2e-3 rad is 5 of those. The sign convention makes u = n x z point along +X.
    tilt = np.arccos(min(1.0, n @ GEOM.plane_normal))
    assert tilt < 2e-3
    abc = project_to_plane(P, GEOM.pivot_mm, n)
    assert np.nanstd(abc[:, 2]) < 0.3  # out-of-plane coordinate is constant up to noise
    # the mean offset is off by the tilt times the ~450 mm lever arm, plus 0.05 mm of averaged noise
    np.testing.assert_allclose(np.nanmean(abc[:, 2]), 12.0, atol=450 * tilt + 0.05)
    center, radius = fit_circle(abc[:, :2])
    # circle fit over a 57 degree arc of 400 points at 0.15 mm: centre and radius within 0.2 mm
    np.testing.assert_allclose(center, [0, 0], atol=0.2)
    assert radius == pytest.approx(450.0, abs=0.2)
    theta = angle_in_plane(P, GEOM.pivot_mm, n)
    ok = np.isfinite(theta)
    # 0.15 mm at 450 mm is 3.3e-4 rad per frame; the max over 390 frames stays under 5 sigma
    assert np.max(np.abs(theta[ok] - th[ok])) < 5 * 0.15 / 450 * np.sqrt(2)


def test_rod_geometry_moves_along_its_axis():
    rod = RodGeometry(origin_mm=(650.0, 120.0, 880.0), yaw_rad=-0.3)
    X = rod.marker(np.array([0.0, 0.01]))
    np.testing.assert_allclose(X[1] - X[0], 10.0 * np.array([np.cos(-0.3), np.sin(-0.3), 0.0]), atol=1e-12)


def test_vector_round_trip_and_validation():
    assert Geometry.from_vector(GEOM.to_vector()) == GEOM
    assert Geometry.from_dict(GEOM.to_dict()) == GEOM
    with pytest.raises(DataError, match="pivot_mm"):
        Geometry(pivot_mm=(1.0, 2.0), yaw_rad=0.0)
    with pytest.raises(DataError, match="points"):
        fit_plane(np.full((10, 3), np.nan))
    with pytest.raises(DataError, match="collinear"):
        fit_plane(np.outer(np.arange(10.0), [1.0, 2.0, 3.0]))


@pytest.mark.parametrize("seed", range(6))
def test_slider_states_invert_the_forward_map_on_random_rigs(seed):
    # The inverse must undo the forward map exactly (to rounding) for any yaw, pivot and marker
    # offsets; the rates are central differences of the recovered angle, so they equal numpy's
    # gradient of the true angle to the same rounding (1e-9 rad over a 1 ms step is 1e-6 rad/s: the
    # tolerance is loose for rates only through that division).
    from pendulum_rig import slider_angle, slider_states

    rng = np.random.default_rng(seed)
    g = Geometry(pivot_mm=tuple(rng.uniform(-2000, 2000, 3)), yaw_rad=float(rng.uniform(-np.pi, np.pi)),
                 slider_lateral_mm=float(rng.uniform(-60, 60)), slider_out_of_plane_mm=float(rng.uniform(-50, 50)))
    t = np.arange(0.0, 2.0, 1e-3)
    w = 2 * np.pi * rng.uniform(0.5, 2.0)
    theta = rng.uniform(0.1, 1.0) * np.sin(w * t)
    r = rng.uniform(0.1, 0.6) + 0.01 * np.cos(3 * w * t)
    pts = g.slider_marker(theta, r)
    X = slider_states(t, pts, g)
    np.testing.assert_allclose(X[:, 0], theta, atol=1e-9)
    np.testing.assert_allclose(X[:, 2], r, atol=1e-9)
    inner = slice(1, -1)
    np.testing.assert_allclose(X[inner, 1], np.gradient(theta, t)[inner], atol=1e-6)
    np.testing.assert_allclose(slider_angle(pts, g), theta, atol=1e-9)
    # a gap stays a gap, and the rates next to it are unknown rather than invented
    pts[100:110] = np.nan
    X = slider_states(t, pts, g)
    assert np.isnan(X[100:110, 0]).all() and np.isnan(X[[99, 110], 1]).all() and np.isfinite(X[98, 1])


def test_fill_gaps_and_the_gap_keeping_resampler():
    from pendulum_rig.gaps import fill_gaps, resample_keeping_gaps

    t = np.array([0.0, 1.0, 2.0, 4.0, 5.0])
    y = np.array([np.nan, 1.0, np.nan, 5.0, np.nan])
    # linear in time across the gap (t = 2 is a third of the way from 1 to 4), ends held
    np.testing.assert_allclose(fill_gaps(t, y), [1.0, 1.0, 7.0 / 3.0, 5.0, 5.0])
    # a flagged sample is replaced like a NaN one
    np.testing.assert_allclose(fill_gaps(t, [0.0, 1.0, 2.0, 99.0, 4.0], missing=[0, 0, 0, 1, 0]),
                               [0.0, 1.0, 2.0, 10.0 / 3.0, 4.0])
    with pytest.raises(DataError, match="at least one tracked frame"):
        fill_gaps(t, np.full(5, np.nan))
    with pytest.raises(DataError, match="missing"):
        fill_gaps(t, y, missing=[True])
    # resampling never bridges a gap nor extrapolates; a coinciding time takes the sample as is
    out = resample_keeping_gaps(np.array([-1.0, 0.5, 1.5, 2.0, 4.5, 6.0]), t, np.array([0.0, 1.0, np.nan, 5.0, 6.0]))
    np.testing.assert_allclose(out, [np.nan, 0.5, np.nan, np.nan, 5.5, np.nan])
