"""Backward warp benchmark: facesynth.backward_warp against cv2.remap (INTER_LINEAR), one run.

    PYTHONPATH=python python benches/bench_warp.py [--quick] [--size N] [--threads N]

A 4-channel float32 image and a displacement map D with 5% NaN, warped by a random flow of
a few pixels (every pixel its own offset, the hard case for caches), at 512x512. Each row is
timed twice: CPU time on one thread (facesynth's pool and OpenCV's set to 1; a loaded
machine inflates it less) and wall time with ``--threads`` (default 2, the target's).
cv2.remap is given its maps ready-made (the fairest case for it); a second cv2 row builds
them from the flow per call, as a user holding a flow must. The tiny-image rows show the
fixed cost of a call (argument checks, allocation, the thread pool). Ratios are cv2's time
over facesynth's: > 1 means facesynth is faster. Target: backward_warp of the 4-channel
image no slower than cv2.remap on 2 threads.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

import facesynth as fs
from facesynth import _core


def best(fn: Callable[[], Any], repeat: int, clock: Callable[[], float] = time.perf_counter) -> float:
    fn()
    out = float("inf")
    for _ in range(repeat):
        t = clock()
        fn()
        out = min(out, clock() - t)
    return out


def timed(fn: Callable[[], Any], repeat: int, threads: int) -> tuple[float, float]:
    """(CPU s on one thread, wall s on ``threads``), best of ``repeat``."""
    fs.set_num_threads(1)
    cv2.setNumThreads(1)
    cpu = best(fn, repeat, time.process_time)
    fs.set_num_threads(threads)
    cv2.setNumThreads(threads)
    return cpu, best(fn, repeat)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    size, repeat = args.size, (10 if args.quick else 50)
    rng = np.random.default_rng(0)
    img = rng.random((size, size, 4), dtype=np.float32)
    flow = (rng.standard_normal((size, size, 2)) * 3).astype(np.float32)
    y, x = np.mgrid[0:size, 0:size].astype(np.float32)
    mx, my = x + flow[..., 0], y + flow[..., 1]
    d = (100 + rng.random((size, size))).astype(np.float32)
    d[rng.random((size, size)) < 0.05] = np.nan
    dz = np.nan_to_num(d, nan=0.0)
    tiny, tiny_flow = img[:8, :8].copy(), flow[:8, :8].copy()
    tmx, tmy = mx[:8, :8].copy(), my[:8, :8].copy()

    constant = dict(borderMode=cv2.BORDER_CONSTANT)
    rows = [
        ("cv2.remap 4-channel (maps given)", lambda: cv2.remap(img, mx, my, cv2.INTER_LINEAR, **constant), None),
        ("cv2.remap 4-channel (maps = grid + flow per call)",
         lambda: cv2.remap(img, x + flow[..., 0], y + flow[..., 1], cv2.INTER_LINEAR, **constant), None),
        ("facesynth.backward_warp 4-channel", lambda: fs.backward_warp(img, flow), 0),
        ("_core.backward_warp 4-channel (no Python wrapper)",
         lambda: _core.backward_warp(img, flow, border="constant", cval=0.0, min_weight=0.5), 0),
        ("facesynth.backward_warp 4-channel, replicated border",
         lambda: fs.backward_warp(img, flow, border="replicate"), 0),
        ("cv2.remap D (NaN zeroed, not NaN-aware)", lambda: cv2.remap(dz, mx, my, cv2.INTER_LINEAR, **constant), None),
        ("facesynth.backward_warp D with 5% NaN (NaN-aware)", lambda: fs.backward_warp(d, flow, cval=np.nan), 5),
        ("cv2.remap 8x8 4-channel (fixed cost)", lambda: cv2.remap(tiny, tmx, tmy, cv2.INTER_LINEAR, **constant), None),
        ("facesynth.backward_warp 8x8 4-channel (fixed cost)", lambda: fs.backward_warp(tiny, tiny_flow), 7),
    ]  # fmt: skip
    times = [(name, *timed(fn, repeat, args.threads), ref) for name, fn, ref in rows]
    print(f"backward warp at {size}x{size}, random flow (sd 3 px); CPU on 1 thread, wall on {args.threads} threads\n")
    print(f"| operation | CPU ms (1 thread) | cv2 / this | wall ms ({args.threads} threads) | cv2 / this |")
    print("|---|---|---|---|---|")
    for name, cpu, wall, ref in times:
        r = times[ref if ref is not None else 0]
        ratio = (f"{r[1] / cpu:.2f}", f"{r[2] / wall:.2f}") if ref is not None else ("", "")
        print(f"| {name} | {cpu * 1e3:.3f} | {ratio[0]} | {wall * 1e3:.3f} | {ratio[1]} |")
    want = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    q = (np.round(flow * 32) / 32).astype(np.float32)
    exact = cv2.remap(img, x + q[..., 0], y + q[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    print(f"\nmax |facesynth - cv2.remap|: {np.abs(fs.backward_warp(img, flow) - want).max():.2e} "
          f"(cv2 4.x rounds positions to 1/32 px); on a 1/32-px flow {np.abs(fs.backward_warp(img, q) - exact).max():.2e}")  # fmt: skip
    ours, theirs = times[2][2], times[0][2]
    print(f"target (4-channel no slower than cv2.remap on {args.threads} threads): "
          f"{'met' if ours <= theirs else 'NOT met'} ({ours * 1e3:.3f} ms against {theirs * 1e3:.3f} ms)")  # fmt: skip


if __name__ == "__main__":
    main()
