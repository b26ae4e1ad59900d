"""Spatio-temporal smoothing (§3.2): equal to scipy.ndimage.gaussian_filter without NaN, noise
removed on talking-mouth maps without blurring the lips beyond a stated bound, NaN-aware,
bad input, thread-count independence."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from scipy import ndimage

import facesynth


def _stack(rng, shape=(7, 40, 52)):
    t, h, w = shape
    y, x = np.mgrid[0:h, 0:w]
    base = 100 + 10 * np.sin(x / 9.0) + 0.01 * (y - h / 2) ** 2
    return (base[None] + rng.normal(0, 0.5, shape) + np.arange(t)[:, None, None] * 0.3).astype(np.float32)


@pytest.mark.parametrize("mode", ["reflect", "mirror", "nearest", "wrap"])
@pytest.mark.parametrize("sigma", [(1.0, 1.5, 2.0), (0.0, 1.0, 0.7), (2.5, 0.0, 3.0)])
def test_equals_scipy_without_nan(mode, sigma):
    s = _stack(np.random.default_rng(0))
    ours = facesynth.smooth(s, sigma=sigma, mode=mode)
    exact = ndimage.gaussian_filter(s.astype(np.float64), sigma, mode=mode, truncate=4.0)
    same_dtype = ndimage.gaussian_filter(s, sigma, mode=mode, truncate=4.0)
    assert ours.dtype == np.float32 and ours.shape == s.shape
    assert np.abs(ours - exact).max() <= 1e-5
    assert np.abs(ours - same_dtype).max() <= 2e-5  # scipy's own float32 passes round thrice


@pytest.mark.parametrize("mode", ["reflect", "wrap"])
def test_equals_scipy_over_many_strips_and_frames(mode):
    # Large enough for several row strips and a temporal ring shorter than the stack, with
    # a width that is no multiple of the vector length; strided input as well.
    rng = np.random.default_rng(5)
    s = (100 + rng.normal(0, 0.5, (13, 150, 301))).astype(np.float32)
    sigma = (1.0, 1.5, 1.5)
    exact = ndimage.gaussian_filter(s.astype(np.float64), sigma, mode=mode, truncate=4.0)
    assert np.abs(facesynth.smooth(s, sigma=sigma, mode=mode) - exact).max() <= 1e-5
    wide = np.zeros((13, 150, 602), np.float32)
    wide[:, :, ::2] = s
    strided = facesynth.smooth(wide[:, :, ::2], sigma=sigma, mode=mode)
    assert np.abs(strided - exact).max() <= 1e-5


@pytest.mark.parametrize("mode", ["reflect", "nearest"])
def test_equals_scipy_with_rows_of_whole_vectors(mode):
    # A width of 64: the y pass reads the input rows directly (no converted copy).
    s = _stack(np.random.default_rng(6), shape=(9, 70, 64))
    exact = ndimage.gaussian_filter(s.astype(np.float64), (1.0, 1.5, 1.5), mode=mode, truncate=4.0)
    assert np.abs(facesynth.smooth(s, sigma=(1.0, 1.5, 1.5), mode=mode) - exact).max() <= 1e-5


def test_single_map_and_window_equal_scipy():
    s = _stack(np.random.default_rng(1))
    ours = facesynth.smooth(s[3], sigma=(0.0, 1.2, 1.2))
    assert np.abs(ours - ndimage.gaussian_filter(s[3].astype(np.float64), 1.2)).max() <= 1e-5
    # The paper's T x n x m window: sigma (size - 1) / 4, cut at 2 sigma.
    ours = facesynth.smooth(s, window=(5, 9, 9))
    ref = ndimage.gaussian_filter(s.astype(np.float64), (1.0, 2.0, 2.0), truncate=2.0)
    assert np.abs(ours - ref).max() <= 1e-5


def _talking(t_len=24, h=128, w=160, seed=3):
    """Truth: a smooth face-like surface with lips whose opening changes over time, and the
    same with 0.4 mm noise and 2% dropouts. The map spans the head as a real one does: the
    mouth is 15% of its width, and opens by up to 5 px (about 10 mm) in 12 frames (half a
    second); the lips' edges and the mouth opening are steps about 1 px wide."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    face = 100 + 12 * np.exp(-((x - w / 2) ** 2 + (y - h / 3) ** 2) / 300.0) - 0.003 * (x - w / 2) ** 2
    truth, lips_all = [], []
    for t in range(t_len):
        opening = 2.5 + 2.5 * np.sin(2 * np.pi * t / 12)  # half-height of the mouth, px
        r = np.hypot((x - w / 2) / 2.0, (y - 0.7 * h))
        lips = 3.0 / (1 + np.exp((r - 7) / 0.5))  # lips, 3 mm proud, ~1 px edge
        cavity = (np.abs(y - 0.7 * h) < opening) & (np.abs(x - w / 2) < 11)
        d = face + lips
        d[cavity] -= 8.0
        truth.append(d)
        lips_all.append(lips)
    truth_a = np.array(truth, np.float32)
    noisy = truth_a + rng.normal(0, 0.4, truth_a.shape).astype(np.float32)
    noisy[rng.random(truth_a.shape) < 0.02] = np.nan
    return truth_a, noisy, np.array(lips_all)


def test_noise_is_removed_and_lip_edges_are_kept():
    truth, noisy, lips = _talking()
    out = facesynth.smooth(noisy, sigma=(1.0, 0.8, 0.8))
    valid = np.isfinite(noisy)
    assert np.isfinite(out).all()  # dropouts are filled by their neighbours in space and time
    rmse_noisy = np.sqrt(np.mean((noisy - truth)[valid] ** 2))
    rmse_out = np.sqrt(np.mean((out - truth) ** 2))
    assert rmse_out <= 0.6 * rmse_noisy, (rmse_out, rmse_noisy)
    # The edge band: pixels within 2 px of a step of the truth (lip ring and mouth opening).
    grad = np.hypot(*np.gradient(truth, axis=(1, 2)))
    band = ndimage.binary_dilation(grad > 1.0, structure=np.ones((1, 5, 5), bool))
    edge_out = np.sqrt(np.mean((out - truth)[band] ** 2))
    # Stated bound: a linear Gaussian spreads the 8 mm step of the mouth opening, so within
    # 2 px of the lip and mouth edges (2% of the pixels) the RMSE may rise, but to at most
    # 1.5 mm (under a fifth of the step); elsewhere it falls by at least two thirds; and the
    # lips keep 90% of their height.
    assert edge_out <= 1.5, edge_out
    assert np.sqrt(np.mean((out - truth)[~band] ** 2)) <= rmse_noisy / 3
    ring = lips > 2.9
    assert np.mean(out[ring] - (truth[ring] - lips[ring])) >= 0.9 * np.mean(lips[ring])


def test_nan_awareness_and_weights():
    s = np.full((3, 20, 20), 50.0, np.float32)
    s[:, 5:15, 5:15] = 60.0
    s[1, 8:12, 8:12] = np.nan  # a hole surrounded by data: filled from it
    s[:, :, :2] = np.nan  # a region without data: stays NaN
    out = facesynth.smooth(s, sigma=(1.0, 1.0, 1.0))
    assert np.isfinite(out[1, 8:12, 8:12]).all() and np.allclose(out[1, 9:11, 9:11], 60.0, atol=0.05)
    assert np.isnan(out[:, :, 0]).all()
    # NaN never leaks, and zero weight is the same as no data.
    w = np.isfinite(s).astype(np.float32)
    filled = np.nan_to_num(s, nan=-1e6)
    assert np.array_equal(facesynth.smooth(filled, sigma=1.0, weights=w), out, equal_nan=True)
    # A weight down-weights a sample.
    s2 = np.full((1, 9, 9), 10.0, np.float32)
    s2[0, 4, 4] = 20.0
    w2 = np.ones_like(s2)
    w2[0, 4, 4] = 0.0
    assert np.allclose(facesynth.smooth(s2, sigma=1.0, weights=w2), 10.0)


def test_bad_input():
    s = np.ones((2, 8, 8), np.float32)
    with pytest.raises(ValueError, match="stack"):
        facesynth.smooth(np.ones((2, 2, 2, 2), np.float32), sigma=1.0)
    with pytest.raises(ValueError, match="stack"):
        facesynth.smooth(s.astype(np.int32), sigma=1.0)
    with pytest.raises(ValueError, match="all NaN"):
        facesynth.smooth(np.full_like(s, np.nan), sigma=1.0)
    with pytest.raises(ValueError, match="sigma"):
        facesynth.smooth(s, sigma=(-1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="sigma, window"):
        facesynth.smooth(s, sigma=1.0, window=(3, 3, 3))
    with pytest.raises(ValueError, match="window"):
        facesynth.smooth(s, window=(2, 3, 3))
    with pytest.raises(ValueError, match="weights"):
        facesynth.smooth(s, sigma=1.0, weights=np.ones((2, 8, 7), np.float32))
    with pytest.raises(ValueError, match="mode"):
        facesynth.smooth(s, sigma=1.0, mode="constant")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="inf"):
        facesynth.smooth(np.full_like(s, np.inf), sigma=1.0)
    one_inf = s.copy()
    one_inf[1, 3, 5] = -np.inf
    with pytest.raises(ValueError, match="inf"):
        facesynth.smooth(one_inf, sigma=1.0)
    negative = np.ones_like(s)
    negative[0, 7, 7] = -0.5
    with pytest.raises(ValueError, match="weights"):
        facesynth.smooth(s, sigma=1.0, weights=negative)
    with pytest.raises(ValueError, match="weights"):
        facesynth.smooth(s, sigma=1.0, weights=np.full_like(s, np.nan))


def test_out_buffer():
    _, noisy, _ = _talking(t_len=5, h=40, w=48)
    fresh = facesynth.smooth(noisy, sigma=(1.0, 1.5, 1.5))
    buf = np.full_like(noisy, 7.0)
    got = facesynth.smooth(noisy, sigma=(1.0, 1.5, 1.5), out=buf)
    assert got is buf and np.array_equal(buf, fresh, equal_nan=True)
    single = np.empty(noisy.shape[1:], np.float32)
    assert facesynth.smooth(noisy[2], sigma=1.0, out=single) is single
    assert np.array_equal(single, facesynth.smooth(noisy[2], sigma=1.0), equal_nan=True)
    with pytest.raises(ValueError, match="out"):
        facesynth.smooth(noisy, sigma=1.0, out=np.empty(noisy.shape, np.float64))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="out"):
        facesynth.smooth(noisy, sigma=1.0, out=np.empty((5, 40, 47), np.float32))
    with pytest.raises(ValueError, match="out"):
        facesynth.smooth(noisy, sigma=1.0, out=noisy)
    w = np.ones_like(noisy)
    with pytest.raises(ValueError, match="out"):
        facesynth.smooth(noisy, sigma=1.0, weights=w, out=w)


def test_bitwise_identical_for_any_thread_count():
    _, noisy, _ = _talking(t_len=9)
    outs = []
    try:
        for n in (1, 2):
            facesynth.set_num_threads(n)
            outs.append(facesynth.smooth(noisy, sigma=(1.0, 1.5, 1.5)))
    finally:
        facesynth.set_num_threads(0)
    assert np.array_equal(outs[0], outs[1], equal_nan=True)


def test_bench_size_output_bits_are_pinned():
    """The benchmark's (50, 512, 512) stack (5% NaN, and without NaN), fresh and into out=,
    and a small odd-sized stack at other sigmas: SHA-1s of the outputs recorded before the
    speed work on the kernel (which must not change a bit), on 1 and 2 threads."""
    rng = np.random.default_rng(1)
    shape = (50, 512, 512)
    clean = (100 + rng.normal(0, 0.5, shape)).astype(np.float32)
    holed = clean.copy()
    holed[rng.random(shape) < 0.05] = np.nan
    small = holed[:17, :301, :203].copy()
    sha = lambda a: hashlib.sha1(a.tobytes()).hexdigest()  # noqa: E731
    cases = [
        (holed, (1.0, 1.5, 1.5), "94619421d8a8a19d8e3a79390917e4109bc60fee"),
        (clean, (1.0, 1.5, 1.5), "a6c2357b11e0322bfb3de644d51576f189165a99"),
        (small, (0.0, 2.0, 0.7), "3384187f55db281ff7ce3ddd15d102f0a0962ad7"),
        (small, (2.5, 0.0, 1.0), "b5763a522702a387e447e5fb5fe6b1f8a4247166"),
        (small, (0.6, 3.1, 3.1), "0fa4bd298d284f6cd01914ad30e71ffdae2a57d0"),
    ]
    out = np.empty_like(holed)
    try:
        for n in (1, 2):
            facesynth.set_num_threads(n)
            for stack, sigma, digest in cases:
                assert sha(facesynth.smooth(stack, sigma=sigma)) == digest, (n, sigma)
            out.fill(7.0)
            facesynth.smooth(holed, sigma=(1.0, 1.5, 1.5), out=out)
            assert sha(out) == cases[0][2], n
    finally:
        facesynth.set_num_threads(0)


@pytest.mark.parametrize("width", [208, 512])
def test_output_layouts_give_the_same_bits(width):
    """The temporal pass writes contiguous outputs itself (from each row's first vector
    boundary on) and other layouts through a row buffer: outputs at several offsets from a
    64-byte boundary, and a strided one, are bitwise the fresh output."""
    rng = np.random.default_rng(5)
    stack = (100 + rng.normal(0, 0.5, (10, 40, width))).astype(np.float32)
    stack[rng.random(stack.shape) < 0.05] = np.nan
    want = facesynth.smooth(stack, sigma=(1.0, 1.5, 1.5))
    n = stack.size
    for shift in (0, 1, 5, 12):
        raw = np.full(n + 16, 3.0, np.float32)
        out = raw[shift : shift + n].reshape(stack.shape)
        facesynth.smooth(stack, sigma=(1.0, 1.5, 1.5), out=out)
        assert np.array_equal(out, want, equal_nan=True), shift
        assert (raw[:shift] == 3.0).all() and (raw[shift + n :] == 3.0).all()
    wide = np.full(stack.shape[:2] + (width + 3,), 3.0, np.float32)
    facesynth.smooth(stack, sigma=(1.0, 1.5, 1.5), out=wide[..., 1 : width + 1])
    assert np.array_equal(wide[..., 1 : width + 1], want, equal_nan=True)
    assert (wide[..., 0] == 3.0).all() and (wide[..., width + 1 :] == 3.0).all()
    # And the clean path (no weight channel), against scipy.
    clean = np.nan_to_num(stack, nan=100.0)
    exact = ndimage.gaussian_filter(clean.astype(np.float64), (1.0, 1.5, 1.5), truncate=4.0)
    assert np.abs(facesynth.smooth(clean, sigma=(1.0, 1.5, 1.5)) - exact).max() <= 1e-5


def test_filter_video_and_command(tmp_path):
    import temporal_truth as tt
    from facesynth.cli import main
    from test_register import NOISE, make_video

    motions = [np.eye(4)] * 5
    make_video(tmp_path / "clip", motions, shape=(64, 80))
    raw = facesynth.Video3D.load(tmp_path / "clip")
    D_true = tt.cast(np.eye(4), raw.shape)
    raw_err = np.sqrt(np.nanmean([(raw.displacement(i) - D_true) ** 2 for i in range(5)]))
    assert main(["filter", str(tmp_path / "clip"), "--sigma", "1,1,1", "--quiet"]) == 0
    video = facesynth.Video3D.load(tmp_path / "clip")
    stack = np.stack([video.displacement(i) for i in range(5)])
    inner = np.isfinite(D_true)
    inner[:3] = inner[-3:] = False
    inner[:, :3] = inner[:, -3:] = False
    assert np.isfinite(stack[:, inner]).all()  # holes filled
    err = np.sqrt(np.mean((stack[:, inner] - D_true[inner]) ** 2))
    assert err <= 0.6 * raw_err and raw_err > 0.8 * NOISE
    assert np.isfinite(video.texture(2)[inner]).all()
    entry = video.provenance[-1]
    assert entry["stage"] == "filter" and entry["settings"]["sigma"] == [1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="window"):
        facesynth.filter_video(video, window=(2, 3, 3))
