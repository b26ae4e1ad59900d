"""Ellipsoid ray grid against the formula of DESIGN.md, written out independently in numpy."""

import numpy as np
import pytest

import facesynth
from facesynth import Ellipsoid


def _rotation(ax: float, ay: float, az: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def test_rays_follow_the_parametric_formula():
    R = _rotation(0.1, -0.3, 0.2)
    e = Ellipsoid([3.0, -4.0, 5.0], R.T, [70.0, 110.0, 90.0], extent=(-100, 100, -75, 70))
    h, w = 37, 53
    rays = e.rays((h, w))
    lon = np.radians(-100 + (np.arange(w) + 0.5) * 200 / w)
    lat = np.radians(70 - (np.arange(h) + 0.5) * 145 / h)
    LON, LAT = np.meshgrid(lon, lat)
    local = np.stack([70 * np.cos(LAT) * np.sin(LON), 110 * np.sin(LAT), 90 * np.cos(LAT) * np.cos(LON)], -1)
    world = local @ R.T
    expected = world / np.linalg.norm(world, axis=-1, keepdims=True)
    assert rays.dtype == np.float32 and rays.shape == (h, w, 3)
    np.testing.assert_allclose(rays, expected, atol=2e-7)


def test_project_inverts_rays():
    e = Ellipsoid([1.0, 2.0, 3.0], _rotation(0.2, 0.1, -0.1).T, [75.0, 115.0, 95.0])
    shape = (64, 96)
    rays = e.rays(shape).astype(np.float64)
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]]
    points = e.centre + 80.0 * rays.reshape(-1, 3)
    got = e.project(points, shape)
    np.testing.assert_allclose(got[:, 0], cols.ravel(), atol=1e-4)
    np.testing.assert_allclose(got[:, 1], rows.ravel(), atol=1e-4)
    np.testing.assert_allclose(got[:, 2], 80.0, atol=1e-4)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(radii=[1.0, 0.0, 1.0]), "radii"),
        (dict(centre=[np.nan, 0, 0]), "centre"),
        (dict(axes=np.diag([1.0, 1.0, -1.0])), "axes"),
        (dict(extent=(10, -10, 0, 5)), "extent"),
    ],
)
def test_bad_ellipsoids_are_refused(kwargs, match):
    args = dict(centre=[0, 0, 0], axes=np.eye(3), radii=[1.0, 1.0, 1.0])
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        Ellipsoid(**args)


def test_kernel_checks_arguments():
    with pytest.raises(ValueError, match="ellipsoid"):
        facesynth._core.ellipsoid_rays(np.zeros(14), (-1, 1, -1, 1), (4, 4))
    with pytest.raises(TypeError, match="float64"):
        facesynth._core.ellipsoid_rays(np.zeros(15, np.float32), (-1, 1, -1, 1), (4, 4))
    with pytest.raises(ValueError, match="shape"):
        Ellipsoid([0, 0, 0], np.eye(3), [1, 1, 1]).rays((1, 4))
