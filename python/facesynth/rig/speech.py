"""The virtual rig's voice: text to speech with its true phone timeline, from eSpeak NG.

eSpeak NG (GPL) comes from the optional ``espeakng-loader`` wheel (``pip install
'facesynth[rig]'``), which bundles the library and its data. It is loaded through ctypes the
first time the rig speaks, never on import.

The timeline comes from eSpeak's own synthesis events: the library is initialised in
synchronous mode with phoneme events, and every event carries the sample at which its phoneme
starts in the audio eSpeak returns. eSpeak's phoneme mnemonics map to ARPAbet through
:data:`ESPEAK_TO_ARPABET` and to visemes through the one table in :mod:`facesynth.visemes`.

**Stops start at their closure.** eSpeak marks a voiceless stop (p t k, often b d g too) at
its *burst*: the closure before it (silence, or weak breath noise in some voices) is counted
in the previous phone. The lips close, and the viseme starts, at the closure. So each stop's
``start`` is moved back from its burst over the run of sound at least :data:`CLOSURE_DROP_DB`
below the loudest point of the phone before (at most :data:`MAX_CLOSURE` seconds, never into
the first half of that phone); eSpeak's own event time is kept as ``"burst"``. After a pause the closure cannot be
heard; there the stop starts :data:`CLOSURE_AFTER_PAUSE` seconds before its burst.
"""

from __future__ import annotations

import ctypes
import json
import os
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..visemes import STOPS, resolve_hh

__all__ = [
    "DEFAULT_VOICE",
    "ESPEAK_TO_ARPABET",
    "PAPER_SENTENCE",
    "SENTENCES",
    "VOICES",
    "Utterance",
    "espeak_available",
    "espeak_pronunciations",
    "speak",
]

#: The sentence every person of the paper read (§4.1); it elicits all 17 visemes.
PAPER_SENTENCE = (
    "She put the red textbook on top of the cold bed and said with a loud voice, "
    "sir do not park that car in the gap and please give me a tip."
)

#: The paper's sentence and the first list of the Harvard sentences (IEEE 1969), phonetically
#: balanced: the rig's sentence set.
SENTENCES: tuple[str, ...] = (
    PAPER_SENTENCE,
    "The birch canoe slid on the smooth planks.",
    "Glue the sheet to the dark blue background.",
    "It's easy to tell the depth of a well.",
    "These days a chicken leg is a rare dish.",
    "Rice is often served in round bowls.",
    "The juice of lemons makes fine punch.",
    "The box was thrown beside the parked truck.",
    "The hogs were fed chopped corn and garbage.",
    "Four hours of steady work faced us.",
    "A large size in stockings is hard to sell.",
)

#: Voice name -> eSpeak NG voice and variant (``language+variant``). "en" is eSpeak's
#: British English; the variants change pitch, formants and voice quality.
VOICES: dict[str, str] = {
    "en-gb-male": "en+m3",
    "en-gb-female": "en+f2",
    "en-us-male": "en-us+m1",
    "en-us-female": "en-us+f3",
    "en-gb-rp-male": "en-gb-x-rp+m2",
    "en-gb-rp-female": "en-gb-x-rp+f4",
    "en-gb-scotland-male": "en-gb-scotland+m4",
    "en-us-nyc-female": "en-us-nyc+f5",
}
DEFAULT_VOICE = "en-gb-male"

#: eSpeak NG English phoneme mnemonic (stress marks removed) -> ARPAbet (lower case).
#: Mostly one to one; the unusual cases:
#:
#: - ``0`` (British "lot", "top") is ``oh``, the rounded vowel Table 1 gives viseme 16; the
#:   CMU set of the recogniser has no ``oh`` and says ``aa`` for it. American voices use
#:   ``0`` for unrounded [ɑ]: ``aa`` there (:data:`AMERICAN_OVERRIDES`).
#: - ``@``, ``@2``, ``@5``, ``a#`` (reduced vowels, "the", "a") are ``ax`` (Table 1: viseme 11);
#:   ``V`` (strut) is ``ah``.
#: - ``i`` (the "happy" vowel) is ``iy``; ``I#``, ``I2`` (reduced i) are ``ih``.
#: - r-coloured vowels are one event in eSpeak: ``A@`` (car) -> ``aa``, ``O@``/``o@``
#:   (four) -> ``ao``, ``e@`` (air) -> ``eh``, ``i@``/``I@`` (near) -> ``ih``, ``U@`` (tour)
#:   -> ``uh``, ``3:``/``3`` (sir, and en-us's final schwa-r) and Scottish ``IR``/``VR``
#:   -> ``er``; the ``r`` a recogniser may hear after them has no eSpeak event.
#: - ``@L`` (syllabic l, "usual") -> ``l``; ``n-`` (syllabic n) -> ``n``.
#: - ``t2``/``d2``/``t#``/``d#`` (flaps and variants) -> ``t``/``d``; ``?`` (glottal stop,
#:   for t) -> ``t``; ``r-`` (linking r) and ``r/`` -> ``r``; ``l/`` (dark l) -> ``l``.
#: - ``;`` is eSpeak's palatal glide between a front vowel and the next vowel ("me a"): ``y``.
#: - ``x`` (loch) -> ``k``, ``C`` (huge) -> ``hh``, ``W`` (wh) -> ``w``.
#: - pauses ``_``, ``_:``, ``_!``, ``_|`` -> ``sil``.
ESPEAK_TO_ARPABET: dict[str, str] = {
    # pauses
    "_": "sil", "_:": "sil", "_!": "sil", "_|": "sil", "_^_": "sil",
    # vowels
    "@": "ax", "@2": "ax", "@5": "ax", "a#": "ax", "@r": "er", "@L": "l",
    "3": "er", "3:": "er", "3:r": "er", "IR": "er", "VR": "er",
    "a": "ae", "aa": "ae", "a2": "ae",
    "A:": "aa", "A@": "aa", "A:r": "aa", "A@r": "aa", "A": "aa",
    "0": "oh", "02": "oh",
    "O": "ao", "O:": "ao", "O@": "ao", "o@": "ao", "O2": "ao", "O@r": "ao", "o@r": "ao", "o": "ao",
    "V": "ah",
    "aI": "ay", "aI@": "ay", "aI2": "ay", "aI3": "ay", "aU": "aw", "aU@": "aw",
    "e": "eh", "E": "eh", "E2": "eh", "E3": "eh", "e@": "eh", "e@r": "eh",
    "eI": "ey",
    "i": "iy", "i:": "iy", "i@": "ih", "i@3": "ih", "I@": "ih",
    "I": "ih", "I#": "ih", "I2": "ih",
    "oU": "ow", "oU#": "ow", "@U": "ow", "OI": "oy",
    "U": "uh", "U@": "uh", "u:": "uw", "u:@": "uw", "u": "uw",
    # consonants
    "p": "p", "b": "b", "t": "t", "d": "d", "k": "k", "g": "g",
    "t2": "t", "d2": "d", "t#": "t", "d#": "d", "?": "t",
    "f": "f", "v": "v", "T": "th", "D": "dh", "s": "s", "z": "z", "z#": "z",
    "S": "sh", "Z": "zh", "h": "hh", "C": "hh", "x": "k",
    "tS": "ch", "dZ": "jh",
    "m": "m", "n": "n", "n-": "n", "N": "ng",
    "l": "l", "l/": "l", "r": "r", "r-": "r", "r/": "r",
    "w": "w", "W": "w", "j": "y", ";": "y",
}  # fmt: skip

#: American voices: eSpeak's ``0`` there is the unrounded [ɑ] of "top", ARPAbet ``aa``.
AMERICAN_OVERRIDES: dict[str, str] = {"0": "aa", "02": "aa"}

#: Longest closure searched for before a stop's burst, in seconds.
MAX_CLOSURE = 0.15
#: Fall in level (dB below the loudest 5 ms of the phone before) that marks a closure.
CLOSURE_DROP_DB = 15.0
#: Closure given to a stop that follows a pause (where silence hides it), in seconds.
CLOSURE_AFTER_PAUSE = 0.06

_STRESS = "'\",%=!"


def espeak_to_arpabet(mnemonic: str, *, american: bool = False) -> str:
    """The ARPAbet phone of one eSpeak NG English phoneme mnemonic.

    Examples
    --------
    >>> espeak_to_arpabet("'oU"), espeak_to_arpabet("0"), espeak_to_arpabet("_:")
    ('ow', 'oh', 'sil')
    >>> espeak_to_arpabet("0", american=True)
    'aa'
    """
    key = mnemonic.lstrip(_STRESS)
    if american and key in AMERICAN_OVERRIDES:
        return AMERICAN_OVERRIDES[key]
    if key in ESPEAK_TO_ARPABET:
        return ESPEAK_TO_ARPABET[key]
    base = key.rstrip("#0123456789") if len(key) > 1 else key
    if base in ESPEAK_TO_ARPABET:
        return ESPEAK_TO_ARPABET[base]
    raise ValueError(f"eSpeak phoneme {mnemonic!r} is not in ESPEAK_TO_ARPABET")


@dataclass(frozen=True, eq=False)
class Utterance:
    """Speech from the rig: samples and the true timeline.

    Attributes
    ----------
    samples : ndarray, shape (N,), float32
        Mono audio in [-1, 1].
    rate : int
        Sample rate in Hz.
    phones : list of dict
        ``{"phone" (ARPAbet, lower case, "sil" for silence), "espeak" (eSpeak's mnemonic),
        "viseme" (0..16), "start", "end"}`` in seconds, contiguous from 0 to the end; stops
        also carry ``"burst"`` (eSpeak's event time) and start at their closure.
    words : list of dict
        ``{"word", "start", "end"}`` in seconds.
    text, voice : str
    """

    samples: NDArray[np.float32]
    rate: int
    phones: list[dict[str, Any]]
    words: list[dict[str, Any]]
    text: str = ""
    voice: str = DEFAULT_VOICE
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def duration(self) -> float:
        """Length in seconds."""
        return len(self.samples) / self.rate

    def timeline(self) -> dict[str, Any]:
        """The timeline as the rig's ``truth/phones.json`` holds it."""
        return {"phones": self.phones, "words": self.words, "text": self.text, "voice": self.voice}

    def write_wav(self, path: str | os.PathLike[str], *, bits: int = 16) -> None:
        """Writes the audio (atomically) as a WAV file."""
        from ..audio import write_wav

        write_wav(path, self.samples, self.rate, bits=bits)

    def write_phones(self, path: str | os.PathLike[str]) -> None:
        """Writes :meth:`timeline` as JSON (atomically)."""
        from ..audio import _atomic_write

        _atomic_write(Path(path), (json.dumps(self.timeline(), indent=1) + "\n").encode())


# --- the library, loaded on first use -------------------------------------------------------

_AUDIO_OUTPUT_SYNCHRONOUS = 2
_INITIALIZE_PHONEME_EVENTS = 0x0001
_INITIALIZE_DONT_EXIT = 0x8000
_EVENT_LIST_TERMINATED, _EVENT_WORD, _EVENT_END, _EVENT_PHONEME = 0, 1, 5, 7
_POS_CHARACTER = 1
_CHARS_UTF8 = 1
_PARAM_RATE = 1


class _EventId(ctypes.Union):
    _fields_ = [("number", ctypes.c_int), ("name", ctypes.c_char_p), ("string", ctypes.c_char * 8)]


class _Event(ctypes.Structure):
    _fields_ = [
        ("type", ctypes.c_int),
        ("unique_identifier", ctypes.c_uint),
        ("text_position", ctypes.c_int),
        ("length", ctypes.c_int),
        ("audio_position", ctypes.c_int),
        ("sample", ctypes.c_int),
        ("user_data", ctypes.c_void_p),
        ("id", _EventId),
    ]


_SynthCallback = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.POINTER(_Event))


class _ESpeak:
    """One fresh instance of eSpeak NG, for one utterance.

    The library keeps global state between utterances (and draws random numbers), so the
    same text would not give the same samples twice. Each utterance therefore gets a freshly
    loaded copy of the library (about 10 ms), seeded, and unloaded afterwards: same text and
    voice, same audio and timeline, in any order and in any process.
    """

    def __init__(self) -> None:
        data_path = _library_files()[1]
        lib = ctypes.CDLL(_private_library())
        lib.espeak_Initialize.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_char_p, ctypes.c_int]
        lib.espeak_Initialize.restype = ctypes.c_int
        lib.espeak_SetSynthCallback.argtypes = [_SynthCallback]
        lib.espeak_SetVoiceByName.argtypes = [ctypes.c_char_p]
        lib.espeak_SetVoiceByName.restype = ctypes.c_int
        lib.espeak_SetParameter.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int]
        lib.espeak_SetParameter.restype = ctypes.c_int
        lib.espeak_Synth.argtypes = [
            ctypes.c_char_p, ctypes.c_size_t, ctypes.c_uint, ctypes.c_int,
            ctypes.c_uint, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p,
        ]  # fmt: skip
        lib.espeak_Synth.restype = ctypes.c_int
        self._seed = getattr(lib, "espeak_ng_SetRandSeed", None)
        if self._seed is not None:
            self._seed.argtypes = [ctypes.c_long]
        options = _INITIALIZE_PHONEME_EVENTS | _INITIALIZE_DONT_EXIT
        rate = lib.espeak_Initialize(_AUDIO_OUTPUT_SYNCHRONOUS, 0, data_path.encode(), options)
        if rate <= 0:
            raise RuntimeError(f"eSpeak NG failed to initialise (returned {rate})")
        self.lib = lib
        self.rate = int(rate)
        self._chunks: list[NDArray[np.int16]] = []
        self._events: list[tuple[int, int, int, int, str]] = []
        self._callback = _SynthCallback(self._on_synth)  # kept alive as long as the library
        lib.espeak_SetSynthCallback(self._callback)

    def close(self) -> None:
        import _ctypes

        self.lib.espeak_Terminate()
        _ctypes.dlclose(self.lib._handle)

    def __enter__(self) -> _ESpeak:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _on_synth(self, wav: Any, count: int, events: Any) -> int:
        if count > 0:
            self._chunks.append(np.ctypeslib.as_array(wav, (count,)).copy())
        i = 0
        while events[i].type != _EVENT_LIST_TERMINATED:
            ev = events[i]
            name = ev.id.string.decode("utf-8", "replace") if ev.type == _EVENT_PHONEME else ""
            self._events.append((ev.type, ev.sample, ev.text_position, ev.length, name))
            i += 1
        return 0

    def synth(self, text: str, voice: str, rate_wpm: int) -> tuple[NDArray[np.int16], list[tuple[int, int, int, int, str]]]:
        if self.lib.espeak_SetVoiceByName(voice.encode()) != 0:
            raise RuntimeError(f"eSpeak NG has no voice {voice!r}")
        self.lib.espeak_SetParameter(_PARAM_RATE, int(rate_wpm), 0)
        if self._seed is not None:
            self._seed(1)
        self._chunks, self._events = [], []
        data = text.encode("utf-8")
        status = self.lib.espeak_Synth(data, len(data) + 1, 0, _POS_CHARACTER, 0, _CHARS_UTF8, None, None)
        if status != 0:
            raise RuntimeError(f"eSpeak NG could not speak {text!r} (error {status})")
        audio = np.concatenate(self._chunks) if self._chunks else np.zeros(0, np.int16)
        return audio, self._events


_lock = threading.Lock()
_private: dict[int, str] = {}


def _library_files() -> tuple[str, str]:
    try:
        import espeakng_loader
    except ImportError as missing:
        raise ImportError(
            "the virtual rig's speech needs eSpeak NG, an optional (GPL) dependency: "
            "pip install 'facesynth[rig]' (it brings the espeakng-loader wheel)"
        ) from missing
    return espeakng_loader.get_library_path(), espeakng_loader.get_data_path()


def _private_library() -> str:
    """A copy of the library that only this module loads, so unloading it really unloads it."""
    pid = os.getpid()
    if pid not in _private:
        import atexit
        import shutil
        import tempfile

        folder = tempfile.mkdtemp(prefix="facesynth-espeak-")
        path = os.path.join(folder, "libespeak-ng.so")
        shutil.copy2(_library_files()[0], path)

        def remove(folder: str = folder, owner: int = pid) -> None:
            if os.getpid() == owner:
                shutil.rmtree(folder, ignore_errors=True)

        atexit.register(remove)
        _private[pid] = path
    return _private[pid]


def espeak_available() -> bool:
    """Whether eSpeak NG (the ``rig`` extra) can be loaded."""
    try:
        with _lock, _ESpeak():
            pass
    except (ImportError, OSError, RuntimeError):
        return False
    return True


def _voice_spec(voice: str) -> str:
    if voice not in VOICES:
        raise ValueError(f"voice: {voice!r} is not a rig voice; choose one of {', '.join(VOICES)}")
    return VOICES[voice]


def _check_text(text: str) -> str:
    if not isinstance(text, str):
        raise TypeError(f"text: expected a string, got {type(text).__name__}")
    if not any(ch.isalnum() for ch in text):
        raise ValueError(f"text: nothing to say in {text!r}")
    return text


def speak(
    text: str = PAPER_SENTENCE,
    *,
    voice: str = DEFAULT_VOICE,
    rate_wpm: int = 160,
    sample_rate: int = 48000,
    silence: float = 0.25,
) -> Utterance:
    """Says ``text`` with eSpeak NG and returns the audio with its true phone timeline.

    Parameters
    ----------
    text : str, optional
        What to say (default: the paper's sentence, about 8 s).
    voice : str, optional
        One of :data:`VOICES` (British and American, male and female).
    rate_wpm : int, optional
        Speaking rate in words per minute, 80..450.
    sample_rate : int, optional
        Rate of the returned audio; eSpeak's 22.05 kHz output is resampled band-limited.
    silence : float, optional
        Seconds of silence before and after the speech (labelled ``sil``).

    Returns
    -------
    Utterance
        Samples (N,) float32 at ``sample_rate`` and the phone and word timeline (seconds).

    Raises
    ------
    ValueError
        Unknown voice (the message lists the valid ones), empty text, rate out of range.
    ImportError
        If eSpeak NG (``pip install 'facesynth[rig]'``) is not installed.

    Examples
    --------
    >>> u = speak("Hello there.", voice="en-us-female")  # doctest: +SKIP
    >>> [p["phone"] for p in u.phones]  # doctest: +SKIP
    ['sil', 'hh', 'ax', 'l', 'ow', 'dh', 'eh', 'sil']
    """
    from ..audio import _check_rate, resample

    spec = _voice_spec(voice)
    _check_text(text)
    if not (80 <= int(rate_wpm) <= 450):
        raise ValueError(f"rate_wpm: expected 80..450 words per minute, got {rate_wpm}")
    sample_rate = _check_rate("sample_rate", sample_rate)
    if not (0 <= float(silence) <= 10):
        raise ValueError(f"silence: expected 0..10 seconds, got {silence}")
    with _lock, _ESpeak() as engine:
        raw, events = engine.synth(text, spec, int(rate_wpm))
        source_rate = engine.rate
        if raw.size == 0 or not any(e[0] == _EVENT_PHONEME for e in events):
            raise ValueError(f"text: eSpeak NG said nothing for {text!r}")
        audio = raw.astype(np.float32) / 32768.0

        american = spec.startswith("en-us")

        def count_phones(word: str) -> int:
            _, evs = engine.synth(word, spec, int(rate_wpm))
            return sum(1 for e in evs if e[0] == _EVENT_PHONEME and espeak_to_arpabet(e[4]) != "sil")

        phones, words = _timeline(text, audio, source_rate, events, count_phones, american)

    pad = int(round(float(silence) * source_rate))
    audio = np.concatenate([np.zeros(pad, np.float32), audio, np.zeros(pad, np.float32)])
    offset = pad / source_rate
    total = len(audio) / source_rate
    for item in phones + words:
        for key in ("start", "end", "burst"):
            if key in item:
                item[key] = round(item[key] + offset, 6)
    if phones[0]["phone"] == "sil":
        phones[0]["start"] = 0.0
    elif offset > 0:
        phones.insert(0, {"phone": "sil", "espeak": "_", "viseme": 0, "start": 0.0, "end": phones[0]["start"]})
    if phones[-1]["phone"] == "sil":
        phones[-1]["end"] = round(total, 6)
    elif offset > 0:
        phones.append({"phone": "sil", "espeak": "_", "viseme": 0, "start": phones[-1]["end"], "end": round(total, 6)})

    out = resample(audio, source_rate, sample_rate)
    peak = float(np.max(np.abs(out)))
    if peak > 1.0:
        out = out / peak
    return Utterance(
        samples=out.astype(np.float32),
        rate=sample_rate,
        phones=phones,
        words=words,
        text=text,
        voice=voice,
        info={"espeak_voice": spec, "rate_wpm": int(rate_wpm), "espeak_rate": source_rate},
    )


def _timeline(
    text: str,
    audio: NDArray[np.float32],
    rate: int,
    events: list[tuple[int, int, int, int, str]],
    count_phones: Any,
    american: bool = False,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Phones and words, seconds from the start of eSpeak's audio, stops closure-corrected."""
    n = len(audio)
    raw: list[dict[str, Any]] = []  # phone events in order, each with the word it belongs to
    word_spans: list[tuple[int, int]] = []
    current_word = -1
    for etype, sample, text_pos, length, name in events:
        if etype == _EVENT_WORD:
            word_spans.append((text_pos, length))
            current_word = len(word_spans) - 1
        elif etype == _EVENT_PHONEME:
            phone = espeak_to_arpabet(name, american=american)
            raw.append({"phone": phone, "espeak": name, "sample": min(max(sample, 0), n),
                        "word": -1 if phone == "sil" else current_word})  # fmt: skip
    # Merge pauses and drop zero-length phones: each phone lasts until the next one starts.
    phones: list[dict[str, Any]] = []
    for _ in range(2):
        merged: list[dict[str, Any]] = []
        for ph in phones or raw:
            if merged and ph["phone"] == "sil" and merged[-1]["phone"] == "sil":
                continue
            merged.append(ph)
        for i, ph in enumerate(merged):
            ph["end_sample"] = merged[i + 1]["sample"] if i + 1 < len(merged) else n
        phones = [ph for ph in merged if ph["end_sample"] > ph["sample"]]
    if phones and phones[0]["sample"] > 0:
        phones.insert(0, {"phone": "sil", "espeak": "_", "sample": 0, "end_sample": phones[0]["sample"], "word": -1})

    # Stops: move the start back over the closure, where the sound falls at least
    # CLOSURE_DROP_DB below the loudest point of the phone before (silence in most voices,
    # a weak voice bar or breath noise in some).
    hop = max(1, rate // 1000)
    win = 5 * hop
    power = np.concatenate([[0.0], np.cumsum(audio.astype(np.float64) ** 2)])

    def level(end: int) -> float:  # dB of the 5 ms ending at sample `end`
        a = max(0, end - win)
        return float(10 * np.log10((power[end] - power[a]) / max(end - a, 1) + 1e-12))

    for i in range(1, len(phones)):
        ph, prev = phones[i], phones[i - 1]
        if ph["phone"] not in STOPS:
            continue
        burst = ph["sample"]
        ph["burst"] = burst
        if prev["phone"] == "sil":
            closure = max(prev["sample"], burst - int(CLOSURE_AFTER_PAUSE * rate))
        else:
            limit = max(prev["sample"] + (burst - prev["sample"]) // 2, burst - int(MAX_CLOSURE * rate))
            loud = max(level(k) for k in range(prev["sample"] + win, max(burst, prev["sample"] + win) + 1, hop))
            closure = burst
            while closure - hop >= limit and level(closure) < loud - CLOSURE_DROP_DB:
                closure -= hop
        ph["sample"] = closure
        prev["end_sample"] = closure

    visemes = resolve_hh([ph["phone"] for ph in phones])
    out_phones = []
    for ph, vis in zip(phones, visemes):
        item = {"phone": ph["phone"], "espeak": ph["espeak"], "viseme": int(vis),
                "start": round(ph["sample"] / rate, 6), "end": round(ph["end_sample"] / rate, 6)}  # fmt: skip
        if "burst" in ph:
            item["burst"] = round(ph["burst"] / rate, 6)
        out_phones.append(item)

    # eSpeak joins some words into one word event ("of the"); share its phones among them in
    # proportion to the phones each has when said alone.
    tokens = [(m.start(), m.group()) for m in re.finditer(r"[A-Za-z0-9]+(?:'[A-Za-z0-9]+)*", text)]
    words = []
    for w, (pos, _length) in enumerate(word_spans):
        members = [k for k, ph in enumerate(phones) if ph["word"] == w]
        if not members:
            continue
        end_pos = word_spans[w + 1][0] - 1 if w + 1 < len(word_spans) else len(text)
        group = [tok for start, tok in tokens if pos - 1 <= start < end_pos]
        if not group:
            continue
        if len(group) == 1:
            shares = [len(members)]
        else:
            counts = [max(1, count_phones(tok)) for tok in group]
            cuts = np.round(np.cumsum(counts) / sum(counts) * len(members)).astype(int)
            shares = np.diff(np.concatenate([[0], cuts])).tolist()
        k = 0
        for tok, share in zip(group, shares):
            if share <= 0:
                continue
            first, last = members[k], members[k + share - 1]
            words.append({"word": tok, "start": out_phones[first]["start"], "end": out_phones[last]["end"]})
            k += share
    return out_phones, words


def espeak_pronunciations(words: list[str], *, voice: str = "en-us-male") -> dict[str, list[str]]:
    """ARPAbet pronunciations of words from eSpeak NG's rules and dictionary (offline).

    Used by :func:`facesynth.align_speech` for words missing from PocketSphinx's dictionary.

    Parameters
    ----------
    words : list of str
    voice : str, optional
        One of :data:`VOICES`; the American voices match the recogniser's dictionary best.

    Returns
    -------
    dict
        word -> list of ARPAbet phones (lower case, no ``sil``). ``oh`` (British) becomes
        ``aa`` and ``ax`` becomes ``ah``, as the recogniser's phone set has neither.

    Examples
    --------
    >>> espeak_pronunciations(["facesynth"])  # doctest: +SKIP
    {'facesynth': ['f', 'ey', 's', 's', 'ih', 'n', 'th']}
    """
    spec = _voice_spec(voice)
    to_cmu = {"oh": "aa", "ax": "ah"}
    result: dict[str, list[str]] = {}
    with _lock, _ESpeak() as engine:
        for word in words:
            _check_text(word)
            _, events = engine.synth(word, spec, 175)
            phones = [espeak_to_arpabet(e[4], american=spec.startswith("en-us")) for e in events if e[0] == _EVENT_PHONEME]
            result[word] = [to_cmu.get(p, p) for p in phones if p != "sil"]
    return result
