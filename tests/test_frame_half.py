"""float16 frames straight to the EXR writer: ``_core.write_exr`` and ``Video3D.frame_writer``
take float16 channels and store them as they are, the same file as float32 channels rounded
by the writer (checked byte for byte, and read back with OpenEXR's own bindings); and
``synthesize()`` (which now hands the kernel's float16 W and texture to the writer) stores
what the float32 output rounded by the writer stored before."""

from __future__ import annotations

import numpy as np
import OpenEXR
import pytest
from synth_cases import library, segments

import facesynth
from facesynth import _core
from facesynth.synthesis import EDGE_MM, OCCLUSION_MM, frame_weights, viseme_timeline


def _values(rng, shape):
    v = (rng.standard_normal(shape) * 3).astype(np.float32)
    v.flat[::97] = np.nan
    v.flat[5] = -0.0
    v.flat[7] = 70000.0  # beyond float16: inf
    v.flat[11] = 1e-6  # a float16 subnormal
    return v


@pytest.mark.parametrize("compression", ["zip", "rle", "none", "piz", "zips"])
def test_float16_channels_are_stored_as_they_are(tmp_path, compression):
    rng = np.random.default_rng(3)
    d = _values(rng, (21, 34))
    rest = _values(rng, (21, 34, 4))
    with np.errstate(over="ignore"):
        r16 = rest.astype(np.float16)  # numpy: round to nearest even, as the writer rounds
    names = ("W", "R", "G", "B")
    ref = [("D", d)] + [(n, rest[..., k]) for k, n in enumerate(names)]
    ours = [("D", d)] + [(n, r16[..., k]) for k, n in enumerate(names)]  # strided views
    _core.write_exr(tmp_path / "a.exr", ref, half=names, compression=compression)
    _core.write_exr(tmp_path / "b.exr", ours, half=names, compression=compression)
    assert (tmp_path / "a.exr").read_bytes() == (tmp_path / "b.exr").read_bytes()
    got = OpenEXR.File(str(tmp_path / "b.exr"), separate_channels=True).channels()
    assert got["D"].pixels.dtype == np.float32 and got["W"].pixels.dtype == np.float16
    for k, n in enumerate(names):
        np.testing.assert_array_equal(got[n].pixels.view(np.uint16), r16[..., k].view(np.uint16))
    # Not asked to be half: widened to float32, exactly.
    _core.write_exr(tmp_path / "c.exr", [("W", r16[..., 0])], compression=compression)
    wide = OpenEXR.File(str(tmp_path / "c.exr"), separate_channels=True).channels()["W"].pixels
    assert wide.dtype == np.float32
    np.testing.assert_array_equal(wide.view(np.uint32), r16[..., 0].astype(np.float32).view(np.uint32))


def test_write_exr_refuses_other_dtypes(tmp_path):
    with pytest.raises(TypeError, match=r"channels\['W'\]"):
        _core.write_exr(tmp_path / "x.exr", [("W", np.zeros((4, 5), np.float64))])
    with pytest.raises(ValueError, match=r"channels\['W'\]"):
        _core.write_exr(tmp_path / "x.exr", [("W", np.zeros((4, 5, 1), np.float16))])
    with pytest.raises(ValueError, match="shape"):
        _core.write_exr(tmp_path / "x.exr", [("D", np.zeros((4, 5), np.float32)), ("W", np.zeros((4, 6), np.float16))])


def test_frame_writer_takes_float16(tmp_path):
    rng = np.random.default_rng(4)
    e = facesynth.Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95])
    d = (100 + rng.standard_normal((3, 9, 13))).astype(np.float32)
    rest = rng.uniform(0, 1, (3, 9, 13, 4)).astype(np.float32)
    r16 = rest.astype(np.float16)
    files = []
    for name, r in (("single", rest), ("half", r16)):
        v = facesynth.Video3D.create(tmp_path / name, ellipsoid=e, shape=(9, 13))
        with v.frame_writer(half=True, compression="rle") as out:
            for i in range(3):
                out.write(i, d[i], r[i, ..., 0], r[i, ..., 1:4])
        files.append([(tmp_path / name / v._meta["frames"][i]["file"]).read_bytes() for i in range(3)])
        back = facesynth.Video3D.load(tmp_path / name)
        np.testing.assert_array_equal(back.confidence(2), r16[2, ..., 0].astype(np.float32))
    assert files[0] == files[1]
    bad = r16[0].copy()
    bad[1, 2, 0] = np.inf
    v = facesynth.Video3D.create(tmp_path / "bad", ellipsoid=e, shape=(9, 13))
    with pytest.raises(ValueError, match="confidence"):
        with v.frame_writer(half=True) as out:
            out.write(0, d[0], bad[..., 0], bad[..., 1:4])


def test_synthesize_stores_the_kernels_float32_output_rounded(tmp_path):
    """The default path (float16 library, float16 W and texture handed to the writer) against
    the same kernel writing float32 and numpy rounding it, as the writer did before."""
    lib = library()
    seq = [(0, 0.12), (1, 0.16), (10, 0.2), (4, 0.12), (0, 0.2)]
    segs = segments(seq)
    audio = np.zeros(int(0.8 * 16000), np.float32)
    v = facesynth.synthesize(lib, audio, rate=16000, segments=segs, out=tmp_path / "v")
    tl = viseme_timeline(segs, fps=v.fps)
    w = np.ascontiguousarray(frame_weights(tl, "paper"), np.float32)
    assert len(w) == len(v)
    maps, flows = lib.packed()
    depth, rest16, flows16 = _core.synthesis_half_library(maps, flows)
    out = (np.empty(w.shape[:1] + depth.shape[1:], np.float32), np.empty(w.shape[:1] + depth.shape[1:] + (4,), np.float32))
    d, r32, _ = _core.synthesize_frames_half(depth, rest16, flows16, w, edge=EDGE_MM, occlusion=OCCLUSION_MM, confidence=True,
                                             out_depth=out[0], out_rest=out[1])  # fmt: skip
    want = r32.astype(np.float16)
    for f in range(len(v)):
        got = OpenEXR.File(str(tmp_path / "v" / v._meta["frames"][f]["file"]), separate_channels=True).channels()
        np.testing.assert_array_equal(got["D"].pixels.view(np.uint32), d[f].view(np.uint32))
        for k, n in enumerate(("W", "R", "G", "B")):
            assert got[n].pixels.dtype == np.float16
            np.testing.assert_array_equal(got[n].pixels.view(np.uint16), want[f, ..., k].view(np.uint16), err_msg=f"{n} {f}")
