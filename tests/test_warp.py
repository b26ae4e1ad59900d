"""Warps against OpenCV's remap and against each other (forward vs. backward with the inverse)."""

import cv2
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter, map_coordinates

import facesynth as fs


def grid(h, w):
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return x, y


def texture(shape, seed=0, channels=None):
    rng = np.random.default_rng(seed)
    full = shape if channels is None else (*shape, channels)
    img = sum(gaussian_filter(rng.standard_normal(full), (s, s, 0)[: len(full)]) * s for s in (1.0, 3.0))
    return (0.5 + 0.2 * img).astype(np.float32)


def random_flow(h, w, seed=1, amp=6.0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-amp, amp, (h, w, 2)).astype(np.float32)


def on_32nd_grid(flow):
    """OpenCV 4.x's remap rounds sampling positions to 1/32 pixel (5.x does not): flows on
    that grid make the comparison exact for either."""
    return (np.round(flow * 32) / 32).astype(np.float32)


@pytest.mark.parametrize("channels", [None, 1, 3, 4])
def test_backward_warp_equals_cv2_remap_constant_border(channels):
    img = texture((40, 52), channels=channels)
    flow = on_32nd_grid(random_flow(40, 52))
    x, y = grid(40, 52)
    want = cv2.remap(img, x + flow[..., 0], y + flow[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    got = fs.backward_warp(img, flow)
    if channels == 1:
        want = want[..., None]
    assert got.shape == img.shape and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-4, rtol=0)


def test_backward_warp_equals_cv2_remap_replicate_border_and_other_grid():
    img = texture((30, 30), channels=3)
    flow = on_32nd_grid(random_flow(20, 45, amp=20.0))  # the output takes the flow's grid
    x, y = grid(20, 45)
    want = cv2.remap(img, x + flow[..., 0], y + flow[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    got = fs.backward_warp(img, flow, border="replicate")
    np.testing.assert_allclose(got, want, atol=1e-4, rtol=0)


def test_backward_warp_equals_scipy_bilinear_off_grid():
    img = texture((40, 52), channels=2)
    flow = random_flow(40, 52, amp=8.0)
    x, y = grid(40, 52)
    coords = [y + flow[..., 1], x + flow[..., 0]]
    want = np.dstack(
        [map_coordinates(img[..., k].astype(np.float64), coords, order=1, mode="constant", cval=0.0) for k in range(2)]
    )
    # scipy's "constant" mode zeroes samples outside [0, n - 1] instead of blending: compare
    # where every neighbour is inside.
    inside = (coords[0] >= 0) & (coords[0] <= 39) & (coords[1] >= 0) & (coords[1] <= 51)
    got = fs.backward_warp(img, flow)
    np.testing.assert_allclose(got[inside], want[inside], atol=1e-5, rtol=0)


def test_backward_warp_nan_aware():
    d = 100 + 10 * texture((40, 40))
    d[10:14, 20:30] = np.nan
    d[:, :3] = np.nan
    flow = on_32nd_grid(random_flow(40, 40, amp=2.0))
    x, y = grid(40, 40)
    mx, my = x + flow[..., 0], y + flow[..., 1]
    valid = np.isfinite(d).astype(np.float32)
    # Independent reference: renormalised bilinear = remap(values * valid) / remap(valid).
    num = cv2.remap(np.nan_to_num(d, nan=0.0), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    den = cv2.remap(valid, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    got = fs.backward_warp(d, flow, cval=np.nan)
    defined = den >= 0.5 + 1e-4
    undefined = den < 0.5 - 1e-4
    with np.errstate(divide="ignore", invalid="ignore"):
        want = num / den
    np.testing.assert_allclose(got[defined], want[defined], rtol=1e-5)
    assert np.isnan(got[undefined]).all()
    # A NaN neighbour with a small weight does not poison the sample.
    assert (defined & (den < 0.99)).sum() > 20


def test_nan_flow_gives_nan():
    img = texture((10, 10))
    flow = np.zeros((10, 10, 2), np.float32)
    flow[3, 4, 1] = np.nan
    out = fs.backward_warp(img, flow)
    assert np.isnan(out[3, 4]) and np.isfinite(np.delete(out.ravel(), 3 * 10 + 4)).all()


def smooth_field(h, w, amp=3.0, seed=3):
    rng = np.random.default_rng(seed)
    f = np.stack([gaussian_filter(rng.standard_normal((h, w)), 12) for _ in range(2)], -1)
    return (amp * f / np.abs(f).max()).astype(np.float32)


def invert(flow, iterations=50):
    """Inverse of a smooth forward flow F by fixed point: G(y) = -F(y + G(y))."""
    h, w, _ = flow.shape
    x, y = grid(h, w)
    g = np.zeros_like(flow)
    for _ in range(iterations):
        mx, my = x + g[..., 0], y + g[..., 1]
        g = -cv2.remap(flow, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return g


def test_forward_warp_matches_backward_warp_with_inverse_flow():
    img = gaussian_filter(texture((80, 80), channels=3), (1.5, 1.5, 0)).astype(np.float32)
    flow = smooth_field(80, 80, amp=4.0)
    inv = invert(flow)
    x, y = grid(80, 80)
    want = cv2.remap(img, x + inv[..., 0], y + inv[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    got = fs.forward_warp(img, flow)
    inner = (slice(8, -8), slice(8, -8))
    err = np.abs(got[inner] - want[inner])
    assert np.isfinite(got[inner]).all()
    assert err.mean() < 2e-3 and err.max() < 2e-2, (err.mean(), err.max())


def test_forward_warp_fills_stretch_gaps_and_not_outside():
    img = texture((40, 40))
    x, y = grid(40, 40)
    flow = np.zeros((40, 40, 2), np.float32)
    flow[..., 0] = 1.5 * (x - 10)  # stretch x by 2.5 about column 10
    flow[..., 0][x > 20] = np.nan  # ... for columns 0..20 only: they land on -15..35
    raw = fs.forward_warp(img, flow, fill=False)
    filled = fs.forward_warp(img, flow)
    assert np.isnan(raw[:, :35]).any()  # stretching by 2.5 leaves gaps ...
    assert np.isfinite(filled[:, :35]).all()  # ... that filling closes
    assert np.isnan(filled[:, 37:]).all()  # ... without growing the support
    # A normalised splat is exact only where sources land on pixels; in between, a target
    # takes the source within a pixel of it: off by at most half a pixel of the source ramp.
    ramp = np.tile(np.arange(40, dtype=np.float32), (40, 1))
    out = fs.forward_warp(ramp, flow)
    target_x = np.arange(35, dtype=np.float32)
    np.testing.assert_allclose(out[5, :35], (target_x + 15) / 2.5, atol=0.5 / 2.5 + 1e-4)


def test_forward_warp_nan_not_splatted():
    d = texture((20, 20))
    d[5, 5] = np.nan
    flow = np.zeros((20, 20, 2), np.float32)
    out = fs.forward_warp(d, flow, fill=False)
    assert np.isnan(out[5, 5]) and np.isfinite(np.delete(out.ravel(), 105)).all()
    assert fs.forward_warp(d, flow)[5, 5] == pytest.approx(
        np.mean([d[5, 4], d[5, 6], d[4, 5], d[6, 5], d[4, 4], d[6, 6], d[4, 6], d[6, 4]]), rel=0.2
    )


@pytest.mark.parametrize("warp", [fs.forward_warp, fs.backward_warp])
def test_same_result_for_any_thread_count(warp):
    img = texture((96, 70), channels=3)
    flow = random_flow(96, 70, amp=5.0)
    try:
        fs.set_num_threads(1)
        one = warp(img, flow)
        fs.set_num_threads(2)
        two = warp(img, flow)
    finally:
        fs.set_num_threads(0)
    assert np.array_equal(one, two, equal_nan=True)


def test_bad_input():
    img = texture((10, 12))
    flow = np.zeros((10, 12, 2), np.float32)
    with pytest.raises(TypeError, match="image"):
        fs.backward_warp(img.astype(np.float64), flow)
    with pytest.raises(TypeError, match="flow"):
        fs.forward_warp(img, flow.astype(np.float64))
    with pytest.raises(ValueError, match="flow"):
        fs.backward_warp(img, np.zeros((10, 12, 3), np.float32))
    with pytest.raises(ValueError, match="flow"):
        fs.forward_warp(img, np.zeros((9, 12, 2), np.float32))
    with pytest.raises(ValueError, match="border"):
        fs.backward_warp(img, flow, border="wrap")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="min_weight"):
        fs.backward_warp(img, flow, min_weight=0.0)
    with pytest.raises(ValueError, match="image"):
        fs.forward_warp(np.zeros(5, np.float32), flow)


@pytest.mark.parametrize("channels", [None, 4])
def test_backward_warp_into_a_buffer(channels):
    img = texture((33, 70), channels=channels)  # large enough for the parallel path
    flow = random_flow(600, 70, amp=4.0)
    want = fs.backward_warp(img, flow, border="replicate")
    buf = np.full(want.shape, -7.0, np.float32)
    got = fs.backward_warp(img, flow, border="replicate", out=buf)
    assert got is buf and np.array_equal(buf, want)
    with pytest.raises(ValueError, match="out"):
        fs.backward_warp(img, flow, out=np.empty((600, 69) + want.shape[2:], np.float32))
    with pytest.raises(ValueError, match="out"):
        fs.backward_warp(img, flow, out=np.empty((600, 140) + want.shape[2:], np.float32)[:, ::2])
    with pytest.raises(TypeError, match="out"):
        fs.backward_warp(img, flow, out=np.empty(want.shape, np.float64))
    same = img[:, :, None] if channels is None else img
    with pytest.raises(ValueError, match="out"):  # the image itself: refused, not overwritten
        _core_warp(same, flow[:33], out=same)


def _core_warp(img, flow, out):
    return fs._core.backward_warp(img, flow, border="constant", cval=0.0, min_weight=0.5, out=out)


def test_backward_warp_4_channels_at_every_border_and_nan():
    """The 4-channel fast path (8 pixels at a time) against the per-channel one, which the
    tests above hold to cv2.remap: pixels inside, across each border and next to NaN."""
    img = texture((37, 45), channels=4)
    img[10, 11, 2] = np.nan
    img[20:22, 30, :] = np.nan
    flow = on_32nd_grid(random_flow(41, 53, amp=7.0))
    flow[5, 9, 0] = np.nan
    for border, cval in (("constant", 0.0), ("constant", np.nan), ("replicate", 0.0)):
        got = fs.backward_warp(img, flow, border=border, cval=cval)
        each = np.dstack([fs.backward_warp(np.ascontiguousarray(img[..., k]), flow, border=border, cval=cval)
                          for k in range(4)])  # fmt: skip
        assert np.array_equal(got, each, equal_nan=True), border


def test_parallel_backward_warp_same_for_any_thread_count():
    img = texture((64, 90), channels=4)  # above the size warped on the calling thread alone
    flow = random_flow(200, 90, amp=6.0)
    try:
        fs.set_num_threads(1)
        one = fs.backward_warp(img, flow, cval=np.nan)
        fs.set_num_threads(2)
        two = fs.backward_warp(img, flow, cval=np.nan)
    finally:
        fs.set_num_threads(0)
    assert np.array_equal(one, two, equal_nan=True)
