"""Frame I/O speed: facesynth's EXR/PNG reader and writer against OpenCV's, in one run.

A 3D-video frame is 512 x 512 with 5 float32 channels (D, W, R, G, B). OpenCV writes at
most 4 channels per EXR (and only names them B, G, R, A or Y), so a user who stores a frame
with OpenCV needs two files: BGR + A (texture and D) and a 1-channel Y file (W). The table
compares:

- the same 3-channel texture written/read as one file by each (like for like);
- the whole 5-channel frame: one facesynth file vs. OpenCV's two files, and the cost per
  megasample (million channel values), which does not depend on how channels are split.

Our writer is atomic (temporary file, fsync, rename); OpenCV's writes in place without
fsync. Rows "cv2 + fsync" add an fsync to OpenCV's time so that both make the data durable;
the plain cv2 rows are what a user gets by default. ZIP (16-line deflate) is OpenCV's
default EXR compression and ours.

Run: ``PYTHONPATH=python python benches/bench_io.py [--repeat 7] [--dir DIR]``. Build the
extension with ``--release`` for representative numbers (the dev profile keeps debug
assertions).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

import facesynth  # noqa: E402

H = W = 512


def timed(fn: Callable[[], object], repeat: int) -> float:
    """Median wall time in ms over ``repeat`` runs after one warm-up."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--dir", type=Path, default=None, help="where to write (default: a temp folder)")
    args = parser.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="bench-io-", dir=args.dir))
    r = args.repeat

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:H, 0:W] / H
    d = (90 + 10 * np.cos(3 * xx) * np.cos(2 * yy) + rng.normal(0, 0.2, (H, W))).astype(np.float32)
    d[rng.random((H, W)) < 0.05] = np.nan
    w = np.clip(rng.normal(0.8, 0.1, (H, W)), 0, 1).astype(np.float32)
    texture = np.clip(rng.normal(0.5, 0.1, (H, W, 3)), 0, 1).astype(np.float32)
    frame = {"D": d, "W": w, "R": texture[..., 0], "G": texture[..., 1], "B": texture[..., 2]}
    rgb = {k: frame[k] for k in "RGB"}
    bgr = np.ascontiguousarray(texture[..., ::-1])
    bgra = np.dstack([bgr, d])
    zip_ = [cv2.IMWRITE_EXR_TYPE, cv2.IMWRITE_EXR_TYPE_FLOAT, cv2.IMWRITE_EXR_COMPRESSION, cv2.IMWRITE_EXR_COMPRESSION_ZIP]
    piz = [cv2.IMWRITE_EXR_TYPE, cv2.IMWRITE_EXR_TYPE_FLOAT, cv2.IMWRITE_EXR_COMPRESSION, cv2.IMWRITE_EXR_COMPRESSION_PIZ]
    none = [cv2.IMWRITE_EXR_TYPE, cv2.IMWRITE_EXR_TYPE_FLOAT, cv2.IMWRITE_EXR_COMPRESSION, cv2.IMWRITE_EXR_COMPRESSION_NO]

    p = {name: folder / name for name in ["fs3.exr", "cv3.exr", "fs5.exr", "cv4.exr", "cv1.exr", "fs.png", "cv.png"]}

    def cv_frame(params: list[int], sync: bool) -> None:
        cv2.imwrite(str(p["cv4.exr"]), bgra, params)
        cv2.imwrite(str(p["cv1.exr"]), w, params)
        if sync:
            fsync(p["cv4.exr"])
            fsync(p["cv1.exr"])

    def cv_write3(params: list[int], sync: bool) -> None:
        cv2.imwrite(str(p["cv3.exr"]), bgr, params)
        if sync:
            fsync(p["cv3.exr"])

    rows: list[tuple[str, float, float, int]] = []  # (task, facesynth ms, opencv ms, megasamples*1e6)
    samples3, samples5 = 3 * H * W, 5 * H * W

    for label, comp, params in [("zip", "zip", zip_), ("piz", "piz", piz), ("none", "none", none)]:
        fs = timed(lambda: facesynth.write_exr(p["fs3.exr"], rgb, compression=comp), r)
        rows.append((f"write 3-ch texture, {label}: cv2", fs, timed(lambda: cv_write3(params, False), r), samples3))
        rows.append((f"write 3-ch texture, {label}: cv2 + fsync", fs, timed(lambda: cv_write3(params, True), r), samples3))
        fs = timed(lambda: facesynth.read_exr(p["fs3.exr"]), r)
        rows.append((f"read 3-ch texture, {label}", fs, timed(lambda: cv2.imread(str(p["cv3.exr"]), cv2.IMREAD_UNCHANGED), r), samples3))

    for label, comp, params in [("zip", "zip", zip_), ("piz", "piz", piz)]:
        fs = timed(lambda: facesynth.write_exr(p["fs5.exr"], frame, compression=comp), r)
        rows.append((f"write 5-ch frame, {label}: cv2 4+1 files", fs, timed(lambda: cv_frame(params, False), r), samples5))
        rows.append((f"write 5-ch frame, {label}: cv2 + fsync", fs, timed(lambda: cv_frame(params, True), r), samples5))

        def cv_read5() -> None:
            cv2.imread(str(p["cv4.exr"]), cv2.IMREAD_UNCHANGED)
            cv2.imread(str(p["cv1.exr"]), cv2.IMREAD_UNCHANGED)

        fs = timed(lambda: facesynth.read_exr(p["fs5.exr"]), r)
        rows.append((f"read 5-ch frame, {label}: cv2 4+1 files", fs, timed(cv_read5, r), samples5))

    png = np.clip(texture * 255, 0, 255).astype(np.uint8)
    png_bgr = np.ascontiguousarray(png[..., ::-1])
    fs = timed(lambda: facesynth.write_png(p["fs.png"], png), r)
    rows.append(("write PNG 512x512x3 uint8", fs, timed(lambda: cv2.imwrite(str(p["cv.png"]), png_bgr), r), samples3))
    fs = timed(lambda: facesynth.read_png(p["fs.png"]), r)
    rows.append(("read PNG 512x512x3 uint8", fs, timed(lambda: cv2.imread(str(p["cv.png"]), cv2.IMREAD_UNCHANGED), r), samples3))

    print(f"facesynth {facesynth.__version__}, {facesynth.get_num_threads()} threads, OpenCV {cv2.__version__}, "
          f"{H}x{W} float32, median of {r} runs, files in {folder}")
    print(f"{'task':44s} {'facesynth ms':>12s} {'OpenCV ms':>10s} {'ratio':>7s} {'fs ms/Msample':>14s} {'cv ms/Msample':>14s}")
    for task, fs, cv, n in rows:
        ratio = cv / fs
        print(f"{task:44s} {fs:12.2f} {cv:10.2f} {ratio:6.2f}x {fs / n * 1e6:14.2f} {cv / n * 1e6:14.2f}")
    print("ratio = OpenCV time / facesynth time (> 1: facesynth is faster)")
    sizes = {k: v.stat().st_size for k, v in p.items() if v.exists()}
    print("file sizes (last written, bytes):", ", ".join(f"{k} {v}" for k, v in sizes.items()))
    for f in folder.iterdir():
        f.unlink()
    folder.rmdir()


if __name__ == "__main__":
    main()
