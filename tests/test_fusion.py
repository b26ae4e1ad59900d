"""fuse_maps against a numpy transcription of the paper's equation 1."""

import numpy as np
import pytest

import facesynth
from facesynth import fuse_maps


def _maps(rng, k=3, shape=(40, 50)):
    d = rng.uniform(80, 120, (k, *shape)).astype(np.float32)
    w = rng.uniform(0, 1, (k, *shape)).astype(np.float32)
    d[rng.uniform(size=d.shape) < 0.3] = np.nan
    w[rng.uniform(size=w.shape) < 0.1] = 0.0
    d[:, :5, :5] = np.nan  # no map has data here
    return d, w


def _reference(d, w, combine):
    has = np.isfinite(d) & (w > 0)
    wk = np.where(has, w, 0.0).astype(np.float64)
    total = wk.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        weights = wk / total  # eq. 1: w_p normalised to sum to 1 over the maps with data
        fused = np.sum(weights * np.where(has, d, 0.0), axis=0)
    fused[total == 0] = np.nan
    conf = wk.max(0) if combine == "max" else np.minimum(total, 1.0)
    return fused, conf


@pytest.mark.parametrize("combine", ["max", "sum"])
def test_fusion_matches_equation_1(combine):
    rng = np.random.default_rng(0)
    d, w = _maps(rng)
    D, W = fuse_maps(d, w, combine=combine)
    ref_d, ref_w = _reference(d, w, combine)
    assert D.dtype == np.float32 and D.shape == d.shape[1:]
    np.testing.assert_array_equal(np.isnan(D), np.isnan(ref_d))
    np.testing.assert_allclose(D, ref_d, rtol=1e-6, equal_nan=True)
    np.testing.assert_allclose(W, ref_w, rtol=1e-6)
    assert np.all(W[:5, :5] == 0) and np.all(np.isnan(D[:5, :5]))


def test_sequences_and_stacks_agree():
    rng = np.random.default_rng(1)
    d, w = _maps(rng)
    a = fuse_maps(d, w)
    b = fuse_maps(list(d), [x.astype(np.float64) for x in w])
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_single_map_is_itself():
    rng = np.random.default_rng(2)
    d, w = _maps(rng, k=1)
    D, W = fuse_maps(d, w)
    has = np.isfinite(d[0]) & (w[0] > 0)
    np.testing.assert_array_equal(D[has], d[0][has])
    assert np.all(np.isnan(D[~has]))


def test_bad_input_is_refused():
    d = np.zeros((2, 4, 4), np.float32)
    with pytest.raises(ValueError, match="confidences"):
        fuse_maps(d, np.zeros((2, 4, 5), np.float32))
    with pytest.raises(ValueError, match="displacements"):
        fuse_maps([np.zeros((4, 4)), np.zeros((4, 5))], [np.zeros((4, 4))] * 2)
    with pytest.raises(ValueError, match="displacements"):
        fuse_maps(np.zeros((4, 4)), np.zeros((4, 4)))
    with pytest.raises(ValueError, match="displacements"):
        fuse_maps([], [])
    with pytest.raises(ValueError, match="confidences"):
        fuse_maps(d, np.full((2, 4, 4), 1.5, np.float32))
    with pytest.raises(TypeError, match="displacements"):
        fuse_maps(d.astype(bool), d)
    with pytest.raises(ValueError, match="combine"):
        fuse_maps(d, d, combine="mean")


def test_bitwise_identical_for_any_thread_count():
    rng = np.random.default_rng(3)
    d, w = _maps(rng, k=4, shape=(300, 301))
    out = []
    try:
        for n in (1, 2):
            facesynth.set_num_threads(n)
            D, W = fuse_maps(d, w)
            out.append(D.tobytes() + W.tobytes())
    finally:
        facesynth.set_num_threads(0)
    assert out[0] == out[1]
