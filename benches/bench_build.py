"""Build time per frame (three units, 512x512 maps): facesynth against a straightforward
numpy/OpenCV/trimesh implementation of the same steps, side by side.

The reference does what a user without facesynth would write:

- shape: each unit's mesh to a displacement map by casting the map's rays with trimesh
  (embree), then the confidence-weighted average of equation 1 in numpy;
- texture: points and normals in numpy, ``cv2.projectPoints`` per camera, a point-splat
  z-buffer (``np.minimum.at``, closed with ``cv2.erode``) for visibility, ``cv2.remap`` of
  the linearised image, ``cv2.distanceTransform`` for the edge weights;
- colour and blending: the same facesynth.colour code for both (numpy already).

Usage::

    python benches/bench_build.py [--capture CAPTURE] [--frames N] [--repeat R]

Without ``--capture`` a short capture is simulated with the virtual rig into a temporary
folder. Run it on a quiet machine (``nice`` it otherwise); times are medians.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # before cv2 is imported
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

import facesynth
from facesynth.build import BuildSettings, build_frame, fit_capture_ellipsoid, fuse_unit_maps, project_texture
from facesynth.capture import RawCapture
from facesynth.colour import apply_colour_response, blend_textures, fit_colour_response

SHAPE = (512, 512)


def reference_shape(frame, ellipsoid):  # type: ignore[no-untyped-def]
    import trimesh

    rays = ellipsoid.rays(SHAPE).reshape(-1, 3).astype(np.float64)
    origins = np.repeat(ellipsoid.centre[None], len(rays), 0)
    ds, ws = [], []
    for s in frame.surfaces:
        mesh = trimesh.Trimesh(s.vertices, s.faces, process=False)
        d = np.full(len(rays), np.nan)
        w = np.zeros(len(rays))
        tri, ray, loc = mesh.ray.intersects_id(origins, rays, multiple_hits=False, return_locations=True)
        d[ray] = np.linalg.norm(loc - ellipsoid.centre, axis=1)
        bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], loc)
        w[ray] = (bary * s.confidence[mesh.faces[tri]]).sum(1)
        ds.append(d.reshape(SHAPE))
        ws.append(w.reshape(SHAPE))
    D, W = np.stack(ds), np.stack(ws)
    total = W.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        fused = np.nansum(D * W, 0) / total
    fused[total <= 0] = np.nan
    return fused.astype(np.float32), W.max(0).astype(np.float32)


def srgb_lut() -> np.ndarray:
    c = np.arange(256) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def reference_texture(D, images, cameras, ellipsoid, *, tol=3.0, min_cos=0.15, ramp=16.0):  # type: ignore[no-untyped-def]
    rays = ellipsoid.rays(SHAPE)
    pts = ellipsoid.centre.astype(np.float32) + D[..., None] * rays
    gy, gx = np.gradient(pts, axis=(0, 1))
    n = np.cross(gy, gx)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    valid = np.isfinite(n[..., 0])
    lut = srgb_lut()
    textures, weights = [], []
    flat = pts.reshape(-1, 3).astype(np.float64)
    for img, cam in zip(images, cameras):
        h, w = cam.size
        rvec, _ = cv2.Rodrigues(cam.R)
        ok = valid.ravel()
        uv = np.full((flat.shape[0], 2), -1.0, np.float32)
        uv[ok] = cv2.projectPoints(flat[ok], rvec, cam.t, cam.K, cam.dist)[0].reshape(-1, 2)
        z = np.full(flat.shape[0], np.inf, np.float32)
        z[ok] = (flat[ok] @ cam.R.T + cam.t)[:, 2]
        uv = np.nan_to_num(uv, nan=-1.0)
        ui, vi = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        inside = ok & (ui >= 0) & (vi >= 0) & (ui < w) & (vi < h)
        zbuf = np.full(h * w, np.inf, np.float32)
        np.minimum.at(zbuf, vi[inside] * w + ui[inside], z[inside])
        zbuf = cv2.erode(zbuf.reshape(h, w), np.ones((3, 3), np.uint8))
        seen = np.zeros(flat.shape[0], bool)
        seen[inside] = z[inside] <= zbuf[vi[inside], ui[inside]] + tol
        view = cam.centre - flat
        cos = np.einsum("ij,ij->i", n.reshape(-1, 3), view) / np.linalg.norm(view, axis=1)
        seen &= cos > min_cos
        linear = lut[img]
        m = uv.reshape(*SHAPE, 2)
        tex = cv2.remap(linear, m[..., 0], m[..., 1], cv2.INTER_LINEAR)
        seen = seen.reshape(SHAPE)
        wa = np.where(seen, ((cos.reshape(SHAPE) - min_cos) / (1 - min_cos)) ** 2, 0).astype(np.float32)
        dist = cv2.distanceTransform(seen.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        t = np.clip((dist - 0.5) / ramp, 0, 1)
        wa *= t * t * (3 - 2 * t)
        tex[~seen] = 0
        textures.append(tex)
        weights.append(wa)
    return np.stack(textures), np.stack(weights)


def timed(fn, repeat):  # type: ignore[no-untyped-def]
    times = []
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--capture", type=Path, default=None)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    tmp = tempfile.TemporaryDirectory()
    capture = args.capture
    if capture is None:
        from facesynth.rig import simulate

        capture = Path(tmp.name) / "capture"
        simulate(capture, frames=args.frames, seed=1)
    cap = RawCapture(capture)
    cams = cap.cameras
    first = cap.load_frame(cap.frames[0])
    from facesynth.build import central_camera

    centre = central_camera(cams)
    e = fit_capture_ellipsoid(first, cams, centre=centre)
    settings = BuildSettings(shape=SHAPE, centre=centre)

    rows = []
    t_load, frame = timed(lambda: cap.load_frame(cap.frames[0], digests=True), args.repeat)
    t_load_ref, _ = timed(
        lambda: [
            (cv2.imread(str(cap.image_path(cap.frames[0], k))), __import__("trimesh").load(cap.surface_path(cap.frames[0], k), process=False))
            for k in range(len(cams))
        ],
        args.repeat,
    )
    rows.append(("read 3 PLY + 3 PNG", t_load, t_load_ref, "cv2.imread + trimesh.load"))
    t_shape, (D, W) = timed(lambda: fuse_unit_maps(frame, ellipsoid=e, shape=SHAPE), args.repeat)
    t_shape_ref, (D_ref, _) = timed(lambda: reference_shape(frame, e), 1)
    rows.append(("shape: 3 maps + fusion", t_shape, t_shape_ref, "trimesh ray casting + numpy"))
    t_tex, (tex, wts) = timed(lambda: project_texture(D, frame.images, cams, ellipsoid=e), args.repeat)
    t_tex_ref, (tex_ref, wts_ref) = timed(lambda: reference_texture(D, frame.images, cams, e), args.repeat)
    rows.append(("texture: 3 cameras", t_tex, t_tex_ref, "cv2.projectPoints + remap + distanceTransform"))

    def colour(t, w):  # type: ignore[no-untyped-def]
        fit = fit_colour_response(t, w, reference=centre)
        return blend_textures(apply_colour_response(t, fit), w)

    t_col, _ = timed(lambda: colour(tex, wts), args.repeat)
    rows.append(("colour fit + blend", t_col, t_col, "(same numpy code)"))
    out = Path(tmp.name) / "video"
    video = facesynth.Video3D.create(out, ellipsoid=e, shape=SHAPE)
    built = build_frame(frame, cams, ellipsoid=e, settings=settings)
    t_write, _ = timed(lambda: video.write_frame(0, built.displacement, built.confidence, built.texture), args.repeat)

    def cv2_write() -> None:
        d = np.nan_to_num(built.displacement)
        cv2.imwrite(str(Path(tmp.name) / "ref_rgb.exr"), np.ascontiguousarray(built.texture[..., ::-1]))
        cv2.imwrite(str(Path(tmp.name) / "ref_dw.exr"), np.dstack([d, built.confidence, np.zeros_like(d)]))

    t_write_ref, _ = timed(cv2_write, args.repeat)
    rows.append(("write frame (EXR)", t_write, t_write_ref, "cv2.imwrite EXR"))
    t_frame, _ = timed(lambda: build_frame(cap.load_frame(cap.frames[0], digests=True), cams, ellipsoid=e, settings=settings), args.repeat)

    n = len(cap.frames)
    t_video, _ = timed(lambda: facesynth.build_video(cap, Path(tmp.name) / "built", ellipsoid=e, shape=SHAPE, workers=2, overwrite=True), 1)

    print(f"facesynth {facesynth.__version__}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}, "
          f"threads {facesynth.get_num_threads()}, maps {SHAPE[0]}x{SHAPE[1]}, {len(cams)} units")
    print(f"{'step':28s} {'facesynth ms':>13s} {'reference ms':>13s} {'ratio':>7s}  reference")
    total = total_ref = 0.0
    for name, a, b, what in rows:
        total += a
        total_ref += b
        print(f"{name:28s} {a * 1e3:13.1f} {b * 1e3:13.1f} {b / a:7.1f}x  {what}")
    print(f"{'sum of steps':28s} {total * 1e3:13.1f} {total_ref * 1e3:13.1f} {total_ref / total:7.1f}x")
    print(f"{'build_frame (one frame)':28s} {t_frame * 1e3:13.1f}")
    print(f"{'build_video per frame':28s} {t_video / n * 1e3:13.1f}   ({n} frames, 2 workers, incl. meta.json; target <= 50 ms)")
    ok = np.isfinite(D) & np.isfinite(D_ref)
    print(f"agreement: shape |D - D_ref| median {np.median(np.abs(D - D_ref)[ok]):.4f} mm; "
          f"texture coverage facesynth {(wts > 0).mean():.3f} vs reference {(wts_ref > 0).mean():.3f}")
    tmp.cleanup()


if __name__ == "__main__":
    main()
