"""Warping maps by a flow field (paper §3.3 and §4.2).

A flow is (H, W, 2) float32 (dx, dy) in OpenCV's convention: pixel x of the source goes to
x + F(x). :func:`backward_warp` gathers (``out(x) = image(x + F(x))``, bilinear, the same as
``cv2.remap`` with ``INTER_LINEAR`` and ``map = grid + flow``); :func:`forward_warp` scatters
(splats every source pixel to x + F(x)), which is what warping frame p by F_pq towards q
needs when only F_pq is known.

Both accept displacement maps (H, W) with NaN for "no data" and textures (H, W, C). Kernels
run in Rust without the GIL; do not change the input arrays from another thread meanwhile.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import NDArray

from . import _core

__all__ = ["backward_warp", "forward_warp"]


def _as_hwc(name: str, image: NDArray[np.float32]) -> tuple[NDArray[np.float32], bool]:
    if not isinstance(image, np.ndarray):
        raise TypeError(f"{name}: expected a float32 numpy array, got {type(image).__name__}")
    if image.ndim == 2:
        return image[:, :, None], True
    if image.ndim == 3:
        return image, False
    raise ValueError(f"{name}: expected shape (H, W) or (H, W, C), got {image.shape}")


def backward_warp(
    image: NDArray[np.float32],
    flow: NDArray[np.float32],
    *,
    border: Literal["constant", "replicate"] = "constant",
    cval: float = 0.0,
    min_weight: float = 0.5,
    out: NDArray[np.float32] | None = None,
) -> NDArray[np.float32]:
    """Sample ``image`` at ``grid + flow`` with bilinear interpolation.

    ``out[y, x] = image(x + flow[y, x, 0], y + flow[y, x, 1])`` with pixel centres at integer
    coordinates: the same as ``cv2.remap(image, grid_x + fx, grid_y + fy, cv2.INTER_LINEAR,
    borderMode=cv2.BORDER_CONSTANT)`` for the defaults.

    Parameters
    ----------
    image : ndarray, float32, shape (H, W) or (H, W, C)
        A displacement map (NaN for no data) or a texture.
    flow : ndarray, float32, shape (Hf, Wf, 2)
        (dx, dy) in pixels; the output has the flow's grid.
    border : {"constant", "replicate"}
        What neighbours outside the image read: ``cval`` (``cv2.BORDER_CONSTANT``) or the
        nearest edge pixel (``cv2.BORDER_REPLICATE``).
    cval : float
        The outside value for ``border="constant"``. ``np.nan`` treats outside neighbours
        as missing data, which suits displacement maps.
    min_weight : float
        NaN handling: a sample is the bilinear mean of its neighbours that hold data, their
        weights renormalised, if those weights sum to at least ``min_weight`` (in (0, 1]);
        otherwise NaN. So a NaN neighbour does not poison a sample that lies mostly on valid
        data, and the edge of a map's support moves by under half a pixel. With no NaN
        about, this is plain bilinear interpolation. A NaN flow gives NaN.
    out : ndarray, float32, shape (Hf, Wf) or (Hf, Wf, C), optional
        A C-contiguous buffer to write the result into (not ``image`` or ``flow``), to save
        an allocation per call in a loop; it is returned.

    Returns
    -------
    ndarray, float32, shape (Hf, Wf) or (Hf, Wf, C)
        The same number of dimensions as ``image`` (``out`` if given).

    Raises
    ------
    TypeError
        If an array is not float32.
    ValueError
        If a shape is wrong, ``border`` unknown or ``min_weight`` outside (0, 1], or ``out``
        is not a C-contiguous buffer of the result's shape.

    Examples
    --------
    >>> import numpy as np
    >>> img = np.arange(12, dtype=np.float32).reshape(3, 4)
    >>> flow = np.zeros((3, 4, 2), np.float32)
    >>> flow[..., 0] = 0.5
    >>> backward_warp(img, flow, border="replicate")[0]
    array([0.5, 1.5, 2.5, 3. ], dtype=float32)
    """
    arr, squeeze = _as_hwc("image", image)
    if out is not None:
        if not isinstance(out, np.ndarray) or out.ndim != arr.ndim - (1 if squeeze else 0):
            raise ValueError(f"out: expected an array with the dimensions of image, got {getattr(out, 'shape', out)}")
        _core.backward_warp(arr, flow, border=border, cval=float(cval), min_weight=float(min_weight),
                            out=out[:, :, None] if squeeze else out)  # fmt: skip
        return out
    res = _core.backward_warp(arr, flow, border=border, cval=float(cval), min_weight=float(min_weight))
    return res[:, :, 0] if squeeze else res


def forward_warp(
    image: NDArray[np.float32],
    flow: NDArray[np.float32],
    *,
    fill: bool = True,
    max_gap: int = 8,
    min_weight: float = 0.2,
    cval: float = float("nan"),
) -> NDArray[np.float32]:
    """Move every pixel of ``image`` to ``x + flow(x)`` (splatting), as the paper warps maps.

    Each source pixel is spread over the four target pixels around ``x + flow(x)`` with
    bilinear weights; each target is the weighted mean of what reached it (a normalised
    splat), and one given less than ``min_weight`` in total counts as empty. Stretching leaves
    gaps: with ``fill``, an empty pixel that has filled pixels on both sides within
    ``max_gap`` pixels along its row, column or a diagonal takes the linear interpolation
    between the nearest two on each such line (lines weighted by the inverse of their span).
    This fills gaps inside the warped support without growing it outwards. Remaining empty
    pixels get ``cval``.

    The result does not depend on the number of threads: each band of target rows sums its
    contributions in source order.

    Parameters
    ----------
    image : ndarray, float32, shape (H, W) or (H, W, C)
        A displacement map (NaN pixels are not splatted) or a texture.
    flow : ndarray, float32, shape (H, W, 2)
        (dx, dy) of each source pixel; NaN entries are not splatted.
    fill : bool
        Fill enclosed gaps.
    max_gap : int
        Longest gap, in pixels, looked across when filling.
    min_weight : float
        Least total splat weight, in (0, 1], for a pixel to count as filled.
    cval : float
        Value of pixels left empty (NaN: "no data").

    Returns
    -------
    ndarray, float32, the shape of ``image``

    Raises
    ------
    TypeError
        If an array is not float32.
    ValueError
        If ``flow`` does not match ``image`` or an option is out of range.

    Examples
    --------
    >>> import numpy as np
    >>> img = np.arange(6, dtype=np.float32).reshape(1, 6).repeat(3, 0)
    >>> flow = np.zeros((3, 6, 2), np.float32)
    >>> flow[..., 0] = 1.0
    >>> forward_warp(img, flow)[1]
    array([nan,  0.,  1.,  2.,  3.,  4.], dtype=float32)
    """
    arr, squeeze = _as_hwc("image", image)
    if max_gap < 0:
        raise ValueError(f"max_gap: must be >= 0, got {max_gap}")
    out = _core.forward_warp(
        arr, flow, min_weight=float(min_weight), max_gap=int(max_gap) if fill else 0, cval=float(cval)
    )
    return out[:, :, 0] if squeeze else out
