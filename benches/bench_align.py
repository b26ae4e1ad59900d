"""Real-time factor of facesynth.align_speech, with and without a transcript.

RTF = seconds of compute per second of audio. Measured on the rig's voices (4 voices x 10
sentences, 48 kHz, so the time includes reading, resampling and the signal checks), side by side
with what a user would otherwise write: a PocketSphinx 5 forced alignment with its default
settings (which fails or drops words on longer sentences: its success rate is shown), and
PocketSphinx's phone recogniser alone.

Rows: one stream (wall and CPU time of one process) and two streams (two worker processes
on the 2 cores, total audio over wall time). Target: RTF <= 0.05 with a transcript.

    nice python benches/bench_align.py [--quick]
"""

from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

VOICES = ("en-gb-male", "en-gb-female", "en-us-male", "en-us-female")


def _corpus(n_sentences: int) -> list[tuple[np.ndarray, int, str]]:
    from facesynth.rig import SENTENCES, speak

    out = []
    for v in VOICES:
        for s in SENTENCES[:n_sentences]:
            u = speak(s, voice=v)
            out.append((u.samples, u.rate, u.text))
    return out


def _facesynth(item: tuple[np.ndarray, int, str], transcript: bool) -> bool:
    from facesynth import align_speech

    x, rate, text = item
    align_speech(x, text if transcript else None, rate=rate)
    return True


_plain: dict[str, object] = {}


def _pocketsphinx_defaults(item: tuple[np.ndarray, int, str], transcript: bool) -> bool:
    """The obvious PocketSphinx 5 code: default decoder, resample with scipy, align."""
    import pocketsphinx
    from scipy.signal import resample_poly

    x, rate, text = item
    pcm = (np.clip(resample_poly(x, 1, rate // 16000), -1, 1) * 32767).astype(np.int16).tobytes()
    model = pocketsphinx.get_model_path()
    key = "align" if transcript else "loop"
    if key not in _plain:
        extra = {} if transcript else {"allphone": os.path.join(model, "en-us", "en-us-phone.lm.bin"), "lm": None}
        _plain[key] = pocketsphinx.Decoder(loglevel="FATAL", **extra)
    d = _plain[key]
    if transcript:
        d.set_align_text(text.lower().replace(",", "").replace(".", ""))  # type: ignore[attr-defined]
    d.start_utt()  # type: ignore[attr-defined]
    d.process_raw(pcm, full_utt=True)  # type: ignore[attr-defined]
    d.end_utt()  # type: ignore[attr-defined]
    if not transcript:
        return d.hyp() is not None  # type: ignore[attr-defined]
    try:
        d.set_alignment()  # type: ignore[attr-defined]
    except RuntimeError:
        return False  # no alignment: the words were dropped
    d.start_utt()  # type: ignore[attr-defined]
    d.process_raw(pcm, full_utt=True)  # type: ignore[attr-defined]
    d.end_utt()  # type: ignore[attr-defined]
    words = [w.name for w in d.get_alignment() if not w.name.startswith("<")]  # type: ignore[attr-defined]
    return len(words) == len(text.split())


def _run_batch(args: tuple[str, bool, list[tuple[np.ndarray, int, str]]]) -> tuple[float, float, int]:
    name, transcript, items = args
    fn = _facesynth if name == "facesynth" else _pocketsphinx_defaults
    fn(items[0], transcript)  # load the models outside the timing
    wall, cpu = time.perf_counter(), time.process_time()
    ok = sum(bool(fn(item, transcript)) for item in items)
    return time.perf_counter() - wall, time.process_time() - cpu, ok


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 sentences per voice instead of 10")
    args = parser.parse_args()
    items = _corpus(3 if args.quick else 10)
    audio = sum(len(x) / r for x, r, _ in items)
    print(f"{len(items)} utterances, {audio:.1f} s of audio, {os.cpu_count()} cores\n")
    print(f"{'method':<44}{'1 stream wall':>14}{'1 stream CPU':>14}{'2 streams':>11}{'ok':>7}")
    rows = [
        ("facesynth.align_speech, transcript", "facesynth", True),
        ("pocketsphinx defaults, transcript", "pocketsphinx", True),
        ("facesynth.align_speech, no transcript", "facesynth", False),
        ("pocketsphinx phone loop, defaults", "pocketsphinx", False),
    ]
    results = {}
    for label, name, transcript in rows:
        wall, cpu, ok = _run_batch((name, transcript, items))
        halves = [items[0::2], items[1::2]]
        with ProcessPoolExecutor(2) as pool:
            list(pool.map(_run_batch, [(name, transcript, items[:1])] * 2))  # warm the workers
            start = time.perf_counter()
            list(pool.map(_run_batch, [(name, transcript, h) for h in halves]))
            two = time.perf_counter() - start
        results[label] = wall / audio
        print(f"{label:<44}{wall / audio:>14.4f}{cpu / audio:>14.4f}{two / audio:>11.4f}{ok:>4}/{len(items)}")
    ratio = results["facesynth.align_speech, transcript"] / results["pocketsphinx defaults, transcript"]
    print(f"\nwith a transcript, facesynth / plain pocketsphinx time: {ratio:.2f}x "
          "(facesynth also resamples, checks the signal and the fit, and refines closures)")  # fmt: skip


if __name__ == "__main__":
    main()
