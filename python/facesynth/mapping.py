"""Displacement maps (paper §2.2): meshes and point clouds to maps, and their fusion (eq. 1).

A displacement map D (H, W) holds, for each pixel of an :class:`~facesynth.Ellipsoid`'s
equi-angular grid, the distance in mm along the pixel's unit ray ``v`` from the centre
``c`` to the surface, so that the surface point is ``x = c + D v``; NaN where there is no
data. Its confidence W (H, W) lies in [0, 1], 0 where there is no data.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _core
from .ellipsoid import Ellipsoid, _shape

if TYPE_CHECKING:
    import trimesh

__all__ = ["displacement_map", "displacement_map_from_points", "fuse_maps"]

Maps = tuple[NDArray[np.float32], NDArray[np.float32]]


def _float_array(name: str, value: Any, shape_text: str, ndim: int) -> NDArray[np.float64]:
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu" or arr.dtype == np.bool_:
        raise TypeError(f"{name}: expected a float array of shape {shape_text}, got dtype {arr.dtype}")
    if arr.ndim != ndim or (ndim == 2 and arr.shape[1] != 3):
        raise ValueError(f"{name}: expected shape {shape_text}, got {arr.shape}")
    return np.ascontiguousarray(arr, dtype=np.float64)


def _vertex_confidence(confidence: ArrayLike | None, n: int, per: str) -> NDArray[np.float32] | None:
    if confidence is None:
        return None
    c = np.asarray(confidence)
    if c.dtype.kind not in "fiu" or c.dtype == np.bool_:
        raise TypeError(f"confidence: expected floats in [0, 1], got dtype {c.dtype}")
    if c.shape != (n,):
        raise ValueError(f"confidence: expected one value per {per}, shape ({n},), got {c.shape}")
    return np.ascontiguousarray(c, dtype=np.float32)


def _mesh_arrays(mesh: Any) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        vertices, faces = mesh.vertices, mesh.faces
    elif isinstance(mesh, Sequence) and len(mesh) == 2:
        vertices, faces = mesh
    else:
        raise TypeError(f"mesh: expected a trimesh.Trimesh or a (vertices, faces) pair, got {type(mesh).__name__}")
    v = np.asarray(vertices)
    if v.dtype.kind != "f":
        raise TypeError(f"vertices: expected a float array of shape (N, 3), got dtype {v.dtype}")
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices: expected shape (N, 3), got {v.shape}")
    f = np.asarray(faces)
    if f.dtype.kind not in "iu":
        raise TypeError(f"faces: expected an integer array of shape (M, 3), got dtype {f.dtype}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces: expected shape (M, 3), got {f.shape}")
    if f.dtype.kind == "u" and f.size and int(f.max()) > np.iinfo(np.int64).max:
        raise ValueError("faces: index too large")
    return np.ascontiguousarray(v, dtype=np.float64), np.ascontiguousarray(f, dtype=np.int64)


def displacement_map(
    mesh: trimesh.Trimesh | tuple[ArrayLike, ArrayLike],
    *,
    ellipsoid: Ellipsoid,
    shape: tuple[int, int] = (512, 512),
    confidence: ArrayLike | None = None,
) -> Maps:
    """The displacement map of a triangle mesh: the outermost surface along every ray.

    Each triangle is rasterised in the map's (longitude, latitude) domain and every pixel
    in its footprint is intersected with its exact ray (in double precision); a pixel keeps
    the farthest hit, i.e. the surface a camera outside would see. Triangles that wrap
    round a pole are handled; triangles seen exactly edge-on from the centre are skipped.

    Parameters
    ----------
    mesh : trimesh.Trimesh or (vertices, faces)
        Vertices (N, 3) float in mm and faces (M, 3) integer indices.
    ellipsoid : Ellipsoid
        The map's ellipsoid and angular extent.
    shape : tuple of 2 ints, optional
        (H, W) of the map.
    confidence : array_like, shape (N,), optional
        Per-vertex confidence in [0, 1], interpolated barycentrically at each hit.
        Without it W is 1 wherever a ray hits.

    Returns
    -------
    D : ndarray, float32, shape (H, W)
        Distance along each pixel's unit ray in mm; NaN where the ray misses the mesh.
    W : ndarray, float32, shape (H, W)
        Confidence; 0 where the ray misses.

    Raises
    ------
    TypeError
        If vertices are not floats or faces not integers.
    ValueError
        If an array has the wrong shape, a vertex is NaN or infinite, the mesh is empty, a
        face refers past the vertices, or a confidence lies outside [0, 1].

    Examples
    --------
    >>> import numpy as np, trimesh
    >>> from facesynth import Ellipsoid, displacement_map
    >>> e = Ellipsoid([0, 0, 0], np.eye(3), [80, 100, 90])
    >>> D, W = displacement_map(trimesh.creation.icosphere(4, radius=95), ellipsoid=e, shape=(8, 8))
    >>> bool(np.all(np.abs(D - 95) < 0.5)), float(W.min())
    (True, 1.0)
    """
    if not isinstance(ellipsoid, Ellipsoid):
        raise TypeError(f"ellipsoid: expected a facesynth.Ellipsoid, got {type(ellipsoid).__name__}")
    vertices, faces = _mesh_arrays(mesh)
    conf = _vertex_confidence(confidence, len(vertices), "vertex")
    return _core.displacement_map_mesh(
        ellipsoid.packed(), ellipsoid.extent_radians, _shape(shape), vertices, faces, conf
    )


def displacement_map_from_points(
    points: ArrayLike,
    confidence: ArrayLike | None = None,
    *,
    ellipsoid: Ellipsoid,
    shape: tuple[int, int] = (512, 512),
    radius_px: float = 1.5,
    sigma_px: float | None = None,
    layer_mm: float = 4.0,
) -> Maps:
    """The displacement map of an unorganised point cloud with per-point confidence.

    Every pixel gathers the points whose map position lies within ``radius_px`` of its
    centre and keeps the outer layer: those at most ``layer_mm`` closer to the centre than
    the outermost one. Seen from the centre the surface is a distance function of direction;
    the pixel fits it to those points by weighted least squares as a linear function of
    their direction's offset from the pixel's ray (weights: a Gaussian of the pixel distance
    times the point's confidence), and D is the fit's value on the pixel's own ray. So D is
    the distance along that ray, with the local slope accounted for, not a point's radius.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Points in mm.
    confidence : array_like, shape (N,), optional
        Per-point confidence in [0, 1]; points of confidence 0 are ignored.
    ellipsoid : Ellipsoid
    shape : tuple of 2 ints, optional
        (H, W) of the map.
    radius_px : float, optional
        Reach of a point in pixels (at most 16). Pixels with no point in reach get no data,
        so the map extends at most this far beyond the cloud's edge.
    sigma_px : float, optional
        Width of the Gaussian kernel in pixels; default ``radius_px / 2``.
    layer_mm : float, optional
        Points further than this behind the outermost point on a ray belong to an inner
        layer (e.g. the far side of a fold) and are ignored.

    Returns
    -------
    D : ndarray, float32, shape (H, W)
        NaN where no point is in reach.
    W : ndarray, float32, shape (H, W)
        The kernel-weighted mean confidence of the points used; 0 where there are none.

    Raises
    ------
    ValueError
        If points are not (N, 3), not finite or none, a confidence lies outside [0, 1], or
        an option is not positive.

    Examples
    --------
    >>> import numpy as np
    >>> from facesynth import Ellipsoid, displacement_map_from_points
    >>> e = Ellipsoid([0, 0, 0], np.eye(3), [100, 100, 100], extent=(-10, 10, -10, 10))
    >>> rng = np.random.default_rng(0)
    >>> u = rng.normal(size=(20000, 3)); u[:, 2] = np.abs(u[:, 2]) + 8
    >>> pts = 90 * u / np.linalg.norm(u, axis=1, keepdims=True)
    >>> D, W = displacement_map_from_points(pts, ellipsoid=e, shape=(16, 16))
    >>> bool(np.nanmax(np.abs(D - 90)) < 1e-3)
    True
    """
    if not isinstance(ellipsoid, Ellipsoid):
        raise TypeError(f"ellipsoid: expected a facesynth.Ellipsoid, got {type(ellipsoid).__name__}")
    pts = _float_array("points", points, "(N, 3)", 2)
    conf = _vertex_confidence(confidence, len(pts), "point")
    sigma = radius_px / 2 if sigma_px is None else sigma_px
    return _core.displacement_map_points(
        ellipsoid.packed(),
        ellipsoid.extent_radians,
        _shape(shape),
        pts,
        conf,
        radius_px=float(radius_px),
        sigma_px=float(sigma),
        layer_mm=float(layer_mm),
    )


def _stack(name: str, maps: ArrayLike | Sequence[ArrayLike]) -> NDArray[np.float32]:
    if isinstance(maps, np.ndarray):
        arr = maps
    else:
        items = [np.asarray(m) for m in maps]  # type: ignore[union-attr]
        if not items:
            raise ValueError(f"{name}: need at least one map")
        shapes = {m.shape for m in items}
        if len(shapes) != 1:
            raise ValueError(f"{name}: every map must have the same shape, got {sorted(shapes)}")
        arr = np.stack(items)
    if arr.dtype.kind not in "fiu" or arr.dtype == np.bool_:
        raise TypeError(f"{name}: expected float maps, got dtype {arr.dtype}")
    if arr.ndim != 3:
        raise ValueError(f"{name}: expected K maps of shape (H, W), i.e. (K, H, W), got shape {arr.shape}")
    return np.ascontiguousarray(arr, dtype=np.float32)


def fuse_maps(
    displacements: ArrayLike | Sequence[ArrayLike],
    confidences: ArrayLike | Sequence[ArrayLike],
    *,
    combine: str = "max",
) -> Maps:
    """Confidence-weighted fusion of displacement maps (paper equation 1).

    ``D = sum_p w_p D_p`` with ``w_p = W_p / sum_q W_q`` over the maps that have data at
    the pixel (finite D and W > 0), so the weights sum to 1 at every pixel.

    Parameters
    ----------
    displacements : sequence of (H, W) arrays or array, shape (K, H, W)
        NaN where a map has no data.
    confidences : sequence of (H, W) arrays or array, shape (K, H, W)
        In [0, 1] (NaN is read as no data).
    combine : {"max", "sum"}, optional
        The fused confidence W: ``"max"`` (default) the largest confidence among the maps
        with data, so fusion never claims more than its best measurement; ``"sum"`` their
        sum clipped to 1, so agreeing measurements add up.

    Returns
    -------
    D : ndarray, float32, shape (H, W)
        NaN where no map has data.
    W : ndarray, float32, shape (H, W)
        0 where no map has data.

    Raises
    ------
    ValueError
        If the shapes differ, there is no map, a confidence lies outside [0, 1], or
        ``combine`` is unknown.

    Examples
    --------
    >>> import numpy as np
    >>> D, W = fuse_maps([np.full((2, 2), 100.0), np.full((2, 2), 104.0)],
    ...                  [np.full((2, 2), 0.25), np.full((2, 2), 0.75)])
    >>> D[0, 0].item(), W[0, 0].item()
    (103.0, 0.75)
    """
    d = _stack("displacements", displacements)
    c = _stack("confidences", confidences)
    if d.shape != c.shape:
        raise ValueError(f"confidences: expected the shape of displacements {d.shape}, got {c.shape}")
    return _core.fuse_maps(d, c, combine=combine)
