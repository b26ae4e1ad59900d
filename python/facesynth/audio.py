"""Audio in and out: robust WAV reading and writing, mono mixing, band-limited resampling.

:func:`read_wav` reads any WAV a recorder or tool is likely to produce: PCM 8/16/24/32-bit,
32/64-bit float, A-law and mu-law, plain ``WAVE_FORMAT_PCM`` or ``WAVE_FORMAT_EXTENSIBLE``,
any channel count and rate, RIFF and RF64, with LIST and other chunks anywhere, odd-sized
chunks (padded or not), and the placeholder sizes (0 or 0xFFFFFFFF) that streaming writers
leave in the header (the samples are then read to the end of the file). Anything else gives a
:class:`~facesynth.FormatError` (a ``ValueError``) that names the file and says what is wrong.

Samples are float32 arrays of shape (N, C) with integer formats scaled to [-1, 1).
"""

from __future__ import annotations

import math
import os
import struct
import tempfile
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._core import FormatError

__all__ = ["load_audio", "read_wav", "resample", "to_mono", "write_wav"]

_PCM, _FLOAT, _ALAW, _MULAW, _EXTENSIBLE = 0x0001, 0x0003, 0x0006, 0x0007, 0xFFFE
_PLACEHOLDER_SIZES = (0, 0xFFFFFFFF, 0x7FFFFFFF, 0x7FFFF000)
#: Magic numbers of other audio and non-audio formats, for a helpful message.
_OTHER_FORMATS = (
    (b"fLaC", "FLAC"),
    (b"OggS", "Ogg"),
    (b"ID3", "MP3"),
    (b"\xff\xfb", "MP3"),
    (b"FORM", "AIFF"),
    (b"\x89PNG", "PNG image"),
    (b"\xff\xd8\xff", "JPEG image"),
    (b"%PDF", "PDF"),
    (b"PK\x03\x04", "ZIP archive"),
    (b"\x1aE\xdf\xa3", "Matroska/WebM"),
    (b"v/1\x01", "OpenEXR image"),
)


def _describe_magic(head: bytes) -> str:
    for magic, name in _OTHER_FORMATS:
        if head.startswith(magic):
            return f"it is a {name} file"
    if len(head) >= 8 and head[4:8] == b"ftyp":
        return "it is an MP4/M4A file"
    if head and all(32 <= b < 127 or b in (9, 10, 13) for b in head[:64]):
        return "it looks like a text file"
    return f"it starts with {head[:12]!r}"


def read_wav(
    path: str | os.PathLike[str], *, allow_truncated: bool = False
) -> tuple[NDArray[np.float32], int]:
    """Reads a WAV file.

    Parameters
    ----------
    path : str or path-like
        The WAV file.
    allow_truncated : bool, optional
        A file cut short inside its sample data (its header declares more than is there) is
        an error unless this is True; then the whole frames present are returned.

    Returns
    -------
    samples : ndarray, shape (N, C), float32
        Integer formats scaled to [-1, 1); float formats as stored.
    rate : int
        Sample rate in Hz.

    Raises
    ------
    FileNotFoundError
        If there is no such file.
    FormatError
        A ``ValueError``: the file is empty, not a WAV file, cut short in its header or data,
        has no samples, or uses an encoding this reader does not know. The message names the
        file.

    Examples
    --------
    >>> import numpy as np, tempfile, os
    >>> path = os.path.join(tempfile.mkdtemp(), "a.wav")
    >>> write_wav(path, np.zeros((160, 2), np.float32), 16000)
    >>> samples, rate = read_wav(path)
    >>> samples.shape, samples.dtype, rate
    ((160, 2), dtype('float32'), 16000)
    """
    path = Path(path)
    data = path.read_bytes()

    def fail(msg: str) -> FormatError:
        return FormatError(f"{path}: {msg}")

    if not data:
        raise fail("empty file (0 bytes), not a WAV file")
    if len(data) < 12:
        if data[:4] in (b"RIFF", b"RF64", b"RIFX"):
            raise fail(f"truncated in the RIFF header ({len(data)} bytes)")
        raise fail(f"not a WAV file: {_describe_magic(data)}")
    magic, form = data[:4], data[8:12]
    if magic not in (b"RIFF", b"RF64", b"RIFX") or form != b"WAVE":
        raise fail(f"not a WAV file: {_describe_magic(data)}")
    endian = ">" if magic == b"RIFX" else "<"

    fmt: bytes | None = None
    data_range: tuple[int, int] | None = None
    ds64_data_size: int | None = None
    truncated_by = 0
    pos = 12
    while pos + 8 <= len(data):
        cid = data[pos : pos + 4]
        (size,) = struct.unpack(endian + "I", data[pos + 4 : pos + 8])
        body = pos + 8
        if cid == b"data":
            if ds64_data_size is not None and size == 0xFFFFFFFF:
                size = ds64_data_size
            available = len(data) - body
            if size in _PLACEHOLDER_SIZES:
                size = available  # a streaming writer never came back to fill it in
            elif size > available:
                truncated_by = size - available
                size = available
            data_range = (body, body + size)
            if fmt is not None:
                break  # anything after the samples does not matter
            pos = body + size + (size & 1)
            continue
        if body + size > len(data):
            if fmt is None and cid == b"fmt ":
                raise fail("truncated in the fmt chunk")
            break
        if cid == b"fmt ":
            fmt = data[body : body + size]
        elif cid == b"ds64" and size >= 24:
            ds64_data_size = struct.unpack("<Q", data[body + 8 : body + 16])[0]
        pos = body + size
        # Chunks are word aligned; some writers forget the pad byte after an odd chunk.
        if size & 1 and not _looks_like_chunk_id(data[pos : pos + 4]):
            pos += 1
    if fmt is None:
        if data_range is not None:
            raise fail("no fmt chunk before the data chunk")
        raise fail(f"truncated: the header ends after {len(data)} bytes with no fmt chunk")
    if data_range is None:
        if pos < len(data):
            raise fail(f"truncated in a chunk header after {pos} bytes, before any samples")
        raise fail("header only: there is no data chunk, so no samples")
    if len(fmt) < 16:
        raise fail(f"fmt chunk too short ({len(fmt)} bytes)")

    tag, channels, rate, _, block_align, bits = struct.unpack(endian + "HHIIHH", fmt[:16])
    if tag == _EXTENSIBLE:
        if len(fmt) < 26:
            raise fail("WAVE_FORMAT_EXTENSIBLE fmt chunk too short")
        tag = struct.unpack(endian + "H", fmt[24:26])[0]
    if channels == 0:
        raise fail("fmt chunk says 0 channels")
    if rate == 0:
        raise fail("fmt chunk says a sample rate of 0 Hz")
    if block_align == 0 or block_align % channels:
        block_align = channels * ((bits + 7) // 8)
    width = block_align // channels
    if width == 0:
        raise fail(f"fmt chunk says {bits} bits per sample")

    start, end = data_range
    nframes = (end - start) // block_align
    if nframes == 0:
        declared = f" (the data chunk declares {truncated_by} bytes)" if truncated_by else ""
        raise fail(f"header only: the file ends before any samples{declared}")
    if truncated_by and not allow_truncated:
        raise fail(
            f"truncated: the data chunk is {truncated_by} bytes short of its declared size "
            f"({nframes / rate:.3f} s present); pass allow_truncated=True to read it"
        )
    raw = np.frombuffer(data, dtype=np.uint8, count=nframes * block_align, offset=start)
    raw = raw.reshape(nframes, channels, width)
    samples = _decode(raw, tag, width, endian, fail)
    return samples, int(rate)


def _looks_like_chunk_id(four: bytes) -> bool:
    return len(four) == 4 and all(32 <= b < 127 for b in four)


def _decode(raw: NDArray[np.uint8], tag: int, width: int, endian: str, fail: Any) -> NDArray[np.float32]:
    nframes, channels, _ = raw.shape
    if tag == _PCM:
        if width == 1:
            return ((raw[..., 0].astype(np.float32) - 128.0) / 128.0).astype(np.float32)
        if width > 4:
            raise fail(f"PCM with {8 * width}-bit containers is not supported")
        # Place the bytes at the top of a 32-bit word (little endian byte order) and scale.
        word = np.zeros((nframes, channels, 4), np.uint8)
        order = raw if endian == "<" else raw[..., ::-1]
        word[..., 4 - width :] = order
        ints = word.view("<i4")[..., 0]
        return (ints.astype(np.float64) / 2147483648.0).astype(np.float32)
    if tag == _FLOAT:
        if width not in (4, 8):
            raise fail(f"IEEE float with {8 * width}-bit samples is not supported")
        flat = np.ascontiguousarray(raw).view(f"{endian}f{width}")[..., 0]
        samples = flat.astype(np.float32)
        if not np.all(np.isfinite(samples)):
            raise fail("float samples contain NaN or infinity")
        return samples
    if tag in (_ALAW, _MULAW) and width == 1:
        table = _ALAW_TABLE if tag == _ALAW else _MULAW_TABLE
        return table[raw[..., 0]]
    raise fail(f"unsupported encoding (format tag 0x{tag:04x}, {8 * width}-bit)")


def _g711_tables() -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    codes = np.arange(256, dtype=np.int32)
    # mu-law (ITU-T G.711)
    u = ~codes & 0xFF
    exp = (u >> 4) & 7
    mant = u & 0x0F
    mag = (((mant << 3) + 0x84) << exp) - 0x84
    mulaw = np.where(u & 0x80, -mag, mag) / 32768.0
    # A-law
    a = codes ^ 0x55
    exp = (a >> 4) & 7
    mant = a & 0x0F
    mag = np.where(exp == 0, (mant << 4) + 8, ((mant << 4) + 0x108) << np.maximum(exp - 1, 0))
    alaw = np.where(a & 0x80, mag, -mag) / 32768.0
    return alaw.astype(np.float32), mulaw.astype(np.float32)


_ALAW_TABLE, _MULAW_TABLE = _g711_tables()


def write_wav(
    path: str | os.PathLike[str],
    samples: ArrayLike,
    rate: int,
    *,
    bits: int = 16,
    floating: bool = False,
) -> None:
    """Writes a WAV file atomically (a temporary file in the same folder, then a rename).

    Parameters
    ----------
    path : str or path-like
        Destination; its folder must exist.
    samples : array_like, shape (N,) or (N, C)
        Float samples in [-1, 1] (clipped for integer output), or integer PCM samples
        (int16, int32, uint8), which are scaled to [-1, 1) first.
    rate : int
        Sample rate in Hz.
    bits : int, optional
        8, 16, 24 or 32 for PCM; 32 or 64 with ``floating=True``.
    floating : bool, optional
        Write IEEE float samples.

    Raises
    ------
    ValueError
        If the samples are empty, not finite, of more than 2 dimensions, or the rate or bit
        depth is not valid.

    Examples
    --------
    >>> import numpy as np, tempfile, os
    >>> path = os.path.join(tempfile.mkdtemp(), "tone.wav")
    >>> t = np.arange(4800) / 48000
    >>> write_wav(path, 0.5 * np.sin(2 * np.pi * 440 * t), 48000, bits=24)
    >>> read_wav(path)[0].shape
    (4800, 1)
    """
    arr = np.asarray(samples)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"samples: expected a non-empty (N,) or (N, C) array, got shape {arr.shape}")
    rate = _check_rate("rate", rate)
    if floating and bits not in (32, 64):
        raise ValueError(f"bits: float WAV must be 32 or 64 bits, got {bits}")
    if not floating and bits not in (8, 16, 24, 32):
        raise ValueError(f"bits: PCM WAV must be 8, 16, 24 or 32 bits, got {bits}")
    channels = arr.shape[1]
    width = bits // 8

    if floating:
        values = _as_float("samples", arr)
        payload = values.astype(f"<f{width}").tobytes()
    else:
        values = _as_float("samples", arr).astype(np.float64)
        scale = float(2 ** (bits - 1))
        ints = np.clip(np.round(values * scale), -scale, scale - 1).astype(np.int64)
        if bits == 8:
            ints = ints + 128
        if bits == 8:
            payload = ints.astype(np.uint8).tobytes()
        elif bits == 24:
            le = ints.astype("<i4").view(np.uint8).reshape(-1, 4)[:, :3]
            payload = np.ascontiguousarray(le).tobytes()
        else:
            payload = ints.astype(f"<i{width}").tobytes()

    tag = _FLOAT if floating else _PCM
    block_align = channels * width
    extensible = channels > 2 or bits > 16
    if extensible:
        guid = struct.pack("<H", tag) + b"\x00\x00\x00\x00\x10\x00\x80\x00\x00\xaa\x00\x38\x9b\x71"
        mask = (1 << channels) - 1 if channels <= 18 else 0
        fmt = struct.pack(
            "<HHIIHHHHI", _EXTENSIBLE, channels, rate, rate * block_align, block_align, bits, 22, bits, mask
        ) + guid
    else:
        fmt = struct.pack("<HHIIHH", tag, channels, rate, rate * block_align, block_align, bits)
    pad = b"\x00" if len(payload) & 1 else b""
    body = b"WAVE" + b"fmt " + struct.pack("<I", len(fmt)) + fmt
    body += b"data" + struct.pack("<I", len(payload)) + payload + pad
    _atomic_write(Path(path), b"RIFF" + struct.pack("<I", len(body)) + body)


def _atomic_write(path: Path, content: bytes) -> None:
    folder = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(content)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _check_rate(name: str, rate: Any) -> int:
    try:
        value = float(rate)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a sample rate in Hz, got {rate!r}") from None
    if not math.isfinite(value) or value <= 0 or value != round(value):
        raise ValueError(f"{name}: expected a positive whole number of Hz, got {rate!r}")
    return int(round(value))


def _as_float(name: str, arr: NDArray[Any]) -> NDArray[np.float32]:
    if np.issubdtype(arr.dtype, np.bool_) or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name}: expected numeric samples, got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.complexfloating):
        raise ValueError(f"{name}: expected real samples, got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.integer):
        info = np.iinfo(arr.dtype)
        if info.min == 0:  # unsigned: 8-bit WAV convention, centred at the midpoint
            mid = (int(info.max) + 1) / 2
            return ((arr.astype(np.float64) - mid) / mid).astype(np.float32)
        return (arr.astype(np.float64) / (float(info.max) + 1.0)).astype(np.float32)
    out = arr.astype(np.float32)
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{name}: contains NaN or infinity")
    return out


def to_mono(samples: ArrayLike) -> NDArray[np.float32]:
    """Mixes (N, C) samples down to mono by averaging the channels.

    Parameters
    ----------
    samples : array_like, shape (N,) or (N, C)

    Returns
    -------
    ndarray, shape (N,), float32

    Examples
    --------
    >>> to_mono(np.array([[1.0, 0.0], [0.5, 0.5]]))
    array([0.5, 0.5], dtype=float32)
    """
    arr = np.asarray(samples)
    if arr.ndim == 1:
        return _as_float("samples", arr)
    if arr.ndim != 2:
        raise ValueError(f"samples: expected shape (N,) or (N, C), got {arr.shape}")
    return _as_float("samples", arr).mean(axis=1, dtype=np.float64).astype(np.float32)


def resample(samples: ArrayLike, rate_in: float, rate_out: float) -> NDArray[np.float32]:
    """Band-limited resampling by the exact rational ratio of the two rates.

    Uses :func:`scipy.signal.resample_poly` (a Kaiser-windowed FIR polyphase filter), so
    content above the lower Nyquist frequency is removed rather than aliased.

    Parameters
    ----------
    samples : array_like, shape (N,) or (N, C)
    rate_in, rate_out : float
        Sample rates in Hz (whole numbers, or rates whose ratio is a fraction with a
        denominator below 10000).

    Returns
    -------
    ndarray, shape (M,) or (M, C), float32
        ``M = ceil(N * rate_out / rate_in)``.

    Examples
    --------
    >>> resample(np.zeros(22050), 22050, 48000).shape
    (48000,)
    """
    from scipy.signal import resample_poly

    arr = _as_float("samples", np.asarray(samples))
    if arr.ndim not in (1, 2):
        raise ValueError(f"samples: expected shape (N,) or (N, C), got {arr.shape}")
    for name, r in (("rate_in", rate_in), ("rate_out", rate_out)):
        if not (isinstance(r, (int, float, np.integer, np.floating)) and math.isfinite(r) and r > 0):
            raise ValueError(f"{name}: expected a positive sample rate in Hz, got {r!r}")
    ratio = Fraction(float(rate_out) / float(rate_in)).limit_denominator(10000)
    if ratio == 1 or arr.shape[0] == 0:
        return arr.copy()
    out = resample_poly(arr.astype(np.float64), ratio.numerator, ratio.denominator, axis=0)
    return out.astype(np.float32)


def load_audio(
    audio: str | os.PathLike[str] | ArrayLike,
    rate: float | None = None,
    *,
    target_rate: int = 16000,
) -> NDArray[np.float32]:
    """Audio from a WAV path or an array, as mono float32 at ``target_rate``.

    Parameters
    ----------
    audio : str, path-like or array_like
        A WAV file (see :func:`read_wav`), or samples of shape (N,) or (N, C): float in
        [-1, 1] or integer PCM (int16, int32, uint8).
    rate : float, optional
        Sample rate of an array in Hz (required for arrays; for a file it must match the
        file's rate if given).
    target_rate : int, optional
        Rate of the result.

    Returns
    -------
    ndarray, shape (M,), float32

    Raises
    ------
    ValueError
        If an array comes without its rate, is empty, has NaN, or looks like
        (channels, samples); FormatError for a bad file.

    Examples
    --------
    >>> load_audio(np.zeros((48000, 2), np.int16), 48000).shape
    (16000,)
    """
    target_rate = _check_rate("target_rate", target_rate)
    if isinstance(audio, (str, os.PathLike)):
        samples, file_rate = read_wav(audio)
        if rate is not None and _check_rate("rate", rate) != file_rate:
            raise ValueError(f"rate: {rate} Hz given, but {os.fspath(audio)} is {file_rate} Hz")
        source_rate: float = file_rate
    else:
        if rate is None:
            raise ValueError("rate: the sample rate is required when audio is an array")
        source_rate = float(rate)
        if not (math.isfinite(source_rate) and source_rate > 0):
            raise ValueError(f"rate: expected a positive sample rate in Hz, got {rate!r}")
        samples = np.asarray(audio)
        if samples.ndim == 2 and samples.shape[1] > 64 and samples.shape[0] < samples.shape[1]:
            raise ValueError(
                f"audio: shape {samples.shape} looks like (channels, samples); "
                "pass (samples, channels), e.g. audio.T"
            )
        if samples.ndim not in (1, 2):
            raise ValueError(f"audio: expected shape (N,) or (N, C), got {samples.shape}")
        if samples.size == 0:
            raise ValueError(f"audio: empty (shape {samples.shape})")
    mono = to_mono(samples)
    return resample(mono, source_rate, target_rate)
