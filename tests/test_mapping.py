"""displacement_map and displacement_map_from_points against trimesh ray casting and the
analytic surfaces of tests/surfaces.py."""

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

import facesynth
from facesynth import Ellipsoid, displacement_map, displacement_map_from_points
import surfaces
from surfaces import blob_mesh, farthest_hits, radius

SHAPE = (512, 512)


@pytest.fixture(scope="module")
def open_head():
    return surfaces.open_head()


@pytest.mark.parametrize("which", ["open_head", "blob"])
def test_distances_match_trimesh_ray_casting(which, open_head):
    if which == "open_head":
        mesh, e = open_head
    else:
        mesh = blob_mesh()
        e = Ellipsoid([1.0, -2.0, 4.0], Rotation.from_rotvec([0.1, 0.2, -0.1]).as_matrix().T, [80, 100, 95])
    D, W = displacement_map(mesh, ellipsoid=e, shape=SHAPE)
    assert D.dtype == np.float32 and W.dtype == np.float32 and D.shape == SHAPE
    ref = farthest_hits(mesh, e.centre, e.rays(SHAPE))
    hit = np.isfinite(ref)
    # Exactly the same pixels have data (no exceptions needed at triangle edges)...
    np.testing.assert_array_equal(np.isfinite(D), hit)
    # ... with the same distance to 1e-3 mm.
    assert np.max(np.abs(D[hit] - ref[hit])) < 1e-3
    np.testing.assert_array_equal(W, hit.astype(np.float32))
    if which == "open_head":
        assert 0.1 < np.mean(~hit) < 0.5  # the cut is inside the map


def test_outermost_surface_wins():
    """Two nested spheres: the map sees only the outer one, whatever the face order."""
    inner = trimesh.creation.icosphere(4, radius=80.0)
    outer = trimesh.creation.icosphere(4, radius=95.0)
    both = trimesh.util.concatenate([outer, inner])
    flipped = trimesh.Trimesh(both.vertices, both.faces[::-1], process=False)
    e = Ellipsoid([0, 0, 0], np.eye(3), [75, 100, 95])
    for mesh in (both, flipped):
        D, _ = displacement_map(mesh, ellipsoid=e, shape=(64, 64))
        ref = farthest_hits(outer, e.centre, e.rays((64, 64)))
        np.testing.assert_allclose(D, ref, atol=1e-3)


def test_vertex_confidence_is_interpolated():
    mesh = trimesh.creation.icosphere(3, radius=90.0)
    conf = np.clip(0.5 + mesh.vertices[:, 0] / 200.0, 0, 1)
    e = Ellipsoid([0, 0, 0], np.eye(3), [90, 90, 90])
    D, W = displacement_map(mesh, ellipsoid=e, shape=(32, 32), confidence=conf)
    # Confidence is linear in x, so barycentric interpolation reproduces it at the hit.
    x = (e.centre + D[..., None] * e.rays((32, 32)))[..., 0]
    np.testing.assert_allclose(W, 0.5 + x / 200.0, atol=1e-5)


def _head_cloud(rng, n, noise):
    """Points on the analytic head (untilted, centred at 0), over the map's extent and a
    little beyond, with isotropic Gaussian noise; and the ellipsoid."""
    e = Ellipsoid([0, 0, 0], np.eye(3), [75, 100, 95])
    lon = rng.uniform(np.radians(-105), np.radians(105), n)
    sin_lat = rng.uniform(np.sin(np.radians(-80)), np.sin(np.radians(75)), n)
    lat = np.arcsin(sin_lat)
    u = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], 1)
    w = u * e.radii
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    pts = w * radius(w)[:, None] + noise * rng.normal(size=(n, 3))
    return e, pts


def test_point_cloud_rmse_against_the_analytic_surface():
    rng = np.random.default_rng(7)
    e, pts = _head_cloud(rng, 1_200_000, 0.2)
    conf = rng.uniform(0.3, 1.0, len(pts)).astype(np.float32)
    D, W = displacement_map_from_points(pts, conf, ellipsoid=e, shape=SHAPE)
    rays = e.rays(SHAPE).reshape(-1, 3).astype(np.float64)
    truth = radius(rays).reshape(SHAPE)
    assert np.all(np.isfinite(D))
    rmse = np.sqrt(np.mean((D - truth) ** 2))
    assert rmse <= 0.25, rmse
    assert np.all((W >= 0.3) & (W <= 1.0))


def test_point_cloud_distance_is_along_the_pixel_ray_on_a_slope():
    """A plane tilted 45 degrees from the central ray: a point's own radius would be off by
    up to a pixel's worth of slope, the fit along each pixel's ray is not."""
    rng = np.random.default_rng(8)
    e = Ellipsoid([0, 0, 0], np.eye(3), [100, 100, 100], extent=(-10, 10, -10, 10))
    tilt = np.radians(45)
    n = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    a, b = np.array([np.cos(tilt), 0.0, -np.sin(tilt)]), np.array([0.0, 1.0, 0.0])
    s = rng.uniform(-70, 70, 400_000)
    t = rng.uniform(-45, 45, 400_000)
    pts = 100.0 / n[2] * np.array([0.0, 0.0, 1.0]) + s[:, None] * a + t[:, None] * b
    pts += 0.2 * rng.normal(size=pts.shape)
    D, _ = displacement_map_from_points(pts, ellipsoid=e, shape=(128, 128))
    rays = e.rays((128, 128)).astype(np.float64)
    truth = 100.0 / (rays @ n)
    assert np.all(np.isfinite(D))
    assert np.sqrt(np.mean((D - truth) ** 2)) <= 0.25
    # A point's radius, for contrast: nearest point per pixel is visibly worse.
    col, row, dist = e.project(pts, (128, 128)).T
    px = np.round(row).astype(int) * 128 + np.round(col).astype(int)
    ok = (np.round(col) >= 0) & (np.round(col) < 128) & (np.round(row) >= 0) & (np.round(row) < 128)
    naive = np.full(128 * 128, np.nan)
    naive[px[ok]] = dist[ok]
    assert np.sqrt(np.nanmean((naive.reshape(128, 128) - truth) ** 2)) > 0.3


def test_point_cloud_keeps_the_outer_layer():
    rng = np.random.default_rng(9)
    e = Ellipsoid([0, 0, 0], np.eye(3), [90, 90, 90], extent=(-20, 20, -20, 20))
    u = rng.normal(size=(300_000, 3))
    u[:, 2] = np.abs(u[:, 2]) * 3 + 2
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    outer = 90.0 * u[:150_000]
    inner = 80.0 * u[150_000:]  # 10 mm behind: an inner layer, e.g. the far side of a fold
    D, _ = displacement_map_from_points(np.vstack([inner, outer]), ellipsoid=e, shape=(32, 32))
    np.testing.assert_allclose(D, 90.0, atol=0.01)


def test_points_with_zero_confidence_are_ignored():
    e = Ellipsoid([0, 0, 0], np.eye(3), [90, 90, 90], extent=(-10, 10, -10, 10))
    pts = np.array([[0.0, 0.0, 90.0], [0.0, 0.0, 95.0]])
    D, W = displacement_map_from_points(pts, [1.0, 0.0], ellipsoid=e, shape=(5, 5))
    assert D[2, 2] == pytest.approx(90.0) and W[2, 2] == 1.0
    assert np.isnan(D[0, 0]) and W[0, 0] == 0.0


VERTS = trimesh.creation.icosphere(2, radius=90.0).vertices
FACES = trimesh.creation.icosphere(2, radius=90.0).faces
E = Ellipsoid([0, 0, 0], np.eye(3), [80, 100, 90])


@pytest.mark.parametrize(
    "mesh, error, match",
    [
        ((VERTS.astype(np.int64), FACES), TypeError, "vertices"),
        ((VERTS, FACES.astype(np.float64)), TypeError, "faces"),
        ((VERTS[:, :2], FACES), ValueError, "vertices"),
        ((VERTS.ravel(), FACES), ValueError, "vertices"),
        ((VERTS, FACES[:, :2]), ValueError, "faces"),
        ((np.where(np.arange(len(VERTS))[:, None] == 7, np.nan, VERTS), FACES), ValueError, "vertices.*finite"),
        ((np.where(np.arange(len(VERTS))[:, None] == 3, np.inf, VERTS), FACES), ValueError, "vertices.*finite"),
        ((np.zeros((0, 3)), np.zeros((0, 3), np.int64)), ValueError, "vertices"),
        ((VERTS, np.zeros((0, 3), np.int64)), ValueError, "faces"),
        ((VERTS, np.where(FACES == 5, len(VERTS), FACES)), ValueError, "faces.*vertex"),
        ((VERTS, np.where(FACES == 5, -1, FACES)), ValueError, "faces"),
        ("not a mesh", TypeError, "mesh"),
    ],
)
def test_bad_meshes_are_refused(mesh, error, match):
    with pytest.raises(error, match=match):
        displacement_map(mesh, ellipsoid=E, shape=(8, 8))


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="confidence"):
        displacement_map((VERTS, FACES), ellipsoid=E, shape=(8, 8), confidence=np.ones(3))
    with pytest.raises(ValueError, match="confidence"):
        displacement_map((VERTS, FACES), ellipsoid=E, shape=(8, 8), confidence=np.full(len(VERTS), 2.0))
    with pytest.raises(TypeError, match="ellipsoid"):
        displacement_map((VERTS, FACES), ellipsoid=E.packed(), shape=(8, 8))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="radii"):
        Ellipsoid([0, 0, 0], np.eye(3), [80, 0, 90])
    bad = E.packed().copy()
    bad[13] = 0.0  # a zero radius straight into the kernel
    with pytest.raises(ValueError, match="radii"):
        facesynth._core.displacement_map_mesh(bad, E.extent_radians, (8, 8), VERTS, FACES.astype(np.int64))
    with pytest.raises(ValueError, match="shape"):
        displacement_map((VERTS, FACES), ellipsoid=E, shape=(1, 8))
    with pytest.raises(ValueError, match="points"):
        displacement_map_from_points(np.zeros((4, 2)), ellipsoid=E)
    with pytest.raises(ValueError, match="points"):
        displacement_map_from_points(np.zeros((0, 3)), ellipsoid=E)
    with pytest.raises(ValueError, match="points.*finite"):
        displacement_map_from_points(np.full((4, 3), np.nan), ellipsoid=E)
    with pytest.raises(ValueError, match="radius_px"):
        displacement_map_from_points(VERTS, ellipsoid=E, radius_px=0.0)
    with pytest.raises(ValueError, match="layer_mm"):
        displacement_map_from_points(VERTS, ellipsoid=E, layer_mm=-1.0)


def test_bitwise_identical_for_any_thread_count(open_head):
    mesh, e = open_head
    rng = np.random.default_rng(5)
    pts = mesh.sample(200_000, seed=1) + 0.2 * rng.normal(size=(200_000, 3))
    results = []
    try:
        for n in (1, 2):
            facesynth.set_num_threads(n)
            D, W = displacement_map(mesh, ellipsoid=e, shape=(256, 256))
            P, Q = displacement_map_from_points(pts, ellipsoid=e, shape=(256, 256))
            results.append((D.tobytes(), W.tobytes(), P.tobytes(), Q.tobytes()))
    finally:
        facesynth.set_num_threads(0)
    assert results[0] == results[1]


def test_ties_go_to_the_lower_face_index_for_any_thread_count(open_head):
    """The mesh twice over, the copy with another confidence: every hit is an exact tie,
    and the first copy must win it, also when the copies land in different workers."""
    mesh, e = open_head
    n = len(mesh.vertices)
    first = np.clip(0.5 + mesh.vertices[:, 0] / 200.0, 0, 1)
    second = 1.0 - first
    twice = (np.concatenate([mesh.vertices, mesh.vertices]), np.concatenate([mesh.faces, mesh.faces + n]))
    results = []
    try:
        for threads in (1, 2):
            facesynth.set_num_threads(threads)
            once_d, once_w = displacement_map(mesh, ellipsoid=e, shape=(128, 128), confidence=first)
            D, W = displacement_map(twice, ellipsoid=e, shape=(128, 128), confidence=np.concatenate([first, second]))
            np.testing.assert_array_equal(D, once_d)
            np.testing.assert_array_equal(W, once_w)
            results.append((D.tobytes(), W.tobytes()))
    finally:
        facesynth.set_num_threads(0)
    assert results[0] == results[1]
    # And the interpolated confidence is the first copy's, linear in x at the hit.
    hit = np.isfinite(D)
    x = (e.centre + D[..., None] * e.rays((128, 128)))[..., 0]
    np.testing.assert_allclose(W[hit], np.clip(0.5 + x[hit] / 200.0, 0, 1), atol=1e-4)


def test_fused_maps_of_several_meshes_are_the_unit_maps_fused(open_head):
    """displacement_maps_fused (one pass over all units, as the build uses it) against each
    unit mapped on its own and fused by fuse_maps: bit for bit, for 1 and 2 threads, and an
    empty unit adds nothing."""
    mesh, e = open_head
    x = mesh.triangles_center[:, 0]
    rng = np.random.default_rng(3)
    units = []
    for lo, hi in ((-np.inf, 20.0), (-30.0, 30.0), (-20.0, np.inf)):  # overlapping thirds
        faces = mesh.faces[(x >= lo) & (x < hi)].astype(np.int64)
        conf = rng.uniform(0.2, 1.0, len(mesh.vertices)).astype(np.float32)
        units.append((np.asarray(mesh.vertices, np.float64), faces, conf))
    units.append((np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.float32)))
    shape = (192, 256)
    packed, extent = e.packed(), e.extent_radians
    results = []
    try:
        for threads in (1, 2):
            facesynth.set_num_threads(threads)
            maps = [facesynth._core.displacement_map_mesh(packed, extent, shape, v, f, c) for v, f, c in units[:3]]
            ref = facesynth.fuse_maps([m[0] for m in maps], [m[1] for m in maps])
            D, W = facesynth._core.displacement_maps_fused(
                packed, extent, shape, [u[0] for u in units], [u[1] for u in units], [u[2] for u in units]
            )
            assert D.tobytes() == ref[0].tobytes() and W.tobytes() == ref[1].tobytes()
            results.append((D.tobytes(), W.tobytes()))
    finally:
        facesynth.set_num_threads(0)
    assert results[0] == results[1]
    assert 0.3 < np.isfinite(D).mean() < 0.95
    # No confidence: 1 wherever a unit is hit.
    D1, W1 = facesynth._core.displacement_maps_fused(packed, extent, shape, [u[0] for u in units], [u[1] for u in units])
    np.testing.assert_array_equal(W1, np.isfinite(D1).astype(np.float32))


def test_fused_maps_refuse_bad_units(open_head):
    mesh, e = open_head
    v, f = np.asarray(mesh.vertices, np.float64), mesh.faces.astype(np.int64)
    packed, extent = e.packed(), e.extent_radians
    bad = f.copy()
    bad[5, 1] = len(v) + 3
    with pytest.raises(ValueError, match="faces"):
        facesynth._core.displacement_maps_fused(packed, extent, (32, 32), [v, v], [f, bad])
    with pytest.raises(ValueError, match="faces: got 1 arrays for 2"):
        facesynth._core.displacement_maps_fused(packed, extent, (32, 32), [v, v], [f])
    with pytest.raises(ValueError, match=r"vertices\[1\]"):
        facesynth._core.displacement_maps_fused(packed, extent, (32, 32), [v, v[:, :2].copy()], [f, f])
    with pytest.raises(ValueError, match="confidence"):
        facesynth._core.displacement_maps_fused(packed, extent, (32, 32), [v], [f], [np.full(len(v), 2.0, np.float32)])
