"""Displacement mapping and map_to_mesh, side by side with the tools a user would pick.

displacement_map of a ~100k-triangle face-sized mesh at 512x512 against Open3D's
RaycastingScene (BVH build included, and without it) and trimesh with embree (multiple hits,
the farthest kept), on the same rays; map_to_mesh against a straightforward numpy version.
Run: PYTHONPATH=python python benches/bench_mapping.py   (build with --release first)
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

import facesynth  # noqa: E402
from facesynth import Ellipsoid, displacement_map, map_to_mesh  # noqa: E402
from surfaces import radius  # noqa: E402

SHAPE = (512, 512)


def face_mesh(n=224):
    """A face-sized grid mesh (2 (n-1)^2 triangles) on the analytic head, lon +-80, lat +-60."""
    lon = np.radians(np.linspace(-80, 80, n))
    lat = np.radians(np.linspace(60, -60, n))
    LON, LAT = np.meshgrid(lon, lat)
    u = np.stack([np.cos(LAT) * np.sin(LON), np.sin(LAT), np.cos(LAT) * np.cos(LON)], -1).reshape(-1, 3)
    v = u * radius(u)[:, None]
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1], i[:-1, 1:], i[1:, :-1], i[1:, 1:]
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    return v, faces


def best(fn, repeat=5):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def numpy_map_to_mesh(D, e):
    """The obvious numpy triangulation: every valid 2x2 cell into two fixed triangles."""
    h, w = D.shape
    rays = e.rays((h, w)).astype(np.float64)
    valid = np.isfinite(D)
    index = np.full((h, w), -1)
    index[valid] = np.arange(valid.sum())
    vertices = e.centre + (D[..., None] * rays)[valid]
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]
    da, db, dc, dd = D[:-1, :-1], D[:-1, 1:], D[1:, :-1], D[1:, 1:]
    faces = []
    for (p, q, r), (dp, dq, dr) in (((a, c, b), (da, dc, db)), ((b, c, d), (db, dc, dd))):
        ok = (p >= 0) & (q >= 0) & (r >= 0)
        ok &= np.maximum(np.maximum(dp, dq), dr) - np.minimum(np.minimum(dp, dq), dr) <= 5.0
        faces.append(np.stack([p[ok], q[ok], r[ok]], 1))
    faces = np.concatenate(faces)
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], cross)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return vertices, faces, normals


def main():
    import open3d as o3d
    import trimesh

    facesynth.set_num_threads(2)
    vertices, faces = face_mesh()
    e = Ellipsoid([0, 0, 0], np.eye(3), [75, 100, 95])
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    rays = e.rays(SHAPE).reshape(-1, 3).astype(np.float32)
    print(f"mesh: {len(faces)} triangles, map {SHAPE[0]}x{SHAPE[1]}, {facesynth.get_num_threads()} threads")

    displacement_map(mesh, ellipsoid=e, shape=SHAPE)  # warm up the pool
    t_ours, (D, _) = best(lambda: displacement_map(mesh, ellipsoid=e, shape=SHAPE), repeat=20)

    origins = np.zeros_like(rays)
    o3d_rays = o3d.core.Tensor(np.hstack([origins, rays]), dtype=o3d.core.Dtype.Float32)

    def o3d_build():
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
        )
        return scene

    def o3d_all():
        return o3d_build().cast_rays(o3d_rays)["t_hit"].numpy()

    t_o3d, hit_o3d = best(o3d_all)
    scene = o3d_build()
    scene.cast_rays(o3d_rays)
    t_o3d_cast, _ = best(lambda: scene.cast_rays(o3d_rays)["t_hit"].numpy())

    def trimesh_embree():
        m = trimesh.Trimesh(vertices, faces, process=False)  # fresh: includes its BVH build
        loc, idx, _ = m.ray.intersects_location(origins.astype(np.float64), rays.astype(np.float64), multiple_hits=True)
        out = np.full(len(rays), -np.inf)
        np.maximum.at(out, idx, np.linalg.norm(loc, axis=1))
        return out

    t_embree, hit_embree = best(trimesh_embree, repeat=2)

    ok = np.isfinite(hit_o3d) & np.isfinite(D.ravel())
    agree_o3d = np.max(np.abs(hit_o3d[ok] - D.ravel()[ok]))
    ok2 = np.isfinite(hit_embree) & np.isfinite(D.ravel())
    agree_embree = np.max(np.abs(hit_embree[ok2] - D.ravel()[ok2]))

    t_mesh, _ = best(lambda: map_to_mesh(D, ellipsoid=e), repeat=10)
    t_mesh_core, _ = best(
        lambda: facesynth._core.map_to_mesh_arrays(e.packed(), e.extent_radians, D), repeat=10
    )
    t_numpy, _ = best(lambda: numpy_map_to_mesh(D, e), repeat=3)

    rows = [
        ("displacement_map (facesynth)", t_ours, t_ours),
        ("Open3D RaycastingScene, BVH build + cast", t_o3d, t_ours),
        ("Open3D RaycastingScene, cast only", t_o3d_cast, t_ours),
        ("trimesh + embree, multiple hits", t_embree, t_ours),
        ("map_to_mesh (facesynth, Trimesh included)", t_mesh, t_mesh),
        ("map_to_mesh kernel only (facesynth)", t_mesh_core, t_mesh),
        ("map_to_mesh in numpy", t_numpy, t_mesh),
    ]
    print(f"{'':46s} {'ms':>9s} {'x ours':>8s}")
    for name, t, ref in rows:
        print(f"{name:46s} {1000 * t:9.2f} {t / ref:8.1f}")
    print(f"max |D - Open3D| {agree_o3d:.2e} mm, max |D - embree| {agree_embree:.2e} mm (both float32 casters)")


if __name__ == "__main__":
    main()
