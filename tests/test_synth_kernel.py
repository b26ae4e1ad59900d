"""The half-library synthesis kernel (``_core.synthesize_frames_half``): equations 7-9 from a
library with float16 confidence, texture and fields, against the float32 kernel on the same
values, numpy's float16 rounding, numpy + cv2.remap, and across threads and code paths."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import facesynth
from facesynth import _core


def _library(n=5, h=24, w=45, seed=0, holes=True):
    """Per-pixel fields up to ~3 px, depth steps of 30 mm, NaN holes, a NaN field."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    depth = np.empty((n, h, w), np.float32)
    rest = np.empty((n, h, w, 4), np.float32)
    flows = np.empty((n, h, w, 2), np.float32)
    for i in range(n):
        depth[i] = np.where((x + 2 * i) % 11 < 4, 130.0, 100.0) + 2 * np.sin(0.3 * x + 0.2 * y + i)
        rest[i] = rng.uniform(-0.02, 1.02, (h, w, 4))
        flows[i] = 0 if i == 0 else np.stack([2.5 * np.sin(0.11 * y + i), 1.5 * np.cos(0.07 * x - i)], -1)
    if holes:
        depth[1, 4:7, 6:9] = np.nan
        rest[2, 7, 20, 3] = np.nan
        flows[3, 5, 9, 0] = np.nan
    return depth, rest.astype(np.float16), flows.astype(np.float16)


def _packed(depth, rest, flows):
    """The same (float16-rounded) values as the float32 kernel's (N, H, W, 5) maps."""
    maps = np.concatenate([depth[..., None], rest.astype(np.float32)], axis=-1)
    return np.ascontiguousarray(maps), flows.astype(np.float32)


# The last two frames tie: the occlusion rule takes the front surface of the equal weights.
WEIGHTS = np.array([[0, 1, 0, 0, 0], [0.3, 0, 0.7, 0, 0], [0.1, 0.2, 0.3, 0.25, 0.15], [0, 0, 0, 0.6, 0.4],
                    [0, 0.5, 0, 0.5, 0], [0.4, 0, 0.2, 0, 0.4]], np.float32)  # fmt: skip
BLENDS = [{}, {"edge": 5.0}, {"edge": 5.0, "occlusion": 8.0}]


def _same(a, b):
    """Bitwise equal, NaN equal to NaN."""
    a, b = np.ascontiguousarray(a), np.ascontiguousarray(b)
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    bits = {2: np.uint16, 4: np.uint32}[a.itemsize]
    return bool(np.all((a.view(bits) == b.view(bits)) | (np.isnan(a) & np.isnan(b))))


@pytest.mark.parametrize("warp", ["backward", "none"])
@pytest.mark.parametrize("blend", BLENDS)
def test_half_kernel_is_the_float32_kernel_on_the_same_values(warp, blend):
    depth, rest, flows = _library()
    maps, flows32 = _packed(depth, rest, flows)
    want, want_f = _core.synthesize_frames(maps, flows32, WEIGHTS, warp=warp, **blend)
    t, (n, h, w) = len(WEIGHTS), depth.shape
    od, o32, of = np.empty((t, h, w), np.float32), np.empty((t, h, w, 4), np.float32), np.empty((t, h, w, 2), np.float32)
    d, r, f = _core.synthesize_frames_half(depth, rest, flows, WEIGHTS, warp=warp, out_depth=od, out_rest=o32, out_flow=of, **blend)
    assert d is od and r is o32 and f is of
    assert _same(d, want[..., 0]) and _same(r, want[..., 1:]) and _same(f, want_f)
    # float16 output: the float32 values rounded to nearest even, as numpy rounds them.
    d16, r16, none = _core.synthesize_frames_half(depth, rest, flows, WEIGHTS, warp=warp, **blend)
    assert none is None and r16.dtype == np.float16 and d16.dtype == np.float32
    assert _same(d16, want[..., 0]) and _same(r16, want[..., 1:].astype(np.float16))
    assert np.isnan(d16).any()  # the hole of frame 0 (viseme 1 alone) reaches the output


@pytest.mark.parametrize("blend", BLENDS)
@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_scalar_path_and_threads_are_bitwise_the_same(blend, dtype):
    depth, rest, flows = _library(n=5, h=40, w=67, seed=1)
    t, (n, h, w) = len(WEIGHTS), depth.shape
    runs = []
    for simd, threads in [(True, 1), (True, 2), ("narrow", 2), (False, 2)]:
        facesynth.set_num_threads(threads)
        try:
            out = (np.empty((t, h, w), np.float32), np.empty((t, h, w, 4), dtype), np.empty((t, h, w, 2), np.float32))
            runs.append(_core.synthesize_frames_half(depth, rest, flows, WEIGHTS, confidence=True, simd=simd,
                                                     out_depth=out[0], out_rest=out[1], out_flow=out[2], **blend))  # fmt: skip
        finally:
            facesynth.set_num_threads(0)
    for other in runs[1:]:
        assert all(_same(a, b) for a, b in zip(runs[0], other))


def test_confidence_rule_is_what_a_frame_stores():
    depth, rest, flows = _library()
    d, raw, _ = _core.synthesize_frames_half(depth, rest, flows, WEIGHTS, edge=5.0)
    _, conf, _ = _core.synthesize_frames_half(depth, rest, flows, WEIGHTS, edge=5.0, confidence=True)
    W = raw[..., 0].astype(np.float32)
    want = np.where(np.isnan(W) | np.isnan(d), 0.0, np.clip(W, 0.0, 1.0)).astype(np.float16)
    assert (W > 1).any() and (W < 0).any() and np.isnan(W).any()  # every case of the rule occurs
    assert _same(conf[..., 0], want) and _same(conf[..., 1:], raw[..., 1:])


def _smooth_library(size=96, n=4, seed=2):
    """Smooth maps (D, W, R, G, B) and smooth fields of up to 4 px, like the benchmark's."""
    rng = np.random.default_rng(seed)
    maps = np.empty((n, size, size, 5), np.float32)
    flows = np.empty((n, size, size, 2), np.float32)
    for i in range(n):
        noise = rng.standard_normal((size, size, 5)).astype(np.float32)
        maps[i] = cv2.GaussianBlur(noise, (0, 0), 3) * np.array([10, 0.5, 0.5, 0.5, 0.5], np.float32) + np.array(
            [100, 0.5, 0.5, 0.5, 0.5], np.float32)  # fmt: skip
        f = cv2.GaussianBlur(rng.standard_normal((size, size, 2)).astype(np.float32), (0, 0), 12)
        flows[i] = 0 if i == 0 else f / np.abs(f).max() * 4
    maps[..., 1:] = np.clip(maps[..., 1:], 0, 1)
    return maps, flows


def test_error_of_the_half_library_against_the_float32_path():
    """What float16 storage of W, texture and fields adds, end to end: far below an 8-bit step
    (1/255 = 3.9e-3) and within one float16 step (4.9e-4 in [0.5, 1)) of the float16 frame the
    float32 path stores."""
    maps, flows = _smooth_library()
    w = np.array([[0.6, 0.4, 0, 0], [0, 0.25, 0.75, 0], [0.5, 0, 0, 0.5]], np.float32)
    depth, rest16, flows16 = np.ascontiguousarray(maps[..., 0]), maps[..., 1:].astype(np.float16), flows.astype(np.float16)
    for edge in (None, 5.0):
        full, _ = _core.synthesize_frames(maps, flows, w, edge=edge)
        d, r, _ = _core.synthesize_frames_half(depth, rest16, flows16, w, edge=edge)
        r = r.astype(np.float32)
        stored = full[..., 1:].astype(np.float16).astype(np.float32)
        assert np.max(np.abs(r - full[..., 1:])) < 1e-3
        assert np.max(np.abs(r - stored)) <= 2.0**-11 + 1e-9
        # D stays float32; only the fields' rounding (< 2^-11 relative, 0.002 px) moves it.
        assert np.max(np.abs(d - full[..., 0])) < 0.01


def test_half_kernel_against_numpy_and_cv2_remap():
    """Equations 7-9 with cv2.remap (which quantises positions to 1/32 px) on the float16
    library's values."""
    maps, flows = _smooth_library()
    depth, rest16, flows16 = np.ascontiguousarray(maps[..., 0]), maps[..., 1:].astype(np.float16), flows.astype(np.float16)
    ref_maps, ref_flows = _packed(depth, rest16, flows16)
    w = np.array([[0.6, 0.4, 0, 0], [0, 0.25, 0.75, 0]], np.float32)
    h, wd = depth.shape[1:]
    gy, gx = np.mgrid[0:h, 0:wd].astype(np.float32)
    d, r, f = _core.synthesize_frames_half(depth, rest16, flows16, w, fields=True)
    for t, row in enumerate(w):
        act = np.flatnonzero(row)
        ft = sum(row[i] * ref_flows[i] for i in act)
        acc = np.zeros(ref_maps.shape[1:], np.float32)
        for i in act:
            shift = ref_flows[i] - ft
            acc += row[i] * cv2.remap(ref_maps[i], gx - shift[..., 0], gy - shift[..., 1], cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
        np.testing.assert_allclose(f[t], ft, atol=1e-5)
        # 1/32 px of the maps' gradients (D about 1 mm/px, texture 0.05/px) and float16 output.
        assert np.max(np.abs(d[t] - acc[..., 0])) < 0.05
        assert np.max(np.abs(r[t].astype(np.float32) - acc[..., 1:])) < 3e-3


def test_bad_input_is_refused():
    depth, rest, flows = _library()
    w = WEIGHTS
    with pytest.raises(TypeError, match="rest"):
        _core.synthesize_frames_half(depth, rest.astype(np.float32), flows, w)
    with pytest.raises(TypeError, match="flows"):
        _core.synthesize_frames_half(depth, rest, flows.astype(np.float32), w)
    with pytest.raises(ValueError, match="rest"):
        _core.synthesize_frames_half(depth, rest[..., :3], flows, w)
    with pytest.raises(ValueError, match="weights"):
        _core.synthesize_frames_half(depth, rest, flows, w * 2)
    with pytest.raises(ValueError, match="warp"):
        _core.synthesize_frames_half(depth, rest, flows, w, warp="forward")
    with pytest.raises(ValueError, match="edge"):
        _core.synthesize_frames_half(depth, rest, flows, w, edge=0.0)
    t, (n, h, wd) = len(w), depth.shape
    with pytest.raises(ValueError, match="both"):
        _core.synthesize_frames_half(depth, rest, flows, w, out_depth=np.empty((t, h, wd), np.float32))
    with pytest.raises(TypeError, match="out_rest"):
        _core.synthesize_frames_half(depth, rest, flows, w, out_depth=np.empty((t, h, wd), np.float32),
                                     out_rest=np.empty((t, h, wd, 4), np.float64))  # fmt: skip
    with pytest.raises(ValueError, match="out_rest"):
        _core.synthesize_frames_half(depth, rest, flows, w, out_depth=np.empty((t, h, wd), np.float32),
                                     out_rest=np.empty((t, h, wd + 1, 4), np.float16))  # fmt: skip
    for bad in ("avx512", 1, None.__class__):
        with pytest.raises(ValueError, match="simd"):
            _core.synthesize_frames_half(depth, rest, flows, w, simd=bad)


def _banded_library(n=4, h=48, w=70, seed=2, captured=False):
    """No-data bands as captured libraries have them: D NaN with W, T still finite (left and
    bottom bands, a block in one viseme only), D and T NaN (top band), -0.0 and negative
    texture values, fields that are whole pixels in places (taps of weight 0) and reach the
    borders."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    depth = np.empty((n, h, w), np.float32)
    rest = rng.uniform(-0.05, 1.05, (n, h, w, 4)).astype(np.float32)
    rest[rest < 0.02] = -0.0
    flows = np.empty((n, h, w, 2), np.float32)
    for i in range(n):
        depth[i] = np.where((x + 3 * i) % 13 < 5, 125.0, 100.0) + np.sin(0.2 * x + 0.3 * y + i)
        f = np.stack([2.7 * np.sin(0.09 * y + i), 1.9 * np.cos(0.05 * x - i)], -1)
        flows[i] = 0 if i == 0 else np.where((x > 30)[..., None], np.round(f), f)
    depth[:, :, :17] = np.nan
    depth[:, 36:, :] = np.nan
    depth[2, 10:20, 40:55] = np.nan
    depth[:, :4, :] = np.nan
    rest[:, :4, :, 1:] = np.nan
    if captured:  # as `facesynth library` writes them: W 0 and texture NaN wherever D has no data
        none = np.isnan(depth)
        rest[..., 0][none] = 0.0
        rest[..., 1:][none] = np.nan
    return depth, rest.astype(np.float16), flows.astype(np.float16)


BAND_WEIGHTS = np.array([[0, 1, 0, 0], [0.5, 0.5, 0, 0], [0, 0.3, 0.7, 0], [0.2, 0, 0.3, 0.5], [0, 0, 0, 1],
                         [0.6, 0, 0, 0.4]], np.float32)  # fmt: skip


@pytest.mark.parametrize("captured", [False, True])
@pytest.mark.parametrize("blend", BLENDS + [{"edge": 5.0, "occlusion": 5.0}])
@pytest.mark.parametrize("warp", ["backward", "none"])
def test_no_data_bands_are_bitwise_the_reference_path(blend, warp, captured):
    """The SIMD paths finish lanes whose D is NaN in every viseme themselves (the AVX2 blocks
    where the rest is finite; the AVX-512 blocks also where the texture is NaN, as captured):
    the same bits as the scalar reference path and the float32 kernel, with 1 and 2 threads."""
    depth, rest, flows = _banded_library(captured=captured)
    maps, flows32 = _packed(depth, rest, flows)
    t, (n, h, w) = len(BAND_WEIGHTS), depth.shape
    runs = []
    for simd, threads in [(True, 1), (True, 2), ("narrow", 1), (False, 1)]:
        facesynth.set_num_threads(threads)
        try:
            for dtype in (np.float32, np.float16):
                out = (np.empty((t, h, w), np.float32), np.empty((t, h, w, 4), dtype), np.empty((t, h, w, 2), np.float32))
                for confidence in (False, True):
                    runs.append((simd, threads, dtype, confidence, _core.synthesize_frames_half(
                        depth, rest, flows, BAND_WEIGHTS, warp=warp, confidence=confidence, simd=simd, out_depth=out[0].copy(),
                        out_rest=out[1].copy(), out_flow=out[2].copy(), **blend)))  # fmt: skip
        finally:
            facesynth.set_num_threads(0)
    ref = {(dt, c): r for s, th, dt, c, r in runs if s is False}
    for simd, threads, dtype, confidence, got in runs:
        want = ref[(dtype, confidence)]
        assert all(_same(a, b) for a, b in zip(got, want)), (simd, threads, dtype, confidence)
    want, want_f = _core.synthesize_frames(maps, flows32, BAND_WEIGHTS, warp=warp, **blend)
    d, r, f = ref[(np.float32, False)]
    assert _same(d, want[..., 0]) and _same(r, want[..., 1:]) and _same(f, want_f)
    # The bands reach the output: D NaN there with finite texture (W 0 with the W rule).
    band = np.isnan(d) & (np.isnan(r[..., 1]) if captured else np.isfinite(r[..., 1]))
    assert band.mean() > 0.3
    assert np.all(ref[(np.float32, True)][1][..., 0][band] == 0)
