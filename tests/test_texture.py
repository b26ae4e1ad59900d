"""Texture projection, visibility, weights, colour response and blending, on a synthetic scene.

The scene is independent of the kernels under test: an analytic head (an ellipsoid with a
nose) triangulated finely with numpy, a procedural colour defined on 3D points, and three
cameras whose images are rendered by ray casting the mesh with trimesh (embree) through
OpenCV's own undistortion. Truth for visibility is trimesh's ray test from each surface point
towards the camera.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import trimesh
from scipy import ndimage

import facesynth
from facesynth import _core
from facesynth.build import central_camera, project_texture
from facesynth.capture import Camera
from facesynth.colour import (
    apply_colour_response,
    blend_textures,
    fit_colour_response,
    fit_line,
    overlap_mask,
)

# ----------------------------------------------------------------------------------------
# The synthetic scene

HEAD = facesynth.Ellipsoid([0.0, 10.0, 0.0], np.eye(3), [78.0, 105.0, 95.0], extent=(-95, 95, -65, 60))
NOSE = dict(lon=0.0, lat=-0.05, sigma_lon=0.09, sigma_lat=0.16, height=26.0)


def true_displacement(lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """Distance from the centre along the ellipsoid ray at (lon, lat): the ellipsoid
    surface plus a Gaussian nose."""
    a, b, c = HEAD.radii
    local = np.stack([a * np.cos(lat) * np.sin(lon), b * np.sin(lat), c * np.cos(lat) * np.cos(lon)], -1)
    base = np.linalg.norm(local, axis=-1)
    bump = NOSE["height"] * np.exp(
        -0.5 * (((lon - NOSE["lon"]) / NOSE["sigma_lon"]) ** 2 + ((lat - NOSE["lat"]) / NOSE["sigma_lat"]) ** 2)
    )
    return base + bump


def grid_angles(shape: tuple[int, int], extent_deg: tuple[float, float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    h, w = shape
    lon0, lon1, lat0, lat1 = (math.radians(v) for v in extent_deg)
    lon = lon0 + (np.arange(w) + 0.5) * (lon1 - lon0) / w
    lat = lat1 - (np.arange(h) + 0.5) * (lat1 - lat0) / h
    return np.meshgrid(lon, lat)


def surface_points(lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    a, b, c = HEAD.radii
    local = np.stack([a * np.cos(lat) * np.sin(lon), b * np.sin(lat), c * np.cos(lat) * np.cos(lon)], -1)
    v = local / np.linalg.norm(local, axis=-1, keepdims=True)
    return HEAD.centre + true_displacement(lon, lat)[..., None] * v


def true_map(shape: tuple[int, int]) -> np.ndarray:
    lon, lat = grid_angles(shape, HEAD.extent)
    return true_displacement(lon, lat).astype(np.float32)


def grid_mesh(points: np.ndarray) -> trimesh.Trimesh:
    h, w, _ = points.shape
    idx = np.arange(h * w).reshape(h, w)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([c, d, b], -1).reshape(-1, 3)])
    return trimesh.Trimesh(points.reshape(-1, 3), faces, process=False)


def true_colour(p: np.ndarray) -> np.ndarray:
    """Linear RGB at 3D points: smooth shading-like variation plus mid-scale detail."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    base = np.array([0.55, 0.36, 0.27])
    smooth = 1.0 + 0.35 * np.sin(x / 21.0) * np.cos(y / 27.0) + 0.15 * np.sin(z / 13.0)
    detail = 0.08 * np.sin(x / 3.1 + 0.7 * y / 3.7) * np.sin(y / 2.9 - z / 4.3)
    rgb = base * smooth[..., None] + np.stack([detail, 0.8 * detail, 0.6 * detail], -1)
    return np.clip(rgb, 0.0, 1.0)


def srgb8(linear: np.ndarray) -> np.ndarray:
    c = np.clip(linear, 0, 1)
    s = np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)
    return np.round(s * 255).astype(np.uint8)


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    c = v.astype(np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 1.0, 0.0])) -> tuple[np.ndarray, np.ndarray]:
    """R, t of a camera at ``eye`` looking at ``target`` (OpenCV axes: x right, y down)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, -up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


def rig_cameras(size: tuple[int, int] = (288, 360), angle_deg: float = 40.0) -> list[Camera]:
    h, w = size
    f = 1.9 * w
    cams = []
    dists = [[-0.12, 0.05, 0.001, -0.0015, 0.0], [0.0] * 5, [-0.08, 0.02, -0.001, 0.001, 0.01]]
    for k, angle in enumerate([-angle_deg, 0.0, angle_deg]):
        a = math.radians(angle)
        eye = np.array([560.0 * math.sin(a), 20.0, 560.0 * math.cos(a)])
        R, t = look_at(eye, np.array([0.0, 5.0, 0.0]))
        K = [[f, 0.0, w / 2 - 0.5 + 3 * k], [0.0, f * 1.01, h / 2 - 0.5 - 2 * k], [0.0, 0.0, 1.0]]
        cams.append(Camera(K, dists[k], R, t, size, name=f"unit{k}"))
    return cams


# Per-camera colour response applied in the rendering (linear): side cameras differ.
RESPONSES = [((1.22, 1.10, 0.86), (0.015, -0.01, 0.03)), ((1.0, 1.0, 1.0), (0.0, 0.0, 0.0)), ((0.80, 0.93, 1.15), (-0.02, 0.02, 0.0))]


def render(mesh: trimesh.Trimesh, cam: Camera, response: tuple[tuple[float, ...], tuple[float, ...]], noise: float, rng: np.random.Generator) -> np.ndarray:
    h, w = cam.size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], -1)[:, None, :]
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4
        norm = cv2.undistortPointsIter(pix, cam.K, cam.dist[:5], None, None, criteria)
    else:  # OpenCV 5 folded the iteration criteria into undistortPoints
        norm = cv2.undistortPoints(pix, cam.K, cam.dist[:5], None, None, None, criteria)
    norm = norm.reshape(-1, 2)
    rays_cam = np.concatenate([norm, np.ones((len(norm), 1))], 1)
    rays = rays_cam @ cam.R  # R^T applied to each row
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    origins = np.repeat(cam.centre[None], len(rays), 0)
    loc, ray_idx, _ = mesh.ray.intersects_location(origins, rays, multiple_hits=False)
    linear = np.full((h * w, 3), 0.02)
    linear[ray_idx] = true_colour(loc)
    gain, offset = (np.asarray(r) for r in response)
    linear = linear * gain + offset + rng.normal(0, noise, linear.shape)
    return srgb8(linear).reshape(h, w, 3)


class Scene:
    def __init__(self, shape: tuple[int, int] = (160, 160), noise: float = 0.004) -> None:
        rng = np.random.default_rng(7)
        lon, lat = grid_angles((420, 420), (-110, 110, -80, 75))
        self.fine = surface_points(lon, lat)
        self.mesh = grid_mesh(self.fine)
        self.cameras = rig_cameras()
        self.images = [render(self.mesh, c, r, noise, rng) for c, r in zip(self.cameras, RESPONSES)]
        self.shape = shape
        self.D = true_map(shape)
        lon, lat = grid_angles(shape, HEAD.extent)
        self.points = surface_points(lon, lat)
        self.colour = true_colour(self.points)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene()


@pytest.fixture(scope="module")
def projected(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    return project_texture(scene.D, scene.images, scene.cameras, ellipsoid=HEAD)


def truly_visible(scene: Scene, cam: Camera) -> np.ndarray:
    """Per map pixel: the segment from the point to the camera misses the mesh."""
    p = scene.points.reshape(-1, 3)
    to_cam = cam.centre - p
    dist = np.linalg.norm(to_cam, axis=1)
    d = to_cam / dist[:, None]
    origins = p + 1.0 * d
    hits = scene.mesh.ray.intersects_any(origins, d)
    return ~hits.reshape(scene.shape)


def facing_cos(scene: Scene, cam: Camera) -> np.ndarray:
    """The cosine between the analytic surface normal (by finite differences of the
    analytic surface) and the direction to the camera."""
    lon, lat = grid_angles(scene.shape, HEAD.extent)
    e = 1e-4
    pu = (surface_points(lon + e, lat) - surface_points(lon - e, lat)) / (2 * e)
    pv = (surface_points(lon, lat + e) - surface_points(lon, lat - e)) / (2 * e)
    n = np.cross(pu, pv)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    to_cam = cam.centre - scene.points
    to_cam /= np.linalg.norm(to_cam, axis=-1, keepdims=True)
    return np.einsum("hwk,hwk->hw", n, to_cam)


# ----------------------------------------------------------------------------------------
# Projection


def test_projection_matches_cv2_project_points() -> None:
    rng = np.random.default_rng(3)
    for trial in range(5):
        rvec = rng.normal(0, 0.3, 3)
        R, _ = cv2.Rodrigues(rvec)
        t = rng.normal(0, 20, 3) + [0, 0, 600]
        dist = rng.normal(0, [0.1, 0.05, 0.002, 0.002, 0.02, 0.01, 0.005, 0.002][: 5 if trial % 2 else 8])
        # cv2.projectPoints ignores K's skew term, so the comparison uses none (skew is
        # checked on its own below).
        K = np.array([[900 + trial, 0.0, 355.0], [0, 905.0, 290.0], [0, 0, 1]])
        cam = Camera(K, dist, R, t, (576, 720))
        pts = rng.uniform(-120, 120, (500, 3))
        ours = cam.project(pts)
        ref, _ = cv2.projectPoints(pts, rvec, t, K, dist)
        ref = ref.reshape(-1, 2)
        z = (pts @ R.T + t)[:, 2]
        assert np.abs(ours[:, :2] - ref).max() < 1e-6
        np.testing.assert_allclose(ours[:, 2], z, rtol=1e-12)


def test_skew_is_applied_as_k_says() -> None:
    K = np.array([[800.0, 2.5, 320], [0, 810, 240], [0, 0, 1]])
    cam = Camera(K, [], np.eye(3), [0, 0, 500], (480, 640))
    p = np.array([[30.0, -20.0, 0.0]])
    x = K @ (p[0] + [0, 0, 500]) / 500
    np.testing.assert_allclose(cam.project(p)[0, :2], x[:2], atol=1e-9)


def test_points_behind_the_camera_have_no_projection() -> None:
    cam = Camera(np.diag([800.0, 800.0, 1.0]) + [[0, 0, 10], [0, 0, 10], [0, 0, 0]], [], np.eye(3), [0, 0, 0], (20, 20))
    out = cam.project([[0, 0, -5.0], [0, 0, 5.0]])
    assert np.isnan(out[0]).all() and np.isfinite(out[1]).all()


def test_camera_validation_names_the_argument() -> None:
    good = dict(K=np.diag([800.0, 800.0, 1.0]), dist=[0, 0, 0, 0, 0], R=np.eye(3), t=[0, 0, 1], size=(10, 10))
    with pytest.raises(ValueError, match="R:"):
        Camera(**{**good, "R": np.diag([1.0, 1.0, -1.0])})
    with pytest.raises(ValueError, match="dist:"):
        Camera(**{**good, "dist": [0.0] * 6})
    with pytest.raises(ValueError, match="K:"):
        Camera(**{**good, "K": np.eye(3) * -1})
    with pytest.raises(ValueError, match="size:"):
        Camera(**{**good, "size": (0, 10)})


# ----------------------------------------------------------------------------------------
# Visibility


def test_visibility_agrees_with_ray_casting(scene: Scene, projected: tuple[np.ndarray, np.ndarray]) -> None:
    _, weights = projected
    for k, cam in enumerate(scene.cameras):
        seen = weights[k] > 0
        truth = truly_visible(scene, cam)
        cos = facing_cos(scene, cam)
        proj = cam.project(scene.points.reshape(-1, 3)).reshape(*scene.shape, 3)
        h, w = cam.size
        inside = (proj[..., 0] >= 2) & (proj[..., 0] <= w - 3) & (proj[..., 1] >= 2) & (proj[..., 1] <= h - 3)
        # Nothing accepted is hidden from the camera or faces away from it.
        wrong = seen & ~(truth & (cos > 0))
        assert wrong.sum() <= 0.002 * seen.sum(), (k, wrong.sum(), seen.sum())
        # What is clearly visible (facing, in the image, not at an occlusion boundary) is accepted.
        clear = truth & (cos > 0.3) & inside & ndimage.binary_erosion(truth, iterations=3)
        assert seen[clear].mean() >= 0.99, (k, seen[clear].mean())
        # The nose hides part of the cheek that faces the side cameras: none of it is taken.
        if k != 1:
            hidden = ~truth & (cos > 0.15)
            assert hidden.sum() > 100, (k, hidden.sum())
            assert np.all(weights[k][hidden] == 0)


def test_side_camera_loses_the_far_cheek_behind_the_nose(scene: Scene, projected: tuple[np.ndarray, np.ndarray]) -> None:
    _, weights = projected
    # Camera 0 is on the face's right (-x): the cheek just to the face's left of the nose
    # (larger longitude, larger column) near the nose's row is in the nose's shadow.
    h, w = scene.shape
    lon, lat = grid_angles(scene.shape, HEAD.extent)
    row = int(np.argmin(np.abs(lat[:, 0] - NOSE["lat"])))
    nose_col = int(np.argmin(np.abs(lon[0] - NOSE["lon"])))
    truth = truly_visible(scene, scene.cameras[0])[row]
    cos = facing_cos(scene, scene.cameras[0])[row]
    shadow = [c for c in range(nose_col, w) if not truth[c] and cos[c] > 0.15]
    assert shadow, "the scene should have a nose shadow"
    assert np.all(weights[0, row, shadow] == 0)
    # The centre camera sees the same pixels.
    assert np.all(weights[1, row, shadow] > 0)


# ----------------------------------------------------------------------------------------
# Sampling


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(1.0 / np.mean((a - b) ** 2)))


def test_centre_camera_samples_the_true_colour(scene: Scene, projected: tuple[np.ndarray, np.ndarray]) -> None:
    textures, weights = projected
    good = weights[1] > 0.2
    assert good.mean() > 0.3
    # The centre camera has unit response: its samples are the true colour up to 8-bit
    # quantisation, sensor noise and resampling.
    assert psnr(textures[1][good], scene.colour[good]) > 36


def test_texture_is_linear_rgb_of_the_image() -> None:
    e = facesynth.Ellipsoid([0, 0, 0], np.eye(3), [90, 90, 90], extent=(-40, 40, -30, 30))
    D = np.full((12, 16), 90, np.float32)
    cam = Camera(np.array([[700, 0, 99.5], [0, 700, 79.5], [0, 0, 1]]), [], np.diag([1.0, -1, -1]), [0, 0, 500], (160, 200))
    values = np.arange(256, dtype=np.uint8)
    for v in (0, 1, 10, 128, 200, 255):
        img = np.empty((160, 200, 3), np.uint8)
        img[..., 0], img[..., 1], img[..., 2] = v, 255 - v, values[v // 2]
        tex, w = project_texture(D, [img], [cam], ellipsoid=e)
        seen = w[0] > 0
        expect = srgb_to_linear(np.array([v, 255 - v, v // 2]))
        np.testing.assert_allclose(tex[0][seen], np.broadcast_to(expect, tex[0][seen].shape), atol=2e-6)


def test_sampling_is_bilinear_like_cv2_remap() -> None:
    # A tilted plane seen by one undistorted camera: each map pixel's sample equals
    # cv2.remap of the linearised image at the pixel's projection.
    e = facesynth.Ellipsoid([0, 0, 0], np.eye(3), [90, 90, 90], extent=(-30, 30, -25, 25))
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    cam = Camera(np.array([[300, 0, 79.5], [0, 300, 59.5], [0, 0, 1]]), [0.05, -0.01, 0, 0, 0], np.diag([1.0, -1, -1]), [0, 0, 400], (120, 160))
    D = np.full((30, 40), 100, np.float32)
    tex, w = project_texture(D, [img], [cam], ellipsoid=e, edge_ramp=0)
    rays = e.rays((30, 40)).astype(np.float64)
    pts = (e.centre + 100.0 * rays).reshape(-1, 3)
    uv = cam.project(pts)[:, :2].astype(np.float32).reshape(30, 40, 2)
    lin = srgb_to_linear(img).astype(np.float32)
    ref = cv2.remap(lin, uv[..., 0], uv[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    seen = w[0] > 0
    assert seen.mean() > 0.5
    # cv2.remap quantises the fractional position to 1/32 pixel: on this noise image (steps
    # up to 1 between pixels) that is up to 1/32 off.
    assert np.abs(tex[0][seen] - ref[seen]).max() < 1 / 32 + 1e-3
    assert np.abs(tex[0][seen] - ref[seen]).mean() < 0.006
    # scipy's exact bilinear interpolation agrees to float precision.
    exact = np.stack([ndimage.map_coordinates(lin[..., k], [uv[..., 1], uv[..., 0]], order=1) for k in range(3)], -1)
    assert np.abs(tex[0][seen] - exact[seen]).max() < 1e-4


# ----------------------------------------------------------------------------------------
# Weights


def test_distance_to_edge_matches_scipy() -> None:
    rng = np.random.default_rng(5)
    mask = ndimage.binary_opening(rng.random((70, 90)) > 0.2)
    ours = _core.distance_to_edge(mask)
    # Outside the array counts as inside the mask: pad with True before scipy's transform.
    ref = ndimage.distance_transform_edt(np.pad(mask, 200, constant_values=True))[200:-200, 200:-200]
    np.testing.assert_allclose(ours, ref, atol=1e-4)
    assert np.isinf(_core.distance_to_edge(np.ones((3, 4), bool))).all()


def test_weights_are_bounded_and_fall_off_smoothly(scene: Scene, projected: tuple[np.ndarray, np.ndarray]) -> None:
    _, weights = projected
    assert weights.dtype == np.float32 and weights.min() >= 0 and weights.max() <= 1
    for k in range(3):
        w = weights[k]
        seen = w > 0
        # No hard cut: where a camera's coverage ends, its weight has already fallen to
        # almost nothing (a hard cut would leave the full angular weight there).
        edge = seen & ndimage.binary_dilation(~seen)
        assert edge.sum() > 50
        assert w[edge].max() < 0.03 * w.max(), (k, w[edge].max())
        # ... and it rises gradually: two pixels in, still small.
        second = seen & ~edge & ndimage.binary_dilation(edge)
        assert np.median(w[second]) < 0.15 * w.max()
    # The weight grows with how squarely the camera sees the surface.
    cos = facing_cos(scene, scene.cameras[1])
    inner = ndimage.binary_erosion(weights[1] > 0, iterations=12)
    assert np.corrcoef(cos[inner], weights[1][inner])[0, 1] > 0.9


def test_the_central_camera_is_found(scene: Scene) -> None:
    assert central_camera(scene.cameras) == 1


# ----------------------------------------------------------------------------------------
# Colour response and blending


def test_fit_line_is_robust_and_unbiased_under_noise_in_both() -> None:
    rng = np.random.default_rng(11)
    truth = rng.uniform(0.2, 0.5, 4000)
    x = truth + rng.normal(0, 0.03, truth.size)
    y = 1.3 * truth + 0.04 + rng.normal(0, 0.03, truth.size)
    y[:300] = rng.uniform(0, 1, 300)  # 7.5% gross outliers
    g, b = fit_line(x, y)
    assert abs(g - 1.3) < 0.045 and abs(b - 0.04) < 0.015
    # Ordinary least squares on the same data is visibly biased (the reason for TLS).
    g_ols = np.polyfit(x[300:], y[300:], 1)[0]
    assert abs(g_ols - 1.3) > 3 * abs(g - 1.3)


def test_colour_correction_reduces_the_disagreement_five_fold(scene: Scene, projected: tuple[np.ndarray, np.ndarray]) -> None:
    textures, weights = projected
    fit = fit_colour_response(textures, weights, reference=1)
    corrected = apply_colour_response(textures, fit)
    for side in (0, 2):
        gain, offset = (np.asarray(v) for v in RESPONSES[side])
        # The inverse of the rendering's response.
        np.testing.assert_allclose(fit.gain[side], 1 / gain, rtol=0.03)
        np.testing.assert_allclose(fit.offset[side], -offset / gain, atol=0.01)
        both = overlap_mask(weights[side], weights[1])
        before = np.abs(textures[side][both] - textures[1][both]).mean()
        after = np.abs(corrected[side][both] - corrected[1][both]).mean()
        assert after * 5 <= before, (side, before, after)
    assert fit.samples[1] == 0 and np.all(fit.gain[1] == 1)


def test_blended_texture_matches_the_truth(scene: Scene, projected: tuple[np.ndarray, np.ndarray]) -> None:
    textures, weights = projected
    fit = fit_colour_response(textures, weights, reference=1)
    tex, total = blend_textures(apply_colour_response(textures, fit), weights)
    seen = total > 0
    assert seen.mean() > 0.6
    assert psnr(tex[seen], scene.colour[seen]) >= 32


def test_no_seam_where_cameras_hand_over(scene: Scene, projected: tuple[np.ndarray, np.ndarray]) -> None:
    textures, weights = projected
    fit = fit_colour_response(textures, weights, reference=1)
    tex, total = blend_textures(apply_colour_response(textures, fit), weights)
    # Boundaries: where a side camera's coverage starts inside the area the centre camera
    # also covers.
    err = np.linalg.norm(tex - scene.colour, axis=-1)
    truth_grad = np.linalg.norm(np.diff(scene.colour, axis=1), axis=-1)
    grad = np.linalg.norm(np.diff(tex, axis=1), axis=-1)
    for side in (0, 2):
        cover = weights[side] > 0
        edge = cover[:, 1:] != cover[:, :-1]
        edge &= (weights[1][:, 1:] > 0) & (weights[1][:, :-1] > 0)
        assert edge.sum() > 20
        near = ndimage.binary_dilation(edge, iterations=6) & ~ndimage.binary_dilation(edge, iterations=2)
        near &= np.isfinite(grad)
        # The gradient across the boundary is no larger than nearby, beyond the texture's own.
        excess_at = (grad - truth_grad)[edge].mean()
        excess_near = (grad - truth_grad)[near].mean()
        assert excess_at < excess_near + 0.01, (side, excess_at, excess_near)
        assert np.nanmean(err[:, 1:][edge]) < 0.03
    # And the same blend without the colour correction does show a step.
    raw, _ = blend_textures(textures, weights)
    raw_grad = np.linalg.norm(np.diff(raw, axis=1), axis=-1)
    cover = weights[0] > 0
    edge = (cover[:, 1:] != cover[:, :-1]) & (weights[1][:, 1:] > 0) & (weights[1][:, :-1] > 0)
    assert np.nanmean(raw_grad[edge]) > np.nanmean(grad[edge])


def test_blend_leaves_nan_where_nothing_is_seen() -> None:
    t = np.zeros((2, 3, 4, 3), np.float32)
    w = np.zeros((2, 3, 4), np.float32)
    w[0, 0, 0] = 1
    t[0, 0, 0] = 0.25
    tex, total = blend_textures(t, w)
    assert tex[0, 0].tolist() == [0.25, 0.25, 0.25]
    assert np.isnan(tex[1:]).all() and total.sum() == 1
    with pytest.raises(ValueError, match="weights"):
        blend_textures(t, -w)


# ----------------------------------------------------------------------------------------
# API hygiene


def test_same_output_for_any_thread_count(scene: Scene) -> None:
    try:
        facesynth.set_num_threads(1)
        a = project_texture(scene.D, scene.images, scene.cameras, ellipsoid=HEAD)
        facesynth.set_num_threads(2)
        b = project_texture(scene.D, scene.images, scene.cameras, ellipsoid=HEAD)
    finally:
        facesynth.set_num_threads(0)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)


def test_bad_arguments_are_refused_by_name(scene: Scene) -> None:
    with pytest.raises(ValueError, match="displacement"):
        project_texture(scene.D.astype(np.float64), scene.images, scene.cameras, ellipsoid=HEAD)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"images\[1\].*calibrated"):
        project_texture(scene.D, [scene.images[0], scene.images[1][:-2], scene.images[2]], scene.cameras, ellipsoid=HEAD)
    with pytest.raises(ValueError, match="images"):
        project_texture(scene.D, scene.images[:2], scene.cameras, ellipsoid=HEAD)
    with pytest.raises(ValueError, match="min_cos"):
        project_texture(scene.D, scene.images, scene.cameras, ellipsoid=HEAD, min_cos=1.5)
    with pytest.raises(ValueError, match="depth_tolerance"):
        project_texture(scene.D, scene.images, scene.cameras, ellipsoid=HEAD, depth_tolerance=0)
    with pytest.raises(ValueError, match="displacement"):
        _core.texture_project(HEAD.packed(), HEAD.extent_radians, np.zeros((3,), np.float32), [], np.zeros((0, 29)))
    with pytest.raises(TypeError, match="images\\[0\\]"):
        _core.texture_project(HEAD.packed(), HEAD.extent_radians, scene.D, [scene.images[0].astype(np.float32)], scene.cameras[0].packed()[None])


# ----------------------------------------------------------------------------------------
# Vignetting and the fused correction kernel


def _vignetted(scene: Scene, strengths: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The scene's per-camera textures with each camera's own radial fall-off applied
    (1 - s r^2 at the pixel each map point lands on, computed here with OpenCV), as a
    vignetted camera would have sampled them."""
    textures, weights, radius2 = project_texture(scene.D, scene.images, scene.cameras, ellipsoid=HEAD, return_radius=True)
    out = textures.copy()
    for k, (cam, s) in enumerate(zip(scene.cameras, strengths)):
        rvec, _ = cv2.Rodrigues(cam.R)
        uv, _ = cv2.projectPoints(scene.points.reshape(-1, 3), rvec, cam.t, cam.K, cam.dist)
        uv = uv.reshape(*scene.shape, 2)
        h, w = cam.size
        r2 = ((uv[..., 0] - cam.K[0, 2]) ** 2 + (uv[..., 1] - cam.K[1, 2]) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        seen = weights[k] > 0
        np.testing.assert_allclose(radius2[k][seen], r2[seen], atol=1e-4)
        out[k] *= (1 - s * r2)[..., None]
    return out.astype(np.float32), weights, radius2


def test_vignetting_is_fitted_on_the_overlap(scene: Scene) -> None:
    strengths = [0.3, 0.2, 0.35]
    textures, weights, radius2 = _vignetted(scene, strengths)
    fit = fit_colour_response(textures, weights, radius2, reference=1)
    assert fit.vignetting is not None
    np.testing.assert_allclose(fit.vignetting[:, 0], -np.asarray(strengths), atol=0.05)
    for side in (0, 2):
        gain, offset = (np.asarray(v) for v in RESPONSES[side])
        np.testing.assert_allclose(fit.gain[side], 1 / gain, rtol=0.05)
    # Corrected, the blend matches the truth better than without a vignetting model.
    tex = _core.texture_blend(textures, weights, radius2, fit.gain, fit.offset, fit.vignetting_coefficients())
    plain = fit_colour_response(textures, weights, reference=1)
    tex_plain, _ = blend_textures(apply_colour_response(textures, plain), weights)
    seen = np.isfinite(tex[..., 0])
    assert psnr(tex[seen], scene.colour[seen]) > psnr(tex_plain[seen], scene.colour[seen]) + 2


def test_relative_vignetting_takes_up_the_ratio_of_fall_offs(scene: Scene) -> None:
    from facesynth.colour import fit_response_from_samples, overlap_samples

    strengths = [0.3, 0.2, 0.35]
    textures, weights, radius2 = _vignetted(scene, strengths)
    samples = overlap_samples(textures, weights, radius2, reference=1)
    rel = fit_response_from_samples(samples, reference=1, vignetting="relative")
    plain = fit_response_from_samples(samples, reference=1, vignetting="off")
    assert rel.vignetting is not None and rel.vignetting[1, 0] == 0
    for side in (0, 2):
        # The side falls off more than the reference: corrected, its V rises less than 1.
        assert rel.vignetting[side, 0] < -0.02, rel.vignetting[:, 0]
        s = samples[side]
        assert s is not None and s.side_radius2 is not None

        def residual(response):  # type: ignore[no-untyped-def]
            v = 1 + response.vignetting_coefficients()[side, 0] * s.side_radius2 if response.vignetting is not None else 1.0
            corrected = response.gain[side] * s.side / np.atleast_1d(v)[:, None] + response.offset[side]
            return np.abs(corrected - s.reference).mean()

        assert residual(rel) < 0.8 * residual(plain), (residual(rel), residual(plain))
    with pytest.raises(ValueError, match="vignetting"):
        fit_response_from_samples(samples, reference=1, vignetting="both")


def test_view_cosine_and_shading_follow_the_analytic_surface(scene: Scene, projected: tuple[np.ndarray, np.ndarray]) -> None:
    textures, weights = projected
    shaded, w2, cosine = project_texture(scene.D, scene.images, scene.cameras, ellipsoid=HEAD, shading=0.2, return_cosine=True)
    np.testing.assert_array_equal(w2, weights)
    for k, cam in enumerate(scene.cameras):
        seen = weights[k] > 0
        assert np.all(cosine[k][~seen] == 0)
        # Against the analytic normals (the kernel's come from finite differences of the map).
        assert np.median(np.abs(cosine[k][seen] - facing_cos(scene, cam)[seen])) < 0.01
        expected = textures[k][seen] / (1 - 0.2 * (1 - facing_cos(scene, cam)[seen]))[:, None]
        assert np.median(np.abs(shaded[k][seen] - expected)) < 2e-3
    # No shading in this scene's images: none is found in it.
    from facesynth.colour import fit_shading, overlap_samples

    _, _, radius2, cos = project_texture(scene.D, scene.images, scene.cameras, ellipsoid=HEAD, return_radius=True, return_cosine=True)
    assert fit_shading(overlap_samples(textures, weights, radius2, reference=1, cosine=cos), reference=1) < 0.03
    with pytest.raises(ValueError, match="shading"):
        project_texture(scene.D, scene.images, scene.cameras, ellipsoid=HEAD, shading=1.0)


def test_shading_is_recovered_from_the_overlap(scene: Scene) -> None:
    from facesynth.colour import fit_response_from_samples, overlap_samples

    # The scene's textures as cameras with lights beside them would see them: darker at
    # grazing view by 1 - 0.12 (1 - cos), cos from the analytic surface.
    textures, weights, radius2 = project_texture(scene.D, scene.images, scene.cameras, ellipsoid=HEAD, return_radius=True)
    cos = np.stack([facing_cos(scene, cam) for cam in scene.cameras]).astype(np.float32)
    shaded = (textures * (1 - 0.12 * (1 - np.clip(cos, 0, 1)))[..., None]).astype(np.float32)
    samples = overlap_samples(shaded, weights, radius2, reference=1, cosine=np.where(weights > 0, cos, 0))
    fit = fit_response_from_samples(samples, reference=1, vignetting="off", shading=True)
    assert abs(fit.shading - 0.12) < 0.02, fit.shading
    plain = fit_response_from_samples(samples, reference=1, vignetting="off")
    assert plain.shading == 0


def test_texture_blend_equals_the_numpy_correction_and_blend(scene: Scene) -> None:
    textures, weights, radius2 = _vignetted(scene, [0.3, 0.2, 0.35])
    fit = fit_colour_response(textures, weights, radius2, reference=1)
    ours = _core.texture_blend(textures, weights, radius2, fit.gain, fit.offset, fit.vignetting_coefficients())
    ref, _ = blend_textures(apply_colour_response(textures, fit, radius2), weights)
    np.testing.assert_allclose(ours, np.clip(ref, 0, 1), atol=2e-6)
    assert np.array_equal(np.isnan(ours), np.isnan(ref))
    try:
        facesynth.set_num_threads(1)
        one = _core.texture_blend(textures, weights, radius2, fit.gain, fit.offset, fit.vignetting_coefficients())
        facesynth.set_num_threads(2)
        two = _core.texture_blend(textures, weights, radius2, fit.gain, fit.offset, fit.vignetting_coefficients())
    finally:
        facesynth.set_num_threads(0)
    assert np.array_equal(one, two, equal_nan=True)
    with pytest.raises(ValueError, match="gain"):
        _core.texture_blend(textures, weights, radius2, fit.gain[:2], fit.offset, fit.vignetting_coefficients())
    with pytest.raises(ValueError, match="weights"):
        _core.texture_blend(textures, -weights, radius2, fit.gain, fit.offset, fit.vignetting_coefficients())
