"""The rig's voice: eSpeak NG speech with its true phone timeline, checked against the audio."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("espeakng_loader")

from facesynth.audio import read_wav  # noqa: E402
from facesynth.rig import PAPER_SENTENCE, VOICES, speak  # noqa: E402
from facesynth.rig.speech import espeak_pronunciations  # noqa: E402
from facesynth.visemes import NUM_VISEMES, STOPS  # noqa: E402


@pytest.fixture(scope="module")
def paper() -> object:
    return speak()


def _level_db(x: np.ndarray) -> float:
    return float(10 * np.log10(np.mean(x.astype(np.float64) ** 2) + 1e-20))


def test_default_utterance(paper) -> None:  # type: ignore[no-untyped-def]
    u = paper
    assert u.text == PAPER_SENTENCE and u.rate == 48000 and u.samples.dtype == np.float32
    assert 7.0 < u.duration < 9.5  # the paper's sentence takes about 8 s (200 frames)
    assert np.max(np.abs(u.samples)) <= 1.0
    starts = [p["start"] for p in u.phones]
    ends = [p["end"] for p in u.phones]
    assert starts[0] == 0 and ends[-1] == pytest.approx(u.duration, abs=1e-4)
    assert all(a == b for a, b in zip(ends, starts[1:])) and all(e > s for s, e in zip(starts, ends))
    assert [w["word"].lower() for w in u.words] == PAPER_SENTENCE.lower().replace(",", "").replace(".", "").split()
    for p in u.phones:
        assert set(p) >= {"phone", "espeak", "viseme", "start", "end"} and p["phone"] == p["phone"].lower()


def test_paper_sentence_elicits_all_17_visemes(paper) -> None:  # type: ignore[no-untyped-def]
    assert {p["viseme"] for p in paper.phones} == set(range(NUM_VISEMES))


def test_timeline_matches_the_audio(paper) -> None:  # type: ignore[no-untyped-def]
    u = paper
    x = u.samples

    def part(a: float, b: float) -> np.ndarray:
        return x[int(a * u.rate) : int(b * u.rate)]

    sil = [part(p["start"], p["end"]) for p in u.phones if p["phone"] == "sil"]
    vowels = [part(p["start"], p["end"]) for p in u.phones if p["viseme"] >= 10 and p["phone"] not in ("w", "er")]
    assert max(_level_db(s) for s in sil) < min(_level_db(v) for v in vowels) - 20
    # A stop's closure (start .. burst) is much quieter than the phone before it.
    checked = 0
    for prev, p in zip(u.phones, u.phones[1:]):
        if p["phone"] in STOPS and prev["phone"] != "sil" and p["burst"] - p["start"] >= 0.015:
            assert _level_db(part(p["start"], p["burst"])) < _level_db(part(prev["start"], prev["end"])) - 10
            checked += 1
    assert checked >= 10
    # Words fall on their phones.
    for w in u.words:
        assert any(abs(p["start"] - w["start"]) < 1e-6 for p in u.phones)


def test_resampled_output_is_band_limited(paper) -> None:  # type: ignore[no-untyped-def]
    # eSpeak speaks at 22.05 kHz; the 48 kHz output must not carry images above 11.025 kHz.
    spec = np.abs(np.fft.rfft(paper.samples.astype(np.float64))) ** 2
    freq = np.fft.rfftfreq(len(paper.samples), 1 / paper.rate)
    band = spec[(freq > 200) & (freq < 10000)].sum()
    images = spec[(freq > 11500) & (freq < 24000)].sum()
    assert images < band * 1e-4


def test_voices() -> None:
    assert len(VOICES) >= 4
    for required in ("en-gb-male", "en-gb-female", "en-us-male", "en-us-female"):
        assert required in VOICES
    f0 = {}
    for voice in ("en-gb-male", "en-gb-female", "en-us-male", "en-us-female"):
        u = speak("Four hours of steady work faced us.", voice=voice)
        assert u.voice == voice and u.duration > 1.5
        f0[voice] = _median_f0(u.samples, u.rate)
    assert f0["en-gb-female"] > 1.4 * f0["en-gb-male"] and f0["en-us-female"] > 1.4 * f0["en-us-male"]
    gb = [p["phone"] for p in speak("top", voice="en-gb-male").phones]
    us = [p["phone"] for p in speak("top", voice="en-us-male").phones]
    assert "oh" in gb and "oh" not in us  # British and American vowels differ


def _median_f0(x: np.ndarray, rate: int) -> float:
    win = int(0.04 * rate)
    f0 = []
    for start in range(0, len(x) - win, win):
        frame = x[start : start + win].astype(np.float64)
        if _level_db(frame) < -40:
            continue
        ac = np.correlate(frame, frame, "full")[win - 1 :]
        lo, hi = int(rate / 400), int(rate / 60)
        lag = lo + int(np.argmax(ac[lo:hi]))
        if ac[lag] > 0.5 * ac[0]:
            f0.append(rate / lag)
    return float(np.median(f0))


def test_rate_changes_duration() -> None:
    slow = speak("The birch canoe slid on the smooth planks.", rate_wpm=120)
    fast = speak("The birch canoe slid on the smooth planks.", rate_wpm=240)
    assert slow.duration > 1.5 * fast.duration
    assert speak("Hello.", sample_rate=16000).rate == 16000


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="en-gb-male") as err:
        speak("hello", voice="klingon")
    assert all(v in str(err.value) for v in VOICES)
    for empty in ("", "   ", "?!"):
        with pytest.raises(ValueError, match="text"):
            speak(empty)
    with pytest.raises(ValueError, match="rate_wpm"):
        speak("hello", rate_wpm=20)
    with pytest.raises(ValueError, match="sample_rate"):
        speak("hello", sample_rate=0)


def test_files(tmp_path: Path) -> None:
    u = speak("Glue the sheet to the dark blue background.", voice="en-us-female")
    u.write_wav(tmp_path / "a.wav")
    x, rate = read_wav(tmp_path / "a.wav")
    assert rate == 48000 and x.shape == (len(u.samples), 1)
    np.testing.assert_allclose(x[:, 0], u.samples, atol=1 / 32767)
    u.write_phones(tmp_path / "phones.json")
    data = json.loads((tmp_path / "phones.json").read_text())
    assert data["phones"] == u.phones and data["words"] == u.words


def test_deterministic() -> None:
    a = speak("These days a chicken leg is a rare dish.", voice="en-gb-female")
    b = speak("These days a chicken leg is a rare dish.", voice="en-gb-female")
    np.testing.assert_array_equal(a.samples, b.samples)
    assert a.phones == b.phones


def test_pronunciations_for_unknown_words() -> None:
    pron = espeak_pronunciations(["facesynth", "pocketsphinx"])
    assert pron["facesynth"][:3] == ["f", "ey", "s"]
    assert pron["pocketsphinx"][:3] == ["p", "aa", "k"]


def test_espeak_is_loaded_only_when_the_rig_speaks() -> None:
    code = (
        "import sys, facesynth, facesynth.rig, facesynth.segment\n"
        "assert 'espeakng_loader' not in sys.modules and 'pocketsphinx' not in sys.modules\n"
        "facesynth.rig.speak('hi')\n"
        "assert 'espeakng_loader' in sys.modules\n"
    )
    env_path = str(Path(__file__).resolve().parents[1] / "python")
    subprocess.run([sys.executable, "-c", code], check=True, env={"PYTHONPATH": env_path, "PATH": "/usr/bin:/bin"})
