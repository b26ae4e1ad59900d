"""The ICP kernel's building blocks against independent references: the reference map's
normals against numpy's finite differences of the surface points, the trimmed selection
against numpy's sort, and the whole registration against the truth and Open3D at the size the
benchmark uses, bitwise for any thread count."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import temporal_truth as tt

import facesynth
from facesynth import _core

SHAPE = (120, 152)


@pytest.fixture(scope="module")
def pair():
    e = tt.ellipsoid()
    rng = np.random.default_rng(11)
    a = tt.noisy(tt.cast(np.eye(4), SHAPE), rng, sigma=0.3)
    M = tt.pose(1.5, [0.3, 1.0, -0.2], [0.8, -0.6, 1.2])
    b = tt.noisy(tt.cast(M, SHAPE), rng, sigma=0.3)
    return e, a, b, np.linalg.inv(M)


def rays64(e, shape):
    """Every pixel's unit ray in float64 (Ellipsoid.rays gives float32): pixel centres at
    equal steps of longitude and latitude, through the scaled ellipsoid."""
    lon_min, lon_max, lat_min, lat_max = e.extent_radians
    h, w = shape
    lon = lon_min + (np.arange(w) + 0.5) * (lon_max - lon_min) / w
    lat = lat_max - (np.arange(h) + 0.5) * (lat_max - lat_min) / h
    lon, lat = np.meshgrid(lon, lat)
    p = e.packed()
    axes, radii = p[3:12].reshape(3, 3), p[12:15]
    local = np.stack([radii[0] * np.cos(lat) * np.sin(lon), radii[1] * np.sin(lat), radii[2] * np.cos(lat) * np.cos(lon)], -1)
    v = local @ axes
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    assert np.abs(v - e.rays(shape)).max() < 1e-6
    return v


def numpy_normals(D, e):
    """Outward unit normals of the surface c + D v by central differences of the points
    (one-sided where a neighbour has no data or at the edge), as map_normals documents."""
    P = e.centre + D[..., None].astype(np.float64) * rays64(e, D.shape)
    h, w = D.shape
    ok = np.isfinite(D)

    def along(axis):
        fwd = np.roll(P, -1, axis)
        bwd = np.roll(P, 1, axis)
        fok = np.roll(ok, -1, axis)
        bok = np.roll(ok, 1, axis)
        idx = np.arange(P.shape[axis])
        last = (idx == P.shape[axis] - 1).reshape((-1, 1) if axis == 0 else (1, -1))
        first = (idx == 0).reshape((-1, 1) if axis == 0 else (1, -1))
        fok = fok & ~last
        bok = bok & ~first
        a = np.where(fok[..., None], fwd, P)
        b = np.where(bok[..., None], bwd, P)
        return a - b, fok | bok

    dx, okx = along(1)
    dy, oky = along(0)
    n = np.cross(dy, dx)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / length
    s = np.where((n * (P - e.centre)).sum(-1) < 0, -1.0, 1.0)
    n = n * s[..., None]
    n[~(ok & okx & oky & (length[..., 0] > 0))] = np.nan
    return n


def test_map_normals_match_numpy_finite_differences(pair):
    e, a, _, _ = pair
    holed = a.copy()
    holed[40:44, 60:70] = np.nan
    holed[0, :] = np.nan
    ours = _core.map_normals(holed, e.packed(), e.extent_radians)
    ref = numpy_normals(holed, e)
    assert ours.shape == SHAPE + (3,) and ours.dtype == np.float32
    assert np.array_equal(np.isnan(ours[..., 0]), np.isnan(ref[..., 0]))
    assert np.nanmax(np.abs(ours - ref)) < 1e-6
    # A single pixel with data and none around it has no normal.
    lone = np.full(SHAPE, np.nan, np.float32)
    lone[50, 50] = 100.0
    assert np.isnan(_core.map_normals(lone, e.packed(), e.extent_radians)).all()


@pytest.mark.parametrize("trim", [1.0, 0.8, 0.37])
def test_trimmed_pairs_are_the_smallest_fraction(pair, trim):
    """The cut is the k-th smallest residual (k = ceil(trim * found)): at the result exactly
    k pairs are kept, barring exact ties of float32 residuals."""
    e, a, b, _ = pair
    r = facesynth.icp(a, b, ellipsoid=e, trim=trim, max_iterations=5, tolerance=0.0)
    found = round(r.fitness * r.points)
    assert r.inliers == int(np.ceil(trim * found))
    assert 0 < r.rms < 1.0


def test_registers_at_the_benchmark_size_as_well_as_open3d():
    """The benchmark's problem (about 110k points, 30 iterations, point-to-plane), against the
    true pose and against Open3D's point-to-plane ICP on the same points."""
    o3d = pytest.importorskip("open3d")
    e, D0, D1, M, mask = tt.benchmark_pair((432, 544))
    truth = np.linalg.inv(M)
    outs = []
    try:
        for n in (1, 2):
            facesynth.set_num_threads(n)
            outs.append(facesynth.icp(D0, D1, ellipsoid=e, mask=mask, max_iterations=30, tolerance=0.0))
    finally:
        facesynth.set_num_threads(0)
    r = outs[0]
    assert r.points > 100_000 and r.iterations == 30
    assert np.array_equal(outs[0].transform, outs[1].transform) and outs[0].rms == outs[1].rms
    ours = (tt.rotation_error_deg(r.transform, truth), tt.translation_error(r.transform, truth))
    assert ours[0] < 0.03 and ours[1] < 0.02

    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tt.points(D1, e, mask)))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tt.points(D0, e)))
    dst.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=8.0, max_nn=30))
    crit = reg.ICPConvergenceCriteria(relative_fitness=0.0, relative_rmse=0.0, max_iteration=30)
    theirs = reg.registration_icp(src, dst, 5.0, np.eye(4), reg.TransformationEstimationPointToPlane(), crit)
    t = np.asarray(theirs.transformation)
    assert ours[0] <= tt.rotation_error_deg(t, truth) and ours[1] <= tt.translation_error(t, truth)


# SHA-1 of the transform's and the rms's float64 bytes, iterations and inliers, for the
# benchmark's problem, recorded before the lookup read its cells with vector loads and stored
# its results in blocks (speed work that must not change a bit).
PINNED = {
    "point_to_plane": ("94c792690a6d7d601d8d8496596fc2b504fc6b1d", 30, 104999, dict(max_iterations=30, tolerance=0.0)),
    "point_to_point": (
        "04fa10cc9038e468fd223f219d12a5ed7ee0f166",
        30,
        108609,
        dict(max_iterations=30, tolerance=0.0, method="point_to_point"),
    ),
    "trimmed_tukey": ("fc09a9bef31ce555021e9cc322578be05dff6502", 12, 75328, dict(max_iterations=12, trim=0.7, loss="tukey")),
    "default": ("f527de715e47861e87d872dc047c9e16595e0d85", 40, 104999, {}),
}


@pytest.mark.parametrize("case", sorted(PINNED))
def test_benchmark_problem_bits_are_pinned(case):
    """The benchmark's problem gives bitwise the recorded result on 1 and 2 threads."""
    digest, iterations, inliers, kwargs = PINNED[case]
    e, D0, D1, _, mask = tt.benchmark_pair((432, 544))
    try:
        for n in (1, 2):
            facesynth.set_num_threads(n)
            r = facesynth.icp(D0, D1, ellipsoid=e, mask=mask, **kwargs)
            got = hashlib.sha1(np.asarray(r.transform, np.float64).tobytes() + np.float64(r.rms).tobytes()).hexdigest()
            assert (got, r.iterations, r.inliers) == (digest, iterations, inliers), f"{n} thread(s)"
    finally:
        facesynth.set_num_threads(0)


def test_strided_maps_give_the_contiguous_result(pair):
    """Maps, mask and weights handed over as strided views (every other row of a taller
    array; the kernel packs them itself) register bitwise as their contiguous copies."""
    e, a, b, _ = pair
    mask = np.ones(a.shape, bool)
    mask[:, :10] = False
    weights = np.linspace(0.5, 1.0, a.size, dtype=np.float32).reshape(a.shape)

    def strided(x):
        tall = np.empty((2 * x.shape[0],) + x.shape[1:], x.dtype)
        tall[::2] = x
        return tall[::2]

    views = [strided(x) for x in (a, b, mask, weights)]
    assert not any(v.flags["C_CONTIGUOUS"] for v in views)
    want = facesynth.icp(a, b, ellipsoid=e, mask=mask, weights=weights, max_iterations=8)
    got = facesynth.icp(views[0], views[1], ellipsoid=e, mask=views[2], weights=views[3], max_iterations=8)
    assert np.array_equal(want.transform, got.transform) and want.rms == got.rms
    assert (want.iterations, want.inliers, want.points) == (got.iterations, got.inliers, got.points)
