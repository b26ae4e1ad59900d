"""Frame I/O speed: facesynth's EXR/PNG reader and writer against OpenEXR's and OpenCV's.

A 3D-video frame is 512 x 512 with 5 float32 channels (D, W, R, G, B).

- OpenEXR (the reference C++ library through its Python bindings, ``pip install openexr``)
  writes any channels: the whole frame is compared like for like, one file each, with
  the same number of threads as facesynth.
- OpenCV writes at most 4 channels per EXR and names them only B, G, R, A or Y, so a user
  storing a frame with OpenCV needs two files: BGR + A (texture and D) and a 1-channel Y
  (W). The table compares the same 3-channel texture as one file each (like for like),
  the 5-channel frame as OpenCV's two files, and the cost per megasample (million channel
  values), which does not depend on how the channels are split. (OpenCV's PyPI 5.x wheels
  are built without OpenEXR, hence the pin below 5; with such a build the OpenCV EXR rows
  are left out.)

Our writer is atomic (temporary file, fsync, rename); the others write in place without
fsync. Rows marked "+ fsync" add an fsync to the other tool's time so that both make the
data durable; the plain rows are what a user gets by default. ZIP (16-line deflate) is
OpenCV's default EXR compression and ours; we deflate at level 1 by default (OpenEXR and
OpenCV at 4), so the "zip L4" rows run ours at level 4 too, like for like.

Run: ``PYTHONPATH=python python benches/bench_io.py [--repeat 7] [--dir DIR]``.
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
import OpenEXR  # noqa: E402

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
    threads = facesynth.get_num_threads()

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:H, 0:W] / H
    d = (90 + 10 * np.cos(3 * xx) * np.cos(2 * yy) + rng.normal(0, 0.2, (H, W))).astype(np.float32)
    d[rng.random((H, W)) < 0.05] = np.nan  # holes
    # noise of a real capture: 0.2 mm in D, sensor noise in the texture (both mostly
    # incompressible in their low bits, like real data)
    w = np.clip(rng.normal(0.8, 0.1, (H, W)), 0, 1).astype(np.float32)
    texture = np.clip(rng.normal(0.5, 0.1, (H, W, 3)), 0, 1).astype(np.float32)
    frame = {"D": d, "W": w, "R": texture[..., 0], "G": texture[..., 1], "B": texture[..., 2]}
    rgb = {k: frame[k] for k in "RGB"}
    bgr = np.ascontiguousarray(texture[..., ::-1])
    bgra = np.dstack([bgr, d])
    p = {n: folder / n for n in ["fs3.exr", "fs5.exr", "ox5.exr", "cv3.exr", "cv4.exr", "cv1.exr", "fs.png", "cv.png"]}
    n3, n5 = 3 * H * W, 5 * H * W
    rows: list[tuple[str, float, str, float, int]] = []  # task, ours, reference, theirs, samples

    ox_comp = {"zip": OpenEXR.ZIP_COMPRESSION, "piz": OpenEXR.PIZ_COMPRESSION, "none": OpenEXR.NO_COMPRESSION}
    for comp in ("zip", "piz", "none"):
        header = {"compression": ox_comp[comp], "type": OpenEXR.scanlineimage}

        def ox_write(sync: bool, header: dict = header) -> None:
            # a copy of the dict: OpenEXR replaces its values with Channel objects
            OpenEXR.File(header, dict(frame), num_threads=threads).write(str(p["ox5.exr"]))
            if sync:
                fsync(p["ox5.exr"])

        def ox_read() -> None:  # the same file as ours reads
            f = OpenEXR.File(str(p["fs5.exr"]), separate_channels=True, num_threads=threads)
            [c.pixels for c in f.channels().values()]

        ours = timed(lambda: facesynth.write_exr(p["fs5.exr"], frame, compression=comp), r)
        rows.append((f"write 5-ch frame, {comp}", ours, "OpenEXR", timed(lambda: ox_write(False), r), n5))
        if comp == "zip":
            l4 = timed(lambda: facesynth.write_exr(p["fs5.exr"], frame, compression=comp, zip_level=4), r)
            rows.append(("write 5-ch frame, zip L4", l4, "OpenEXR", timed(lambda: ox_write(False), r), n5))
        rows.append((f"write 5-ch frame, {comp}", ours, "OpenEXR + fsync", timed(lambda: ox_write(True), r), n5))
        ours = timed(lambda: facesynth.read_exr(p["fs5.exr"]), r)
        rows.append((f"read 5-ch frame, {comp}", ours, "OpenEXR", timed(ox_read, r), n5))

    cv_exr = cv2.haveImageWriter("x.exr")
    if cv_exr:
        cv_comp = {
            "zip": cv2.IMWRITE_EXR_COMPRESSION_ZIP,
            "piz": cv2.IMWRITE_EXR_COMPRESSION_PIZ,
            "none": cv2.IMWRITE_EXR_COMPRESSION_NO,
        }
        for comp in ("zip", "piz", "none"):
            params = [cv2.IMWRITE_EXR_TYPE, cv2.IMWRITE_EXR_TYPE_FLOAT, cv2.IMWRITE_EXR_COMPRESSION, cv_comp[comp]]

            def cv_write3(sync: bool, params: list[int] = params) -> None:
                cv2.imwrite(str(p["cv3.exr"]), bgr, params)
                if sync:
                    fsync(p["cv3.exr"])

            def cv_write5(sync: bool, params: list[int] = params) -> None:
                cv2.imwrite(str(p["cv4.exr"]), bgra, params)
                cv2.imwrite(str(p["cv1.exr"]), w, params)
                if sync:
                    fsync(p["cv4.exr"])
                    fsync(p["cv1.exr"])

            def cv_read5() -> None:
                cv2.imread(str(p["cv4.exr"]), cv2.IMREAD_UNCHANGED)
                cv2.imread(str(p["cv1.exr"]), cv2.IMREAD_UNCHANGED)

            ours = timed(lambda: facesynth.write_exr(p["fs3.exr"], rgb, compression=comp), r)
            rows.append((f"write 3-ch texture, {comp}", ours, "cv2", timed(lambda: cv_write3(False), r), n3))
            rows.append((f"write 3-ch texture, {comp}", ours, "cv2 + fsync", timed(lambda: cv_write3(True), r), n3))
            ours = timed(lambda: facesynth.read_exr(p["fs3.exr"]), r)
            their = timed(lambda: cv2.imread(str(p["fs3.exr"]), cv2.IMREAD_UNCHANGED), r)  # same file
            rows.append((f"read 3-ch texture, {comp}", ours, "cv2", their, n3))
            ours = timed(lambda: facesynth.write_exr(p["fs5.exr"], frame, compression=comp), r)
            rows.append((f"write 5-ch frame, {comp}", ours, "cv2 4+1 files", timed(lambda: cv_write5(False), r), n5))
            rows.append((f"write 5-ch frame, {comp}", ours, "cv2 4+1 + fsync", timed(lambda: cv_write5(True), r), n5))
            ours = timed(lambda: facesynth.read_exr(p["fs5.exr"]), r)
            rows.append((f"read 5-ch frame, {comp}", ours, "cv2 4+1 files", timed(cv_read5, r), n5))

    png = np.clip(texture * 255, 0, 255).astype(np.uint8)
    png_bgr = np.ascontiguousarray(png[..., ::-1])
    ours = timed(lambda: facesynth.write_png(p["fs.png"], png), r)
    rows.append(("write PNG 512x512x3 uint8", ours, "cv2", timed(lambda: cv2.imwrite(str(p["cv.png"]), png_bgr), r), n3))
    for name in ("fs.png", "cv.png"):  # each reads the same file: ours, then OpenCV's
        ours = timed(lambda: facesynth.read_png(p[name]), r)
        their = timed(lambda: cv2.imread(str(p[name]), cv2.IMREAD_UNCHANGED), r)
        rows.append((f"read PNG 512x512x3 ({name[:2]})", ours, "cv2", their, n3))

    print(
        f"facesynth {facesynth.__version__} ({threads} threads), OpenEXR {OpenEXR.OPENEXR_VERSION}, "
        f"OpenCV {cv2.__version__} (EXR {'yes' if cv_exr else 'not built in: OpenCV EXR rows left out'}); "
        f"{H}x{W} float32, median of {r} runs"
    )
    head = f"{'task':28s} {'facesynth ms':>12s}  {'other':18s} {'other ms':>9s} {'ratio':>7s} {'fs ms/Ms':>9s} {'other ms/Ms':>11s}"
    print(head)
    print("-" * len(head))
    for task, ours, ref, their, n in rows:
        print(f"{task:28s} {ours:12.2f}  {ref:18s} {their:9.2f} {their / ours:6.2f}x {ours / n * 1e6:9.2f} {their / n * 1e6:11.2f}")
    print("ratio = other / facesynth (> 1: facesynth is faster); ms/Ms = ms per million channel values")
    sizes = {k: v.stat().st_size for k, v in p.items() if v.exists()}
    print("file sizes of the last files written (bytes):", ", ".join(f"{k} {v}" for k, v in sizes.items()))
    for f in folder.iterdir():
        f.unlink()
    folder.rmdir()


if __name__ == "__main__":
    main()
