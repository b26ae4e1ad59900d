"""Synthesis benchmark (§4.2, equations 7-9): frames per second at 512x512 of facesynth's Rust
kernel against a numpy + cv2.remap implementation of the same equations. Plain script:

    PYTHONPATH=python python benches/bench_synth.py [--quick] [--threads N]

Each frame blends two visemes with D, W, R, G, B and smooth, varying flows, as the paper's
method does (weights from a real timeline of equation 6). Prints ms a frame (wall clock with
``--threads``, and CPU time on one thread, which a loaded machine inflates less), frames per
second and ratios (theirs / ours: > 1 means facesynth is faster). Target: <= 1 ms a frame on
2 cores by synthesize()'s default rules (edge and occlusion 5 mm); the row marked "what
synthesize(half=True) runs" is the kernel call `facesynth synth` makes (W and texture written
as float16 and stored as they are; the float16 library is made once per library and is not
in that row: its time is printed below the table).

Then the whole path from a new WAV to its 3D video: the rig's voice says a sentence, and
:func:`facesynth.synthesize` aligns it (pocketsphinx, with the transcript), makes the frames
and writes the 3D video (EXR frames); its time against the audio's duration (the real-time
factor: < 1 is faster than real time).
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


def errors(maps, flows, weights, depth, rest16, flows16, ref) -> None:
    """What the half library and float16 outputs change, against the float32 kernel."""
    f = slice(0, 5)
    w = weights[f]
    for edge in (None, 5.0):
        full, _ = _core.synthesize_frames(maps, flows, w, edge=edge)
        d16, r16, _ = _core.synthesize_frames_half(depth, rest16, flows16, w, edge=edge)
        stored = full[..., 1:].astype(np.float16).astype(np.float32)  # what a float16 frame stores today
        r = r16.astype(np.float32)
        dd = np.abs(d16 - full[..., 0])
        dr = np.abs(r - full[..., 1:])
        ds = np.abs(r - stored)
        print(f"half path vs float32 path (edge {edge}): D max {np.nanmax(dd):.2e} mm, rms {np.sqrt(np.nanmean(dd ** 2)):.2e}; "
              f"W/T max {np.nanmax(dr):.2e}, rms {np.sqrt(np.nanmean(dr ** 2)):.2e} (8-bit step {1 / 255:.2e}); "
              f"vs the float16 frame stored today: max {np.nanmax(ds):.2e}, "
              f"{np.mean(ds > 0) * 100:.1f} % of values differ; float16 storage alone: max "
              f"{np.nanmax(np.abs(stored - full[..., 1:])):.2e}")  # fmt: skip
    d16, r16, _ = _core.synthesize_frames_half(depth, rest16, flows16, weights[:3])
    diff = max(float(np.max(np.abs(ref[..., 0] - d16))), float(np.max(np.abs(ref[..., 1:] - r16.astype(np.float32)))))
    print(f"max |half path - cv2| = {diff:.2e} (no edge rule)")


def best_of(fn, repeat: int, clock=time.perf_counter) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = clock()
        fn()
        best = min(best, clock() - t)
    return best


def single_thread_cpu(fn, repeat: int, threads: int) -> float:
    """CPU seconds of ``fn`` on one thread (facesynth's pool and OpenCV's set to 1)."""
    import cv2

    facesynth.set_num_threads(1)
    cv2.setNumThreads(1)
    try:
        return best_of(fn, repeat, time.process_time)
    finally:
        facesynth.set_num_threads(threads)
        cv2.setNumThreads(threads)


def whole_path(size: int, maps: np.ndarray, flows: np.ndarray) -> tuple[float, float, float, int]:
    """(seconds, CPU seconds, audio seconds, frames) of WAV -> aligned -> synthesised -> written 3D video."""
    import tempfile
    from pathlib import Path

    from facesynth.rig import speak

    e = facesynth.Ellipsoid([0, 0, 0], np.eye(3), [80, 110, 100])
    lib = facesynth.VisemeLibrary(maps[..., 0], maps[..., 1], maps[..., 2:5], flows, ellipsoid=e)
    text = "The birch canoe slid on the smooth planks."
    with tempfile.TemporaryDirectory() as tmp:
        wav = Path(tmp) / "new.wav"
        utt = speak(text)
        utt.write_wav(wav)
        t, c = time.perf_counter(), time.process_time()
        video = facesynth.synthesize(lib, wav, transcript=text, out=Path(tmp) / "video")
        seconds, cpu = time.perf_counter() - t, time.process_time() - c
        return seconds, cpu, float(utt.duration), len(video)


def main() -> None:
    import cv2

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="256x256, fewer frames")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-path", action="store_true", help="skip the WAV -> 3D video timing")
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

    def both(fn, repeat):
        """(wall seconds a frame with the threads, CPU seconds a frame on one thread)."""
        return best_of(fn, repeat) / n_frames, single_thread_cpu(fn, max(1, repeat - 2), args.threads) / n_frames

    def ours_fn(**kw):
        return lambda: _core.synthesize_frames(maps, flows, weights, out=out, out_flow=out_flow, **kw)

    ours = both(ours_fn(), repeat)
    rows.append(("paper, backward warp (into buffers)", *ours))
    edged = both(ours_fn(edge=5.0), repeat)
    rows.append(("paper, edge 5 mm", *edged))
    default = both(ours_fn(edge=5.0, occlusion=5.0), repeat)
    rows.append(("**paper, edge 5 mm + occlusion 5 mm (the default's rules, float32 kernel: what --float32 runs)**", *default))
    rows.append(("paper, backward warp (new arrays)", *both(lambda: _core.synthesize_frames(maps, flows, weights), repeat)))
    rows.append(("crossfade baseline (no warp)", *both(ours_fn(warp="none"), repeat)))
    dom_fn = lambda: _core.synthesize_frames(maps, flows, dom, out=out, out_flow=out_flow)  # noqa: E731
    rows.append(("dominance (<= 4 visemes), backward", *both(dom_fn, repeat)))
    few = weights[:5]
    fw = best_of(lambda: _core.synthesize_frames(maps, flows, few, warp="forward"), 2) / 5
    fw_cpu = single_thread_cpu(lambda: _core.synthesize_frames(maps, flows, few, warp="forward"), 1, args.threads) / 5
    rows.append(("paper, forward warp (splatting)", fw, fw_cpu))
    # The half library: D float32, W and texture float16, fields float16 (16 bytes a pixel of
    # a viseme against 28); frames written as D float32 and W, T float16 (12 bytes a pixel).
    t0 = time.process_time()
    depth, rest16, flows16 = _core.synthesis_half_library(maps, flows)
    pack_cpu = time.process_time() - t0
    assert np.array_equal(rest16, maps[..., 1:].astype(np.float16)) and np.array_equal(flows16, flows.astype(np.float16))
    out_d = np.empty((n_frames, size, size), np.float32)
    # A captured library's no-data bands (D NaN, W and texture still there): left and bottom.
    banded = depth.copy()
    banded[:, :, : size * 140 // 512] = np.nan
    banded[:, size * 400 // 512 :, :] = np.nan
    # And as a capture has them: texture NaN there too, W 0 (what `facesynth library` writes).
    no_data = np.isnan(banded)
    rest_captured = rest16.copy()
    rest_captured[..., 0][no_data] = 0
    rest_captured[..., 1:][no_data] = np.nan
    out_r16 = np.empty((n_frames, size, size, 4), np.float16)
    out_r32 = np.empty((n_frames, size, size, 4), np.float32)

    def half_fn(out_rest=out_r16, **kw):
        return lambda: _core.synthesize_frames_half(depth, rest16, flows16, weights, out_depth=out_d, out_rest=out_rest, **kw)

    half_rows = [
        ("half library, backward warp, f16 out", half_fn()),
        ("half library, edge 5 mm, f16 out + W rule", half_fn(edge=5.0, confidence=True)),
        ("**half library, edge + occlusion 5 mm, f16 out + W rule (the default's rules: what synthesize(half=True) runs)**",
         half_fn(edge=5.0, occlusion=5.0, confidence=True)),
        ("half library, edge 5 mm, f32 out", half_fn(out_r32, edge=5.0, confidence=True)),
        ("half library, edge + occlusion 5 mm, f32 out + W rule (the writer rounding W, T)",
         half_fn(out_r32, edge=5.0, occlusion=5.0, confidence=True)),
        ("half library, edge 5 mm, f16 out + F^t", half_fn(edge=5.0, confidence=True, out_flow=out_flow)),
        ("half library, crossfade (no warp), f16 out", half_fn(warp="none", confidence=True)),
        ("half library, default's rules, f16 out, no-data bands (D NaN in 43 % of pixels, W T finite)",
         lambda: _core.synthesize_frames_half(banded, rest16, flows16, weights, out_depth=out_d, out_rest=out_r16,
                                              edge=5.0, occlusion=5.0, confidence=True)),  # fmt: skip
        # The same kernel held to its AVX2 blocks (what a machine without AVX-512 runs).
        ("half library, default's rules, f16 out, AVX2 blocks only (simd='narrow')",
         half_fn(edge=5.0, occlusion=5.0, confidence=True, simd="narrow")),
        ("half library, default's rules, f16 out, no-data bands, AVX2 blocks only",
         lambda: _core.synthesize_frames_half(banded, rest16, flows16, weights, out_depth=out_d, out_rest=out_r16,
                                              edge=5.0, occlusion=5.0, confidence=True, simd="narrow")),  # fmt: skip
        ("half library, default's rules, f16 out, no data as captured (D and texture NaN, W 0, in 43 % of pixels)",
         lambda: _core.synthesize_frames_half(banded, rest_captured, flows16, weights, out_depth=out_d,
                                              out_rest=out_r16, edge=5.0, occlusion=5.0, confidence=True)),  # fmt: skip
        ("half library, default's rules, f16 out, no data as captured, AVX2 blocks only",
         lambda: _core.synthesize_frames_half(banded, rest_captured, flows16, weights, out_depth=out_d,
                                              out_rest=out_r16, edge=5.0, occlusion=5.0, confidence=True,
                                              simd="narrow")),  # fmt: skip
    ]
    for name, fn in half_rows:
        rows.append((name, *both(fn, repeat)))
    theirs = both(lambda: remap_frames(maps, flows, weights), 2)
    rows.append(("numpy + cv2.remap, same equations", *theirs))

    ref = remap_frames(maps, flows, weights[:3])
    mine, _ = _core.synthesize_frames(maps, flows, weights[:3])
    diff = float(np.max(np.abs(ref - mine)))

    print(f"synthesis at {size}x{size}, {n_frames} frames, 5 channels, {args.threads} threads "
          f"(facesynth pool {facesynth.get_num_threads()}, cv2 {cv2.getNumThreads()})\n")  # fmt: skip
    print(f"| kernel | ms/frame ({args.threads} threads) | frames/s | CPU ms/frame (1 thread) | "
          f"cv2.remap / this (CPU) | CPU 1 thread / wall {args.threads} threads |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for name, t, cpu in rows:
        print(f"| {name} | {t * 1e3:.3f} | {1 / t:.0f} | {cpu * 1e3:.3f} | {theirs[1] / cpu:.2f} | {cpu / t:.2f} |")
    print(f"\nmax |facesynth - cv2| = {diff:.2e} (no edge rule)")
    errors(maps, flows, weights, depth, rest16, flows16, ref)
    print(f"half library made once by _core.synthesis_half_library: {pack_cpu * 1e3:.1f} CPU ms ({len(maps)} visemes)")
    names = [r[0] for r in rows]
    runs = rows[names.index(half_rows[2][0])][1:]
    f32_out = rows[names.index(half_rows[4][0])][1:]
    targets = (("paper, backward", ours), ("default (edge + occlusion 5 mm), float32 kernel (--float32)", default),
               ("half library, default's rules, f16 out (what synthesize(half=True) and `facesynth synth` run)", runs),
               ("half library, default's rules, f32 out", f32_out))
    for name, (t, _) in targets:
        print(f"target <= 1 ms a frame on {args.threads} threads, {name}: {'met' if t <= 1e-3 else 'NOT met'} ({t * 1e3:.3f} ms)")
    if not args.no_path:
        seconds, cpu, audio, frames = whole_path(size, maps, flows)
        print(f"\nWAV -> 3D video ({frames} frames at {size}x{size}, alignment and EXR writing included): "
              f"{seconds:.2f} s wall ({cpu:.2f} CPU s, {args.threads} threads) for {audio:.2f} s of audio, "
              f"real-time factor {seconds / audio:.2f} ({'faster' if seconds < audio else 'slower'} than real time)")


if __name__ == "__main__":
    main()
