"""The rasteriser against OpenCV's projection, analytic depth and trimesh's ray casting."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

import facesynth
from facesynth.rig import Camera, Rig, render


@pytest.fixture(scope="module")
def rig_camera() -> Camera:
    # A colour camera of the rig: realistic intrinsics and a distortion of its own.
    cam = Rig.random(3).units[0].colour
    assert abs(cam.dist[0]) > 0.03
    return cam


def _look(cam_rig: Camera, points_cam: np.ndarray) -> np.ndarray:
    """Camera-frame points of `cam_rig` back in the rig frame."""
    return (points_cam - cam_rig.t) @ cam_rig.R


def _undistorted(cam: Camera, uv: np.ndarray) -> np.ndarray:
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    src = uv.reshape(-1, 1, 2).astype(np.float64)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4
        pts = cv2.undistortPointsIter(src, cam.K, cam.dist, None, None, criteria)
    else:  # OpenCV 5
        pts = cv2.undistortPoints(src, cam.K, cam.dist, None, None, criteria=criteria)
    return pts.reshape(-1, 2)


def test_markers_land_where_opencv_projects_them(rig_camera: Camera) -> None:
    cam = rig_camera
    rng = np.random.default_rng(0)
    H, W = cam.size
    # Marker centres spread over the whole frame, corners included (where distortion is largest).
    uv = np.column_stack([rng.uniform(15, W - 15, 40), rng.uniform(15, H - 15, 40)])
    xy = _undistorted(cam, uv)
    depth = rng.uniform(500, 900, len(uv))
    centres = _look(cam, np.column_stack([xy * depth[:, None], depth]))
    ico = trimesh.creation.icosphere(subdivisions=3, radius=1.5)
    verts = np.concatenate([ico.vertices + c for c in centres])
    faces = np.concatenate([ico.faces + k * len(ico.vertices) for k in range(len(centres))])
    marker = np.repeat(np.arange(len(centres)), len(ico.faces))
    out = cam.render(verts, faces)
    expected = cam.project(centres)  # cv2.projectPoints
    rows, cols = np.nonzero(out["triangle"] >= 0)
    owner = marker[out["triangle"][rows, cols]]
    for k in range(len(centres)):
        sel = owner == k
        assert sel.sum() >= 4
        centroid = np.array([cols[sel].mean(), rows[sel].mean()])
        assert np.linalg.norm(centroid - expected[k]) <= 0.5, (k, centroid, expected[k])


def test_every_pixel_sees_the_point_opencv_projects_onto_it(rig_camera: Camera) -> None:
    # Interpolated rig positions, projected back with cv2.projectPoints, land on the pixel
    # centre: distortion, depth and barycentrics are all exact.
    cam = rig_camera
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=120.0)
    centre = _look(cam, np.array([[20.0, -10.0, 650.0]]))[0]
    v = sphere.vertices + centre
    out = cam.render(v, sphere.faces, attributes=v.astype(np.float32) - centre.astype(np.float32))
    rows, cols = np.nonzero(out["triangle"] >= 0)
    pts = out["attributes"][rows, cols].astype(np.float64) + centre
    uv = cam.project(pts)
    err = np.hypot(uv[:, 0] - cols, uv[:, 1] - rows)
    assert len(rows) > 20000
    assert np.quantile(err, 0.99) < 0.02 and err.max() < 0.1


def test_plane_depth_is_analytic(rig_camera: Camera) -> None:
    cam = rig_camera
    H, W = cam.size
    # A tilted plane n . x = d in the camera frame, as two big triangles covering the view.
    n = np.array([0.2, -0.3, 1.0])
    n /= np.linalg.norm(n)
    d = 600.0
    corners_xy = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    z = d / (corners_xy @ n[:2] + n[2])
    corners = np.column_stack([corners_xy * z[:, None], z])
    out = cam.render(_look(cam, corners), [[0, 1, 2], [0, 2, 3]])
    grid = np.stack(np.meshgrid(np.arange(W), np.arange(H)), -1).reshape(-1, 2).astype(float)
    xy = _undistorted(cam, grid)
    expected = (d / (xy @ n[:2] + n[2])).reshape(H, W)
    assert np.all(out["triangle"] >= 0)
    np.testing.assert_allclose(out["depth"], expected, rtol=2e-6)


def test_sphere_depth_within_the_facets_sagitta(rig_camera: Camera) -> None:
    cam = rig_camera
    r = 100.0
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=r)
    centre_cam = np.array([-30.0, 20.0, 700.0])
    out = cam.render(sphere.vertices + _look(cam, centre_cam[None])[0], sphere.faces)
    rows, cols = np.nonzero(out["triangle"] >= 0)
    xy = _undistorted(cam, np.column_stack([cols, rows]).astype(float))
    ray = np.column_stack([xy, np.ones(len(xy))])
    # Ray-sphere intersection: |s ray - c| = r, nearest s; depth z = s.
    a = (ray**2).sum(1)
    b = ray @ centre_cam
    disc = b**2 - a * (centre_cam @ centre_cam - r * r)
    inside = disc > 0
    s = (b[inside] - np.sqrt(disc[inside])) / a[inside]
    edge = sphere.edges_unique_length.max()
    sagitta = r - np.sqrt(r * r - (edge / np.sqrt(3)) ** 2)
    depth = out["depth"][rows, cols][inside]
    # The faceted surface lies inside the sphere by at most the sagitta along the normal,
    # so at most sagitta / cos(incidence) along the ray, and never outside it.
    hit = ray[inside] * s[:, None]
    normal = (hit - centre_cam) / r
    cos = np.abs((normal * ray[inside]).sum(1)) / np.sqrt(a[inside])
    dz = depth - s
    assert inside.mean() > 0.995
    assert dz.min() > -1e-3
    front = cos > 0.3
    assert np.all(dz[front] <= sagitta / cos[front] + 1e-3)


def test_triangles_agree_with_trimesh_ray_casting() -> None:
    cam = Camera(K=[[400, 0, 79.5], [0, 400, 59.5], [0, 0, 1]], dist=[], R=np.eye(3), t=[0, 0, 0], size=(120, 160))
    mesh = trimesh.creation.box(extents=(80, 60, 40))
    mesh.apply_transform(trimesh.transformations.rotation_matrix(0.6, [1, 1, 0]))
    mesh.apply_translation([0, 0, 300])
    out = cam.render(mesh.vertices, mesh.faces)
    H, W = cam.size
    cols, rows = np.meshgrid(np.arange(W), np.arange(H))
    dirs = np.column_stack([(cols.ravel() - 79.5) / 400, (rows.ravel() - 59.5) / 400, np.ones(H * W)])
    locs, ray_idx, tri_idx = mesh.ray.intersects_location(np.zeros_like(dirs), dirs, multiple_hits=False)
    ref = np.full(H * W, -1)
    ref[ray_idx] = tri_idx
    ours = out["triangle"].ravel()
    # Disagreement only where a ray grazes an edge shared by two triangles of one face.
    hit_ours, hit_ref = ours >= 0, ref >= 0
    assert (hit_ours != hit_ref).sum() <= 0.002 * H * W
    both = hit_ours & hit_ref
    same_face = np.all(np.isclose(mesh.face_normals[ours[both]], mesh.face_normals[ref[both]]), axis=1)
    assert same_face.mean() > 0.999
    depth_ref = np.full(H * W, np.nan)
    depth_ref[ray_idx] = locs[:, 2]
    np.testing.assert_allclose(out["depth"].ravel()[both], depth_ref[both], atol=1e-3)


def test_shared_edges_drawn_exactly_once() -> None:
    cam = Camera(K=[[300, 0, 40], [0, 300, 30], [0, 0, 1]], dist=[-0.2, 0.05, 0, 0, 0], R=np.eye(3), t=[0, 0, 0], size=(60, 80))
    grid = trimesh.creation.icosphere(subdivisions=2, radius=40)
    v = grid.vertices.copy()
    v[:, 2] = 200 + 0.0 * v[:, 2]  # flatten into one plane: every pixel covered once
    front = grid.faces[grid.vertices[grid.faces].mean(1)[:, 2] > 0]
    total = cam.render(v, front)["triangle"]
    counts = np.zeros(cam.size, int)
    for k in range(len(front)):
        counts += cam.render(v, front[k : k + 1], barycentric=False)["triangle"] >= 0
    assert counts.max() == 1
    assert (counts == 1).sum() == (total >= 0).sum()


def test_texture_sampling_matches_bilinear_reference() -> None:
    from scipy.ndimage import map_coordinates

    cam = Camera(K=[[300, 0, 40], [0, 300, 30], [0, 0, 1]], dist=[-0.1, 0, 0, 0, 0], R=np.eye(3), t=[0, 0, 0], size=(60, 80))
    v = np.array([[-50, -40, 250], [50, -40, 260], [50, 40, 270], [-50, 40, 255]], float)
    uv = np.array([[0.1, 0.2], [0.9, 0.15], [0.8, 0.95], [0.05, 0.9]], np.float32)
    tex = np.random.default_rng(1).random((37, 53, 3)).astype(np.float32)
    out = cam.render(v, [[0, 1, 2], [0, 2, 3]], attributes=uv, uv=uv, texture=tex)
    m = out["triangle"] >= 0
    u, w = out["attributes"][m, 0], out["attributes"][m, 1]
    x, y = u * 53 - 0.5, w * 37 - 0.5
    ref = np.stack([map_coordinates(tex[..., c], [y, x], order=1, mode="nearest") for c in range(3)], -1)
    np.testing.assert_allclose(out["texture"][m], ref, atol=1e-5)
    assert np.isnan(out["texture"][~m]).all()


def test_same_output_for_any_thread_count(rig_camera: Camera) -> None:
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=150)
    v = mesh.vertices + _look(rig_camera, np.array([[0.0, 0.0, 700.0]]))[0]
    attr = np.asarray(mesh.vertex_normals, np.float32)
    outs = []
    try:
        for n in (1, 2):
            facesynth.set_num_threads(n)
            outs.append(rig_camera.render(v, mesh.faces, attributes=attr))
    finally:
        facesynth.set_num_threads(0)
    for key in outs[0]:
        assert outs[0][key].tobytes() == outs[1][key].tobytes(), key


def test_near_plane_and_backfaces() -> None:
    cam = Camera(K=[[100, 0, 32], [0, 100, 24], [0, 0, 1]], dist=[], R=np.eye(3), t=[0, 0, 0], size=(48, 64))
    tri = np.array([[-50, -50, 100], [50, -50, 100], [0, 50, 100]], float)
    # Counter-clockwise seen from the camera (normal towards it) is the front.
    front = [[0, 2, 1]]
    back = [[0, 1, 2]]
    assert (cam.render(tri, front, cull_backfaces=True)["triangle"] >= 0).any()
    assert not (cam.render(tri, back, cull_backfaces=True)["triangle"] >= 0).any()
    assert (cam.render(tri, back)["triangle"] >= 0).any()
    assert not (cam.render(tri, back, near=150.0)["triangle"] >= 0).any()


def test_bad_arguments_name_themselves() -> None:
    K = np.array([[100, 0, 32], [0, 100, 24], [0, 0, 1]], float)
    v = np.zeros((3, 3))
    ok = dict(K=K, dist=np.zeros(5), R=np.eye(3), t=np.zeros(3), size=(48, 64))
    with pytest.raises(ValueError, match="faces"):
        render(v, [[0, 1, 3]], **ok)
    with pytest.raises(ValueError, match="vertices"):
        render(np.full((3, 3), np.nan), [[0, 1, 2]], **ok)
    with pytest.raises(ValueError, match="dist"):
        render(v, [[0, 1, 2]], **{**ok, "dist": np.zeros(3)})
    with pytest.raises(ValueError, match="R"):
        render(v, [[0, 1, 2]], **{**ok, "R": 2 * np.eye(3)})
    with pytest.raises(ValueError, match="size"):
        render(v, [[0, 1, 2]], **{**ok, "size": (0, 64)})
    with pytest.raises(ValueError, match="attributes"):
        render(v, [[0, 1, 2]], attributes=np.zeros((4, 2)), **ok)
    with pytest.raises(ValueError, match="uv and texture"):
        render(v, [[0, 1, 2]], uv=np.zeros((3, 2)), **ok)
    with pytest.raises(TypeError, match="vertices"):
        facesynth._core.render(v.astype(np.float32), np.zeros((1, 3), np.int32), **ok)
