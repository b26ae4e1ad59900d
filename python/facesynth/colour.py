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

Vignetting: given where each map pixel lands in each image (``radius2``, the squared
distance from the principal point in units of the half diagonal, as
:func:`facesynth.build.project_texture` returns it with ``return_radius=True``), each
camera's relative illumination ``V(r2) = 1 + a r2`` is fitted too, the reference camera's
included: the same surface point is seen at different image radii by two cameras, so the
ratio of their values across the overlap pins down both fall-offs. Its linearisation

    y (1 + a_ref r2_ref) = g x (1 + a_side r2_side) + b (1 + a_ref r2_ref)

is solved by robust least squares jointly over every side camera and channel (one ``a`` per
camera), then gain and offset are refitted as above on the de-vignetted values. The
corrected texture is ``gain * T / V(r2) + offset``. This is only well posed when the overlap
is seen at clearly different radii by the two cameras: where ``r2_side`` and ``r2_ref`` are
nearly proportional over the overlap (units aimed at the same point from either side), only
a combination of the coefficients is determined, the gains absorb the rest, and the
individual ``a`` are not to be trusted.

What such a rig does determine is each side camera's vignetting *relative* to the
reference's (``vignetting="relative"``): with the reference's ``a`` held at 0, the side's
``V(r2_side)`` takes up the ratio of the two fall-offs over the overlap, which a constant
gain cannot (on the virtual rig, units whose strengths differ by 0.1 leave a 1.5% trend
across the overlap). It is fitted per channel as ``ref = g x + h r2_side x + b`` by
Tukey-reweighted least squares, ``a = -h / g`` (the median over channels), then gain and
offset are refitted on ``x / V``. The reference camera's own fall-off stays in the blend.

View-dependent shading (``shading=True``): with the lights by the cameras, a surface seen at
a grazing angle is darker in that camera than in one that faces it, a difference no
per-camera gain can take up (the two cameras' view angles vary independently over the
overlap). Each sample is divided by ``1 - s (1 - cos)``, cos that of its view angle in its
camera, with one ``s`` for the rig found by a one-dimensional search that minimises the
robust scatter of the overlap about the fitted lines (on the virtual rig it removes half of
the remaining disagreement). The texture kernel takes it out as it samples
(:func:`facesynth.build.project_texture` with ``shading=s``).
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
    vignetting: NDArray[np.float64] | None = None
    """(C, P) coefficients ``a1..aP`` of ``V(r2) = 1 + a1 r2 + ... + aP r2^P`` per camera,
    or None for no vignetting model."""
    shading: float = 0.0
    """The view-dependent shading ``s`` the gains and offsets were fitted after: textures
    divided by ``1 - s (1 - cos)`` (0: none; see the module notes)."""

    def vignetting_coefficients(self) -> NDArray[np.float64]:
        """``vignetting`` as a (C, P) array, (C, 0) when there is none."""
        if self.vignetting is None:
            return np.zeros((len(self.gain), 0))
        return np.asarray(self.vignetting, dtype=np.float64).reshape(len(self.gain), -1)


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


class OverlapSamples(NamedTuple):
    """Block means over one side camera's overlap with the reference camera."""

    side: NDArray[np.float64]
    """(n, 3) the side camera's values."""
    reference: NDArray[np.float64]
    """(n, 3) the reference camera's values."""
    side_radius2: NDArray[np.float64] | None
    """(n,) the side camera's squared image radius, or None."""
    reference_radius2: NDArray[np.float64] | None
    """(n,) the reference camera's squared image radius, or None."""
    side_cosine: NDArray[np.float64] | None = None
    """(n,) the cosine of the side camera's view angle, or None."""
    reference_cosine: NDArray[np.float64] | None = None
    """(n,) the cosine of the reference camera's view angle, or None."""

    def unshaded(self, shading: float) -> OverlapSamples:
        """The values with the view shading ``1 - shading (1 - cos)`` divided out (as they
        are when there are no cosines or ``shading`` is 0)."""
        if shading == 0 or self.side_cosine is None or self.reference_cosine is None:
            return self
        side = self.side / (1 - shading * (1 - self.side_cosine))[:, None]
        ref = self.reference / (1 - shading * (1 - self.reference_cosine))[:, None]
        return self._replace(side=side, reference=ref)

    @staticmethod
    def concatenate(parts: list[OverlapSamples]) -> OverlapSamples:
        """The samples of several frames together."""
        if not parts:
            return OverlapSamples(np.zeros((0, 3)), np.zeros((0, 3)), None, None)
        radii = all(p.side_radius2 is not None and p.reference_radius2 is not None for p in parts)
        cosines = all(p.side_cosine is not None and p.reference_cosine is not None for p in parts)
        return OverlapSamples(
            np.concatenate([p.side for p in parts]),
            np.concatenate([p.reference for p in parts]),
            np.concatenate([p.side_radius2 for p in parts]) if radii else None,  # type: ignore[misc]
            np.concatenate([p.reference_radius2 for p in parts]) if radii else None,  # type: ignore[misc]
            np.concatenate([p.side_cosine for p in parts]) if cosines else None,  # type: ignore[misc]
            np.concatenate([p.reference_cosine for p in parts]) if cosines else None,  # type: ignore[misc]
        )


def _check_maps(textures: ArrayLike, weights: ArrayLike, radius2: ArrayLike | None) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32] | None]:
    T = np.asarray(textures, dtype=np.float32)
    Wt = np.asarray(weights, dtype=np.float32)
    if T.ndim != 4 or T.shape[-1] != 3:
        raise ValueError(f"textures: expected shape (C, H, W, 3), got {T.shape}")
    if Wt.shape != T.shape[:3]:
        raise ValueError(f"weights: expected shape {T.shape[:3]} (C, H, W), got {Wt.shape}")
    R = None
    if radius2 is not None:
        R = np.asarray(radius2, dtype=np.float32)
        if R.shape != T.shape[:3]:
            raise ValueError(f"radius2: expected shape {T.shape[:3]} (C, H, W), got {R.shape}")
    return T, Wt, R


def overlap_samples(
    textures: ArrayLike,
    weights: ArrayLike,
    radius2: ArrayLike | None = None,
    *,
    reference: int,
    min_weight: float = 0.1,
    block: int = 4,
    cosine: ArrayLike | None = None,
) -> list[OverlapSamples | None]:
    """Block means of every camera and the reference over their overlap (blocks entirely
    inside it), the samples :func:`fit_colour_response` fits; None for the reference.

    Parameters
    ----------
    textures, weights, radius2
        As in :func:`fit_colour_response`.
    cosine : array_like, float, shape (C, H, W), optional
        Each seen point's view cosine per camera (for the shading fit).
    reference : int
    min_weight, block
        As in :func:`fit_colour_response`.

    Returns
    -------
    list of OverlapSamples or None, one per camera
    """
    T, Wt, R = _check_maps(textures, weights, radius2)
    cos = None
    if cosine is not None:
        _, _, cos = _check_maps(textures, weights, cosine)
    n = T.shape[0]
    if not 0 <= int(reference) < n:
        raise ValueError(f"reference: expected a camera index in 0..{n - 1}, got {reference}")
    if block < 1:
        raise ValueError(f"block: must be >= 1, got {block}")
    ref = int(reference)
    out: list[OverlapSamples | None] = []
    for p in range(n):
        if p == ref:
            out.append(None)
            continue
        both = overlap_mask(Wt[p], Wt[ref], min_weight=min_weight)
        rows, cols = np.nonzero(_blocks(both, block).all(axis=(1, 3)))

        def means(a: NDArray[Any]) -> NDArray[np.float64]:
            # (n, block, block, ...) gathered, then averaged in float64.
            return np.asarray(_blocks(a, block)[rows, :, cols].mean(axis=(1, 2), dtype=np.float64))

        out.append(
            OverlapSamples(
                means(T[p]),
                means(T[ref]),
                None if R is None else means(R[p]),
                None if R is None else means(R[ref]),
                None if cos is None else means(cos[p]),
                None if cos is None else means(cos[ref]),
            )
        )
    return out


def _tukey(r: NDArray[np.float64], c: float = 4.685) -> NDArray[np.float64]:
    scale = 1.4826 * np.median(np.abs(r - np.median(r)))
    if not scale > 0:
        return np.ones_like(r)
    u = r / (c * scale)
    return np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0)


def fit_shading(
    samples: list[OverlapSamples | None], *, reference: int, upper: float = 0.5
) -> float:
    """The view-dependent shading ``s`` of a rig (samples divided by ``1 - s (1 - cos)``):
    the value in ``[0, upper]`` that minimises the summed squared robust scatter (MAD) of
    every side camera's overlap about its fitted lines, per channel. A grid of 0.025 steps,
    then golden-section search around the best. 0 without cosines.

    Parameters
    ----------
    samples : list of OverlapSamples or None
        From :func:`overlap_samples` with ``cosine``.
    reference : int
    upper : float, optional
        The largest shading tried.

    Returns
    -------
    float

    Examples
    --------
    >>> rng = np.random.default_rng(2)
    >>> albedo = rng.uniform(0.1, 0.6, (2000, 3))
    >>> cs, cr = rng.uniform(0.3, 1, 2000), rng.uniform(0.3, 1, 2000)
    >>> side = 0.8 * albedo * (1 - 0.1 * (1 - cs))[:, None] + 0.01
    >>> ref = albedo * (1 - 0.1 * (1 - cr))[:, None]
    >>> s = OverlapSamples(side, ref, None, None, cs, cr)
    >>> round(fit_shading([s, None], reference=1), 2)
    0.1
    """
    usable = [s for p, s in enumerate(samples) if p != reference and s is not None and s.side_cosine is not None and len(s.side) >= 10]
    if not usable:
        return 0.0

    def scatter(shading: float) -> float:
        total = 0.0
        for s in usable:
            u = s.unshaded(shading)
            for k in range(3):
                gain, offset = fit_line(u.side[:, k], u.reference[:, k], iterations=6)
                r = (u.reference[:, k] - gain * u.side[:, k] - offset) / np.sqrt(1 + gain * gain)
                total += float(np.median(np.abs(r - np.median(r)))) ** 2
        return total

    grid = np.arange(0.0, upper + 1e-9, 0.025)
    values = [scatter(float(v)) for v in grid]
    i = int(np.argmin(values))
    lo, hi = float(grid[max(i - 1, 0)]), float(grid[min(i + 1, len(grid) - 1)])
    golden = (np.sqrt(5) - 1) / 2
    a, b = hi - golden * (hi - lo), lo + golden * (hi - lo)
    fa, fb = scatter(a), scatter(b)
    for _ in range(12):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - golden * (hi - lo)
            fa = scatter(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + golden * (hi - lo)
            fb = scatter(b)
    best = 0.5 * (lo + hi)
    return float(best) if scatter(best) <= values[i] else float(grid[i])


def fit_relative_vignetting(
    samples: list[OverlapSamples | None], *, reference: int, iterations: int = 10, limit: float = 0.9
) -> NDArray[np.float64]:
    """Each side camera's vignetting relative to the reference's, ``a`` of ``V(r2) = 1 + a r2``
    in the side camera's image radius with the reference's held at 0 (see the module notes).

    Per side camera and channel, ``ref = g x + h r2_side x + b`` (``x`` the side's values)
    by least squares reweighted with Tukey's biweight; ``a`` is the median over channels of
    ``-h / g``, clipped to ``[-limit, limit]``. Cameras without samples (or radii) get 0.

    Parameters
    ----------
    samples : list of OverlapSamples or None
        From :func:`overlap_samples` with ``radius2`` (one entry per camera).
    reference : int
    iterations : int, optional
        Reweighting passes.
    limit : float, optional
        Bound on the coefficients.

    Returns
    -------
    ndarray, float64, shape (C, 1)

    Examples
    --------
    >>> rng = np.random.default_rng(1)
    >>> x = rng.uniform(0.1, 0.6, (400, 3)); r2 = rng.uniform(0, 0.5, 400)
    >>> ref = 1.2 * x / (1 + 0.1 * r2[:, None]) + 0.02   # the side camera falls off less
    >>> s = OverlapSamples(x, ref, r2, r2)
    >>> float(fit_relative_vignetting([None, s], reference=0)[1, 0].round(2))
    0.1
    """
    out = np.zeros((len(samples), 1))
    for p, s in enumerate(samples):
        if p == reference or s is None or s.side_radius2 is None or len(s.side) < 10:
            continue
        rs = np.asarray(s.side_radius2, dtype=np.float64)
        ratios = []
        for k in range(3):
            x, y = s.side[:, k], s.reference[:, k]
            A = np.stack([x, rs * x, np.ones_like(x)], 1)
            w = np.ones(len(x))
            theta = np.zeros(3)
            for _ in range(iterations):
                sw = np.sqrt(w)
                # einsum normal equations, not BLAS (see fit_vignetting).
                Aw = A * sw[:, None]
                N = np.einsum("ni,nj->ij", Aw, Aw)
                try:
                    theta = np.linalg.solve(N, np.einsum("ni,n->i", Aw, y * sw))
                except np.linalg.LinAlgError:
                    break
                w = _tukey(y - A @ theta)
            if abs(theta[0]) > 1e-6:
                ratios.append(-theta[1] / theta[0])
        out[p, 0] = np.clip(np.median(ratios), -limit, limit) if ratios else 0.0
    return out


def fit_vignetting(
    samples: list[OverlapSamples | None], *, reference: int, iterations: int = 8, limit: float = 0.9
) -> NDArray[np.float64]:
    """Each camera's vignetting coefficient ``a`` of ``V(r2) = 1 + a r2``, from overlap samples.

    Solves ``y = -a_ref r2_ref y + g x + (g a_side) r2_side x + b + (b a_ref) r2_ref`` by
    least squares reweighted with Tukey's biweight, jointly over every side camera and
    channel (``x`` the reference's values, ``y`` the side's), then ``a_side`` is the
    median over channels of ``(g a_side) / g``. Cameras without samples get 0.

    Parameters
    ----------
    samples : list of OverlapSamples or None
        From :func:`overlap_samples` with ``radius2`` (one entry per camera).
    reference : int
    iterations : int, optional
        Reweighting passes.
    limit : float, optional
        Coefficients are clipped to ``[-limit, limit]`` (0.9: 90% fall-off at the corners).

    Returns
    -------
    ndarray, float64, shape (C, 1)
    """
    n = len(samples)
    sides = [p for p, s in enumerate(samples) if s is not None and len(s.side) >= 10 and s.side_radius2 is not None]
    out = np.zeros((n, 1))
    if not sides:
        return out
    # Per (side, channel) equation group o: y = [-r2_ref y, x, r2_side x, 1, r2_ref] .
    # [a_ref, g, g a_side, b, b a_ref]; a_ref is shared. The normal equations are assembled
    # from each group's 5x5 block.
    groups = []
    for p in sides:
        s = samples[p]
        assert s is not None and s.side_radius2 is not None and s.reference_radius2 is not None
        rs, rr = s.side_radius2, s.reference_radius2
        for k in range(3):
            x, y = s.reference[:, k], s.side[:, k]
            groups.append((np.stack([-rr * y, x, rs * x, np.ones_like(x), rr], 1), y))
    m = 1 + 4 * len(groups)
    weights = [np.ones(len(y)) for _, y in groups]
    theta = np.zeros(m)
    for _ in range(iterations):
        N = np.zeros((m, m))
        v = np.zeros(m)
        for o, ((A, y), w) in enumerate(zip(groups, weights)):
            idx = np.r_[0, 1 + 4 * o : 5 + 4 * o]
            Aw = A * w[:, None]
            # einsum, not BLAS: threaded matmul on tall-thin arrays spins on a busy machine.
            N[np.ix_(idx, idx)] += np.einsum("ni,nj->ij", Aw, A)
            v[idx] += np.einsum("ni,n->i", Aw, y)
        try:
            theta = np.linalg.solve(N, v)
        except np.linalg.LinAlgError:
            return out
        for o, (A, y) in enumerate(groups):
            idx = np.r_[0, 1 + 4 * o : 5 + 4 * o]
            weights[o] = _tukey(y - np.einsum("ni,i->n", A, theta[idx]))
    out[reference, 0] = np.clip(theta[0], -limit, limit)
    for j, p in enumerate(sides):
        ratios = [theta[2 + 4 * (3 * j + k)] / theta[1 + 4 * (3 * j + k)] for k in range(3) if abs(theta[1 + 4 * (3 * j + k)]) > 1e-6]
        out[p, 0] = np.clip(np.median(ratios), -limit, limit) if ratios else 0.0
    return out


def fit_response_from_samples(
    samples: list[OverlapSamples | None],
    *,
    reference: int,
    vignetting: bool | str = True,
    shading: bool = False,
    min_samples: int = 50,
) -> ColourResponse:
    """:func:`fit_colour_response` on samples already gathered (e.g. pooled over frames
    with :meth:`OverlapSamples.concatenate`).

    Parameters
    ----------
    samples : list of OverlapSamples or None
        One entry per camera, None for the reference.
    reference : int
    vignetting : bool or {"off", "relative", "joint"}, optional
        Fit the vignetting too (needs samples with radii): every camera's, the reference's
        included (True or "joint", :func:`fit_vignetting`), or each side camera's relative
        to the reference's ("relative", :func:`fit_relative_vignetting`).
    shading : bool, optional
        Fit the view-dependent shading first (:func:`fit_shading`; needs samples with
        cosines) and the rest on the values with it divided out.
    min_samples : int, optional
        A camera with fewer samples keeps gain 1, offset 0 (and takes no part in the
        vignetting fit).

    Returns
    -------
    ColourResponse
    """
    n = len(samples)
    if not 0 <= int(reference) < n:
        raise ValueError(f"reference: expected a camera index in 0..{n - 1}, got {reference}")
    usable: list[OverlapSamples | None] = [s if s is not None and len(s.side) >= min_samples else None for s in samples]
    shade = fit_shading(usable, reference=reference) if shading else 0.0
    usable = [None if s is None else s.unshaded(shade) for s in usable]
    mode = vignetting_mode(vignetting)
    with_radii = any(s is not None and s.side_radius2 is not None for s in usable)
    vig = None
    if mode != "off" and with_radii:
        fit = fit_relative_vignetting if mode == "relative" else fit_vignetting
        vig = fit(usable, reference=reference)
    gain = np.ones((n, 3))
    offset = np.zeros((n, 3))
    count = np.zeros(n, dtype=np.int64)
    for p, s in enumerate(usable):
        if s is None or p == reference:
            continue
        src, dst = s.side, s.reference
        if vig is not None and s.side_radius2 is not None and s.reference_radius2 is not None:
            src = src / (1 + vig[p, 0] * s.side_radius2)[:, None]
            dst = dst / (1 + vig[reference, 0] * s.reference_radius2)[:, None]
        for ch in range(3):
            gain[p, ch], offset[p, ch] = fit_line(src[:, ch], dst[:, ch])
        count[p] = len(src)
    return ColourResponse(gain, offset, count, vig, shade)


def vignetting_mode(vignetting: bool | str) -> str:
    """``"off"``, ``"relative"`` or ``"joint"`` for a vignetting option (False and True are
    ``"off"`` and ``"joint"``)."""
    if isinstance(vignetting, (bool, np.bool_)):
        return "joint" if vignetting else "off"
    if vignetting not in ("off", "relative", "joint"):
        raise ValueError(f"vignetting: expected True, False, 'off', 'relative' or 'joint', got {vignetting!r}")
    return str(vignetting)


def fit_colour_response(
    textures: ArrayLike,
    weights: ArrayLike,
    radius2: ArrayLike | None = None,
    *,
    reference: int,
    min_weight: float = 0.1,
    block: int = 4,
    min_samples: int = 50,
) -> ColourResponse:
    """Gain and offset per camera and channel that match each camera to ``reference``,
    and with ``radius2`` each camera's vignetting.

    Parameters
    ----------
    textures : array_like, float, shape (C, H, W, 3)
        Each camera's texture map, linear RGB.
    weights : array_like, float, shape (C, H, W)
        Each camera's blending weight (0 where it sees nothing).
    radius2 : array_like, float, shape (C, H, W), optional
        Each map pixel's squared image radius in each camera (see the module notes); with
        it the vignetting ``V(r2) = 1 + a r2`` of every camera, the reference's included,
        is fitted as well and the gains and offsets apply to ``T / V``.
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
        ``gain`` and ``offset`` (C, 3): ``gain * texture / V + offset`` matches the
        reference; ``vignetting`` (C, 1) or None without ``radius2``.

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
    samples = overlap_samples(textures, weights, radius2, reference=reference, min_weight=min_weight, block=block)
    return fit_response_from_samples(samples, reference=int(reference), vignetting=radius2 is not None, min_samples=min_samples)


def apply_colour_response(textures: ArrayLike, response: ColourResponse, radius2: ArrayLike | None = None) -> NDArray[np.float32]:
    """``gain * texture / V(radius2) + offset`` for each camera, (C, H, W, 3) float32
    (``V`` = 1 without ``radius2`` or a vignetting model)."""
    T = np.asarray(textures, dtype=np.float32)
    g = response.gain.astype(np.float32)[:, None, None, :]
    b = response.offset.astype(np.float32)[:, None, None, :]
    coef = response.vignetting_coefficients()
    if radius2 is None or coef.shape[1] == 0:
        return np.asarray(T * g + b, dtype=np.float32)
    r2 = np.asarray(radius2, dtype=np.float64)
    v = np.ones_like(r2)
    for j in range(coef.shape[1]):
        v += coef[:, j, None, None] * r2 ** (j + 1)
    scale = np.where(v > 1e-3, 1.0 / v, 1.0).astype(np.float32)
    return np.asarray(T * scale[..., None] * g + b, dtype=np.float32)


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
