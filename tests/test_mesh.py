"""map_to_mesh: round trips checked by trimesh proximity and ray casting, normals against a
numpy area-weighted reference, UVs against trimesh's own texture lookup."""

import numpy as np
import pytest
import trimesh

import facesynth
from facesynth import Ellipsoid, displacement_map, map_to_mesh, texture_image
import surfaces

SHAPE = (512, 512)


@pytest.fixture(scope="module")
def head_round_trip():
    mesh, e = surfaces.open_head()
    D, W = displacement_map(mesh, ellipsoid=e, shape=SHAPE)
    return mesh, e, D, map_to_mesh(D, ellipsoid=e, confidence=W)


def test_round_trip_vertices_lie_on_the_original_surface(head_round_trip):
    mesh, e, D, out = head_round_trip
    pixels = out.metadata["pixels"]
    assert len(out.vertices) > 0.5 * D.size
    # Every vertex against trimesh's own hit along that pixel's ray...
    ref = surfaces.farthest_hits(mesh, e.centre, e.rays(SHAPE)).ravel()[pixels]
    expected = e.centre + ref[:, None] * e.rays(SHAPE).reshape(-1, 3)[pixels].astype(np.float64)
    assert np.max(np.linalg.norm(out.vertices - expected, axis=1)) < 1e-3
    # ... and a regular subset against trimesh's closest point (all 200k would take ~30 s).
    _, dist, _ = trimesh.proximity.closest_point(mesh, out.vertices[::29])
    assert dist.max() < 0.05


def test_round_trip_on_a_deformed_icosphere():
    mesh = surfaces.blob_mesh()
    e = Ellipsoid([1.0, -2.0, 4.0], np.eye(3), [80, 100, 95])
    D, _ = displacement_map(mesh, ellipsoid=e, shape=SHAPE)
    out = map_to_mesh(D, ellipsoid=e)
    _, dist, _ = trimesh.proximity.closest_point(mesh, out.vertices[::31])
    assert dist.max() < 0.05
    # The reconstructed surface is close to the original between vertices too.
    samples = out.sample(5000, seed=0) if hasattr(out, "sample") else out.vertices
    _, gap, _ = trimesh.proximity.closest_point(mesh, samples)
    assert np.percentile(gap, 99) < 0.1


def test_faces_point_out_and_normals_are_area_weighted(head_round_trip):
    _, e, _, out = head_round_trip
    tri = out.vertices[out.faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(np.einsum("ij,ij->i", cross, tri.mean(1) - e.centre) > 0)
    ref = np.zeros_like(out.vertices)
    for k in range(3):
        np.add.at(ref, out.faces[:, k], cross)
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(out.vertex_normals, ref, atol=1e-9)
    # trimesh agrees on which way the faces face.
    assert np.all(np.einsum("ij,ij->i", out.face_normals, cross) > 0)


def _srgb8(linear):
    c = np.clip(linear, 0, 1)
    s = np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)
    return np.round(s * 255).astype(np.uint8)


def test_texture_applies_as_is():
    rng = np.random.default_rng(0)
    e = Ellipsoid([0, 0, 0], np.eye(3), [80, 100, 90], extent=(-60, 60, -40, 40))
    h, w = 37, 53
    D = np.full((h, w), 95.0, np.float32)
    tex = rng.uniform(0, 1, (h, w, 3)).astype(np.float32)
    out = map_to_mesh(D, ellipsoid=e, texture=tex)
    assert isinstance(out.visual, trimesh.visual.TextureVisuals)
    got = trimesh.visual.color.uv_to_color(out.visual.uv, out.visual.material.image)[:, :3]
    y, x = np.divmod(out.metadata["pixels"], w)
    np.testing.assert_array_equal(got, _srgb8(tex)[y, x])
    np.testing.assert_allclose(out.visual.uv[:, 0], (x + 0.5) / w)
    np.testing.assert_allclose(out.visual.uv[:, 1], 1 - (y + 0.5) / h)
    np.testing.assert_array_equal(texture_image(tex), _srgb8(tex))
    # Vertex positions sit on the pixel rays.
    np.testing.assert_allclose(out.vertices, 95.0 * e.rays((h, w))[y, x], atol=1e-4)


def test_holes_and_jumps_stay_open():
    e = Ellipsoid([0, 0, 0], np.eye(3), [80, 100, 90], extent=(-60, 60, -40, 40))
    h, w = 40, 60
    rng = np.random.default_rng(1)
    D = (95.0 + rng.uniform(-0.5, 0.5, (h, w))).astype(np.float32)
    D[10:15, 10:20] = np.nan
    D[:, 40:] += 8.0  # a step above max_jump
    conf = np.ones((h, w), np.float32)
    conf[30:35, 5:8] = 0.2
    out = map_to_mesh(D, ellipsoid=e, confidence=conf, max_jump=5.0, min_confidence=0.5)
    y, x = np.divmod(out.metadata["pixels"], w)
    fy, fx = y[out.faces], x[out.faces]
    assert np.all(fy.max(1) - fy.min(1) <= 1) and np.all(fx.max(1) - fx.min(1) <= 1)
    fd = D[fy, fx]
    assert np.all(np.isfinite(fd))
    assert np.all(fd.max(1) - fd.min(1) <= 5.0)
    assert not np.any((fx.min(1) == 39) & (fx.max(1) == 40))
    assert not np.any((y >= 30) & (y < 35) & (x >= 5) & (x < 8))
    # Every cell with four good corners and no jump has its two triangles.
    good = np.isfinite(D) & (conf >= 0.5)
    c = good[:-1, :-1] & good[1:, :-1] & good[:-1, 1:] & good[1:, 1:]
    stack = np.stack([D[:-1, :-1], D[1:, :-1], D[:-1, 1:], D[1:, 1:]])
    c &= (stack.max(0) - stack.min(0)) <= 5.0
    cells = np.zeros((h - 1, w - 1), int)
    np.add.at(cells, (fy.min(1), fx.min(1)), 1)
    assert np.all(cells[c] == 2)
    assert np.all(cells <= 2)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(displacement=np.zeros((4, 4, 1))), ValueError, "displacement"),
        (dict(displacement=np.zeros((4, 4), bool)), TypeError, "displacement"),
        (dict(texture=np.zeros((4, 5, 3))), ValueError, "texture"),
        (dict(texture=np.zeros((4, 4))), ValueError, "texture"),
        (dict(confidence=np.zeros((3, 4))), ValueError, "confidence"),
        (dict(max_jump=0.0), ValueError, "max_jump"),
        (dict(ellipsoid="sphere"), TypeError, "ellipsoid"),
    ],
)
def test_bad_input_is_refused(kwargs, error, match):
    args = dict(displacement=np.full((4, 4), 90.0, np.float32), ellipsoid=Ellipsoid([0, 0, 0], np.eye(3), [1, 1, 1]))
    args.update(kwargs)
    with pytest.raises(error, match=match):
        map_to_mesh(args.pop("displacement"), **args)


def test_empty_map_gives_an_empty_mesh():
    out = map_to_mesh(np.full((4, 4), np.nan, np.float32), ellipsoid=Ellipsoid([0, 0, 0], np.eye(3), [1, 1, 1]))
    assert len(out.vertices) == 0 and len(out.faces) == 0


def test_bitwise_identical_for_any_thread_count(head_round_trip):
    _, e, D, _ = head_round_trip
    got = []
    try:
        for n in (1, 2):
            facesynth.set_num_threads(n)
            arrays = facesynth._core.map_to_mesh_arrays(e.packed(), e.extent_radians, D)
            got.append(b"".join(a.tobytes() for a in arrays))
    finally:
        facesynth.set_num_threads(0)
    assert got[0] == got[1]
