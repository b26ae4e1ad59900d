"""Exports: PLY/OBJ sequences load in trimesh, the NPY's layout, animate_mesh vs. the map's surface."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from render_fixtures import ellipsoid, make_video

import facesynth
from facesynth.export import animate_mesh, common_pixels, export_meshes, export_vertices_npy


@pytest.fixture(scope="module")
def video(tmp_path_factory: pytest.TempPathFactory) -> facesynth.Video3D:
    v = make_video(tmp_path_factory.mktemp("export") / "clip", frames=4, audio=False)
    # A hole in one frame only: those pixels must leave the fixed topology.
    d, w, t = v.frame(2)
    d = d.copy()
    d[30:34, 40:45] = np.nan
    v.write_frame(2, d, np.where(np.isfinite(d), w, 0), t)
    return v


@pytest.mark.parametrize("fmt", ["ply", "obj"])
def test_meshes_load_in_trimesh(video: facesynth.Video3D, tmp_path, fmt: str) -> None:  # type: ignore[no-untyped-def]
    files = export_meshes(video, tmp_path / "meshes", format=fmt)
    assert [f.name for f in files] == [f"{i:06d}.{fmt}" for i in range(len(video))]
    for i, f in enumerate(files):
        loaded = trimesh.load(f, process=False)
        ref = video.mesh(i)
        assert len(loaded.vertices) == len(ref.vertices) and len(loaded.faces) == len(ref.faces)
        np.testing.assert_allclose(loaded.vertices, ref.vertices, atol=1e-5)
    if fmt == "ply":
        colours = trimesh.load(files[0], process=False).visual.vertex_colors
        pixels = video.mesh(0).metadata["pixels"]
        expected = facesynth.texture_image(video.texture(0)).reshape(-1, 3)[pixels]
        np.testing.assert_array_equal(colours[:, :3], expected)
    else:
        assert (tmp_path / "meshes" / "000000.png").exists() and (tmp_path / "meshes" / "000003.mtl").exists()
        assert trimesh.load(files[1], process=False).visual.uv.shape == (len(video.mesh(1).vertices), 2)
    assert not [p for p in (tmp_path / "meshes").iterdir() if p.name.startswith(".")]


def test_posed_meshes(tmp_path) -> None:  # type: ignore[no-untyped-def]
    v = make_video(tmp_path / "posed", frames=2, shape=(32, 32), audio=False)
    pose = np.eye(4)
    pose[:3, 3] = [5.0, -3.0, 12.0]
    v.set_pose(1, pose)
    files = export_meshes(v, tmp_path / "m", posed=True)
    moved = trimesh.load(files[1], process=False).vertices
    np.testing.assert_allclose(moved, v.mesh(1).vertices - pose[:3, 3], atol=1e-4)


def test_vertices_npy_layout(video: facesynth.Video3D, tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "vertices.npy"
    verts = export_vertices_npy(video, path)
    stored = np.load(path)
    assert stored.dtype == np.float32 and stored.shape == verts.shape
    pixels = common_pixels(video)
    assert stored.shape == (len(video), len(pixels), 3)
    valid_all = np.all([np.isfinite(video.displacement(i)) for i in range(len(video))], axis=0)
    assert len(pixels) == valid_all.sum() < video.shape[0] * video.shape[1]
    for i in range(len(video)):
        mesh = video.mesh(i)
        where = {p: k for k, p in enumerate(mesh.metadata["pixels"].tolist())}
        rows = [where[p] for p in pixels.tolist()]
        np.testing.assert_allclose(stored[i], mesh.vertices[rows], atol=1e-4)
    half = export_vertices_npy(video, None, step=2)
    assert half.shape[1] == len(common_pixels(video, step=2)) < len(pixels) // 3


def test_animate_sphere_reproduces_the_maps(video: facesynth.Video3D, tmp_path) -> None:  # type: ignore[no-untyped-def]
    e = video.ellipsoid
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=70.0)
    sphere.apply_translation(e.centre)
    out = tmp_path / "anim.npy"
    anim = animate_mesh(video, sphere, out=out)
    np.testing.assert_array_equal(np.load(out), anim)
    assert anim.shape == (len(video), len(sphere.vertices), 3)
    where = e.project(sphere.vertices, video.shape)
    h, w = video.shape
    inner = (where[:, 0] > 2) & (where[:, 0] < w - 3) & (where[:, 1] > 8) & (where[:, 1] < h - 3)
    assert inner.sum() > 500
    rest = sphere.vertices.astype(np.float32)
    for i in range(len(video)):
        surface = video.mesh(i)
        moved = anim[i].astype(np.float64)
        # Each vertex stays on its own ray from the centre...
        u0 = sphere.vertices - e.centre
        u1 = moved - e.centre
        cosang = np.sum(u0 * u1, axis=1) / np.linalg.norm(u0, axis=1) / np.linalg.norm(u1, axis=1)
        assert np.min(cosang) > 1 - 1e-9
        # ...and lands on the map's surface where the map has data.
        ok = inner & ~np.all(anim[i] == rest, axis=1)
        assert ok.sum() > 0.9 * inner.sum()
        _, distance, _ = trimesh.proximity.closest_point(surface, moved[ok])
        assert np.max(distance) < 0.08
    outside = (where[:, 0] < -1) | (where[:, 0] > w) | (where[:, 1] < -1) | (where[:, 1] > h)
    assert outside.sum() > 100
    np.testing.assert_array_equal(anim[:, outside], np.broadcast_to(rest[outside], anim[:, outside].shape))


def test_bad_input(video: facesynth.Video3D, tmp_path) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="format"):
        export_meshes(video, tmp_path / "m", format="stl")
    with pytest.raises(FileNotFoundError):
        export_meshes(video, tmp_path / "missing" / "m")
    with pytest.raises(FileNotFoundError):
        export_vertices_npy(video, tmp_path / "missing" / "v.npy")
    with pytest.raises(ValueError, match="step"):
        export_vertices_npy(video, None, step=0)
    with pytest.raises(ValueError, match="mesh"):
        animate_mesh(video, np.zeros((0, 3)))
    with pytest.raises(ValueError, match="centre"):
        animate_mesh(video, [video.ellipsoid.centre])
    with pytest.raises(TypeError, match="Video3D"):
        export_meshes("not a video", tmp_path / "m")  # type: ignore[arg-type]
    empty = facesynth.Video3D.create(tmp_path / "empty", ellipsoid=ellipsoid(), shape=(16, 16))
    for call in (lambda: export_meshes(empty, tmp_path / "m"), lambda: export_vertices_npy(empty, None),
                 lambda: animate_mesh(empty, [[0.0, 0.0, 90.0]])):
        with pytest.raises(ValueError, match="no frames"):
            call()
