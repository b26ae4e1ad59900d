"""WAV reading/writing, mono mixing and resampling, cross-checked against scipy.io.wavfile."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
import scipy.io.wavfile as sciwav

from facesynth import FormatError
from facesynth.audio import load_audio, read_wav, resample, to_mono, write_wav


def _tone(n: int, channels: int, rate: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    cols = [0.6 * np.sin(2 * np.pi * (220 + 110 * c) * t) + 0.05 * rng.standard_normal(n) for c in range(channels)]
    return np.clip(np.stack(cols, axis=1), -0.99, 0.99).astype(np.float32)


@pytest.mark.parametrize(
    ("bits", "floating", "tol"),
    [(8, False, 1 / 127), (16, False, 1 / 32767), (24, False, 1e-6), (32, False, 1e-7), (32, True, 0), (64, True, 0)],
)
@pytest.mark.parametrize(("channels", "rate"), [(1, 8000), (2, 44100), (6, 48000), (1, 11025)])
def test_round_trip(tmp_path: Path, bits: int, floating: bool, tol: float, channels: int, rate: int) -> None:
    x = _tone(1001, channels, rate)
    path = tmp_path / "a.wav"
    write_wav(path, x, rate, bits=bits, floating=floating)
    y, r = read_wav(path)
    assert r == rate and y.shape == x.shape and y.dtype == np.float32
    np.testing.assert_allclose(y, x, atol=tol + 1e-7)
    assert [p.name for p in tmp_path.iterdir()] == ["a.wav"]  # no temporary left behind


@pytest.mark.parametrize("dtype", [np.uint8, np.int16, np.int32, np.float32, np.float64])
@pytest.mark.parametrize("channels", [1, 2, 3])
def test_reads_scipy_files(tmp_path: Path, dtype: type, channels: int) -> None:
    x = _tone(999, channels, 22050)
    if dtype == np.uint8:
        ints = np.round(x * 128 + 128).clip(0, 255).astype(np.uint8)
        expect = (ints.astype(np.float64) - 128) / 128
    elif dtype in (np.int16, np.int32):
        scale = float(np.iinfo(dtype).max) + 1
        ints = np.round(x * scale).astype(dtype)
        expect = ints / scale
    else:
        ints = x.astype(dtype)
        expect = x
    sciwav.write(tmp_path / "s.wav", 22050, ints if channels > 1 else ints[:, 0])
    y, r = read_wav(tmp_path / "s.wav")
    assert r == 22050 and y.shape == (999, channels)
    np.testing.assert_allclose(y, expect, atol=1e-7)


@pytest.mark.parametrize("bits", [16, 24, 32])
def test_scipy_reads_ours(tmp_path: Path, bits: int) -> None:
    x = _tone(500, 2, 48000)
    write_wav(tmp_path / "o.wav", x, 48000, bits=bits)  # 24/32-bit are WAVE_FORMAT_EXTENSIBLE
    r, y = sciwav.read(tmp_path / "o.wav")
    assert r == 48000
    scale = 2.0 ** (bits - 1) if bits != 24 else 2.0**31  # scipy puts 24-bit in the top of int32
    np.testing.assert_allclose(y / scale, x, atol=2.0 ** -(bits - 1) + 1e-7)


def _riff(chunks: list[tuple[bytes, bytes]], *, riff_size: int | None = None, pad: bool = True) -> bytes:
    body = b"WAVE"
    for cid, payload in chunks:
        body += cid + struct.pack("<I", len(payload)) + payload
        if pad and len(payload) & 1:
            body += b"\x00"
    return b"RIFF" + struct.pack("<I", len(body) if riff_size is None else riff_size) + body


def _fmt(channels: int = 1, rate: int = 16000, bits: int = 16, tag: int = 1) -> bytes:
    ba = channels * bits // 8
    return struct.pack("<HHIIHH", tag, channels, rate, rate * ba, ba, bits)


def _pcm16(x: np.ndarray) -> bytes:
    return np.round(x * 32768).clip(-32768, 32767).astype("<i2").tobytes()


@pytest.mark.parametrize("placeholder", [0, 0xFFFFFFFF])
def test_streaming_placeholder_sizes(tmp_path: Path, placeholder: int) -> None:
    x = _tone(800, 2, 16000)
    blob = bytearray(_riff([(b"fmt ", _fmt(2)), (b"data", _pcm16(x))], riff_size=placeholder))
    blob[40:44] = struct.pack("<I", placeholder)
    (tmp_path / "p.wav").write_bytes(bytes(blob))
    y, r = read_wav(tmp_path / "p.wav")
    assert r == 16000 and y.shape == (800, 2)
    np.testing.assert_allclose(y, x, atol=1 / 32768)


@pytest.mark.parametrize("pad", [True, False])
def test_list_and_odd_chunks(tmp_path: Path, pad: bool) -> None:
    x = _tone(301, 1, 8000)
    info = b"INFOISFT" + struct.pack("<I", 5) + b"Lavf\x00"  # odd-sized LIST chunk
    blob = _riff(
        [(b"LIST", info), (b"fmt ", _fmt(1, 8000)), (b"junk", b"abc"), (b"data", _pcm16(x)), (b"LIST", info)],
        pad=pad,
    )
    (tmp_path / "l.wav").write_bytes(blob)
    y, r = read_wav(tmp_path / "l.wav")
    assert r == 8000
    np.testing.assert_allclose(y[:, 0], x[:, 0], atol=1 / 32768)


def test_float_extensible_from_bytes(tmp_path: Path) -> None:
    x = _tone(100, 2, 32000)
    guid = struct.pack("<H", 3) + b"\x00\x00\x00\x00\x10\x00\x80\x00\x00\xaa\x00\x38\x9b\x71"
    fmt = struct.pack("<HHIIHHHHI", 0xFFFE, 2, 32000, 32000 * 8, 8, 32, 22, 32, 3) + guid
    (tmp_path / "f.wav").write_bytes(_riff([(b"fmt ", fmt), (b"fact", struct.pack("<I", 100)), (b"data", x.astype("<f4").tobytes())]))
    y, r = read_wav(tmp_path / "f.wav")
    assert r == 32000
    np.testing.assert_array_equal(y, x)


def test_mulaw(tmp_path: Path) -> None:
    # G.711 mu-law codes 0x00/0x80 are the extremes, 0xFF/0x7F are zero.
    (tmp_path / "u.wav").write_bytes(_riff([(b"fmt ", _fmt(1, 8000, 8, tag=7)), (b"data", bytes([0x00, 0x80, 0xFF, 0x7F]))]))
    y, _ = read_wav(tmp_path / "u.wav")
    np.testing.assert_allclose(y[:, 0], [-32124 / 32768, 32124 / 32768, 0, 0], atol=1e-6)


def _good_wav(tmp_path: Path) -> bytes:
    write_wav(tmp_path / "good.wav", _tone(1600, 1, 16000), 16000)
    return (tmp_path / "good.wav").read_bytes()


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda good: b"", "empty file"),
        (lambda good: good[:44], "header only"),
        (lambda good: good[:36], "header only|truncated"),
        (lambda good: good[:30], "truncated"),
        (lambda good: good[:10], "truncated"),
        (lambda good: good[:40], "truncated"),
        (lambda good: good[:1000], "truncated"),
        (lambda good: bytes(np.random.default_rng(1).integers(0, 256, 4000, dtype=np.uint8)), "not a WAV"),
        (lambda good: b"RIFF" + good[4:8] + b"AVI " + good[12:], "not a WAV"),
        (lambda good: b"\x89PNG\r\n\x1a\n" + bytes(200), "PNG"),
        (lambda good: b"hello, this is a transcript\n" * 4, "text"),
        (lambda good: good[:20] + struct.pack("<H", 0x55) + good[22:], "unsupported encoding"),
    ],
)
def test_bad_files(tmp_path: Path, make, message: str) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "bad.wav"
    path.write_bytes(make(_good_wav(tmp_path)))
    with pytest.raises(FormatError, match=message) as err:
        read_wav(path)
    assert str(path) in str(err.value)
    assert isinstance(err.value, ValueError)


def test_truncated_data_can_be_read_on_request(tmp_path: Path) -> None:
    (tmp_path / "t.wav").write_bytes(_good_wav(tmp_path)[:1044])
    y, _ = read_wav(tmp_path / "t.wav", allow_truncated=True)
    assert y.shape == (500, 1)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        read_wav(tmp_path / "nope.wav")


def test_failed_write_keeps_previous_file(tmp_path: Path) -> None:
    good = _good_wav(tmp_path)
    bad = np.full(10, np.nan)
    with pytest.raises(ValueError, match="NaN"):
        write_wav(tmp_path / "good.wav", bad, 16000)
    assert (tmp_path / "good.wav").read_bytes() == good
    for args in [(np.zeros(0), 16000), (np.zeros(10), 0), (np.zeros(10), 16000.5)]:
        with pytest.raises(ValueError):
            write_wav(tmp_path / "x.wav", *args)
    with pytest.raises(ValueError, match="bits"):
        write_wav(tmp_path / "x.wav", np.zeros(10), 16000, bits=12)


def test_to_mono() -> None:
    x = np.array([[1.0, -1.0, 0.5], [0.2, 0.4, 0.0]])
    np.testing.assert_allclose(to_mono(x), [1 / 6, 0.2], atol=1e-7)
    assert to_mono(np.ones(5)).shape == (5,)


@pytest.mark.parametrize(("rin", "rout"), [(22050, 48000), (48000, 16000), (44100, 16000), (8000, 16000)])
def test_resample_band_limited(rin: int, rout: int) -> None:
    n = rin  # one second
    t = np.arange(n) / rin
    low = np.sin(2 * np.pi * 500 * t)
    y = resample(low, rin, rout)
    assert y.shape == (rout,) and y.dtype == np.float32
    ty = np.arange(rout) / rout
    mid = slice(rout // 10, -rout // 10)
    np.testing.assert_allclose(y[mid], np.sin(2 * np.pi * 500 * ty)[mid], atol=2e-3)
    if rout < rin:  # a tone above the new Nyquist frequency must vanish, not alias
        high = np.sin(2 * np.pi * (0.6 * rout) * t)
        assert np.sqrt(np.mean(resample(high, rin, rout)[mid] ** 2)) < 0.01


def test_load_audio(tmp_path: Path) -> None:
    x = _tone(48000, 2, 48000)
    write_wav(tmp_path / "s.wav", x, 48000, bits=24)
    from_file = load_audio(tmp_path / "s.wav")
    from_array = load_audio(x, 48000)
    assert from_file.shape == (16000,)
    np.testing.assert_allclose(from_file, from_array, atol=1e-5)
    ints = np.round(x * 32767).astype(np.int16)
    np.testing.assert_allclose(load_audio(ints, 48000), from_array, atol=1e-3)
    with pytest.raises(ValueError, match="rate"):
        load_audio(x)
    with pytest.raises(ValueError, match="channels, samples"):
        load_audio(x.T, 48000)
    with pytest.raises(ValueError, match="empty"):
        load_audio(np.zeros(0), 16000)
    with pytest.raises(ValueError, match="NaN"):
        load_audio(np.full(100, np.nan), 16000)
    with pytest.raises(ValueError, match="44100 Hz given"):
        load_audio(tmp_path / "s.wav", 44100)
