"""Hole filling by moving least squares (§3.2, Wang & Oliveira): holes cut from ray-cast truth
maps, against cv2.inpaint (TELEA and NS); no step at the hole boundary; texture holes;
which holes are filled; bad input; thread-count independence."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import temporal_truth as tt

import facesynth

SHAPE = (128, 160)


def _holes(shape):
    h, w = shape
    y, x = np.mgrid[0:h, 0:w]
    holes = np.zeros(shape, bool)
    holes |= (y - 40) ** 2 + (x - 60) ** 2 < 7**2  # round, on the brow and eye
    holes |= (np.abs(y - 75) < 3) & (np.abs(x - 95) < 14)  # long, across the cheek
    holes |= ((y - 60) / 5.0) ** 2 + ((x - 94) / 6.0) ** 2 < 1  # on the side of the nose
    holes |= (y - 100) ** 2 + (x - 40) ** 2 < 4**2  # small
    return holes


@pytest.fixture(scope="module")
def truth():
    D, material = tt.cast(np.eye(4), SHAPE, material=True)
    # A smooth colour pattern fixed to the head (linear RGB).
    m = material.astype(np.float64)
    tex = np.stack(
        [0.5 + 0.3 * np.sin(m[..., 0] / 17.0), 0.4 + 0.2 * np.cos(m[..., 1] / 13.0), 0.3 + 0.1 * np.sin(m[..., 2] / 7.0)],
        axis=-1,
    ).astype(np.float32)
    assert np.isfinite(D).all()
    return D, tex


def _inpaint(D, holes, flags):
    lo = float(np.nanmin(D))
    src = np.nan_to_num(D - lo, nan=0.0).astype(np.float32)  # float32 keeps full precision
    return cv2.inpaint(src, holes.astype(np.uint8), 5, flags) + lo


def test_rmse_at_most_half_of_cv2_inpaint(truth):
    D, _ = truth
    holes = _holes(SHAPE)
    holed = D.copy()
    holed[holes] = np.nan
    ours = facesynth.fill_holes(holed)
    assert np.isfinite(ours).all()
    assert np.array_equal(ours[~holes], D[~holes])  # data is never touched
    rmse = np.sqrt(np.mean((ours - D)[holes] ** 2))
    for flags in (cv2.INPAINT_TELEA, cv2.INPAINT_NS):
        theirs = _inpaint(holed, holes, flags)
        rmse_cv = np.sqrt(np.mean((theirs - D)[holes] ** 2))
        assert rmse <= 0.5 * rmse_cv, (flags, rmse, rmse_cv)
    assert rmse < 0.1


def test_no_step_at_the_hole_boundary(truth):
    D, _ = truth
    holes = _holes(SHAPE)
    holed = D.copy()
    holed[holes] = np.nan
    ours = facesynth.fill_holes(holed).astype(np.float64)
    Dd = D.astype(np.float64)
    steps, natural = [], []
    for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        q_in = np.roll(holes, (dy, dx), axis=(0, 1))
        pairs = holes & ~q_in  # p in a hole, its neighbour q outside
        q = (np.roll(ours, (dy, dx), axis=(0, 1)), np.roll(Dd, (dy, dx), axis=(0, 1)))
        steps.append(((ours - q[0]) - (Dd - q[1]))[pairs])
        natural.append(np.abs(Dd - q[1])[pairs])
    step = np.abs(np.concatenate(steps))
    # Across the boundary the filled surface changes as the true one does. Stated bound:
    # the mismatch is at most 0.2 mm anywhere (the worst is on the side of the nose, where the
    # surface itself changes by mm per pixel), a tenth of cv2.inpaint's, and typically under
    # a tenth of the surface's own change between neighbours.
    assert step.max() < 0.2, step.max()
    for flags in (cv2.INPAINT_TELEA, cv2.INPAINT_NS):
        theirs = _inpaint(holed, holes, flags).astype(np.float64)
        their_step = max(
            np.abs((theirs - np.roll(theirs, s, axis=(0, 1))) - (Dd - np.roll(Dd, s, axis=(0, 1))))[holes & ~np.roll(holes, s, axis=(0, 1))].max()
            for s in ((0, 1), (1, 0), (0, -1), (-1, 0))
        )
        assert step.max() <= 0.1 * their_step, (flags, step.max(), their_step)
    assert np.median(step) < 0.1 * np.median(np.concatenate(natural))


def test_texture_holes_are_filled(truth):
    D, tex = truth
    holes = _holes(SHAPE)
    holed = D.copy()
    holed[holes] = np.nan
    tex_holed = tex.copy()
    tex_holed[holes] = np.nan
    extra = np.zeros(SHAPE, bool)
    extra[20:24, 100:108] = True  # a colour-only hole
    tex_holed[extra] = np.nan
    d_out, t_out = facesynth.fill_holes(holed, texture=tex_holed)
    assert np.isfinite(d_out).all() and np.isfinite(t_out).all()
    where = holes | extra
    rmse = np.sqrt(np.mean((t_out - tex)[where] ** 2))
    src = np.clip(np.nan_to_num(tex_holed, nan=0.0) * 255 + 0.5, 0, 255).astype(np.uint8)
    theirs = cv2.inpaint(src, where.astype(np.uint8), 5, cv2.INPAINT_TELEA).astype(np.float32) / 255
    rmse_cv = np.sqrt(np.mean((theirs - tex)[where] ** 2))
    assert rmse <= 0.5 * rmse_cv, (rmse, rmse_cv)
    assert np.array_equal(t_out[~where], tex[~where])


def test_which_holes_are_filled():
    y, x = np.mgrid[0:30, 0:40].astype(np.float32)
    D = 100 + 0.2 * x + 0.1 * y
    D[0:3, 10:14] = np.nan  # open to the border: the outside, not a hole
    D[10:14, 10:14] = np.nan  # a 16-pixel hole
    D[20:22, 30:31] = np.nan  # a 2-pixel hole
    out = facesynth.fill_holes(D)
    assert np.isnan(out[0:3, 10:14]).all() and np.isfinite(out[10:22]).all()
    assert np.isnan(facesynth.fill_holes(D, max_hole=4)[10:14, 10:14]).all()
    region = np.zeros(D.shape, bool)
    region[0:3, 10:14] = True
    out = facesynth.fill_holes(D, mask=region)
    assert np.allclose(out[0:3, 10:14], (100 + 0.2 * x + 0.1 * y)[0:3, 10:14], atol=1e-3)
    assert np.isnan(out[10:14, 10:14]).all()  # outside the region: left
    planes = facesynth.fill_holes(D, degree=1)
    assert np.allclose(planes[10:14, 10:14], (100 + 0.2 * x + 0.1 * y)[10:14, 10:14], atol=1e-3)


def test_bad_input():
    D = np.ones((10, 10), np.float32)
    with pytest.raises(ValueError, match="displacement"):
        facesynth.fill_holes(np.ones((2, 3, 4), np.float32))
    with pytest.raises(ValueError, match="all NaN"):
        facesynth.fill_holes(np.full((10, 10), np.nan, np.float32))
    with pytest.raises(ValueError, match="texture"):
        facesynth.fill_holes(D, texture=np.ones((10, 9, 3), np.float32))
    with pytest.raises(ValueError, match="mask"):
        facesynth.fill_holes(D, mask=np.ones((10, 10), np.uint8))
    with pytest.raises(ValueError, match="degree"):
        facesynth.fill_holes(D, degree=3)
    with pytest.raises(ValueError, match="ring"):
        facesynth.fill_holes(D, ring=0)


def test_bitwise_identical_for_any_thread_count(truth):
    D, tex = truth
    holed = D.copy()
    holed[_holes(SHAPE)] = np.nan
    outs = []
    try:
        for n in (1, 2):
            facesynth.set_num_threads(n)
            outs.append(facesynth.fill_holes(holed, texture=tex))
    finally:
        facesynth.set_num_threads(0)
    for a, b in zip(*outs):
        assert np.array_equal(a, b, equal_nan=True)
