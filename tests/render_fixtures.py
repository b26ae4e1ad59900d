"""A small analytic 3D video for the rendering and export tests: a sphere with a moving bump."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import facesynth

RADIUS = 85.0
FPS = 25.0
RATE = 16000


def ellipsoid() -> facesynth.Ellipsoid:
    return facesynth.Ellipsoid([10.0, -5.0, 20.0], np.eye(3), [80.0, 100.0, 90.0], extent=(-80, 80, -60, 60))


def bump_maps(e: facesynth.Ellipsoid, shape: tuple[int, int], frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    h, w = shape
    rays = e.rays(shape).astype(np.float64)
    yy, xx = np.mgrid[0:h, 0:w]
    cx, cy = w * (0.35 + 0.06 * frame), h * 0.5
    bump = 8.0 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * (0.08 * w) ** 2))
    d = (RADIUS + bump).astype(np.float32)
    d[: h // 10, : w // 10] = np.nan  # a hole
    conf = np.where(np.isfinite(d), 1.0, 0.0).astype(np.float32)
    checker = ((xx // 8 + yy // 8) % 2).astype(np.float64)
    tex = np.stack([0.2 + 0.6 * checker, 0.3 + 0.2 * (xx / w), 0.5 - 0.3 * checker], axis=2).astype(np.float32)
    assert rays.shape == (h, w, 3)
    return d, conf, tex


def make_video(folder: Path, *, frames: int = 5, shape: tuple[int, int] = (64, 64), audio: bool = True) -> facesynth.Video3D:
    e = ellipsoid()
    video = facesynth.Video3D.create(folder, ellipsoid=e, shape=shape, fps=FPS)
    with video.batch():
        for i in range(frames):
            video.write_frame(i, *bump_maps(e, shape, i))
        if audio:
            t = np.arange(int(RATE * frames / FPS)) / RATE
            video.set_audio((0.3 * np.sin(2 * np.pi * 440 * t)).astype(np.float32)[:, None], RATE)
    return facesynth.Video3D.load(folder)
