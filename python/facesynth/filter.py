"""Temporal filtering of registered 3D video (paper §3.2).

:func:`smooth` is a NaN-aware spatio-temporal Gaussian (normalised convolution: values times
weights and the weights are smoothed alike and divided), separable and parallel; on input
without NaN it equals ``scipy.ndimage.gaussian_filter`` with the same ``sigma``,
``truncate`` and ``mode``. :func:`fill_holes` fills holes by moving least squares (Wang &
Oliveira, the paper's [17]): every hole pixel gets the value at its own position of a
quadric in pixel coordinates fitted, with weights falling off as the fourth power of the
distance, to the ring of valid pixels around its hole, so patches meet the surface without a
step and follow the whole ring in their middle. :func:`filter_video` runs both over a
registered :class:`facesynth.Video3D`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Literal, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _core

if TYPE_CHECKING:
    from .video import Video3D

Mode = Literal["reflect", "mirror", "nearest", "wrap"]


def _sigma(sigma: Any, window: Any) -> tuple[tuple[float, float, float], float | None]:
    if (sigma is None) == (window is None):
        raise ValueError("sigma, window: give exactly one of them")
    if window is not None:
        try:
            wt, wy, wx = (int(v) for v in window)
        except (TypeError, ValueError):
            raise ValueError(f"window: expected (T, n, m) odd sizes in frames and pixels, got {window!r}") from None
        if any(v < 1 or v % 2 == 0 for v in (wt, wy, wx)):
            raise ValueError(f"window: sizes must be odd and >= 1, got {(wt, wy, wx)}")
        # A window of size s spans +-2 sigma: sigma = (s - 1) / 4, truncated at 2 sigma.
        return (tuple((s - 1) / 4.0 for s in (wt, wy, wx)), 2.0)  # type: ignore[return-value]
    if isinstance(sigma, (int, float, np.integer, np.floating)):
        s = float(sigma)
        values = (s, s, s)
    else:
        try:
            st, sy, sx = (float(v) for v in sigma)
        except (TypeError, ValueError):
            raise ValueError(f"sigma: expected a number or (t, y, x), got {sigma!r}") from None
        values = (st, sy, sx)
    if not all(math.isfinite(v) and v >= 0 for v in values):
        raise ValueError(f"sigma: each must be finite and >= 0, got {values}")
    return values, None


def smooth(
    stack: ArrayLike,
    *,
    sigma: float | tuple[float, float, float] | None = None,
    window: tuple[int, int, int] | None = None,
    weights: ArrayLike | None = None,
    truncate: float = 4.0,
    mode: Mode = "reflect",
    min_weight: float = 0.5,
    out: NDArray[np.float32] | None = None,
) -> NDArray[np.float32]:
    """NaN-aware spatio-temporal Gaussian smoothing of a stack of registered maps.

    Parameters
    ----------
    stack : array_like, float32, shape (T, H, W) or (H, W)
        Maps (mm), NaN for no data. A single (H, W) map is smoothed spatially.
    sigma : float or tuple of 3 floats
        Standard deviations (t, y, x) in frames and pixels (0 leaves an axis alone).
    window : tuple of 3 odd ints
        Instead of ``sigma``: the paper's T x n x m window, a Gaussian of
        ``sigma = (size - 1) / 4`` cut at 2 sigma, so its support is exactly the window.
    weights : array_like, float32, same shape as ``stack``, optional
        Confidences >= 0 (e.g. the W channel); default 1 for every sample with data.
    truncate : float, optional
        Kernel radius in sigmas, ``int(truncate * sigma + 0.5)`` as scipy.ndimage.
    mode : {"reflect", "mirror", "nearest", "wrap"}, optional
        Border extension, as scipy.ndimage.
    min_weight : float, optional
        Output is NaN where the kernel-weighted share of valid data is below this (so holes
        shrink only where enough data surrounds them).
    out : ndarray, float32, same shape as ``stack``, optional
        An array to write the result into (returned), e.g. to reuse one buffer over many
        stacks; it must not share memory with ``stack`` or ``weights``.

    Returns
    -------
    ndarray, float32, same shape as ``stack`` (``out`` if given)

    Raises
    ------
    ValueError
        If the stack is empty, all NaN, contains inf, not 2-D/3-D, if a weight is negative
        or not finite, an option is invalid, or ``out`` is not a float32 array of the
        stack's shape or overlaps the input.

    Examples
    --------
    >>> import numpy as np, facesynth
    >>> s = np.full((5, 8, 8), 100.0, np.float32); s[2, 4, 4] = np.nan
    >>> out = facesynth.smooth(s, sigma=(1.0, 1.0, 1.0))
    >>> bool(np.allclose(out, 100.0))
    True
    """
    arr = np.asarray(stack)
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"stack: expected a float32 array, got dtype {arr.dtype}")
    single = arr.ndim == 2
    if single:
        arr = arr[None]
    if arr.ndim != 3:
        raise ValueError(f"stack: expected shape (T, H, W) or (H, W), got {np.shape(stack)}")
    arr = np.asarray(arr, dtype=np.float32)  # inf is refused by the kernel, in the same pass
    sig, trunc = _sigma(sigma, window)
    if single:
        sig = (0.0, sig[1], sig[2])
    w = None
    if weights is not None:
        w = np.asarray(weights, dtype=np.float32)
        if single and w.ndim == 2:
            w = w[None]
        if w.shape != arr.shape:
            raise ValueError(f"weights: expected the shape of stack {arr.shape}, got {w.shape}")
    if not (math.isfinite(min_weight) and min_weight > 0):
        raise ValueError(f"min_weight: expected a number > 0, got {min_weight!r}")
    target = None
    if out is not None:
        if not isinstance(out, np.ndarray) or out.dtype != np.float32 or out.shape != np.shape(stack):
            raise ValueError(
                f"out: expected a float32 array of shape {np.shape(stack)}, got "
                f"{getattr(out, 'dtype', type(out).__name__)} {getattr(out, 'shape', '')}"
            )
        if np.may_share_memory(out, arr) or (w is not None and np.may_share_memory(out, w)):
            raise ValueError("out: must not share memory with stack or weights")
        target = out[None] if single else out
    result = _core.smooth_stack(
        arr, sig, weights=w, truncate=float(trunc if trunc is not None else truncate), mode=mode,
        min_weight=float(min_weight), out=target,
    )
    if out is not None:
        return out
    return result[0] if single else result


@overload
def fill_holes(
    displacement: ArrayLike, *, texture: None = None, mask: ArrayLike | None = None, ring: int = 4,
    degree: int = 2, max_hole: int | None = None,
) -> NDArray[np.float32]: ...
@overload
def fill_holes(
    displacement: ArrayLike, *, texture: ArrayLike, mask: ArrayLike | None = None, ring: int = 4,
    degree: int = 2, max_hole: int | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]: ...


def fill_holes(
    displacement: ArrayLike,
    *,
    texture: ArrayLike | None = None,
    mask: ArrayLike | None = None,
    ring: int = 4,
    degree: int = 2,
    max_hole: int | None = None,
) -> NDArray[np.float32] | tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Fills holes in a displacement map (and its texture) by moving least squares.

    A hole is a 4-connected region of NaN that does not touch the map's border (the area
    outside the face does), or, with ``mask``, the NaN pixels inside ``mask``. Each hole
    pixel p gets ``f(p)`` of the polynomial f (degree 2 in the pixel coordinates) that
    minimises ``sum_q w(|p - q|) (f(q) - D(q))^2`` over the hole's ring q of valid pixels
    (those within ``ring`` pixels of it), with ``w(d) = d^-4``: near the edge the nearest
    ring pixels dominate (no step), in the middle the whole ring counts (a smooth patch).

    Parameters
    ----------
    displacement : array_like, float32, shape (H, W)
        mm, NaN for no data.
    texture : array_like, float32, shape (H, W, 3), optional
        Filled alike (per channel, with the same weights) where it is NaN or where the
        displacement is.
    mask : array_like, bool, shape (H, W), optional
        The region whose missing pixels are filled (holes open to the border included).
    ring : int, optional
        Width of the ring of valid pixels fitted around each hole.
    degree : int, optional
        1 (local planes) or 2 (local quadrics).
    max_hole : int, optional
        Leave holes with more pixels than this.

    Returns
    -------
    ndarray, float32, shape (H, W)
        The filled map; or ``(map, texture)`` if ``texture`` is given.

    Raises
    ------
    ValueError
        If shapes disagree, the map is all NaN, or an option is invalid.

    Examples
    --------
    >>> import numpy as np, facesynth
    >>> y, x = np.mgrid[0:20, 0:20].astype(np.float32)
    >>> D = 100 + 0.5 * x + 0.01 * y * y
    >>> holed = D.copy(); holed[8:12, 5:15] = np.nan
    >>> bool(np.abs(facesynth.fill_holes(holed) - D).max() < 1e-3)
    True
    """
    D = np.asarray(displacement)
    if D.ndim != 2:
        raise ValueError(f"displacement: expected shape (H, W), got {D.shape}")
    if not np.issubdtype(D.dtype, np.floating):
        raise ValueError(f"displacement: expected float32, got dtype {D.dtype}")
    D = D.astype(np.float32, copy=False)
    if np.isinf(D).any():
        raise ValueError("displacement: must not contain inf (NaN marks no data)")
    if not np.isfinite(D).any():
        raise ValueError("displacement: has no finite value (all NaN)")
    region = None
    if mask is not None:
        region = np.asarray(mask)
        if region.dtype != np.bool_ or region.shape != D.shape:
            raise ValueError(f"mask: expected a boolean array of shape {D.shape}, got {region.dtype} {region.shape}")
    if not (isinstance(ring, (int, np.integer)) and ring >= 1):
        raise ValueError(f"ring: expected an integer >= 1, got {ring!r}")
    if degree not in (1, 2):
        raise ValueError(f"degree: expected 1 or 2, got {degree!r}")
    limit = 0 if max_hole is None else int(max_hole)
    if max_hole is not None and limit < 1:
        raise ValueError(f"max_hole: expected a pixel count >= 1 or None, got {max_hole!r}")
    filled, _, _, _ = _core.fill_holes_mls(D[..., None], mask=region, ring=int(ring), degree=int(degree), max_hole=limit)
    out = filled[..., 0]
    if texture is None:
        return out
    T = np.asarray(texture, dtype=np.float32)
    if T.shape != D.shape + (3,):
        raise ValueError(f"texture: expected shape {D.shape + (3,)}, got {T.shape}")
    tex = T.copy()
    tex[~np.isfinite(D)] = np.nan
    if not np.isfinite(tex).all(axis=-1).any():
        return out, T.copy()
    # Colour is filled wherever the shape was (and in the texture's own holes).
    tex_region = np.isfinite(out) if region is None else (region | np.isfinite(out))
    tex_filled, _, _, _ = _core.fill_holes_mls(tex, mask=tex_region, ring=int(ring), degree=int(degree), max_hole=limit)
    # Keep the given colour wherever it was not filled (e.g. outside the face).
    result = T.copy()
    new = np.isfinite(tex_filled).all(axis=-1) & ~np.isfinite(tex).all(axis=-1)
    result[new] = tex_filled[new]
    return out, result


def filter_video(
    video: Video3D,
    *,
    sigma: float | tuple[float, float, float] | None = (1.0, 1.0, 1.0),
    window: tuple[int, int, int] | None = None,
    use_confidence: bool = True,
    fill: bool = True,
    ring: int = 4,
    max_hole: int | None = None,
    min_weight: float = 0.5,
    progress: bool = False,
) -> None:
    """Smooths a registered 3D video's shape over space and time, then fills its holes.

    The D channel of all frames is smoothed together by :func:`smooth` (weighted by the
    confidence W unless ``use_confidence`` is false), then each frame's shape and texture
    holes are filled by :func:`fill_holes`. Frames are written back in one atomic batch with
    a provenance entry; an exception leaves the video as it was. Run it after
    ``register``: smoothing unregistered frames averages different points of the face.

    Parameters
    ----------
    video : Video3D
    sigma : float or tuple of 3 floats, optional
        (t, y, x) in frames and pixels; default (1, 1, 1).
    window : tuple of 3 odd ints, optional
        The paper's T x n x m window instead of ``sigma``.
    use_confidence : bool, optional
    fill : bool, optional
        Fill holes after smoothing (default True).
    ring, max_hole : optional
        As :func:`fill_holes`.
    min_weight : float, optional
        As :func:`smooth`.
    progress : bool, optional
        Show a progress bar (tqdm) on stderr.

    Raises
    ------
    ValueError
        If the video has no frames, or as :func:`smooth` and :func:`fill_holes`.
    """
    n = len(video)
    if n == 0:
        raise ValueError(f"video: {video.path} has no frames")
    if window is not None:
        sigma = None
    stack = np.stack([video.displacement(i) for i in range(n)])
    conf = np.stack([np.nan_to_num(video.confidence(i), nan=0.0) for i in range(n)]) if use_confidence else None
    if conf is not None:
        conf = np.where(np.isfinite(stack), np.clip(conf, 0.0, 1.0), 0.0).astype(np.float32)
        if not (conf > 0).any():
            conf = None
    smoothed = smooth(stack, sigma=sigma, window=window, weights=conf, min_weight=min_weight)
    bar = None
    if progress:
        from tqdm import tqdm  # type: ignore[import-untyped]

        bar = tqdm(total=n, desc="filter", unit="frame")
    filled_px = 0
    with video.batch():
        for i in range(n):
            D = smoothed[i]
            W = np.nan_to_num(video.confidence(i), nan=0.0).astype(np.float32)
            tex = video.texture(i)
            if fill and np.isfinite(D).any():
                before = np.isnan(D).sum()
                D, tex = fill_holes(D, texture=tex, ring=ring, max_hole=max_hole)
                filled_px += int(before - np.isnan(D).sum())
            W = np.where(np.isfinite(D), W, 0.0).astype(np.float32)
            video.write_frame(i, D, W, tex)
            if bar:
                bar.update(1)
        video.add_provenance(
            "filter",
            settings={
                "sigma": list(_sigma(sigma, window)[0]),
                "window": list(window) if window is not None else None,
                "use_confidence": bool(use_confidence),
                "fill": bool(fill),
                "ring": int(ring),
                "max_hole": max_hole,
                "min_weight": float(min_weight),
                "fill_method": "moving least squares, quadric, weights d^-4 (Wang & Oliveira 2003)",
            },
            inputs=["."],
            run={"video": str(video.path.resolve())},
            filled_pixels=filled_px,
        )
    if bar:
        bar.close()
