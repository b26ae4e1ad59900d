"""Rendering speed: one relit, textured view of a 512x512-map mesh at 640x480 per frame.

facesynth's path (map -> mesh with ``map_to_mesh_arrays``, z-buffer rasteriser with normals
and texture, Lambert in numpy) against what a user would pick without it: Open3D's
``RaycastingScene`` (the scene rebuilt each frame, as the mesh changes) casting the same
pinhole rays, then numpy interpolation of the normals and UVs and cv2.remap of the texture.
Also the whole ``render_video`` per frame (three views + H.264 encoding).

Run: ``PYTHONPATH=python python benches/bench_render_video.py [--threads N]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def best(fn, repeat: int = 5) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """Best wall time and best process CPU time (all threads): on a shared machine the CPU
    time is the steadier figure."""
    fn()
    walls, cpus = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return min(walls), min(cpus)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()

    import cv2
    import open3d as o3d

    import facesynth
    from facesynth import render as R

    facesynth.set_num_threads(args.threads)
    e = facesynth.Ellipsoid([0, 0, 0], np.eye(3), [80, 100, 90])
    shape = (512, 512)
    yy, xx = np.mgrid[0:512, 0:512]
    d = (88 + 6 * np.exp(-((xx - 256) ** 2 + (yy - 330) ** 2) / 2000.0)).astype(np.float32)
    w = np.ones(shape, np.float32)
    tex = np.stack([(xx % 32) / 32, (yy % 32) / 32, np.full(shape, 0.5)], axis=2).astype(np.float32)
    size = (480, 640)
    cam = R.view_camera(e, size=size)
    light = R._light(R.DEFAULT_LIGHT)

    def ours() -> np.ndarray:
        mesh = R._frame_mesh(e, d, w, tex)
        return R._draw(mesh, cam, e, light, R.DEFAULT_AMBIENT, True)

    mesh = R._frame_mesh(e, d, w, tex)

    def ours_draw_only() -> np.ndarray:
        return R._draw(mesh, cam, e, light, R.DEFAULT_AMBIENT, True)

    h, wd = size
    v, u = np.mgrid[0:h, 0:wd].astype(np.float64)
    dirs_cam = np.stack([(u - cam.K[0, 2]) / cam.K[0, 0], (v - cam.K[1, 2]) / cam.K[1, 1], np.ones_like(u)], axis=2)
    dirs = (dirs_cam @ cam.R).reshape(-1, 3)
    origin = -cam.R.T @ cam.t
    rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], axis=1).astype(np.float32)
    l_world = (light @ e.axes).astype(np.float32)

    def open3d_path() -> np.ndarray:
        m = R._frame_mesh(e, d, w, tex)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32)))
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        bc = hit["primitive_uvs"].numpy()
        valid = prim != scene.INVALID_ID
        f = m.faces[np.where(valid, prim, 0)]
        b = np.stack([1 - bc[:, 0] - bc[:, 1], bc[:, 0], bc[:, 1]], axis=1)
        n = np.einsum("pk,pkc->pc", b, m.normals[f])
        uv = np.einsum("pk,pkc->pc", b, m.uv[f])
        ht, wt = m.texture.shape[:2]
        mx = (uv[:, 0] * wt - 0.5).astype(np.float32).reshape(h, wd)
        my = (uv[:, 1] * ht - 0.5).astype(np.float32).reshape(h, wd)
        albedo = cv2.remap(m.texture, mx, my, cv2.INTER_LINEAR)
        cosine = (n @ l_world) / np.maximum(np.linalg.norm(n, axis=1), 1e-12)
        shade = (R.DEFAULT_AMBIENT + (1 - R.DEFAULT_AMBIENT) * np.maximum(cosine, 0)).reshape(h, wd, 1)
        img = albedo * shade
        img[~valid.reshape(h, wd)] = np.nan
        return img

    a, b = ours(), open3d_path()
    both = np.isfinite(a[..., 0]) & np.isfinite(b[..., 0])
    agree = float(np.mean(np.abs(a[both] - b[both]) < 0.02))

    t_ours = best(ours)
    t_draw = best(ours_draw_only)
    t_o3d = best(open3d_path, repeat=3)

    with tempfile.TemporaryDirectory() as tmp:
        video = facesynth.Video3D.create(Path(tmp) / "v", ellipsoid=e, shape=shape, fps=25.0)
        with video.batch():
            for i in range(10):
                video.write_frame(i, d, w, tex)
        t0, c0 = time.perf_counter(), time.process_time()
        R.render_video(video, Path(tmp) / "v.mp4", size=size)
        t_video = ((time.perf_counter() - t0) / 10, (time.process_time() - c0) / 10)

    print(f"512x512 map ({len(mesh.vertices)} vertices, {len(mesh.faces)} triangles) -> 640x480, relit, "
          f"{args.threads} threads; pixels agreeing within 0.02: {agree:.4f}")
    print(f"{'path':48s} {'wall ms':>9s} {'fps':>7s} {'CPU ms':>9s} {'CPU ratio':>9s}")
    rows = [
        ("facesynth: map->mesh + rasterise + Lambert", t_ours),
        ("facesynth: rasterise + Lambert (mesh reused)", t_draw),
        ("Open3D RaycastingScene + numpy shading", t_o3d),
        ("render_video per frame (3 views + H.264)", t_video),
    ]
    for name, (wall, cpu) in rows:
        print(f"{name:48s} {wall * 1e3:9.1f} {1 / wall:7.1f} {cpu * 1e3:9.1f} {cpu / t_ours[1]:9.2f}")
    print("(render_video's CPU time leaves out ffmpeg, a separate process)")


if __name__ == "__main__":
    main()
