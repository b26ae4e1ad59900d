"""Rigid registration of displacement maps (paper §3.1).

:func:`icp` registers two maps of one ellipsoid grid. Its nearest-point search is a lookup in
the reference map: a moving point is projected onto the reference grid (its parametric
longitude and latitude), the reference map is read there, and the match is refined to the
foot of the point on the reference's tangent plane, so an iteration costs O(points) with no
k-d tree. :func:`register_sequence` chains frame-to-frame estimates and refines each against
frame 0 (no drift); :func:`register_video` does that for a :class:`facesynth.Video3D`, writes
the poses and resamples every map into the reference pose with :func:`resample_map`.
:func:`pose_errors` scores a trajectory against true poses in frame 0's gauge or in the best
one (the absolute trajectory error), with the relative pose error between frames;
:func:`smooth_trajectory` smooths poses over time (an option of :func:`register_sequence`).

Transforms follow Open3D's ``registration_icp``: the 4x4 result takes the moving map's
points onto the reference, ``x_ref = T x_moving``. That is the rig-to-reference pose a
:class:`~facesynth.Video3D` stores per frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _core
from .ellipsoid import Ellipsoid

if TYPE_CHECKING:
    from .video import Video3D

Method = Literal["point_to_point", "point_to_plane"]
Loss = Literal["l2", "huber", "tukey"]
Weighting = Literal["confidence", "stability"]


@dataclass(frozen=True)
class IcpResult:
    """What :func:`icp` found.

    Attributes
    ----------
    transform : ndarray, float64, shape (4, 4)
        Takes the moving map's points onto the reference surface (x_ref = T x_moving).
    rms : float
        RMS distance in mm of the kept correspondences at ``transform`` (point to the
        reference's tangent plane).
    iterations : int
        Updates made.
    converged : bool
        Whether the last update moved no point by more than ``tolerance``.
    inliers : int
        Correspondences kept (after the distance gate and trimming).
    fitness : float
        Fraction of the moving points that found a correspondence within ``max_distance``.
    points : int
        Moving points taking part (in the mask, with data).
    """

    transform: NDArray[np.float64]
    rms: float
    iterations: int
    converged: bool
    inliers: int
    fitness: float
    points: int
    settings: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)


def _map(name: str, value: ArrayLike) -> NDArray[np.float32]:
    arr = np.asarray(value)
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected a (H, W) displacement map, got shape {arr.shape}")
    if arr.dtype != np.float32:
        if not np.issubdtype(arr.dtype, np.floating):
            raise ValueError(f"{name}: expected a float32 (H, W) map, got dtype {arr.dtype}")
        arr = arr.astype(np.float32)
    if np.isinf(arr).any():
        raise ValueError(f"{name}: must not contain inf (NaN marks no data)")
    return arr


def _ellipsoid(value: Any) -> Ellipsoid:
    if not isinstance(value, Ellipsoid):
        raise ValueError(f"ellipsoid: expected a facesynth.Ellipsoid, got {type(value).__name__}")
    return value


def _transform(name: str, value: ArrayLike | None) -> NDArray[np.float64]:
    if value is None:
        return np.eye(4)
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: must be finite, got {T.tolist()}")
    return np.ascontiguousarray(T)


def nose_tip(reference: ArrayLike, ellipsoid: Ellipsoid) -> tuple[int, int]:
    """The (row, col) of the nose tip in a displacement map: the point standing highest above
    its surroundings.

    The height above the ellipsoid (D minus the ellipsoid's own radius along each ray), lightly
    smoothed, is compared with the heights at W/16 pixels away in the eight compass directions;
    the tip is the pixel of the middle third of the columns (and the middle two thirds of the
    rows) that stands highest above the highest of those eight. A pixel that lacks data in any
    of the eight directions is no candidate, so the rims of a map (where the surface curls
    away and a one-sided average would make it look prominent) are never taken for the nose.

    Parameters
    ----------
    reference : array_like, float32, shape (H, W)
        A displacement map (mm, NaN for no data).
    ellipsoid : Ellipsoid
        The map's ellipsoid.

    Returns
    -------
    tuple of 2 ints

    Raises
    ------
    ValueError
        If no pixel of the middle of the map has data all around it.

    Examples
    --------
    >>> import numpy as np
    >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 110, 95], extent=(-60, 60, -60, 60))
    >>> D = np.full((64, 64), 100.0, np.float32); D[40, 30] = 120.0   # the "nose"
    >>> nose_tip(D, e)
    (40, 30)
    """
    from .filter import smooth

    D = _map("reference", reference)
    e = _ellipsoid(ellipsoid)
    h, w = D.shape
    rays = e.rays((h, w)).astype(np.float64)
    local = rays @ e.axes.T / e.radii
    height = (D - 1.0 / np.linalg.norm(local, axis=-1)).astype(np.float32)
    if not np.isfinite(height).any():
        raise ValueError("reference: has no finite value (all NaN)")
    s = max(0.5, w / 256)
    height = smooth(height, sigma=(0.0, s, s), mode="nearest", min_weight=0.5)
    d = max(2, w // 16)
    padded = np.pad(height, d, constant_values=np.nan)
    around = np.stack(
        [padded[d + dy : d + dy + h, d + dx : d + dx + w] for dy in (-d, 0, d) for dx in (-d, 0, d) if dy or dx]
    )
    with np.errstate(invalid="ignore"):
        prominence = height - around.max(axis=0)
    prominence[np.isnan(around).any(axis=0)] = np.nan
    middle = np.full_like(prominence, np.nan)
    rows, cols = slice(h // 6, h - h // 6), slice(w // 3, w - w // 3)
    middle[rows, cols] = prominence[rows, cols]
    if not np.isfinite(middle).any():
        raise ValueError("reference: no pixel in the middle of the map has data all around it to find the nose tip; pass mask=")
    row, col = np.unravel_index(int(np.nanargmax(middle)), middle.shape)
    return int(row), int(col)


def upper_face_mask(
    reference: ArrayLike, ellipsoid: Ellipsoid, *, margin: int = 2, below_tip_mm: float | None = None
) -> NDArray[np.bool_]:
    """The default ICP mask: the pixels with data in the rows above the nose tip.

    The nose tip is found by :func:`nose_tip`. The mask keeps the rows at least ``margin``
    rows above it. The lower face (mouth, jaw) moves non-rigidly in speech and is left out,
    as in the paper. The eyes stay in: the built confidence W lowers the pull of noisy rims,
    and :func:`register_sequence`'s ``gate`` leaves out blinking lids where they move. With ``below_tip_mm`` the nose below the
    row of the tip takes part too (:func:`register_sequence`'s default).

    Parameters
    ----------
    reference : array_like, float32, shape (H, W)
        The reference displacement map (mm, NaN for no data).
    ellipsoid : Ellipsoid
        The maps' ellipsoid.
    margin : int, optional
        Rows between the nose tip and the mask's lowest row.
    below_tip_mm : float, optional
        Instead of ``margin``: the mask reaches this far (mm, along the surface at the tip's
        column) below the nose tip, so that the nose down to its tip takes part.
        :func:`register_sequence` uses :data:`SEQUENCE_BELOW_TIP_MM` by default.

    Returns
    -------
    ndarray, bool, shape (H, W)

    Raises
    ------
    ValueError
        If the nose tip cannot be found, or lies in the top rows.

    Examples
    --------
    >>> import numpy as np
    >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 110, 95], extent=(-60, 60, -60, 60))
    >>> D = np.full((64, 64), 100.0, np.float32); D[40, 30] = 120.0   # the "nose"
    >>> m = upper_face_mask(D, e, margin=1)
    >>> bool(m[38].all()), bool(m[39].any())
    (True, False)
    """
    D = _map("reference", reference)
    e = _ellipsoid(ellipsoid)
    tip_row, tip_col = nose_tip(D, e)
    h, w = D.shape
    if below_tip_mm is None:
        last = tip_row - int(margin)
    else:
        if not (isinstance(below_tip_mm, (int, float, np.floating)) and math.isfinite(below_tip_mm) and below_tip_mm >= 0):
            raise ValueError(f"below_tip_mm: expected a finite number of mm >= 0, got {below_tip_mm!r}")
        last = min(h, tip_row + _rows_below(D, e, tip_row, tip_col, float(below_tip_mm)))
    if last <= 0:
        raise ValueError(f"reference: the nose tip was found in row {tip_row}, leaving no rows above it; pass mask=")
    mask = np.zeros((h, w), dtype=bool)
    mask[:last] = True
    return mask & np.isfinite(D)


SEQUENCE_BELOW_TIP_MM = 12.0
"""How far below the nose tip (mm, as :func:`nose_tip` finds it) the default mask of
:func:`register_sequence` reaches.

The tip :func:`nose_tip` finds lies a few mm above the pronasale, so this takes the nose down
to about its tip. Measured on maps built from five rig captures (10-40 frames each, 256 x 256
maps, about 1.85 mm a row at the nose): with the confidence weighting, the median rotation
error falls from 0.046 to 0.038 degree on average over the five (6 rows); 22 mm (12 rows,
into the upper lip) is about as accurate in rotation but worse in translation."""


SEQUENCE_GATE = 8.0
"""Default ``gate`` of :func:`register_sequence`: after a frame's refinement, its pixels
whose smoothed residual against frame 0 exceeds this many robust standard deviations
(1.4826 x the median absolute smoothed residual of that frame), in a region of at least
0.2% of the mask, are taken to move non-rigidly and the frame is registered again without
them.

On maps built from six rig captures (10-215 frames, 256 x 256) it fired on exactly the
frames whose eyelids were more than 0.3 closed (1, 4 and 6 frames of seeds 2 and 4 and the
215-frame demo capture) and on no other frame. On seed 4's four blink frames the rotation
error in frame 0's gauge fell from 0.075-0.113 to 0.027-0.058 degree; on the demo
capture's six (whose maps are noisier, 0.055 degree a frame) it made no difference. Its
residual comes from the resampling that carries the mask into the frame, so it adds no
resampling."""

_GATE_SIGMA = 3.0  # px: the residual is smoothed first, so that noise does not trip the gate
_GATE_GROW = 3  # px the gated region is grown by, to take in its fading rim
_GATE_MIN_FRACTION = 0.002  # of the mask: smaller regions are left to the robust loss


def _rows_below(D: NDArray[np.float32], e: Ellipsoid, row: int, col: int, mm: float) -> int:
    """Rows below ``row`` that span ``mm``, at the row pitch of the surface just above it
    in the column ``col`` (the nose's ridge, which runs about vertically)."""
    h, w = D.shape
    column = D[:, col].astype(np.float64)
    rays = e.rays((h, w))[:, col].astype(np.float64)
    points = rays * column[:, None]
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)[max(0, row - max(4, h // 32)) : row]
    good = steps[np.isfinite(steps)]
    pitch = float(np.median(good)) if good.size else float("nan")
    if not math.isfinite(pitch) or pitch <= 0:
        return 0
    return int(round(mm / pitch))


def icp(
    reference: ArrayLike,
    moving: ArrayLike,
    *,
    ellipsoid: Ellipsoid,
    init: ArrayLike | None = None,
    mask: ArrayLike | None = None,
    method: Method = "point_to_plane",
    max_iterations: int = 50,
    tolerance: float = 1e-4,
    trim: float = 1.0,
    loss: Loss = "huber",
    loss_scale: float = 3.0,
    max_distance: float = 10.0,
    weights: ArrayLike | None = None,
    normal_sigma: float = 0.7,
) -> IcpResult:
    """Rigidly registers one displacement map to another (ICP by map lookup, §3.1).

    Parameters
    ----------
    reference : array_like, float32, shape (H, W)
        The map registered to (mm along each ray, NaN for no data).
    moving : array_like, float32, shape (H, W)
        The map to move, on the same ellipsoid grid.
    ellipsoid : Ellipsoid
        The maps' ellipsoid (and angular extent).
    init : array_like, shape (4, 4), optional
        Starting estimate of the transform (default identity).
    mask : array_like, bool, shape (H, W), optional
        Moving pixels taking part. Default :func:`upper_face_mask` of ``reference``: the rows
        above the nose tip.
    method : {"point_to_plane", "point_to_point"}, optional
        ``"point_to_plane"`` (default) minimises distances to the reference's tangent planes
        (normals from the map's gradients) by the linearised 6x6 normal equations.
        ``"point_to_point"`` (the paper's) solves each update in closed form (Horn's
        quaternion method, the Kabsch solution) on pairs (point, its foot on the tangent
        plane); it converges more slowly where the surface is smooth.
    max_iterations : int, optional
    tolerance : float, optional
        Converged when an update moves no moving point by more than this (mm).
    trim : float, optional
        Fraction of the correspondences kept each iteration, smallest residuals first,
        in (0, 1]. Default 1: on measurement noise, trimming biases the pose (it cuts the
        tails unevenly over the face); use it for gross outliers.
    loss : {"huber", "l2", "tukey"}, optional
        Weighting of the kept residuals; Huber (default) keeps all the data while capping
        the pull of outliers.
    loss_scale : float, optional
        Huber/Tukey threshold, in robust standard deviations (1.4826 x median residual).
    max_distance : float, optional
        Correspondences farther apart than this (mm) are ignored.
    weights : array_like, float32, shape (H, W), optional
        Per-pixel weights (finite, >= 0) of the moving map's points, multiplying the robust
        weights; 0 leaves a pixel out. :func:`stability_weights` makes them from a sequence.
    normal_sigma : float, optional
        Standard deviation (pixels) of the NaN-aware Gaussian that smooths the reference
        before its normals are taken (the lookup itself reads the map as it is).

    Returns
    -------
    IcpResult

    Raises
    ------
    ValueError
        If the maps differ in shape, have no data, the mask selects no pixel with data,
        ``init`` is not a finite rigid 4x4 matrix, or an option is out of range.
    facesynth.ConvergenceError
        If too few correspondences remain (the maps do not overlap or ``init`` is far off).

    Examples
    --------
    >>> import numpy as np, facesynth
    >>> e = facesynth.Ellipsoid([0, 0, 0], np.eye(3), [80, 100, 90], extent=(-70, 70, -60, 60))
    >>> rays = e.rays((48, 64)).astype(np.float64)
    >>> def head(shift):  # an ellipsoid of radii (80, 100, 90) moved by `shift`
    ...     v, o = rays / [80, 100, 90], -np.asarray(shift) / [80, 100, 90]
    ...     a, b, c = (v * v).sum(-1), 2 * (o * v).sum(-1), (o * o).sum() - 1
    ...     return ((-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)).astype(np.float32)
    >>> r = facesynth.icp(head([0, 0, 0]), head([1.0, -0.5, 2.0]), ellipsoid=e,
    ...                   mask=np.ones((48, 64), bool))
    >>> np.round(r.transform[:3, 3], 2).tolist(), r.converged
    ([-1.0, 0.5, -2.0], True)
    """
    e = _ellipsoid(ellipsoid)
    ref = _map("reference", reference)
    mov = _map("moving", moving)
    if ref.shape != mov.shape:
        raise ValueError(f"moving: expected the shape of reference {ref.shape}, got {mov.shape}")
    T0 = _transform("init", init)
    if mask is None:
        if not np.isfinite(ref).any():
            raise ValueError("reference: has no finite value (all NaN)")
        m = upper_face_mask(ref, e)
    else:
        m = np.asarray(mask)
        if m.dtype != np.bool_:
            raise ValueError(f"mask: expected a boolean (H, W) array, got dtype {m.dtype}")
        if m.shape != ref.shape:
            raise ValueError(f"mask: expected shape {ref.shape}, got {m.shape}")
        if not m.any():
            raise ValueError("mask: selects no pixels")
    if not (isinstance(max_iterations, (int, np.integer)) and max_iterations >= 1):
        raise ValueError(f"max_iterations: expected an integer >= 1, got {max_iterations!r}")
    for name, value in (("tolerance", tolerance), ("loss_scale", loss_scale), ("max_distance", max_distance)):
        if not (isinstance(value, (int, float, np.floating)) and math.isfinite(value) and value >= 0):
            raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
    if not (isinstance(trim, (int, float, np.floating)) and 0 < trim <= 1):
        raise ValueError(f"trim: expected a fraction in (0, 1], got {trim!r}")
    if not (isinstance(normal_sigma, (int, float, np.floating)) and 0 <= normal_sigma <= 50):
        raise ValueError(f"normal_sigma: expected a number of pixels in [0, 50], got {normal_sigma!r}")
    wts = None
    if weights is not None:
        wts = np.asarray(weights)
        if not np.issubdtype(wts.dtype, np.floating) and not np.issubdtype(wts.dtype, np.integer):
            raise ValueError(f"weights: expected a float32 (H, W) array, got dtype {wts.dtype}")
        wts = np.ascontiguousarray(wts, dtype=np.float32)
        if wts.shape != ref.shape:
            raise ValueError(f"weights: expected shape {ref.shape}, got {wts.shape}")
    out = _core.icp_maps(
        ref,
        mov,
        e.packed(),
        e.extent_radians,
        T0,
        mask=np.ascontiguousarray(m),
        method=method,
        max_iterations=int(max_iterations),
        tolerance=float(tolerance),
        trim=float(trim),
        loss=loss,
        loss_scale=float(loss_scale),
        max_distance=float(max_distance),
        weights=wts,
        normal_sigma=float(normal_sigma),
    )
    settings = {
        "method": method,
        "max_iterations": int(max_iterations),
        "tolerance": float(tolerance),
        "trim": float(trim),
        "loss": loss,
        "loss_scale": float(loss_scale),
        "max_distance": float(max_distance),
        "normal_sigma": float(normal_sigma),
        "weights": "given" if weights is not None else None,
    }
    return IcpResult(
        transform=out["transform"],
        rms=float(out["rms"]),
        iterations=int(out["iterations"]),
        converged=bool(out["converged"]),
        inliers=int(out["inliers"]),
        fitness=float(out["fitness"]),
        points=int(out["points"]),
        settings=settings,
    )


def resample_map(
    moving: ArrayLike,
    transform: ArrayLike,
    *,
    ellipsoid: Ellipsoid,
    channels: ArrayLike | None = None,
    tolerance: float = 1e-4,
) -> tuple[NDArray[np.float32], NDArray[np.float32] | None]:
    """Re-expresses a frame's map in the reference pose (the ellipsoid moved by the pose).

    Each reference pixel's ray is carried into the frame by the inverse of ``transform``
    and marched (secant steps on the distance along the ray) to where it meets the frame's
    surface ``c + D v``; no mesh is built. The new D is the distance along the reference ray,
    and ``channels`` (confidence, texture) are read bilinearly where the ray meets the
    surface. Rays that meet no data give NaN.

    Parameters
    ----------
    moving : array_like, float32, shape (H, W)
        The frame's displacement map.
    transform : array_like, shape (4, 4)
        Takes the frame's points to the reference (an :func:`icp` result, or a video's pose).
    ellipsoid : Ellipsoid
    channels : array_like, float32, shape (H, W, C), optional
        Per-pixel values to carry along (NaN-aware bilinear reads).
    tolerance : float, optional
        How close (mm) the ray's point must come to the surface.

    Returns
    -------
    D : ndarray, float32, shape (H, W)
    channels : ndarray, float32, shape (H, W, C), or None

    Raises
    ------
    ValueError
        If shapes disagree or ``transform`` is not a finite rigid 4x4 matrix.

    Examples
    --------
    >>> import numpy as np, facesynth
    >>> e = facesynth.Ellipsoid([0, 0, 0], np.eye(3), [90, 90, 90], extent=(-60, 60, -45, 45))
    >>> D = np.full((4, 6), 90.0, np.float32)     # a sphere about the centre ...
    >>> c, s = np.cos(0.1), np.sin(0.1)
    >>> T = np.eye(4); T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    >>> out, _ = facesynth.resample_map(D, T, ellipsoid=e)   # ... is unchanged by rotation
    >>> bool(np.allclose(out[:, 1:-1], 90.0))                 # (edge rays leave the map)
    True
    """
    e = _ellipsoid(ellipsoid)
    mov = _map("moving", moving)
    T = _transform("transform", transform)
    ch = None
    if channels is not None:
        ch = np.asarray(channels, dtype=np.float32)
        if ch.ndim != 3 or ch.shape[:2] != mov.shape:
            raise ValueError(f"channels: expected shape ({mov.shape[0]}, {mov.shape[1]}, C), got {ch.shape}")
    return _core.resample_map(mov, e.packed(), e.extent_radians, T, channels=ch, tolerance=float(tolerance))


def stability_weights(
    maps: Sequence[ArrayLike] | NDArray[np.float32],
    poses: ArrayLike,
    *,
    ellipsoid: Ellipsoid,
    sigma: float = 2.0,
    floor: float = 0.1,
) -> NDArray[np.float32]:
    """Per-pixel ICP weights from how steady each pixel is over a registered sequence.

    Every map is resampled into the reference pose with its pose (:func:`resample_map`),
    each pixel's deviation from its temporal median is taken, and the weight is the inverse
    of its mean square over the frames (spatially smoothed by a NaN-aware Gaussian of
    ``sigma`` pixels, and at least ``floor`` mm), scaled so that the largest weight is 1.
    Noisy pixels (grazing rims, seams between stereo units) and pixels that do not move
    rigidly with the head (blinking eyelids, eyes, brows) pull less: this is the
    inverse-variance weighting of a least-squares fit with unequal noise. No truth is used.

    Parameters
    ----------
    maps : sequence of (H, W) float32 arrays, or an array (T, H, W)
        Displacement maps on one ellipsoid grid; at least 3.
    poses : array_like, shape (T, 4, 4)
        ``poses[t]`` takes frame t's points to the reference (:func:`register_sequence`).
    ellipsoid : Ellipsoid
    sigma : float, optional
        Spatial smoothing of the per-pixel mean squares (pixels).
    floor : float, optional
        Least RMS deviation (mm) a weight is computed from, so no pixel dominates.

    Returns
    -------
    ndarray, float32, shape (H, W)
        In (0, 1]; 0 where no frame (or only one) has data.

    Raises
    ------
    ValueError
        If there are fewer than 3 maps, or shapes disagree.

    Examples
    --------
    >>> import numpy as np, facesynth
    >>> e = facesynth.Ellipsoid([0, 0, 0], np.eye(3), [80, 100, 90], extent=(-70, 70, -60, 60))
    >>> rng = np.random.default_rng(0)
    >>> maps = [np.full((16, 24), 90.0, np.float32) + rng.normal(0, 0.1, (16, 24)).astype(np.float32)
    ...         for _ in range(5)]
    >>> for m in maps:
    ...     m[:, :4] += rng.normal(0, 2.0, (16, 4)).astype(np.float32)   # a noisy rim
    >>> w = facesynth.stability_weights(maps, np.stack([np.eye(4)] * 5), ellipsoid=e)
    >>> bool(w[:, :3].max() < 0.05 < 0.5 < np.median(w[:, 8:]))   # the rim pulls far less
    True
    """
    from .filter import smooth

    e = _ellipsoid(ellipsoid)
    frames = [_map(f"maps[{i}]", m) for i, m in enumerate(maps)]
    if len(frames) < 3:
        raise ValueError(f"maps: expected at least 3 maps to tell steady pixels from unsteady ones, got {len(frames)}")
    shape = frames[0].shape
    for i, f in enumerate(frames):
        if f.shape != shape:
            raise ValueError(f"maps[{i}]: expected shape {shape} (that of maps[0]), got {f.shape}")
    P = np.asarray(poses, dtype=np.float64)
    if P.shape != (len(frames), 4, 4):
        raise ValueError(f"poses: expected shape ({len(frames)}, 4, 4), got {P.shape}")
    if not (math.isfinite(sigma) and sigma >= 0 and math.isfinite(floor) and floor > 0):
        raise ValueError(f"sigma, floor: expected sigma >= 0 and floor > 0, got {sigma!r}, {floor!r}")
    registered = np.stack([m if t == 0 else resample_map(m, P[t], ellipsoid=e)[0] for t, m in enumerate(frames)])
    count = np.isfinite(registered).sum(axis=0)
    with np.errstate(invalid="ignore"), __import__("warnings").catch_warnings():
        __import__("warnings").simplefilter("ignore", RuntimeWarning)
        centre = np.nanmedian(registered, axis=0)
        # Mean square about the median, corrected for the median's own share (n / (n - 1)).
        ms = np.nanmean((registered - centre) ** 2, axis=0) * count / np.maximum(count - 1, 1)
    ms = np.where(count >= 2, ms, np.nan).astype(np.float32)
    if sigma > 0:
        ms = smooth(ms, sigma=(0.0, sigma, sigma), mode="nearest", min_weight=0.2)
    w = 1.0 / np.maximum(ms, floor * floor)
    w = np.where(np.isfinite(w), w, 0.0)
    top = float(w.max())
    return (w / top if top > 0 else w).astype(np.float32)


def _confidence(name: str, value: ArrayLike, shape: tuple[int, ...]) -> NDArray[np.float32]:
    W = np.asarray(value)
    if W.shape != shape:
        raise ValueError(f"{name}: expected shape {shape} (that of the maps), got {W.shape}")
    if not np.issubdtype(W.dtype, np.floating):
        raise ValueError(f"{name}: expected a float32 (H, W) map in [0, 1], got dtype {W.dtype}")
    W = np.nan_to_num(W.astype(np.float32), nan=0.0)
    if not (np.all(np.isfinite(W)) and W.min(initial=0.0) >= 0):
        raise ValueError(f"{name}: expected values in [0, 1] (NaN counts as 0)")
    return np.ascontiguousarray(np.minimum(W, 1.0))


def _carried(reference: NDArray[np.float32], pose: NDArray[np.float64], e: Ellipsoid,
             mask: NDArray[np.bool_], weights: NDArray[np.float32] | None = None) -> list[Any]:
    """The reference's ``mask`` (and ``weights``) carried into a frame whose points ``pose``
    takes to the reference: each frame pixel gets the value of the reference point its ray
    sees (the reference resampled into the frame's pose), False / 0 where it sees none."""
    return _carried_and_seen(reference, pose, e, mask, weights)[1:]


def _carried_and_seen(reference: NDArray[np.float32], pose: NDArray[np.float64], e: Ellipsoid,
                      mask: NDArray[np.bool_], weights: NDArray[np.float32] | None = None) -> list[Any]:
    """As :func:`_carried`, with the reference's displacement as the frame's rays see it first."""
    planes = [mask.astype(np.float32)] + ([weights] if weights is not None else [])
    seen, ch = resample_map(reference, np.linalg.inv(pose), ellipsoid=e, channels=np.dstack(planes))
    assert ch is not None
    ch = np.nan_to_num(ch, nan=0.0)
    out: list[Any] = [seen, ch[..., 0] > 0.5]
    if weights is not None:
        out.append(np.ascontiguousarray(np.clip(ch[..., 1], 0.0, None), dtype=np.float32))
    if not out[1].any():
        out[1] = mask
    return out


def _rigid_part(frame: NDArray[np.float32], seen: NDArray[np.float32], mask: NDArray[np.bool_],
                gate: float) -> NDArray[np.bool_] | None:
    """``mask`` (a frame's pixels) less the region where ``frame`` departs from ``seen`` (the
    reference resampled into the frame's registered pose) by more than ``gate`` robust
    standard deviations (see register_sequence's ``gate``), or None if there is none."""
    from scipy import ndimage

    from .filter import smooth

    residual = np.where(mask, frame - seen, np.nan).astype(np.float32)
    s = _GATE_SIGMA
    smoothed = np.abs(smooth(residual, sigma=(0.0, s, s), mode="nearest", min_weight=0.3))
    finite = smoothed[np.isfinite(smoothed)]
    if finite.size == 0:
        return None
    threshold = gate * 1.4826 * float(np.median(finite))
    with np.errstate(invalid="ignore"):
        moving = smoothed > threshold
    if moving.sum() < _GATE_MIN_FRACTION * mask.sum():
        return None
    moving = ndimage.binary_dilation(moving, iterations=_GATE_GROW)
    rest = mask & ~moving
    return rest if rest.any() else None


def register_sequence(
    maps: Sequence[ArrayLike] | NDArray[np.float32],
    *,
    ellipsoid: Ellipsoid,
    mask: ArrayLike | None = None,
    refine: bool = True,
    weighting: Weighting | None = "confidence",
    confidence: Sequence[ArrayLike] | NDArray[np.float32] | None = None,
    gate: float | None = SEQUENCE_GATE,
    smooth_window: int | None = None,
    progress: Callable[[int], None] | None = None,
    **icp_options: Any,
) -> tuple[NDArray[np.float64], list[IcpResult]]:
    """Poses of a sequence of maps relative to the first: chained, then refined (§3.1).

    Frame t is registered to frame t-1 starting from the previous step's motion, the steps
    are chained, ``T_{0,t} = T_{0,t-1} T_{t-1,t}``, and the chained estimate starts a direct
    registration of frame t to frame 0, so that errors do not add up along the sequence.
    With ``weighting="confidence"`` (default) and ``confidence`` given, each moving frame's
    points are weighted by its built confidence W (lower at grazing angles and seams, where
    the measurement is noisier) in both registrations; this costs nothing extra. With
    ``weighting="stability"`` (3 frames or more), every frame is instead registered to frame 0
    once more with per-pixel weights from how steady each pixel was over the sequence
    (:func:`stability_weights`, carried into each frame like the mask), at twice the cost.
    With ``gate`` (default :data:`SEQUENCE_GATE`) and ``refine``, a frame with a region that
    clearly moved non-rigidly against frame 0 (a blink) is registered once more without it.

    Parameters
    ----------
    maps : sequence of (H, W) float32 arrays, or an array (T, H, W)
        Displacement maps on one ellipsoid grid; the first is the reference.
    ellipsoid : Ellipsoid
    mask : array_like, bool, shape (H, W), optional
        Pixels of the first map taking part; default :func:`upper_face_mask` of it with
        ``below_tip_mm=SEQUENCE_BELOW_TIP_MM``: the upper face and the nose down to its tip.
        For frame t the mask is carried along with the head: frame t's pixels that see a
        masked point of the first map under the current pose estimate take part, so the same
        part of the face is used however the head turns.
    refine : bool, optional
        Register each frame directly to frame 0 after chaining (default True).
    weighting : {"confidence", "stability", None}, optional
        ``"confidence"`` (default): each frame's points weighted by ``confidence`` (without
        it, as ``None``). ``"stability"``: a second pass weighted by :func:`stability_weights`
        (with ``refine``, for 3 frames or more). ``None``: every pixel of the mask pulls alike.
    confidence : sequence of (H, W) float32 arrays, or an array (T, H, W), optional
        Per-frame confidence W in [0, 1] (NaN counts as 0), as the build stage writes it;
        :func:`register_video` passes the video's.
    gate : float or None, optional
        After a frame's refinement, its residual against frame 0 (frame 0 resampled into
        the frame's pose, in the carried mask) is smoothed by a NaN-aware Gaussian of 3
        pixels, and the pixels where it exceeds ``gate`` robust standard deviations of that
        frame's smoothed residual (grown by 3 pixels) are left out of one more registration,
        if they make at least 0.2% of the mask. Noise, spread over the whole mask, does not
        trip it; a blinking eyelid does (:data:`SEQUENCE_GATE`). A frame with no such region
        keeps its pose bitwise, and so do all other frames (the chain runs on the poses
        before the gate). ``None`` turns it off.
    smooth_window : int, optional
        If given, the poses are finally smoothed over time by :func:`smooth_trajectory`
        with this window (odd, frames): a local quadratic fit, which assumes that the head
        moves smoothly over the window. Off by default; ``results`` stay those of the
        registrations.
    progress : callable, optional
        Called with the index of each frame done.
    **icp_options
        Passed to :func:`icp` (method, trim, max_iterations, ...).

    Returns
    -------
    poses : ndarray, float64, shape (T, 4, 4)
        ``poses[t]`` takes frame t's points to frame 0's; ``poses[0]`` is the identity.
    results : list of IcpResult
        The final registration of each frame (``results[0]`` is frame 0 against itself).

    Raises
    ------
    ValueError
        If there are no maps, shapes differ, or an option is invalid.

    Examples
    --------
    >>> import numpy as np, facesynth
    >>> e = facesynth.Ellipsoid([0, 0, 0], np.eye(3), [80, 100, 90], extent=(-70, 70, -60, 60))
    >>> rays = e.rays((32, 48)).astype(np.float64)
    >>> def head(z):
    ...     v, o = rays / [80, 100, 90], -np.array([0, 0, z]) / [80, 100, 90]
    ...     a, b, c = (v * v).sum(-1), 2 * (o * v).sum(-1), (o * o).sum() - 1
    ...     return ((-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)).astype(np.float32)
    >>> poses, _ = facesynth.register_sequence([head(0), head(0.5), head(1.0)], ellipsoid=e,
    ...                                        mask=np.ones((32, 48), bool))
    >>> np.round(poses[:, 2, 3], 2).tolist()
    [0.0, -0.5, -1.0]
    """
    e = _ellipsoid(ellipsoid)
    frames = [_map(f"maps[{i}]", m) for i, m in enumerate(maps)]
    if not frames:
        raise ValueError("maps: expected at least one map")
    shape = frames[0].shape
    for i, f in enumerate(frames):
        if f.shape != shape:
            raise ValueError(f"maps[{i}]: expected shape {shape} (that of maps[0]), got {f.shape}")
    reference = frames[0]
    if weighting not in ("confidence", "stability", None):
        raise ValueError(f"weighting: expected 'confidence', 'stability' or None, got {weighting!r}")
    if "weights" in icp_options:
        raise ValueError("weights: not an option of register_sequence (see weighting=)")
    if smooth_window is not None:
        _window(smooth_window)
    if gate is not None and not (isinstance(gate, (int, float, np.floating)) and not isinstance(gate, bool)
                                 and math.isfinite(gate) and gate > 0):
        raise ValueError(f"gate: expected a number of robust standard deviations > 0, or None, got {gate!r}")
    conf: list[NDArray[np.float32] | None] = [None] * len(frames)
    if confidence is not None:
        if len(confidence) != len(frames):
            raise ValueError(f"confidence: expected {len(frames)} maps (one per frame), got {len(confidence)}")
        if weighting == "confidence":
            conf = [_confidence(f"confidence[{i}]", c, shape) for i, c in enumerate(confidence)]
    if mask is None:
        if not np.isfinite(reference).any():
            raise ValueError("maps[0]: has no finite value (all NaN)")
        mask = upper_face_mask(reference, e, below_tip_mm=SEQUENCE_BELOW_TIP_MM)
    poses = np.zeros((len(frames), 4, 4))
    poses[0] = np.eye(4)
    results = [icp(reference, reference, ellipsoid=e, mask=mask, **icp_options)]
    results[0] = IcpResult(np.eye(4), results[0].rms, 0, True, results[0].inliers, results[0].fitness,
                           results[0].points, results[0].settings)
    if progress is not None:
        progress(0)
    ref_mask = np.asarray(mask, dtype=bool)
    masks = [ref_mask]
    step = np.eye(4)
    # The chain runs on the poses before any gate, so that a gated frame changes no other.
    anchor = np.eye(4)
    for t in range(1, len(frames)):
        # Frame to frame, starting from the previous step's motion (heads move smoothly).
        local = icp(frames[t - 1], frames[t], ellipsoid=e, mask=masks[t - 1], init=step, weights=conf[t], **icp_options)
        step = local.transform
        chained = anchor @ step
        if refine:
            # The mask is the reference's, carried along with the head into frame t.
            (m,) = _carried(reference, chained, e, ref_mask)
            result = icp(reference, frames[t], ellipsoid=e, mask=m, init=chained, weights=conf[t], **icp_options)
            poses[t] = result.transform
        else:
            result, poses[t] = local, chained
        anchor = poses[t].copy()
        seen, m = _carried_and_seen(reference, poses[t], e, ref_mask)
        if gate is not None and refine:
            # A region that moved non-rigidly against frame 0 (a blink): once more without it.
            rigid = _rigid_part(frames[t], seen, m, float(gate))
            if rigid is not None:
                result = icp(reference, frames[t], ellipsoid=e, mask=rigid, init=poses[t], weights=conf[t], **icp_options)
                poses[t] = result.transform
        masks.append(m)
        results.append(result)
        if progress is not None:
            progress(t)
    if weighting == "stability" and refine and len(frames) >= 3:
        weights = stability_weights(frames, poses, ellipsoid=e)
        for t in range(1, len(frames)):
            m, w = _carried(reference, poses[t], e, ref_mask, weights)
            result = icp(reference, frames[t], ellipsoid=e, mask=m, init=poses[t], weights=w, **icp_options)
            poses[t] = result.transform
            results[t] = result
    if smooth_window is not None:
        poses = smooth_trajectory(poses, window=smooth_window)
    return poses, results


def register_video(
    video: Video3D,
    *,
    mask: ArrayLike | None = None,
    reference: int = 0,
    weighting: Weighting | None = "confidence",
    gate: float | None = SEQUENCE_GATE,
    smooth_window: int | None = None,
    resample: bool = True,
    progress: bool = False,
    **icp_options: Any,
) -> list[IcpResult]:
    """Registers every frame of a 3D video to its first, writes the poses and resamples.

    Runs :func:`register_sequence` on the stored maps, composes the result with any pose
    already stored (so running it twice is harmless), writes each frame's rig-to-reference
    pose to meta.json and, with ``resample``, replaces every frame's D, W and texture by
    their values in the reference pose (:func:`resample_map`). Everything is committed in
    one atomic batch with a provenance entry; an exception leaves the video as it was.

    Parameters
    ----------
    video : Video3D
    mask : array_like, bool, shape (H, W), optional
        Default :func:`upper_face_mask` of the reference frame.
    reference : int, optional
        Must be 0 (the paper registers to the first frame); reserved.
    weighting : {"confidence", "stability", None}, optional
        As :func:`register_sequence`; ``"confidence"`` (default) weights each frame's points
        by the video's confidence W.
    gate : float or None, optional
        As :func:`register_sequence`: frames with a region that moved non-rigidly (a blink)
        are registered again without it; ``None`` turns it off.
    smooth_window : int, optional
        As :func:`register_sequence`: smooth the poses over this many frames (off by default).
    resample : bool, optional
        Resample the maps into the reference pose (default True).
    progress : bool, optional
        Show a progress bar (tqdm) on stderr.
    **icp_options
        Passed to :func:`icp`.

    Returns
    -------
    list of IcpResult
        Per frame, its registration to the reference.

    Raises
    ------
    ValueError
        If the video has no frames, or as :func:`icp`.
    """
    if reference != 0:
        raise ValueError(f"reference: only frame 0 is supported, got {reference!r}")
    n = len(video)
    if n == 0:
        raise ValueError(f"video: {video.path} has no frames")
    e = video.ellipsoid
    maps = [video.displacement(i) for i in range(n)]
    confidence = [video.confidence(i) for i in range(n)] if weighting == "confidence" else None
    bar = None
    if progress:
        from tqdm import tqdm  # type: ignore[import-untyped]

        bar = tqdm(total=2 * n if resample else n, desc="register", unit="frame")
    poses, results = register_sequence(
        maps, ellipsoid=e, mask=mask, weighting=weighting, confidence=confidence, gate=gate,
        smooth_window=smooth_window, progress=(lambda _i: bar.update(1)) if bar else None, **icp_options
    )
    old = video.poses
    new = np.array([poses[t] @ old[t] for t in range(n)])
    with video.batch():
        if resample:
            for t in range(1, n):
                W = np.nan_to_num(video.confidence(t), nan=0.0)
                channels = np.concatenate([W[..., None], video.texture(t)], axis=-1).astype(np.float32)
                D, ch = resample_map(maps[t], poses[t], ellipsoid=e, channels=channels)
                assert ch is not None
                W2 = np.where(np.isfinite(D), np.clip(np.nan_to_num(ch[..., 0], nan=0.0), 0.0, 1.0), 0.0)
                video.write_frame(t, D, W2.astype(np.float32), ch[..., 1:], pose=new[t])
                if bar:
                    bar.update(1)
            if bar:
                bar.update(1)
        video.set_poses(new)
        rms = [r.rms for r in results[1:]] or [0.0]
        video.add_provenance(
            "register",
            settings={**(results[-1].settings if results else {}), "resampled": bool(resample), "weighting": weighting,
                      "gate": gate, "smooth_window": smooth_window,
                      "mask": "given" if mask is not None else "upper_face_mask"},
            inputs=["."],
            run={"video": str(video.path.resolve())},
            rms_mm_median=float(np.median(rms)),
            rms_mm_max=float(np.max(rms)),
            converged=int(sum(r.converged for r in results)),
        )
    if bar:
        bar.close()
    return results


Gauge = Literal["first", "best"]


def _rigid_stack(name: str, value: ArrayLike) -> NDArray[np.float64]:
    P = np.asarray(value, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4) or len(P) == 0:
        raise ValueError(f"{name}: expected rigid poses of shape (T, 4, 4) with T >= 1, got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError(f"{name}: must be finite")
    R = P[:, :3, :3]
    if not (np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-6) and np.all(np.linalg.det(R) > 0)):
        raise ValueError(f"{name}: the 3x3 blocks must be rotations (orthonormal, det +1)")
    return P


def _angle_deg(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation angles (deg) of a stack of rotation matrices, accurate for small angles
    (from the skew part and the trace together, not the trace alone)."""
    skew = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=-1)
    trace = np.trace(R, axis1=1, axis2=2)
    return np.degrees(np.arctan2(0.5 * np.linalg.norm(skew, axis=-1), 0.5 * (trace - 1.0)))


def _rigid_inverse(P: NDArray[np.float64]) -> NDArray[np.float64]:
    out = np.zeros_like(P)
    Rt = P[..., :3, :3].swapaxes(-1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ P[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


@dataclass(frozen=True)
class PoseErrors:
    """Per-frame errors of an estimated pose trajectory against the true one
    (:func:`pose_errors`).

    Attributes
    ----------
    rotation_deg : ndarray, float64, shape (T,)
        Angle of ``inv(G @ true[t]) @ estimated[t]`` (degrees), G the gauge.
    translation_mm : ndarray, float64, shape (T,)
        ``|estimated[t][:3, 3] - (G @ true[t])[:3, 3]|`` (mm).
    relative_rotation_deg : ndarray, float64, shape (T - 1,)
        Relative pose error between consecutive frames (gauge-free): the angle of
        ``inv(inv(true[t-1]) @ true[t]) @ (inv(estimated[t-1]) @ estimated[t])``.
    relative_translation_mm : ndarray, float64, shape (T - 1,)
        The length of that transform's translation.
    gauge : ndarray, float64, shape (4, 4)
        G: the rigid transform applied to the true trajectory before comparing.
    kind : {"first", "best"}
        How G was chosen.
    """

    rotation_deg: NDArray[np.float64]
    translation_mm: NDArray[np.float64]
    relative_rotation_deg: NDArray[np.float64]
    relative_translation_mm: NDArray[np.float64]
    gauge: NDArray[np.float64]
    kind: Gauge

    def summary(self) -> dict[str, float]:
        """Medians and 95th percentiles: ``rotation_median_deg``, ``rotation_p95_deg``,
        ``translation_median_mm``, ``translation_p95_mm``, ``rpe_rotation_median_deg``,
        ``rpe_rotation_p95_deg``, ``rpe_translation_median_mm``, ``rpe_translation_p95_mm``.

        With ``kind="first"`` frame 0 (exact by construction) is left out of the absolute
        figures; with ``"best"`` every frame counts. NaN where there is nothing to count."""

        def stats(x: NDArray[np.float64]) -> tuple[float, float]:
            if x.size == 0:
                return float("nan"), float("nan")
            return float(np.median(x)), float(np.percentile(x, 95))

        skip = 1 if self.kind == "first" and len(self.rotation_deg) > 1 else 0
        out: dict[str, float] = {}
        for key, x in (("rotation", self.rotation_deg[skip:]), ("translation", self.translation_mm[skip:]),
                       ("rpe_rotation", self.relative_rotation_deg), ("rpe_translation", self.relative_translation_mm)):
            unit = "deg" if key.endswith("rotation") else "mm"
            out[f"{key}_median_{unit}"], out[f"{key}_p95_{unit}"] = stats(x)
        return out


def pose_errors(estimated: ArrayLike, true: ArrayLike, *, gauge: Gauge = "first") -> PoseErrors:
    """Errors of an estimated pose trajectory against the true one, in a stated gauge.

    A trajectory of registered poses is known only up to the choice of the reference frame
    (the gauge): ``estimated[t]`` takes frame t's points into the coordinates of an estimated
    reference, which differs from the true reference by a fixed rigid transform G (with maps
    that are measured, G is frame 0's own measurement bias). The errors are those of
    ``estimated[t]`` against ``G @ true[t]``:

    - ``gauge="first"``: G makes frame 0 exact, ``G = estimated[0] @ inv(true[0])``. With
      ``true`` relative to frame 0 and ``estimated[0]`` the identity (as
      :func:`register_sequence` returns it) G is the identity: the error of ``T_{0,t}``
      against ``P_0^-1 P_t``. Every frame's error then carries frame 0's own bias.
    - ``gauge="best"``: the absolute trajectory error (ATE) of Sturm et al. (2012, the TUM
      RGB-D benchmark), here with G a full rigid pose found from all frames by least squares
      on the poses (not Horn's alignment of positions alone): its rotation is the chordal L2
      mean of ``R_est[t] R_true[t]^T``, the rotation nearest (in the Frobenius norm, by an
      SVD with det +1) to their sum, which minimises ``sum_t |R_G R_true[t] - R_est[t]|_F^2``;
      its translation then minimises ``sum_t |R_G p_true[t] + t_G - p_est[t]|^2``, i.e.
      ``t_G = mean_t(p_est[t] - R_G p_true[t])``.

    The relative pose error (RPE) between consecutive frames does not depend on the gauge.

    Parameters
    ----------
    estimated : array_like, float64, shape (T, 4, 4)
        Estimated poses (e.g. :func:`register_sequence`'s, frame t to frame 0).
    true : array_like, float64, shape (T, 4, 4)
        True poses in the same convention (x_ref = true[t] x_t). Any fixed reference will
        do: with a rig's rig-to-reference poses ``P`` pass ``P`` or ``inv(P[0]) @ P``.
    gauge : {"first", "best"}, optional

    Returns
    -------
    PoseErrors

    Raises
    ------
    ValueError
        If the stacks differ in length, are not (T, 4, 4) rigid transforms, or ``gauge`` is
        unknown.

    Examples
    --------
    >>> import numpy as np
    >>> true = np.stack([np.eye(4)] * 5); true[:, 0, 3] = np.arange(5.0)
    >>> est = true.copy(); est[0, 1, 3] += 0.5     # only frame 0 is off, by 0.5 mm
    >>> np.round(pose_errors(est, true, gauge="first").translation_mm, 3).tolist()
    [0.0, 0.5, 0.5, 0.5, 0.5]
    >>> np.round(pose_errors(est, true, gauge="best").translation_mm, 3).tolist()
    [0.4, 0.1, 0.1, 0.1, 0.1]
    """
    E = _rigid_stack("estimated", estimated)
    P = _rigid_stack("true", true)
    if len(E) != len(P):
        raise ValueError(f"estimated, true: expected the same number of poses, got {len(E)} and {len(P)}")
    if gauge == "first":
        G = E[0] @ _rigid_inverse(P[0])
    elif gauge == "best":
        G = np.eye(4)
        G[:3, :3] = _nearest_rotation(np.einsum("tij,tkj->ik", E[:, :3, :3], P[:, :3, :3]))
        G[:3, 3] = np.mean(E[:, :3, 3] - P[:, :3, 3] @ G[:3, :3].T, axis=0)
    else:
        raise ValueError(f"gauge: expected 'first' or 'best', got {gauge!r}")
    aligned = G @ P
    delta = _rigid_inverse(aligned) @ E
    rel_true = _rigid_inverse(P[:-1]) @ P[1:]
    rel_est = _rigid_inverse(E[:-1]) @ E[1:]
    rel = _rigid_inverse(rel_true) @ rel_est
    return PoseErrors(
        rotation_deg=_angle_deg(delta[:, :3, :3]),
        translation_mm=np.linalg.norm(E[:, :3, 3] - aligned[:, :3, 3], axis=-1),
        relative_rotation_deg=_angle_deg(rel[:, :3, :3]),
        relative_translation_mm=np.linalg.norm(rel[:, :3, 3], axis=-1),
        gauge=G,
        kind=gauge,
    )


def _nearest_rotation(M: NDArray[np.float64]) -> NDArray[np.float64]:
    """The rotation nearest to M in the Frobenius norm (SVD, det +1)."""
    U, _, Vt = np.linalg.svd(M)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ S @ Vt


def _window(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 3 or value % 2 == 0:
        raise ValueError(f"window: expected an odd number of frames >= 3, got {value!r}")
    return int(value)


def smooth_trajectory(poses: ArrayLike, *, window: int = 9) -> NDArray[np.float64]:
    """Smooths a pose trajectory over time by a local quadratic fit (Savitzky-Golay).

    Each rotation is written as a rotation vector about the trajectory's chordal L2 mean
    rotation, and each coordinate of that vector and of the translation is replaced by the
    value at the frame of a least-squares quadratic fitted over ``window`` frames centred on
    it (``scipy.signal.savgol_filter``, order 2; the first and last frames by the fit of the
    first and last window). A trajectory that is quadratic in time (and turns about one axis)
    is kept exactly; per-frame errors that are independent from frame to frame shrink (by
    about 0.6 in standard deviation for 9 frames). At 25 frames a second, 9 frames (0.36 s)
    pass head motion up to about 2 Hz nearly unchanged (half power at about 4.6 Hz), so this
    assumes a head that moves smoothly at that scale. The result is re-expressed relative to
    its first frame when the input's first pose is the identity (as
    :func:`register_sequence` returns it).

    Parameters
    ----------
    poses : array_like, float64, shape (T, 4, 4)
        Rigid poses, one per frame.
    window : int, optional
        Frames in each fit: odd, at least 3; shortened to the longest odd length <= T.

    Returns
    -------
    ndarray, float64, shape (T, 4, 4)
        The input unchanged if T < 3.

    Raises
    ------
    ValueError
        If ``poses`` is not a stack of rigid 4x4 transforms or ``window`` is not odd >= 3.

    Examples
    --------
    >>> import numpy as np
    >>> poses = np.stack([np.eye(4)] * 7)
    >>> poses[:, 0, 3] = 0.1 * np.arange(1, 8) ** 2           # a quadratic path is kept
    >>> poses[3, 1, 3] = 0.7                                  # a jump in one frame is not
    >>> out = smooth_trajectory(poses, window=5)
    >>> bool(np.allclose(out[:, 0, 3], poses[:, 0, 3])), round(float(out[3, 1, 3]), 3)
    (True, 0.34)
    """
    from scipy.signal import savgol_filter
    from scipy.spatial.transform import Rotation

    P = _rigid_stack("poses", poses)
    w = _window(window)
    n = len(P)
    w = min(w, n if n % 2 else n - 1)
    if w < 3:
        return P.copy()
    mean = _nearest_rotation(P[:, :3, :3].sum(axis=0))
    tangent = Rotation.from_matrix(np.einsum("ji,tjk->tik", mean, P[:, :3, :3])).as_rotvec()
    order = min(2, w - 1)
    tangent = savgol_filter(tangent, w, order, axis=0, mode="interp")
    shift = savgol_filter(P[:, :3, 3], w, order, axis=0, mode="interp")
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = mean @ Rotation.from_rotvec(tangent).as_matrix()
    out[:, :3, 3] = shift
    if np.array_equal(P[0], np.eye(4)):
        out = _rigid_inverse(out[0]) @ out
        out[0] = np.eye(4)
    return out
