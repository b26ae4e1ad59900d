"""Colour response correction and blending of per-camera texture maps (paper §2.2).

Each camera of the rig has its own colour response. As in the paper, a linear gain and offset
per side camera and per channel is fitted on the overlap of its texture map with the central
camera's, and applied before the views are blended. The fit is robust and symmetric:

- robust: iteratively reweighted with Tukey's biweight on the residuals, so pixels where the
  two views disagree for other reasons (a highlight, a small misregistration at an edge, a
  blink between exposures) do not pull the line;
- symmetric (total least squares, orthogonal residuals): both views carry sensor noise, and
  ordinary least squares of one on the other would shrink the gain towards 0 by the ratio of
  noise to texture variance.

It is fitted on block averages (``block`` x ``block`` pixels, only blocks entirely inside the
overlap), which cuts the sensor noise and the effect of sub-pixel misregistration while
keeping the shading range that pins down the line.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray


class ColourResponse(NamedTuple):
    """Per-camera linear colour correction ``corrected = gain * texture + offset``."""

    gain: NDArray[np.float64]
    """(C, 3)."""
    offset: NDArray[np.float64]
    """(C, 3)."""
    samples: NDArray[np.int64]
    """(C,) number of block samples each fit used (0 for the reference camera or a camera
    with too little overlap, which keeps gain 1 and offset 0)."""


def _tls_line(x: NDArray[np.float64], y: NDArray[np.float64], w: NDArray[np.float64]) -> tuple[float, float]:
    sw = w.sum()
    mx, my = (w * x).sum() / sw, (w * y).sum() / sw
    dx, dy = x - mx, y - my
    sxx, syy, sxy = (w * dx * dx).sum() / sw, (w * dy * dy).sum() / sw, (w * dx * dy).sum() / sw
    # Principal direction of the 2x2 covariance: the line that minimises orthogonal distances.
    theta = 0.5 * np.arctan2(2 * sxy, sxx - syy)
    c, s = np.cos(theta), np.sin(theta)
    if abs(c) < 1e-9:
        return 1.0, 0.0
    gain = s / c
    return float(gain), float(my - gain * mx)


def fit_line(
    source: ArrayLike, target: ArrayLike, *, iterations: int = 20, tukey_c: float = 4.685
) -> tuple[float, float]:
    """Robust orthogonal line fit ``target ~ gain * source + offset``.

    Parameters
    ----------
    source, target : array_like, shape (N,)
        Paired samples.
    iterations : int, optional
        Reweighting passes (it stops early once the line settles).
    tukey_c : float, optional
        Tukey's biweight constant, in robust standard deviations of the residual.

    Returns
    -------
    gain, offset : float

    Raises
    ------
    ValueError
        If fewer than 3 finite pairs are given or the lengths differ.

    Examples
    --------
    >>> x = np.linspace(0, 1, 200)
    >>> y = 0.8 * x + 0.05
    >>> y[::10] = 1.0  # outliers
    >>> g, b = fit_line(x, y)
    >>> round(g, 3), round(b, 3)
    (0.8, 0.05)
    """
    x = np.asarray(source, dtype=np.float64).ravel()
    y = np.asarray(target, dtype=np.float64).ravel()
    if x.shape != y.shape:
        raise ValueError(f"target: expected {x.size} values like source, got {y.size}")
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    if x.size < 3:
        raise ValueError(f"source: need at least 3 finite pairs to fit a line, got {x.size}")
    w = np.ones_like(x)
    # Start from a median-based line (Theil-Sen's intercept with a quantile slope), so that
    # the first weights are not set by the outliers.
    lo, hi = np.percentile(x, [25, 75])
    gain = 1.0
    if hi > lo:
        ylo, yhi = np.median(y[x <= lo]), np.median(y[x >= hi])
        xlo, xhi = np.median(x[x <= lo]), np.median(x[x >= hi])
        if xhi > xlo:
            gain = float((yhi - ylo) / (xhi - xlo))
    offset = float(np.median(y - gain * x))
    for _ in range(iterations):
        r = (y - gain * x - offset) / np.sqrt(1 + gain * gain)
        scale = 1.4826 * np.median(np.abs(r - np.median(r)))
        if not scale > 0:
            break
        u = r / (tukey_c * scale)
        w = np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0)
        if np.count_nonzero(w) < 3:
            break
        new_gain, new_offset = _tls_line(x, y, w)
        settled = abs(new_gain - gain) < 1e-7 and abs(new_offset - offset) < 1e-7
        gain, offset = new_gain, new_offset
        if settled:
            break
    return gain, offset


def _blocks(values: NDArray[Any], block: int) -> NDArray[Any]:
    h, w = values.shape[:2]
    hb, wb = h // block, w // block
    v = values[: hb * block, : wb * block]
    return v.reshape(hb, block, wb, block, *values.shape[2:])


def overlap_mask(weight_a: NDArray[np.floating[Any]], weight_b: NDArray[np.floating[Any]], *, min_weight: float = 0.1) -> NDArray[np.bool_]:
    """Pixels two cameras both see well: each weight above ``min_weight`` of its maximum."""
    wa, wb = np.asarray(weight_a), np.asarray(weight_b)
    ta = min_weight * float(wa.max(initial=0.0))
    tb = min_weight * float(wb.max(initial=0.0))
    return np.asarray((wa > max(ta, 0.0)) & (wb > max(tb, 0.0)))


def fit_colour_response(
    textures: ArrayLike,
    weights: ArrayLike,
    *,
    reference: int,
    min_weight: float = 0.1,
    block: int = 4,
    min_samples: int = 50,
) -> ColourResponse:
    """Gain and offset per camera and channel that match each camera to ``reference``.

    Parameters
    ----------
    textures : array_like, float, shape (C, H, W, 3)
        Each camera's texture map, linear RGB.
    weights : array_like, float, shape (C, H, W)
        Each camera's blending weight (0 where it sees nothing).
    reference : int
        The camera the others are matched to (the central one).
    min_weight : float, optional
        Overlap pixels are those where both weights exceed this fraction of their maximum.
    block : int, optional
        Side of the square blocks averaged before fitting (1: individual pixels).
    min_samples : int, optional
        A camera with fewer overlap blocks keeps gain 1, offset 0.

    Returns
    -------
    ColourResponse
        ``gain`` and ``offset`` (C, 3): ``gain * texture + offset`` matches the reference.

    Raises
    ------
    ValueError
        If the shapes do not agree or ``reference`` is out of range.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> t = rng.uniform(0.1, 0.8, (1, 32, 32, 3)).repeat(2, 0)
    >>> t[1] = (t[1] - 0.02) / 1.25  # camera 1 is darker
    >>> fit = fit_colour_response(t, np.ones((2, 32, 32)), reference=0, block=1)
    >>> fit.gain[1].round(3).tolist(), fit.offset[1].round(3).tolist()
    ([1.25, 1.25, 1.25], [0.02, 0.02, 0.02])
    """
    T = np.asarray(textures, dtype=np.float32)
    Wt = np.asarray(weights, dtype=np.float32)
    if T.ndim != 4 or T.shape[-1] != 3:
        raise ValueError(f"textures: expected shape (C, H, W, 3), got {T.shape}")
    if Wt.shape != T.shape[:3]:
        raise ValueError(f"weights: expected shape {T.shape[:3]} (C, H, W), got {Wt.shape}")
    n = T.shape[0]
    if not 0 <= int(reference) < n:
        raise ValueError(f"reference: expected a camera index in 0..{n - 1}, got {reference}")
    if block < 1:
        raise ValueError(f"block: must be >= 1, got {block}")
    gain = np.ones((n, 3))
    offset = np.zeros((n, 3))
    samples = np.zeros(n, dtype=np.int64)
    ref = int(reference)
    for p in range(n):
        if p == ref:
            continue
        both = overlap_mask(Wt[p], Wt[ref], min_weight=min_weight)
        full = _blocks(both, block).all(axis=(1, 3))
        if np.count_nonzero(full) < min_samples:
            continue
        src = _blocks(T[p], block).mean(axis=(1, 3), dtype=np.float64)[full]
        dst = _blocks(T[ref], block).mean(axis=(1, 3), dtype=np.float64)[full]
        for ch in range(3):
            gain[p, ch], offset[p, ch] = fit_line(src[:, ch], dst[:, ch])
        samples[p] = src.shape[0]
    return ColourResponse(gain, offset, samples)


def apply_colour_response(textures: ArrayLike, response: ColourResponse) -> NDArray[np.float32]:
    """``gain * texture + offset`` for each camera, (C, H, W, 3) float32."""
    T = np.asarray(textures, dtype=np.float32)
    g = response.gain.astype(np.float32)[:, None, None, :]
    b = response.offset.astype(np.float32)[:, None, None, :]
    return np.asarray(T * g + b, dtype=np.float32)


def blend_textures(textures: ArrayLike, weights: ArrayLike) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The weight-normalised sum of per-camera textures.

    Parameters
    ----------
    textures : array_like, float, shape (C, H, W, 3)
    weights : array_like, float, shape (C, H, W)
        Non-negative.

    Returns
    -------
    texture : ndarray, float32, shape (H, W, 3)
        NaN where no camera contributes.
    total : ndarray, float32, shape (H, W)
        The sum of the weights.

    Examples
    --------
    >>> t = np.stack([np.zeros((1, 2, 3)), np.ones((1, 2, 3))])
    >>> w = np.array([[[1.0, 0.0]], [[3.0, 0.0]]])
    >>> tex, total = blend_textures(t, w)
    >>> tex[0, 0].tolist(), bool(np.isnan(tex[0, 1, 0])), total.tolist()
    ([0.75, 0.75, 0.75], True, [[4.0, 0.0]])
    """
    T = np.asarray(textures, dtype=np.float32)
    Wt = np.asarray(weights, dtype=np.float32)
    if T.ndim != 4 or T.shape[-1] != 3:
        raise ValueError(f"textures: expected shape (C, H, W, 3), got {T.shape}")
    if Wt.shape != T.shape[:3]:
        raise ValueError(f"weights: expected shape {T.shape[:3]} (C, H, W), got {Wt.shape}")
    if np.any(Wt < 0):
        raise ValueError("weights: must be non-negative")
    total = Wt.sum(axis=0)
    num = np.einsum("chw,chwk->hwk", Wt, np.where(Wt[..., None] > 0, T, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        out = num / total[..., None]
    out[total <= 0] = np.nan
    return out.astype(np.float32), total.astype(np.float32)
