"""Synthesis benchmark (§4.2, equations 7-9): frames per second at 512x512 of facesynth's Rust
kernel against a numpy + cv2.remap implementation of the same equations. Plain script:

    PYTHONPATH=python python benches/bench_synth.py [--quick] [--threads N]

Each frame blends two visemes with D, W, R, G, B and smooth, varying flows, as the paper's
method does (weights from a real timeline of equation 6). Prints ms a frame, frames per
second and ratios (theirs / ours: > 1 means facesynth is faster). Target: <= 1 ms a frame on
2 cores.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import facesynth
from facesynth import _core
from facesynth.synthesis import frame_weights, viseme_timeline


def library(size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """17 visemes: smooth maps (D, W, R, G, B) and smooth flows of a few pixels."""
    import cv2

    maps = np.empty((17, size, size, 5), np.float32)
    flows = np.empty((17, size, size, 2), np.float32)
    for i in range(17):
        noise = rng.standard_normal((size, size, 5)).astype(np.float32)
        maps[i] = cv2.GaussianBlur(noise, (0, 0), 4) * 10 + np.array([100, 1, 0.5, 0.5, 0.5], np.float32)
        f = cv2.GaussianBlur(rng.standard_normal((size, size, 2)).astype(np.float32), (0, 0), 30)
        flows[i] = 0 if i == 0 else f / np.abs(f).max() * 4
    return maps, flows


def remap_frames(maps: np.ndarray, flows: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The same equations with numpy and cv2.remap (INTER_LINEAR, replicated border)."""
    import cv2

    n, h, w, c = maps.shape
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
    out = np.empty((len(weights), h, w, c), np.float32)
    for f, row in enumerate(weights):
        act = np.flatnonzero(row)
        ft = sum(row[i] * flows[i] for i in act)
        acc = np.zeros((h, w, c), np.float32)
        for i in act:
            shift = flows[i] - ft
            mx, my = gx - shift[..., 0], gy - shift[..., 1]
            d = cv2.remap(maps[i, ..., :1], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            rest = cv2.remap(maps[i, ..., 1:], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            acc[..., 0] += row[i] * d
            acc[..., 1:] += row[i] * rest
        out[f] = acc
    return out


def best_of(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    import cv2

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="256x256, fewer frames")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    size = 256 if args.quick else 512
    facesynth.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    rng = np.random.default_rng(0)
    maps, flows = library(size, rng)
    seq = [(0, 0.12), (1, 0.08), (10, 0.16), (4, 0.08), (12, 0.12), (7, 0.1), (16, 0.14), (0, 0.2)]
    segs, t = [], 0.0
    for v, d in seq:
        segs.append({"viseme": v, "start": t, "end": t + d})
        t += d
    tl = viseme_timeline(segs, fps=25)
    n_frames = 25
    weights = np.ascontiguousarray(frame_weights(tl, "paper")[:n_frames])
    dom = np.ascontiguousarray(frame_weights(tl, "dominance")[:n_frames])
    out = np.empty((n_frames, size, size, 5), np.float32)
    out_flow = np.empty((n_frames, size, size, 2), np.float32)
    repeat = 5

    rows = []
    ours = best_of(lambda: _core.synthesize_frames(maps, flows, weights, out=out, out_flow=out_flow), repeat) / n_frames
    rows.append(("paper, backward warp (into buffers)", ours, None))
    alloc = best_of(lambda: _core.synthesize_frames(maps, flows, weights), repeat) / n_frames
    rows.append(("paper, backward warp (new arrays)", alloc, None))
    fade = best_of(lambda: _core.synthesize_frames(maps, flows, weights, warp="none", out=out, out_flow=out_flow), repeat)
    rows.append(("crossfade baseline (no warp)", fade / n_frames, None))
    domt = best_of(lambda: _core.synthesize_frames(maps, flows, dom, out=out, out_flow=out_flow), repeat) / n_frames
    rows.append(("dominance (<= 4 visemes), backward", domt, None))
    fw = best_of(lambda: _core.synthesize_frames(maps, flows, weights[:5], warp="forward"), 2) / 5
    rows.append(("paper, forward warp (splatting)", fw, None))
    theirs = best_of(lambda: remap_frames(maps, flows, weights), 2) / n_frames
    rows.append(("numpy + cv2.remap, same equations", theirs, theirs / ours))

    ref = remap_frames(maps, flows, weights[:3])
    mine, _ = _core.synthesize_frames(maps, flows, weights[:3])
    diff = float(np.max(np.abs(ref - mine)))

    print(f"synthesis at {size}x{size}, {n_frames} frames, 5 channels, {args.threads} threads "
          f"(facesynth pool {facesynth.get_num_threads()}, cv2 {cv2.getNumThreads()})")  # fmt: skip
    print(f"{'kernel':<40} {'ms/frame':>9} {'frames/s':>9} {'ratio':>7}")
    for name, t, ratio in rows:
        r = f"{ratio:7.2f}" if ratio is not None else f"{'':>7}"
        print(f"{name:<40} {t * 1e3:9.3f} {1 / t:9.0f} {r}")
    print(f"ratio: cv2.remap time / facesynth time (paper, into buffers). max |facesynth - cv2| = {diff:.2e}")
    print(f"target <= 1 ms a frame: {'met' if ours <= 1e-3 else 'NOT met'} ({ours * 1e3:.3f} ms)")


if __name__ == "__main__":
    main()
