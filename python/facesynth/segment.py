"""Speech to phones, words and visemes (paper §4.1), with PocketSphinx 5.

:func:`align_speech` takes any recording (a WAV path, or an array and its rate), converts it
to 16 kHz mono (band-limited) and

- **with a transcript** runs forced alignment at word and phone level: the transcript's words
  are looked up in PocketSphinx's CMU dictionary (words it lacks get pronunciations from
  eSpeak NG when the ``rig`` extra is installed, or from ``pronunciations=``); a first pass
  aligns the words (with optional silences between them), a second the phones within them.
  Beams are wide and ``bestpath`` is off, as PocketSphinx 5 otherwise drops the final words
  or fails outright on long sentences.
- **without a transcript** recognises phones with PocketSphinx's phonetic language model.
  This is a fallback: it is markedly less accurate (on the rig's voices its viseme error
  rate is about 50-60%, against a few per cent of boundaries off by more than a frame with
  the transcript), and the result says so in ``Segments.method`` and ``Segments.info["note"]``.

PocketSphinx aligns digital silence, noise and a wrong transcript without complaint, so the
aligner checks first:

- there is a signal (not empty, not digital silence);
- there is speech: at least :data:`MIN_VOICED` seconds of voiced frames, found by a pitch
  detector (normalised autocorrelation peak above 0.5 at a lag of 2.5-16 ms, a true local
  maximum after a dip, in a pre-emphasised frame at most 35 dB below the loudest), which
  silence, white or low-pass noise and mains hum do not pass;
- the transcript fits: a misfit score combines the alignment's mean per-frame acoustic score
  relative to a free phone loop over the same audio (a goodness-of-pronunciation measure)
  and the share of phones squeezed to the 3-frame minimum of their HMM (words forced into
  audio that does not hold them are squeezed); above :data:`MAX_MISFIT` the transcript does
  not fit. A transcript of other words often fails earlier, when no alignment reaches its end.

A failed check raises :class:`AlignmentError` (a ``ValueError``), or with
``on_mismatch="warn"`` warns with :class:`AlignmentWarning` and returns the result.

**Stops start at their closure.** The recogniser often labels the silent closure before a
stop's burst as a short silence, or starts the stop early, in the vowel's transition. A
silence of at most :data:`MAX_CLOSURE` seconds between speech and a stop (p b t d k g) is
the stop's closure and is given to the stop; after a longer pause, where the closure cannot
be heard, the stop starts :data:`CLOSURE_AFTER_PAUSE` seconds before its burst (the
convention the rig's truth uses). Then the closure is found in the audio: within -60..+80 ms
of the recogniser's boundary, the first point where the energy stays
:data:`CLOSURE_DROP_DB` below the loudest point of the phone before.

Times: PocketSphinx frame k's 25.6 ms window starts at k x 10 ms, so a boundary before
frame k is reported at k x 10 ms + 7.8 ms (half the window less half a frame). The same audio
always gives the same result (seeded dither; the front end's noise estimate is reset).
On the rig's 4 test voices x 10 sentences, 95% of phone boundaries fall within 40 ms of the
truth (median 6.5 ms), clean and with white noise at 20 dB SNR.

Visemes come from the one table in :mod:`facesynth.visemes` (``hh`` takes the next phone's
viseme); consecutive phones with the same viseme form one viseme segment.
"""

from __future__ import annotations

import json
import math
import os
import re
import threading
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .visemes import DIPHTHONG_SPLIT, STOPS, VISEMES, resolve_hh

__all__ = [
    "AlignmentError",
    "AlignmentWarning",
    "Segments",
    "align_speech",
    "boundary_errors",
    "match_phones",
    "phones_to_visemes",
    "rhubarb_shape",
    "transcript_words",
]

#: Seconds of voiced speech needed to accept that a recording holds speech.
MIN_VOICED = 0.15
#: Misfit = -(alignment score - phone-loop score) per frame (PocketSphinx log units, base
#: 1.0001) + SQUEEZE_WEIGHT x (share of word phones at the 3-frame minimum). Measured on 6
#: rig voices x 10 sentences, clean and with white noise at 20 and 10 dB SNR: the right
#: transcript scores at most 35.2, the next sentence's transcript (where it aligns at all) at
#: least 38.7. Real recordings of natural speech score lower (better) than eSpeak's voices.
SQUEEZE_WEIGHT = 110.0
MAX_MISFIT = 37.0
#: The same for narrowband audio (no sound above 4.3 kHz, e.g. sampled at 8 kHz) (8 kHz telephone band: the model is wideband):
#: right transcripts at most 54.2, wrong ones at least 58 on 5 voices x 10 sentences; one
#: right transcript in ten does not align at all at 8 kHz.
MAX_MISFIT_NARROWBAND = 56.0
#: Longest silence before a stop that is taken as its closure, in seconds.
MAX_CLOSURE = 0.15
#: Closure given to a stop after a longer pause, in seconds.
CLOSURE_AFTER_PAUSE = 0.06

_RATE = 16000
_FRAME = 0.01  # PocketSphinx's frame period in seconds
#: A boundary before PocketSphinx frame k lies between the centres of frames k-1 and k: frame
#: k's 25.625 ms window starts at k * 10 ms, so its centre is 12.8 ms later, and the boundary
#: is on average half a frame before that: k * 10 ms + 7.8 ms.
_OFFSET = 0.025625 / 2 - _FRAME / 2
_FILLERS = {"sil", "<sil>", "<s>", "</s>", "+nsn+", "+spn+", "[noise]", "[speech]", "sp"}


class AlignmentError(ValueError):
    """The audio holds no alignable speech, or the transcript does not fit it."""


class AlignmentWarning(UserWarning):
    """A check failed but ``on_mismatch="warn"`` asked for a result anyway."""


# --- the result ---------------------------------------------------------------------------


@dataclass
class Segments:
    """Phones, words and visemes of a recording, in seconds.

    Attributes
    ----------
    phones : list of dict
        ``{"phone" (ARPAbet lower case, "sil"), "start", "end"}``, plus ``"word"`` (index
        into ``words``) for forced alignment. Contiguous from 0 to ``duration``.
    words : list of dict
        ``{"word", "start", "end"}`` (empty without a transcript).
    visemes : list of dict
        ``{"viseme" (0..16), "label" (Table 1's MPEG-4 label), "start", "end"}``.
    duration : float
        Length of the audio in seconds.
    method : str
        ``"forced alignment"`` or ``"phone recognition (less accurate)"``.
    transcript : str or None
    info : dict
        Scores of the checks and notes.

    Examples
    --------
    >>> seg = Segments(phones=[{"phone": "sil", "start": 0.0, "end": 0.5},
    ...                        {"phone": "m", "start": 0.5, "end": 0.6},
    ...                        {"phone": "aa", "start": 0.6, "end": 1.0}], duration=1.0)
    >>> [(v["viseme"], v["start"]) for v in seg.visemes]
    [(0, 0.0), (1, 0.5), (10, 0.6)]
    >>> [r["mid_frame"] for r in seg.frame_ranges(25)]
    [6, 14, 20]
    """

    phones: list[dict[str, Any]]
    words: list[dict[str, Any]] = field(default_factory=list)
    visemes: list[dict[str, Any]] = field(default_factory=list)
    duration: float = 0.0
    method: str = "forced alignment"
    transcript: str | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.duration and self.phones:
            self.duration = float(self.phones[-1]["end"])
        if not self.visemes and self.phones:
            self.visemes = phones_to_visemes(self.phones)

    # views ----------------------------------------------------------------------------
    def __repr__(self) -> str:
        return (
            f"Segments({len(self.phones)} phones, {len(self.words)} words, {len(self.visemes)} visemes, "
            f"{self.duration:.2f} s, {self.method})"
        )

    def phone_boundaries(self) -> NDArray[np.float64]:
        """Start times of every phone after the first, in seconds."""
        return np.array([p["start"] for p in self.phones[1:]], dtype=np.float64)

    def frame_ranges(self, fps: float = 25.0, *, times: ArrayLike | None = None) -> list[dict[str, Any]]:
        """The frames of a video that each viseme covers.

        Parameters
        ----------
        fps : float, optional
            Frame rate; frame k is at time k / fps (unless ``times`` is given).
        times : array_like, shape (T,), optional
            The time of each frame in seconds (e.g. from a 3D video's meta.json).

        Returns
        -------
        list of dict
            Per viseme: ``{"viseme", "label", "start", "end", "first_frame", "stop_frame",
            "mid_frame"}``: frames ``first_frame <= k < stop_frame`` lie in the viseme
            (possibly none for a viseme shorter than a frame); ``mid_frame`` is the frame
            nearest its middle, the paper's static viseme frame (§4.2).
        """
        if times is None:
            if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
                raise ValueError(f"fps: expected a positive frame rate, got {fps!r}")
            n = int(math.floor(self.duration * fps + 1e-9)) + 1
            t = np.arange(n, dtype=np.float64) / fps
        else:
            t = np.asarray(times, dtype=np.float64)
            if t.ndim != 1 or t.size == 0 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
                raise ValueError("times: expected an increasing 1-D array of frame times")
        out = []
        for v in self.visemes:
            first = int(np.searchsorted(t, v["start"] - 1e-9, side="left"))
            stop = int(np.searchsorted(t, v["end"] - 1e-9, side="left"))
            mid = 0.5 * (v["start"] + v["end"])
            k = int(np.clip(np.searchsorted(t, mid), 0, len(t) - 1))
            if k > 0 and abs(t[k - 1] - mid) <= abs(t[k] - mid):
                k -= 1
            out.append({"viseme": v["viseme"], "label": v["label"], "start": v["start"], "end": v["end"],
                        "first_frame": first, "stop_frame": stop, "mid_frame": k})  # fmt: skip
        return out

    # files ----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (the segments.json layout)."""
        return {
            "schema": "facesynth.segments/1",
            "duration": self.duration,
            "method": self.method,
            "transcript": self.transcript,
            "phones": self.phones,
            "words": self.words,
            "visemes": self.visemes,
            "info": self.info,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Segments:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(
                phones=[dict(p) for p in data["phones"]],
                words=[dict(w) for w in data.get("words", [])],
                visemes=[dict(v) for v in data.get("visemes", [])],
                duration=float(data.get("duration", 0.0)),
                method=str(data.get("method", "forced alignment")),
                transcript=data.get("transcript"),
                info=dict(data.get("info", {})),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"not a segments dict: {err}") from None

    def to_json(self, path: str | os.PathLike[str], *, extra: Mapping[str, Any] | None = None) -> None:
        """Writes segments.json (atomically); ``extra`` adds top-level keys."""
        data = self.to_dict()
        if extra:
            data.update(extra)
        _write_text(path, json.dumps(data, indent=1) + "\n")

    @classmethod
    def from_json(cls, path: str | os.PathLike[str]) -> Segments:
        """Reads a file written by :meth:`to_json`."""
        try:
            data = json.loads(Path(path).read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not JSON: {err}") from None
        try:
            return cls.from_dict(data)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None

    def rhubarb_cues(self) -> list[dict[str, Any]]:
        """Mouth cues in Rhubarb Lip Sync's shapes A-H and X (see :func:`rhubarb_shape`)."""
        names = [p["phone"] for p in self.phones]
        shapes = []
        for i, name in enumerate(names):
            if name == "hh":
                nxt = next((n for n in names[i + 1 :] if n != "hh"), "sil")
                name = nxt
            shapes.append(rhubarb_shape(name))
        cues: list[dict[str, Any]] = []
        for p, shape in zip(self.phones, shapes):
            if cues and cues[-1]["value"] == shape:
                cues[-1]["end"] = p["end"]
            else:
                cues.append({"start": p["start"], "end": p["end"], "value": shape})
        return cues

    def to_rhubarb_json(self, path: str | os.PathLike[str], *, sound_file: str = "") -> None:
        """Writes Rhubarb Lip Sync's JSON export (``metadata`` and ``mouthCues``)."""
        cues = [{"start": round(c["start"], 2), "end": round(c["end"], 2), "value": c["value"]} for c in self.rhubarb_cues()]
        data = {"metadata": {"soundFile": sound_file, "duration": round(self.duration, 2)}, "mouthCues": cues}
        _write_text(path, json.dumps(data, indent=2) + "\n")

    def to_rhubarb_tsv(self, path: str | os.PathLike[str]) -> None:
        """Writes Rhubarb's TSV export: one ``start<TAB>shape`` line per cue, then the end with X."""
        lines = [f"{c['start']:.2f}\t{c['value']}" for c in self.rhubarb_cues()]
        lines.append(f"{self.duration:.2f}\tX")
        _write_text(path, "\n".join(lines) + "\n")

    def to_textgrid(self, path: str | os.PathLike[str]) -> None:
        """Writes a Praat TextGrid (long text format) with tiers words, phones and visemes."""
        tiers = [
            ("words", [(w["start"], w["end"], w["word"]) for w in self.words]),
            ("phones", [(p["start"], p["end"], p["phone"]) for p in self.phones]),
            ("visemes", [(v["start"], v["end"], f"{v['viseme']} {v['label']}") for v in self.visemes]),
        ]
        xmax = self.duration
        out = ['File type = "ooTextFile"', 'Object class = "TextGrid"', "", "xmin = 0", f"xmax = {xmax!r}",
               "tiers? <exists>", f"size = {len(tiers)}", "item []:"]  # fmt: skip
        for i, (name, intervals) in enumerate(tiers, 1):
            filled = _fill_gaps(intervals, xmax)
            out += [f"    item [{i}]:", '        class = "IntervalTier"', f'        name = "{name}"',
                    "        xmin = 0", f"        xmax = {xmax!r}", f"        intervals: size = {len(filled)}"]  # fmt: skip
            for j, (a, b, text) in enumerate(filled, 1):
                text = text.replace('"', '""')
                out += [f"        intervals [{j}]:", f"            xmin = {a!r}", f"            xmax = {b!r}",
                        f'            text = "{text}"']  # fmt: skip
        _write_text(path, "\n".join(out) + "\n")


def _fill_gaps(intervals: list[tuple[float, float, str]], xmax: float) -> list[tuple[float, float, str]]:
    filled: list[tuple[float, float, str]] = []
    t = 0.0
    for a, b, text in sorted(intervals):
        a, b = max(a, t), min(b, xmax)
        if b <= a:
            continue
        if a > t + 1e-9:
            filled.append((t, a, ""))
        filled.append((a, b, text))
        t = b
    if t < xmax - 1e-9 or not filled:
        filled.append((t, xmax, ""))
    return filled


def _write_text(path: str | os.PathLike[str], text: str) -> None:
    from .audio import _atomic_write

    _atomic_write(Path(path), text.encode("utf-8"))


#: ARPAbet phone -> Rhubarb Lip Sync mouth shape. A: closed lips (p b m); B: slightly open,
#: teeth together (most consonants, "ee"); C: open (eh, ae, ih, ah-like); D: wide open (aa);
#: E: slightly rounded (ao, er, r); F: puckered (uw, ow, w); G: upper teeth on lower lip
#: (f v); H: tongue raised (long l); X: rest (silence).
_RHUBARB: dict[str, str] = {
    "sil": "X",
    "p": "A", "b": "A", "m": "A",
    "f": "G", "v": "G",
    "l": "H",
    "aa": "D", "ay": "D", "aw": "D",
    "ae": "C", "ah": "C", "ax": "C", "eh": "C", "ey": "C", "ih": "C",
    "ao": "E", "oh": "E", "oy": "E", "er": "E", "r": "E",
    "uw": "F", "uh": "F", "ow": "F", "w": "F",
}  # fmt: skip


def rhubarb_shape(phone: str) -> str:
    """The Rhubarb Lip Sync mouth shape (A-H, X) of an ARPAbet phone (other consonants: B).

    Examples
    --------
    >>> rhubarb_shape("m"), rhubarb_shape("aa"), rhubarb_shape("s"), rhubarb_shape("sil")
    ('A', 'D', 'B', 'X')
    """
    return _RHUBARB.get(phone.lower().rstrip("012"), "B")


def phones_to_visemes(phones: Sequence[Mapping[str, Any]], *, split_diphthongs: bool = False) -> list[dict[str, Any]]:
    """Viseme segments of a phone sequence: ``hh`` takes the next vowel's viseme, runs merge.

    With ``split_diphthongs`` the diphthongs of :data:`facesynth.visemes.DIPHTHONG_SPLIT`
    become two visemes of half the phone each.
    """
    names = [str(p["phone"]) for p in phones]
    visemes = resolve_hh(names)
    pieces: list[tuple[int, float, float]] = []
    for p, name, vis in zip(phones, names, visemes):
        a, b = float(p["start"]), float(p["end"])
        if split_diphthongs and name in DIPHTHONG_SPLIT:
            first, second = DIPHTHONG_SPLIT[name]
            m = 0.5 * (a + b)
            pieces += [(first, a, m), (second, m, b)]
        else:
            pieces.append((vis, a, b))
    out: list[dict[str, Any]] = []
    for vis, a, b in pieces:
        if out and out[-1]["viseme"] == vis:
            out[-1]["end"] = b
        else:
            out.append({"viseme": vis, "label": VISEMES[vis][0], "start": a, "end": b})
    return out


# --- signal checks ------------------------------------------------------------------------


def _signal_report(x: NDArray[np.float32]) -> dict[str, float]:
    """Level and voicing of 16 kHz mono audio (25 ms frames every 10 ms)."""
    win, hop = 400, 160
    if len(x) < win:
        x = np.pad(x, (0, win - len(x)))
    n = 1 + (len(x) - win) // hop
    idx = np.arange(win)[None, :] + hop * np.arange(n)[:, None]
    frames = x[idx].astype(np.float64)
    frames -= frames.mean(axis=1, keepdims=True)
    energy = np.sqrt(np.mean(frames**2, axis=1))
    loud = float(energy.max())
    report = {"peak": float(np.max(np.abs(x))), "rms_db": float(20 * np.log10(np.sqrt(np.mean(x.astype(np.float64) ** 2)) + 1e-12))}
    if loud <= 0:
        report["voiced"] = 0.0
        return report
    # Pre-emphasis whitens low-pass noise, whose autocorrelation would otherwise stay high.
    frames = np.diff(frames, axis=1, prepend=frames[:, :1]) * np.hanning(win)[None, :]
    spec = np.fft.rfft(frames, n=1024, axis=1)
    ac = np.fft.irfft(np.abs(spec) ** 2, axis=1)[:, :win]
    lo, hi = int(0.0025 * _RATE), int(0.016 * _RATE)  # pitch 62.5..400 Hz
    # Normalise by the autocorrelation of the window itself so a periodic frame scores ~1.
    wac = np.correlate(np.hanning(win), np.hanning(win), "full")[win - 1 :]
    norm = ac[:, : hi + 1] / (ac[:, :1] + 1e-20) / wac[: hi + 1][None, :] * wac[0]
    lag = lo + np.argmax(norm[:, lo:hi], axis=1)
    rows = np.arange(n)
    peak = norm[rows, lag]
    # A pitch peak is a true local maximum with a dip before it (not a slowly decaying
    # autocorrelation, nor a tone longer than the lag range).
    interior = (lag > lo) & (lag < hi - 1)
    dip = np.minimum.accumulate(norm[:, 1:], axis=1)[rows, lag - 2] < 0.5 * peak
    peak = np.where(interior & dip, peak, 0.0)
    active = energy > loud * 10 ** (-35 / 20)
    voiced = (peak > 0.5) & active
    report["voiced"] = float(voiced.sum() * hop / _RATE)
    return report


def _narrowband(x: NDArray[np.float32]) -> bool:
    """Whether the audio has (next to) nothing above 4.3 kHz: telephone-band or 8 kHz audio."""
    spec = np.abs(np.fft.rfft(x.astype(np.float64))) ** 2
    freq = np.fft.rfftfreq(len(x), 1 / _RATE)
    low = spec[(freq > 100) & (freq < 4000)].sum()
    high = spec[(freq > 4300) & (freq < 7500)].sum()
    return bool(high < 1e-4 * low)


def _check_signal(x: NDArray[np.float32], on_mismatch: str) -> dict[str, float]:
    if x.size < _RATE // 10:
        raise AlignmentError(f"audio: too short to align ({x.size / _RATE:.3f} s)")
    if not np.any(x):
        raise AlignmentError("audio: digital silence (every sample is zero)")
    report = _signal_report(x)
    if report["peak"] < 10 ** (-80 / 20):
        raise AlignmentError(f"audio: silence (peak {20 * np.log10(report['peak']):.0f} dBFS)")
    if report["voiced"] < MIN_VOICED:
        _mismatch(
            f"audio: no speech found (voice activity: {report['voiced']:.2f} s voiced, "
            f"{MIN_VOICED} s needed); is it silence or noise?",
            on_mismatch,
        )
    return report


def _mismatch(message: str, on_mismatch: str) -> None:
    if on_mismatch == "warn":
        warnings.warn(message, AlignmentWarning, stacklevel=3)
    else:
        raise AlignmentError(message)


# --- PocketSphinx -------------------------------------------------------------------------


class _Decoders:
    """PocketSphinx decoders, built once per process (loading the model takes a second)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self._align: Any = None
        self._loop: Any = None
        self._fit_loop: Any = None

    @staticmethod
    def _common() -> dict[str, Any]:
        import pocketsphinx

        model = pocketsphinx.get_model_path()
        return {"hmm": os.path.join(model, "en-us", "en-us"), "samprate": _RATE, "loglevel": "FATAL"}

    def align(self) -> Any:
        if self._align is None:
            import pocketsphinx

            model = pocketsphinx.get_model_path()
            self._align = pocketsphinx.Decoder(
                dict=os.path.join(model, "en-us", "cmudict-en-us.dict"),
                bestpath=False, beam=1e-100, wbeam=1e-80, pbeam=1e-100, lpbeam=1e-80, lponlybeam=1e-80,
                **self._common(),
            )  # fmt: skip
        return self._align

    def loop(self, *, cheap: bool = False) -> Any:
        import pocketsphinx

        lm = os.path.join(pocketsphinx.get_model_path(), "en-us", "en-us-phone.lm.bin")
        if cheap:
            if self._fit_loop is None:
                self._fit_loop = pocketsphinx.Decoder(allphone=lm, lw=2.0, beam=1e-10, pbeam=1e-10, ds=2, **self._common())
            return self._fit_loop
        if self._loop is None:
            # lw=4 (PocketSphinx suggests 2) chosen on rig voices and sentences that the tests
            # do not use: viseme error rate 0.59 against 0.62 at lw=2 and 0.65 at lw=1.
            self._loop = pocketsphinx.Decoder(allphone=lm, lw=4.0, beam=1e-20, pbeam=1e-20, **self._common())
        return self._loop


_decoders = _Decoders()
_LOG_BASE = math.log(1.0001)


def _pcm16(x: NDArray[np.float32]) -> bytes:
    # One LSB of seeded Gaussian dither keeps digital silence (closures, pauses) from giving
    # -inf log energies; seeded here rather than in PocketSphinx, whose generator runs on from
    # call to call, so that the same audio always gives the same alignment.
    noise = np.random.default_rng(0x5EED).standard_normal(len(x))
    return np.clip(np.round(x.astype(np.float64) * 32767.0 + noise), -32768, 32767).astype("<i2").tobytes()


_WORD_RE = re.compile(r"[a-z0-9]+(?:['’][a-z0-9]+)*'?")


def transcript_words(transcript: str) -> list[str]:
    """The words of a transcript as the dictionary spells them (lower case, punctuation gone).

    Examples
    --------
    >>> transcript_words("Sir, do NOT park that car -- it's mine!")
    ['sir', 'do', 'not', 'park', 'that', 'car', "it's", 'mine']
    """
    return [w.replace("’", "'") for w in _WORD_RE.findall(transcript.lower())]


def _ensure_pronunciations(decoder: Any, words: list[str], pronunciations: Mapping[str, str | Sequence[str]] | None) -> dict[str, str]:
    added: dict[str, str] = {}
    given = {k.lower(): v for k, v in (pronunciations or {}).items()}
    for word, phones in given.items():
        text = phones if isinstance(phones, str) else " ".join(phones)
        text = text.upper()
        bad = [p for p in text.split() if p.lower().rstrip("012") not in _CMU_PHONES]
        if bad or not text.split():
            raise ValueError(f"pronunciations: {word!r} has phones outside the CMU set: {bad or text!r}")
        decoder.add_word(word, re.sub(r"[012]", "", text), True)
        added[word] = text
    missing = [w for w in dict.fromkeys(words) if w not in given and decoder.lookup_word(w) is None]
    if not missing:
        return added
    try:
        from .rig.speech import espeak_pronunciations

        found = espeak_pronunciations(missing)
    except ImportError:
        raise ValueError(
            f"transcript: {', '.join(repr(w) for w in missing)} not in the dictionary; install eSpeak NG "
            "(pip install 'facesynth[rig]') to derive pronunciations, or pass "
            "pronunciations={word: 'ARPAbet phones'}"
        ) from None
    for word in missing:
        phones = [p for p in found.get(word, []) if p in _CMU_PHONES]
        if not phones:
            raise ValueError(f"transcript: no pronunciation for {word!r}; pass pronunciations={{word: 'phones'}}")
        decoder.add_word(word, " ".join(phones).upper(), True)
        added[word] = " ".join(phones).upper()
    return added


_CMU_PHONES = frozenset(
    "aa ae ah ao aw ay b ch d dh eh er ey f g hh ih iy jh k l m n ng ow oy p r s sh t th uh uw v w y z zh".split()
)


def _time(frame: int) -> float:
    return frame * _FRAME + _OFFSET if frame > 0 else 0.0


def _run(decoder: Any, pcm: bytes) -> None:
    # The front end's noise estimate (remove_noise) runs on from one utterance to the next:
    # reset it, so that the same audio always gives the same result.
    decoder.reinit_feat()
    decoder.start_utt()
    decoder.process_raw(pcm, full_utt=True)
    decoder.end_utt()


def _forced(pcm: bytes, words: list[str]) -> tuple[list[dict[str, Any]], list[dict[str, Any]], dict[str, float]]:
    d = _decoders.align()
    d.set_align_text(" ".join(words))
    _run(d, pcm)
    try:
        d.set_alignment()
    except RuntimeError:
        raise AlignmentError(
            f"the transcript does not fit the audio: no alignment reaches the end of its {len(words)} words"
        ) from None
    _run(d, pcm)
    # Do not call d.hyp() here: after the phone pass it crashes PocketSphinx 5.
    phones: list[dict[str, Any]] = []
    out_words: list[dict[str, Any]] = []
    score = frames = squeezed = counted = 0
    for entry in d.get_alignment():
        name = re.sub(r"\(\d+\)$", "", entry.name).lower()
        score += entry.score
        frames += entry.duration
        is_word = name not in _FILLERS
        if is_word:
            out_words.append({"word": name, "start": _time(entry.start), "end": _time(entry.start + entry.duration)})
        for ph in entry:
            label = ph.name.lower()
            label = "sil" if label in _FILLERS else label
            if is_word:
                counted += 1
                squeezed += ph.duration <= 3
            phones.append({"phone": label, "start": _time(ph.start), "end": _time(ph.start + ph.duration),
                           **({"word": len(out_words) - 1} if is_word else {})})  # fmt: skip
    stats = {"align_score": score / max(frames, 1), "squeezed": squeezed / max(counted, 1), "frames": float(frames)}
    return phones, out_words, stats


def _loop_score(pcm: bytes) -> float:
    d = _decoders.loop(cheap=True)
    # With ds=2 the search reuses the previous frame's senone scores on skipped frames, and
    # that state runs on from the last utterance it decoded. Decoding the audio once first
    # makes the score depend on this audio alone (the same audio always scores the same).
    _run(d, pcm)
    _run(d, pcm)
    total = frames = 0.0
    for s in d.seg():
        total += math.log(max(s.ascore, 1e-300)) / _LOG_BASE
        frames += s.end_frame - s.start_frame + 1
    return total / max(frames, 1.0)


def _recognise(pcm: bytes) -> list[dict[str, Any]]:
    d = _decoders.loop()
    _run(d, pcm)
    phones = []
    for s in d.seg():
        label = s.word.lower()
        label = "sil" if label in _FILLERS else label
        phones.append({"phone": label, "start": _time(s.start_frame), "end": _time(s.end_frame + 1)})
    return phones


# --- post-processing ----------------------------------------------------------------------


def _tidy(phones: list[dict[str, Any]], duration: float) -> list[dict[str, Any]]:
    """Contiguous phones from 0 to the end, silences merged, stops given their closures."""
    out: list[dict[str, Any]] = []
    for p in phones:
        if p["end"] <= p["start"]:
            continue
        if out and p["phone"] == "sil" and out[-1]["phone"] == "sil":
            out[-1]["end"] = p["end"]
            continue
        out.append(dict(p))
    if not out:
        return [{"phone": "sil", "start": 0.0, "end": duration}]
    # Stops after a silence: a short silence is the closure; after a pause, a fixed closure.
    merged: list[dict[str, Any]] = []
    for i, p in enumerate(out):
        prev = merged[-1] if merged else None
        if p["phone"] in STOPS and prev is not None and prev["phone"] == "sil":
            gap = prev["end"] - prev["start"]
            speech_before = len(merged) >= 2
            if gap <= MAX_CLOSURE + 1e-9 and speech_before:
                merged.pop()
                p["closure"] = True
                p["start"] = prev["start"]
            else:
                cut = max(prev["start"], p["start"] - CLOSURE_AFTER_PAUSE)
                prev["end"] = cut
                p["start"] = cut
                if prev["end"] <= prev["start"]:
                    merged.pop()
        merged.append(p)
    merged[0]["start"] = 0.0
    for a, b in zip(merged, merged[1:]):
        a["end"] = b["start"]
    if merged[-1]["end"] < duration - 1e-9:
        if merged[-1]["phone"] == "sil":
            merged[-1]["end"] = duration
        else:
            merged.append({"phone": "sil", "start": merged[-1]["end"], "end": duration})
    for p in merged:
        p["start"] = round(float(p["start"]), 4)
        p["end"] = round(float(p["end"]), 4)
    merged[-1]["end"] = duration
    return merged


#: Energy drop (dB below the preceding phone's loudest 10 ms) that marks a stop's closure.
CLOSURE_DROP_DB = 15.0


def _envelope_db(x: NDArray[np.float32], hop: int = 80, win: int = 160) -> NDArray[np.float64]:
    """Log energy in dB of 10 ms windows every 5 ms; entry k is centred at (k * hop + win / 2)."""
    if len(x) < win:
        x = np.pad(x, (0, win - len(x)))
    n = 1 + (len(x) - win) // hop
    c = np.concatenate([[0.0], np.cumsum(x.astype(np.float64) ** 2)])
    starts = np.arange(n) * hop
    energy = (c[starts + win] - c[starts]) / win
    return np.asarray(10 * np.log10(energy + 1e-12), dtype=np.float64)


def _refine_closures(phones: list[dict[str, Any]], x: NDArray[np.float32]) -> None:
    """Moves each stop's start to its closure: where the energy falls after the phone before.

    The recogniser's boundary is a first guess: within [-60, +80] ms of it, the closure is
    the first 5 ms step at which the energy is :data:`CLOSURE_DROP_DB` below the loudest
    point of the preceding phone so far (less in noise: at most 60% of the way down to the
    noise floor) and stays there for 15 ms. Stops after a pause keep their convention.
    """
    env = _envelope_db(x)
    hop, half = 80 / _RATE, 80 / _RATE
    floor = float(np.percentile(env, 10))

    def index(t: float) -> int:
        return int(np.clip(round((t - half) / hop), 0, len(env) - 1))

    for i in range(1, len(phones)):
        ph, prev = phones[i], phones[i - 1]
        if ph["phone"] not in STOPS or prev["phone"] == "sil":
            continue
        start = ph["start"]
        lo_t = max(prev["start"] + 0.02, start - 0.06)
        hi_t = min(ph["end"] - 0.01, start + 0.08)
        if hi_t <= lo_t:
            continue
        a, lo, hi = index(prev["start"]), index(lo_t), index(hi_t)
        running = float(env[a : lo + 1].max())
        for k in range(lo, hi + 1):
            running = max(running, float(env[k]))
            drop = min(CLOSURE_DROP_DB, 0.6 * (running - floor))
            if drop < 6:
                break
            if np.all(env[k : k + 3] < running - drop):
                t = round(k * hop + half, 4)
                ph["start"] = t
                prev["end"] = t
                break


def align_speech(
    audio: str | os.PathLike[str] | ArrayLike,
    transcript: str | None = None,
    *,
    rate: float | None = None,
    on_mismatch: str = "raise",
    pronunciations: Mapping[str, str | Sequence[str]] | None = None,
    split_diphthongs: bool = False,
) -> Segments:
    """Phones, words and visemes of a recording, by forced alignment or phone recognition.

    Parameters
    ----------
    audio : str, path-like or array_like
        A WAV file (any rate, channels, PCM 8-32 bit or float), or samples (N,) or (N, C).
    transcript : str, optional
        What is said. Without it, phones are recognised (less accurate; no words).
    rate : float, optional
        Sample rate of an array (required for arrays).
    on_mismatch : {"raise", "warn"}, optional
        What to do when there is no speech or the transcript does not fit the audio.
    pronunciations : mapping, optional
        word -> ARPAbet phones (``"F EY S"`` or a list) for words the dictionary lacks or
        that are said differently; otherwise eSpeak NG provides missing ones if installed.
        Words added to the dictionary stay there for the rest of the process.
    split_diphthongs : bool, optional
        Split ay, ey, oy, aw, ow into two visemes.

    Returns
    -------
    Segments
        Phones (ARPAbet), words and visemes with start and end times in seconds.

    Raises
    ------
    AlignmentError
        (a ``ValueError``) Empty audio, digital silence, no speech, or a transcript that does
        not fit (unless ``on_mismatch="warn"``).
    FormatError
        A file that is not a readable WAV (zero-byte, header only, truncated, garbage).
    ValueError
        Bad arguments; words without a pronunciation.

    Examples
    --------
    >>> from facesynth.rig import speak  # doctest: +SKIP
    >>> u = speak("The birch canoe slid on the smooth planks.")  # doctest: +SKIP
    >>> seg = align_speech(u.samples, u.text, rate=u.rate)  # doctest: +SKIP
    >>> [w["word"] for w in seg.words][:3]  # doctest: +SKIP
    ['the', 'birch', 'canoe']
    """
    from .audio import load_audio

    if on_mismatch not in ("raise", "warn"):
        raise ValueError(f"on_mismatch: expected 'raise' or 'warn', got {on_mismatch!r}")
    try:
        x = load_audio(audio, rate, target_rate=_RATE)
    except ValueError as err:
        if isinstance(audio, (str, os.PathLike)) or "empty" not in str(err):
            raise
        raise AlignmentError(str(err)) from None
    duration = len(x) / _RATE
    report = _check_signal(x, on_mismatch)
    pcm = _pcm16(x)
    info: dict[str, Any] = {"voiced_seconds": round(report["voiced"], 3), "level_dbfs": round(report["rms_db"], 1)}

    if transcript is None:
        with _decoders.lock:
            phones = _recognise(pcm)
        info["note"] = (
            "phone recognition without a transcript (PocketSphinx phonetic language model): "
            "much less accurate than forced alignment; give the transcript when it is known"
        )
        tidy = _tidy(phones, duration)
        _refine_closures(tidy, x)
        return Segments(
            phones=tidy,
            visemes=phones_to_visemes(tidy, split_diphthongs=split_diphthongs),
            duration=duration,
            method="phone recognition (less accurate)",
            transcript=None,
            info=info,
        )

    if not isinstance(transcript, str):
        raise TypeError(f"transcript: expected a string, got {type(transcript).__name__}")
    words = transcript_words(transcript)
    if not words:
        raise ValueError(f"transcript: no words in {transcript!r}")
    with _decoders.lock:
        decoder = _decoders.align()
        added = _ensure_pronunciations(decoder, words, pronunciations)
        phones, out_words, stats = _forced(pcm, words)
        reference = _loop_score(pcm)
    fit = stats["align_score"] - reference
    misfit = -fit + SQUEEZE_WEIGHT * stats["squeezed"]
    info.update({"fit_score": round(fit, 2), "squeezed_phones": round(stats["squeezed"], 3), "misfit": round(misfit, 2)})
    if added:
        info["added_pronunciations"] = added
    narrow = _narrowband(x)
    limit = MAX_MISFIT_NARROWBAND if narrow else MAX_MISFIT
    if narrow:
        info["note"] = "narrowband audio: the acoustic model is wideband (16 kHz), alignment is less reliable"
    if misfit > limit:
        _mismatch(
            f"the transcript does not fit the audio (misfit {misfit:.1f}, at most {limit} expected: "
            f"acoustic fit {fit:.1f} per frame against a free phone loop, {100 * stats['squeezed']:.0f}% of "
            "phones squeezed to their minimum length): is it the right transcript for this recording?",
            on_mismatch,
        )
    tidy = _tidy(phones, duration)
    _refine_closures(tidy, x)
    _attach_words(tidy, out_words)
    return Segments(
        phones=tidy,
        words=out_words,
        visemes=phones_to_visemes(tidy, split_diphthongs=split_diphthongs),
        duration=duration,
        method="forced alignment",
        transcript=transcript,
        info=info,
    )


def _attach_words(phones: list[dict[str, Any]], words: list[dict[str, Any]]) -> None:
    """Word start/end follow their phones after the closure correction."""
    for i, w in enumerate(words):
        members = [p for p in phones if p.get("word") == i]
        if members:
            w["start"], w["end"] = members[0]["start"], members[-1]["end"]
        w["start"], w["end"] = round(float(w["start"]), 4), round(float(w["end"]), 4)


# --- evaluation against a reference timeline ---------------------------------------------

#: Phones a recogniser and a reference may name differently for the same sound.
_SAME_SOUND = [{"ax", "ah"}, {"oh", "aa", "ao"}, {"er", "r"}, {"ih", "iy", "y"}, {"uh", "uw"}]


def _match_cost(a: str, b: str) -> float:
    if a == b:
        return 0.0
    if any(a in group and b in group for group in _SAME_SOUND):
        return 0.3
    va, vb = resolve_hh([a])[0], resolve_hh([b])[0]
    return 0.5 if va == vb and va > 0 else 1.0


def match_phones(predicted: Sequence[str], reference: Sequence[str]) -> list[tuple[int, int]]:
    """Pairs (i, j) of predicted and reference phones that correspond.

    The two sequences are aligned by edit distance (insertion and deletion cost 1;
    substitution 0 for the same phone, 0.3 for names of the same sound such as ``ah``/``ax``
    or ``aa``/``oh``, 0.5 for the same viseme, 1 otherwise); aligned pairs whose cost is
    below 1 are returned.

    Examples
    --------
    >>> match_phones(["sil", "dh", "ah", "sil", "k", "ae", "t"], ["sil", "dh", "ax", "k", "ae", "t"])
    [(0, 0), (1, 1), (2, 2), (4, 3), (5, 4), (6, 5)]
    """
    n, m = len(predicted), len(reference)
    cost = np.zeros((n + 1, m + 1))
    cost[:, 0] = np.arange(n + 1)
    cost[0, :] = np.arange(m + 1)
    sub = np.array([[_match_cost(a, b) for b in reference] for a in predicted]).reshape(n, m)
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            cost[i, j] = min(cost[i - 1, j] + 1, cost[i, j - 1] + 1, cost[i - 1, j - 1] + sub[i - 1, j - 1])
    pairs = []
    i, j = n, m
    while i > 0 and j > 0:
        if cost[i, j] == cost[i - 1, j - 1] + sub[i - 1, j - 1]:
            if sub[i - 1, j - 1] < 1:
                pairs.append((i - 1, j - 1))
            i, j = i - 1, j - 1
        elif cost[i, j] == cost[i - 1, j] + 1:
            i -= 1
        else:
            j -= 1
    return pairs[::-1]


def boundary_errors(
    predicted: Sequence[Mapping[str, Any]], reference: Sequence[Mapping[str, Any]], *, skip_pause_stops: bool = True
) -> NDArray[np.float64]:
    """Signed errors (predicted - reference, seconds) of the start of every matched phone.

    Phones are paired by :func:`match_phones`; the first phone of either sequence is left out
    (it starts at 0), and so, with ``skip_pause_stops``, is a stop that follows a silence in the
    reference, whose start (its closure, hidden in the pause) is a convention, not a sound.

    Examples
    --------
    >>> ref = [{"phone": "sil", "start": 0, "end": 0.2}, {"phone": "m", "start": 0.2, "end": 0.3},
    ...        {"phone": "aa", "start": 0.3, "end": 0.5}]
    >>> hyp = [{"phone": "sil", "start": 0, "end": 0.21}, {"phone": "m", "start": 0.21, "end": 0.33},
    ...        {"phone": "aa", "start": 0.33, "end": 0.5}]
    >>> np.round(boundary_errors(hyp, ref), 3)
    array([0.01, 0.03])
    """
    pairs = match_phones([p["phone"] for p in predicted], [p["phone"] for p in reference])
    errors = []
    for i, j in pairs:
        if i == 0 or j == 0:
            continue
        if skip_pause_stops and reference[j]["phone"] in STOPS and reference[j - 1]["phone"] == "sil":
            continue
        errors.append(float(predicted[i]["start"]) - float(reference[j]["start"]))
    return np.array(errors, dtype=np.float64)


def segment_video(
    video: Any,
    *,
    transcript: str | None = None,
    use_transcript: bool = True,
    audio: str | os.PathLike[str] | None = None,
    on_mismatch: str = "raise",
    split_diphthongs: bool = False,
) -> Segments:
    """Aligns a 3D video's own audio and marks the frame range of each viseme (§4.1).

    Writes ``segments.json`` into the video (phones, words, visemes with times, and the frame
    range of each viseme) with a provenance entry, atomically.

    Parameters
    ----------
    video : Video3D
        The 3D video; its ``meta.json`` names the audio and the transcript.
    transcript : str, optional, keyword-only
        What is said, overriding the video's own transcript.
    use_transcript : bool, keyword-only
        False to recognise phones without any transcript (less accurate).
    audio : path, optional, keyword-only
        A WAV file to use instead of the video's audio.
    on_mismatch : {"raise", "warn"}, keyword-only
        What to do when the transcript does not fit the audio.
    split_diphthongs : bool, keyword-only
        Two visemes for ay, ey, oy, aw, ow.

    Returns
    -------
    Segments

    Raises
    ------
    ValueError
        If the video has no audio, or the audio has no speech (:class:`AlignmentError`).
    FileNotFoundError
        If the audio file is missing.

    Examples
    --------
    >>> from facesynth import Video3D                      # doctest: +SKIP
    >>> segments = segment_video(Video3D.load("video"))    # doctest: +SKIP
    """
    if audio is not None:
        audio_path = Path(audio)
    else:
        name = video.meta.get("audio")
        if not name:
            raise ValueError(f"{video.path}: the 3D video has no audio (meta.json lists none); pass audio=")
        audio_path = video.path / name
    if not audio_path.is_file():
        raise FileNotFoundError(f"{audio_path}: no audio file")
    text = None if not use_transcript else (transcript or video.transcript)
    settings = {"transcript": text is not None, "split_diphthongs": split_diphthongs, "warn": on_mismatch == "warn"}
    seg = align_speech(audio_path, text, on_mismatch=on_mismatch, split_diphthongs=split_diphthongs)
    times = video.times
    data = seg.to_dict()
    data.update({"fps": video.fps, "frames": seg.frame_ranges(video.fps, times=times if len(times) else None), "audio": audio_path.name})
    with video.batch():
        video.set_segments(data)
        from .capture import file_digest

        video.add_provenance("segment", settings, inputs={audio_path.name: file_digest(audio_path)}, method=seg.method,
                             info=seg.info,
                             run={"audio": str(audio_path.resolve())})
    return seg
