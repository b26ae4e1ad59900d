"""The whole path from a new WAV to its 3D video (issue 8: "faster than real time" on 2 cores
at the default 512 x 512 maps): alignment (pocketsphinx, with the transcript), visemes and
W(t), synthesis (equations 6-9, the Rust kernel) and writing the EXR frames, meta.json and the
audio, by :func:`facesynth.synthesize`.

    PYTHONPATH=python python benches/bench_wav_to_video.py [--quick] [--threads 2] [--library DIR]

The library is the rig's person (seed 3) at the 17 viseme poses of the rig's articulation
model: true maps (real skin texture, so the EXR compression sees real data) and the rig's true
flow to neutral. It is built once and cached (``--cache``, default a folder in the system's
temporary directory); ``--library`` takes any saved library instead.

Printed: per stage the wall seconds (with ``--threads``), the whole path's process CPU
seconds, and audio seconds / wall seconds (> 1 is faster than real time), for the default
(writers in parallel with the synthesis, W and texture as float16, RLE), two of its options,
and the path as it was (one frame written after another on the main thread, every channel
float32, ZIP) in the same run; then the CPU milliseconds per frame of each stage on one
thread.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

import facesynth
from facesynth import _core
from facesynth.library import VisemeLibrary

TEXT = "The birch canoe slid on the smooth planks."
QUICK_TEXT = "Hello."


def rig_library(size: int, cache: Path) -> VisemeLibrary:
    """The rig person's 17 viseme poses: true maps and true flows to neutral (cached)."""
    folder = cache / f"library-{size}"
    if (folder / "library.json").is_file():
        return VisemeLibrary.load(folder)
    from facesynth.evaluate import _fill_nan
    from facesynth.rig.articulation import VISEME_POSES
    from facesynth.rig.person import FrameState, cached_person
    from facesynth.rig.simulate import reference_ellipsoid
    from facesynth.rig.truth import true_flow

    person = cached_person(3)
    e = reference_ellipsoid(person)
    shape = (size, size)
    neutral = FrameState()
    visemes = {}
    for i, pose in enumerate(VISEME_POSES):
        state = FrameState(pose)
        tm = person.truth(state, e, shape)
        flow = np.zeros(shape + (2,), np.float32) if i == 0 else _fill_nan(true_flow(person, state, neutral, e, shape))
        visemes[i] = (tm.displacement, tm.confidence, tm.texture, flow)
        print(f"  library: viseme {i} made", flush=True)
    lib = VisemeLibrary.from_visemes(visemes, ellipsoid=e)
    cache.mkdir(parents=True, exist_ok=True)
    lib.save(folder)
    return lib


def run_path(lib: VisemeLibrary, wav: Path, text: str, out: Path, **options: object) -> dict[str, float]:
    timings: dict[str, float] = {}
    cpu = time.process_time()
    video = facesynth.synthesize(lib, wav, transcript=text, out=out, overwrite=True, timings=timings, **options)
    timings["cpu"] = time.process_time() - cpu
    timings["frames"] = len(video)
    return timings


def old_path(lib: VisemeLibrary, wav: Path, text: str, out: Path) -> dict[str, float]:
    """The path as it was: the frames made in chunks, then written one after another on the
    calling thread, every channel float32."""
    from facesynth.audio import read_wav
    from facesynth.segment import align_speech
    from facesynth.synthesis import frame_weights, synthesize_maps, viseme_timeline

    t: dict[str, float] = {}
    start, cpu = time.perf_counter(), time.process_time()
    samples, sr = read_wav(wav)
    seg = align_speech(samples, text, rate=sr)
    tl = viseme_timeline(seg)
    weights = frame_weights(tl)
    t["align"] = time.perf_counter() - start
    video = facesynth.Video3D.create(out, ellipsoid=lib.ellipsoid, shape=lib.shape, overwrite=True)
    t["synthesis"] = t["write"] = 0.0
    with video.batch():
        for s in range(0, len(weights), 16):
            a = time.perf_counter()
            maps = synthesize_maps(lib, weights[s : s + 16])
            b = time.perf_counter()
            for n in range(len(maps["D"])):
                video.write_frame(s + n, maps["D"][n], maps["W"][n], maps["T"][n], time=float(tl.times[s + n]))
            t["synthesis"] += b - a
            t["write"] += time.perf_counter() - b
        a = time.perf_counter()
        video.set_audio(samples, int(sr))
        video.set_segments(seg.to_dict())
    t["write"] += time.perf_counter() - a
    t["total"] = time.perf_counter() - start
    t["cpu"] = time.process_time() - cpu
    t["frames"] = len(weights)
    return t


def one_thread_stages(lib: VisemeLibrary, wav: Path, text: str, tmp: Path) -> dict[str, float]:
    """CPU ms a frame of each stage on one thread (facesynth's pool set to 1)."""
    from facesynth.audio import read_wav
    from facesynth.segment import align_speech
    from facesynth.synthesis import _frames, frame_weights, viseme_timeline

    threads = facesynth.get_num_threads()
    facesynth.set_num_threads(1)
    try:
        c = time.process_time()
        samples, sr = read_wav(wav)
        seg = align_speech(samples, text, rate=sr)
        weights = frame_weights(viseme_timeline(seg))
        align = time.process_time() - c
        n = min(len(weights), 16)
        c = time.process_time()
        frames, _ = _frames(lib, weights[:n], warp="backward", max_gap=2, edge=5.0, occlusion=None, out=None)
        synth = time.process_time() - c
        out = {"align (whole utterance) / frame": align / len(weights), "synthesis": synth / n}
        half16 = ("W", "R", "G", "B")
        for label, half, comp in (("EXR write, float32, ZIP (before)", None, "zip"),
                                  ("EXR write, W R G B float16, ZIP", half16, "zip"),
                                  ("EXR write, W R G B float16, RLE (default)", half16, "rle")):  # fmt: skip
            c = time.process_time()
            for m in range(n):
                f = frames[m]
                ch = [("D", f[..., 0]), ("W", f[..., 1]), ("R", f[..., 2]), ("G", f[..., 3]), ("B", f[..., 4])]
                _core.write_exr(tmp / f"bench-{m}.exr", ch, compression=comp, half=half)
            out[label] = (time.process_time() - c) / n
        return out
    finally:
        facesynth.set_num_threads(threads)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help='256 x 256 maps and "Hello." (not the target setting)')
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--library", type=Path, help="a saved library (default: the rig's, built once and cached)")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "facesynth-bench-wav-to-video")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each path (the best is shown)")
    args = ap.parse_args()
    facesynth.set_num_threads(args.threads)
    size = 256 if args.quick else 512
    text = QUICK_TEXT if args.quick else TEXT
    lib = VisemeLibrary.load(args.library) if args.library else rig_library(size, args.cache)

    from facesynth.rig import speak

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        wav = tmp / "new.wav"
        utt = speak(text)
        utt.write_wav(wav)
        audio = float(utt.duration)
        run_path(lib, wav, text, tmp / "warm")  # warm-up: decoder models, page cache
        rows = []
        for label, fn in (
            ("facesynth.synthesize (parallel writers, float16 W/texture, RLE)", lambda: run_path(lib, wav, text, tmp / "new")),
            ("synthesize, parallel writers, float16, ZIP", lambda: run_path(lib, wav, text, tmp / "zip", compression="zip")),
            ("synthesize, parallel writers, float32, ZIP", lambda: run_path(lib, wav, text, tmp / "f32", half=False, compression="zip")),
            ("as before: serial writes, float32", lambda: old_path(lib, wav, text, tmp / "old")),
        ):
            rows.append((label, min((fn() for _ in range(args.repeat)), key=lambda t: t["total"])))
        stages = one_thread_stages(lib, wav, text, tmp)
        frame = facesynth.Video3D.load(tmp / "new").frame(0)
        assert frame.displacement.dtype == np.float32

    h, w = lib.shape
    frames = int(rows[0][1]["frames"])
    print(f"\nWAV -> 3D video: {audio:.2f} s of audio, {frames} frames at {h}x{w}, {args.threads} threads\n")
    print("| path | align s | synthesis s | writing s (waiting) | total wall s | CPU s | audio s / wall s | vs before |")
    print("|---|---|---|---|---|---|---|---|")
    before = rows[-1][1]["total"]
    for label, t in rows:
        print(f"| {label} | {t['align']:.2f} | {t['synthesis']:.2f} | {t['write']:.2f} | {t['total']:.2f} | "
              f"{t['cpu']:.2f} | {audio / t['total']:.2f} | {before / t['total']:.2f}x |")  # fmt: skip
    best = rows[0][1]["total"]
    print(f"\nfaster than real time: {'yes' if best < audio else 'NO'} ({audio / best:.2f} x real time)")
    print("\n| stage, 1 thread | CPU ms / frame |\n|---|---|")
    for k, v in stages.items():
        print(f"| {k} | {v * 1e3:.1f} |")


if __name__ == "__main__":
    main()
