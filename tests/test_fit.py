"""Ellipsoid.fit against points sampled from known ellipsoids (full and face-only caps)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facesynth import Ellipsoid

TRUE_RADII = np.array([74.0, 104.0, 93.0])
TRUE_CENTRE = np.array([12.0, -30.0, 850.0])


def _sample(rng, n, rotation, noise, cap=None):
    """Points on the ellipsoid (axes = rows of rotation.T...) with Gaussian noise along the
    radial direction, optionally only the front cap |lon| < cap[0], |lat| < cap[1] (deg)."""
    u = rng.normal(size=(4 * n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    if cap is not None:
        lon = np.degrees(np.arctan2(u[:, 0], u[:, 2]))
        lat = np.degrees(np.arcsin(u[:, 1]))
        u = u[(np.abs(lon) < cap[0]) & (np.abs(lat) < cap[1])]
    u = u[:n]
    local = u * TRUE_RADII
    local += noise * rng.normal(size=(len(u), 1)) * u
    return TRUE_CENTRE + local @ rotation.T


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.abs(np.sum(a * b, axis=1)), -1, 1)))


@pytest.mark.parametrize("cap, tol_c, tol_r, tol_a", [(None, 0.05, 0.05, 0.1), ((80, 60), 0.5, 0.5, 0.5)])
def test_fit_recovers_the_ellipsoid(cap, tol_c, tol_r, tol_a):
    rng = np.random.default_rng(1)
    R = Rotation.from_euler("xyz", [8, -15, 5], degrees=True).as_matrix()
    pts = _sample(rng, 20000, R, 0.2, cap)
    e = Ellipsoid.fit(pts)
    np.testing.assert_allclose(e.centre, TRUE_CENTRE, atol=tol_c)
    np.testing.assert_allclose(e.radii, TRUE_RADII, atol=tol_r)
    # The true v1, v2, v3 are R's columns; the fit names them after the world axes.
    assert np.all(_angle_deg(e.axes, R.T) < tol_a)
    assert np.all(np.sum(e.axes * R.T, axis=1) > 0)
    assert np.linalg.det(e.axes) > 0


def test_moments_alone_are_a_fair_start_on_a_full_ellipsoid():
    rng = np.random.default_rng(2)
    pts = _sample(rng, 20000, np.eye(3), 0.2)
    e = Ellipsoid.fit(pts, method="moments")
    np.testing.assert_allclose(e.centre, TRUE_CENTRE, atol=1.0)
    # Not uniform over the surface, so the second moments only approximate the radii.
    np.testing.assert_allclose(e.radii, TRUE_RADII, rtol=0.1)
    assert np.all(_angle_deg(e.axes, np.eye(3)) < 5)


def test_orientation_hint_names_the_axes():
    rng = np.random.default_rng(3)
    # A head lying on its side: up is world -x, out of the face world +z.
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # columns v1, v2, v3
    pts = _sample(rng, 5000, R, 0.1)
    hint = np.array([[0.1, 1.0, 0.0], [-1.0, 0.1, 0.0], [0.0, 0.0, 1.0]])
    e = Ellipsoid.fit(pts, orientation=hint)
    np.testing.assert_allclose(e.axes, R.T, atol=1e-3)
    np.testing.assert_allclose(e.radii, TRUE_RADII, atol=0.05)


def test_weights_ignore_outliers_given_zero_weight():
    rng = np.random.default_rng(4)
    pts = _sample(rng, 5000, np.eye(3), 0.1)
    junk = rng.uniform(-300, 300, size=(500, 3)) + TRUE_CENTRE
    w = np.r_[np.ones(len(pts)), np.zeros(len(junk))]
    e = Ellipsoid.fit(np.vstack([pts, junk]), weights=w)
    np.testing.assert_allclose(e.radii, TRUE_RADII, atol=0.05)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(points=np.zeros((5, 3))), "points"),
        (dict(points=np.zeros((20, 2))), "points"),
        (dict(points=np.full((20, 3), np.nan)), "points"),
        (dict(weights=-np.ones(20)), "weights"),
        (dict(weights=np.ones(3)), "weights"),
        (dict(method="ransac"), "method"),
        (dict(orientation=np.eye(2)), "orientation"),
    ],
)
def test_fit_refuses_bad_input(kwargs, match):
    rng = np.random.default_rng(0)
    args = dict(points=rng.normal(size=(20, 3)) * 50)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        Ellipsoid.fit(args.pop("points"), **args)
