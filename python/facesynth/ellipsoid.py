"""The ellipsoid of the displacement mapping (paper §2.2).

An :class:`Ellipsoid` has a centre, three orthonormal axes (v1 ear to ear towards the face's
left, v2 up, v3 out of the face) and three radii, in millimetres: 9 degrees of freedom. With
an angular ``extent`` it defines the equi-angular ray grid of every map: column ``x`` of a
(H, W) map looks along parametric longitude
``lon_min + (x + 0.5) (lon_max - lon_min) / W`` and row ``y`` along latitude
``lat_max - (y + 0.5) (lat_max - lat_min) / H``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _core

#: Default angular extent of a map in degrees: (lon_min, lon_max, lat_min, lat_max).
DEFAULT_EXTENT_DEG: tuple[float, float, float, float] = (-100.0, 100.0, -75.0, 70.0)


def _vector3(name: str, value: ArrayLike) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{name}: expected 3 numbers, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: must be finite, got {arr.tolist()}")
    return arr


@dataclass(frozen=True, eq=False)
class Ellipsoid:
    """An ellipsoid and the angular extent of the maps it defines.

    Parameters
    ----------
    centre : array_like, shape (3,)
        Centre in mm.
    axes : array_like, shape (3, 3)
        Rows v1, v2, v3: orthonormal and right-handed.
    radii : array_like, shape (3,)
        Radii along v1, v2, v3 in mm, all > 0.
    extent : tuple of 4 floats, optional
        (lon_min, lon_max, lat_min, lat_max) in degrees.

    Raises
    ------
    ValueError
        If a value is not finite, a radius is not positive, or the axes are not a rotation.

    Examples
    --------
    >>> import numpy as np
    >>> e = Ellipsoid(centre=[0, 0, 0], axes=np.eye(3), radii=[75, 115, 95])
    >>> e.rays((4, 8)).shape
    (4, 8, 3)
    """

    centre: NDArray[np.float64]
    axes: NDArray[np.float64]
    radii: NDArray[np.float64]
    extent: tuple[float, float, float, float] = field(default=DEFAULT_EXTENT_DEG)

    def __post_init__(self) -> None:
        centre = _vector3("centre", self.centre)
        radii = _vector3("radii", self.radii)
        axes = np.asarray(self.axes, dtype=np.float64)
        if axes.shape != (3, 3):
            raise ValueError(f"axes: expected shape (3, 3), got {axes.shape}")
        if not np.all(np.isfinite(axes)):
            raise ValueError("axes: must be finite")
        if np.any(radii <= 0):
            raise ValueError(f"radii: must all be > 0, got {radii.tolist()}")
        if not np.allclose(axes @ axes.T, np.eye(3), atol=1e-6) or np.linalg.det(axes) < 0:
            raise ValueError("axes: rows must be orthonormal and right-handed (a rotation)")
        extent = tuple(float(v) for v in self.extent)
        if len(extent) != 4 or not all(math.isfinite(v) for v in extent):
            raise ValueError(f"extent: expected 4 finite numbers in degrees, got {self.extent!r}")
        lon0, lon1, lat0, lat1 = extent
        if not (-180 <= lon0 < lon1 <= 180 and -90 < lat0 < lat1 < 90):
            raise ValueError(
                "extent: need -180 <= lon_min < lon_max <= 180 and -90 < lat_min < lat_max < 90 "
                f"(degrees), got {extent}"
            )
        for name, value in (("centre", centre), ("axes", axes), ("radii", radii)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "extent", extent)

    @property
    def extent_radians(self) -> tuple[float, float, float, float]:
        """The extent in radians, as the kernels take it."""
        lon0, lon1, lat0, lat1 = (math.radians(v) for v in self.extent)
        return (lon0, lon1, lat0, lat1)

    def packed(self) -> NDArray[np.float64]:
        """The 15 numbers the kernels take: centre (3), axes row-major (9), radii (3)."""
        return np.concatenate([self.centre, self.axes.ravel(), self.radii])

    def rays(self, shape: tuple[int, int]) -> NDArray[np.float32]:
        """Unit ray direction of every pixel of a map of ``shape``.

        Parameters
        ----------
        shape : tuple of 2 ints
            (H, W) of the map.

        Returns
        -------
        ndarray, float32, shape (H, W, 3)

        Raises
        ------
        ValueError
            If a side is below 2 or above 16384 pixels.

        Examples
        --------
        >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95], extent=(-90, 90, -60, 60))
        >>> v = e.rays((3, 3))
        >>> np.allclose(v[1, 1], [0, 0, 1])
        True
        """
        return _core.ellipsoid_rays(self.packed(), self.extent_radians, _shape(shape))

    def project(self, points: ArrayLike, shape: tuple[int, int]) -> NDArray[np.float64]:
        """Where world points fall on a map of ``shape``: (col, row, distance) per point.

        Parameters
        ----------
        points : array_like, shape (N, 3)
            Points in mm.
        shape : tuple of 2 ints
            (H, W) of the map.

        Returns
        -------
        ndarray, float64, shape (N, 3)
            Fractional column and row (pixel centres at integers) and the distance from the
            centre in mm.

        Examples
        --------
        >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95], extent=(-90, 90, -60, 60))
        >>> e.project([[0, 0, 90]], (3, 3)).round(6).tolist()
        [[1.0, 1.0, 90.0]]
        """
        pts = np.ascontiguousarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points: expected shape (N, 3), got {pts.shape}")
        return _core.ellipsoid_project(self.packed(), self.extent_radians, _shape(shape), pts)

    def transformed(self, pose: ArrayLike) -> Ellipsoid:
        """This ellipsoid moved by a rigid 4x4 ``pose`` (x' = R x + t); radii and extent kept.

        Examples
        --------
        >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95])
        >>> T = np.eye(4); T[:3, 3] = [1, 2, 3]
        >>> e.transformed(T).centre.tolist()
        [1.0, 2.0, 3.0]
        """
        T = np.asarray(pose, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"pose: expected a finite 4x4 matrix, got shape {T.shape}")
        R, t = T[:3, :3], T[:3, 3]
        return Ellipsoid(R @ self.centre + t, (R @ self.axes.T).T, self.radii, self.extent)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready description (as stored in meta.json)."""
        return {
            "centre": self.centre.tolist(),
            "axes": self.axes.tolist(),
            "radii": self.radii.tolist(),
            "extent_deg": list(self.extent),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Ellipsoid:
        """The inverse of :meth:`to_dict`.

        Raises
        ------
        ValueError
            If a key is missing or a value is invalid.
        """
        try:
            return cls(data["centre"], data["axes"], data["radii"], tuple(data["extent_deg"]))
        except KeyError as missing:
            raise ValueError(f"ellipsoid: missing key {missing}") from None

    @classmethod
    def fit(
        cls,
        points: ArrayLike,
        *,
        weights: ArrayLike | None = None,
        method: str = "lsq",
        extent: tuple[float, float, float, float] = DEFAULT_EXTENT_DEG,
        orientation: ArrayLike | None = None,
    ) -> Ellipsoid:
        """The ellipsoid that best fits a point cloud on a surface (all 9 parameters).

        ``method="moments"`` takes the weighted centroid and the principal axes of the
        covariance, with radii ``sqrt(3 var)`` (exact for points spread evenly over a
        sphere). ``method="lsq"`` (default) refines the better of that start and an
        algebraic sphere fit (which suits a face-only cap, whose centroid lies far from the
        centre) by Levenberg-Marquardt least squares over centre, rotation and log-radii of
        the radial distance ``|q| (1 - 1 / |q / r|)`` of each point ``q`` (in the ellipsoid's
        frame) to the surface, weighted by ``weights``.

        The axes are then named and signed after ``orientation``: its rows are the rough
        world directions of v1 (ear to ear, to the face's left), v2 (up) and v3 (out of the
        face), by default the world axes +x, +y, +z. Each fitted axis goes to the hint row
        it is closest to, pointing the same way, and the frame is made right-handed.

        Parameters
        ----------
        points : array_like, shape (N, 3)
            At least 9 points in mm.
        weights : array_like, shape (N,), optional
            Non-negative weights (e.g. confidence).
        method : {"lsq", "moments"}, optional
        extent : tuple of 4 floats, optional
            The extent of the result, in degrees.
        orientation : array_like, shape (3, 3), optional
            Rows: approximate v1, v2, v3 in world coordinates.

        Returns
        -------
        Ellipsoid

        Raises
        ------
        ValueError
            If points are not (N, 3), not finite or too few, weights are negative or of the
            wrong length, or the method is unknown.

        Examples
        --------
        >>> rng = np.random.default_rng(0)
        >>> u = rng.normal(size=(2000, 3)); u /= np.linalg.norm(u, axis=1, keepdims=True)
        >>> e = Ellipsoid.fit(u * [75, 100, 95] + [1, 2, 3])
        >>> np.round(e.radii, 3).tolist(), np.round(e.centre, 3).tolist()
        ([75.0, 100.0, 95.0], [1.0, 2.0, 3.0])
        """
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points: expected shape (N, 3), got {pts.shape}")
        if len(pts) < 9:
            raise ValueError(f"points: need at least 9 points to fit 9 parameters, got {len(pts)}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("points: must be finite")
        if weights is None:
            w = np.ones(len(pts))
        else:
            w = np.asarray(weights, dtype=np.float64)
            if w.shape != (len(pts),):
                raise ValueError(f"weights: expected shape ({len(pts)},), got {w.shape}")
            if not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w > 0):
                raise ValueError("weights: must be finite, >= 0, and not all 0")
        hint = np.eye(3) if orientation is None else np.asarray(orientation, dtype=np.float64)
        if hint.shape != (3, 3) or not np.all(np.isfinite(hint)):
            raise ValueError(f"orientation: expected a finite (3, 3) matrix, got shape {hint.shape}")
        if method not in ("lsq", "moments"):
            raise ValueError(f"method: expected 'lsq' or 'moments', got {method!r}")

        centre, axes, radii = _fit_moments(pts, w)
        if method == "lsq":
            centre, axes, radii = _fit_least_squares(pts, w, centre, axes, radii)
        axes, radii = _name_axes(axes, radii, hint)
        return cls(centre, axes, radii, extent)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Ellipsoid):
            return NotImplemented
        return bool(
            np.array_equal(self.centre, other.centre)
            and np.array_equal(self.axes, other.axes)
            and np.array_equal(self.radii, other.radii)
            and self.extent == other.extent
        )

    __hash__ = None  # type: ignore[assignment]


def _shape(shape: tuple[int, int]) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape: expected (H, W), got {shape!r}") from None
    if h < 2 or w < 2:
        raise ValueError(f"shape: each side must be at least 2 pixels, got {(h, w)}")
    return h, w


def _fit_moments(
    pts: NDArray[np.float64], w: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Centroid, principal axes (rows) and radii sqrt(3 var) of a weighted cloud."""
    ws = w / w.sum()
    centre = ws @ pts
    d = pts - centre
    cov = (d * ws[:, None]).T @ d
    var, vec = np.linalg.eigh(cov)
    radii = np.sqrt(3.0 * np.maximum(var, 1e-12 * var.max()))
    return centre, vec.T, radii


def _radial_residuals(
    params: NDArray[np.float64], pts: NDArray[np.float64], sw: NDArray[np.float64], axes0: NDArray[np.float64]
) -> NDArray[np.float64]:
    from scipy.spatial.transform import Rotation

    centre, rotvec, log_r = params[:3], params[3:6], params[6:]
    axes = axes0 @ Rotation.from_rotvec(rotvec).as_matrix().T
    q = (pts - centre) @ axes.T
    norm_q = np.linalg.norm(q, axis=1)
    norm_u = np.linalg.norm(q / np.exp(log_r), axis=1)
    return sw * norm_q * (1.0 - 1.0 / np.maximum(norm_u, 1e-12))


def _fit_least_squares(
    pts: NDArray[np.float64],
    w: NDArray[np.float64],
    centre: NDArray[np.float64],
    axes: NDArray[np.float64],
    radii: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    # A deterministic subset keeps the fit fast on dense clouds.
    step = max(1, len(pts) // 20000)
    p, ws = pts[::step], w[::step]
    sw = np.sqrt(ws / ws.mean())

    # Second start: the algebraic sphere |x|^2 = 2 c.x + k, centred where a cap's
    # curvature points rather than at its centroid.
    a = np.hstack([2.0 * p, np.ones((len(p), 1))])
    sol, *_ = np.linalg.lstsq(a * sw[:, None], (p * p).sum(1) * sw, rcond=None)
    sphere_c = sol[:3]
    sphere_r = math.sqrt(max(sol[3] + sphere_c @ sphere_c, 1e-12))

    best = None
    for c0, r0 in ((centre, radii), (sphere_c, np.full(3, sphere_r))):
        x0 = np.concatenate([c0, np.zeros(3), np.log(r0)])
        res = least_squares(_radial_residuals, x0, args=(p, sw, axes), method="lm", x_scale="jac")
        if best is None or res.cost < best.cost:
            best = res
    assert best is not None
    x = best.x
    fitted_axes = axes @ Rotation.from_rotvec(x[3:6]).as_matrix().T
    return x[:3], fitted_axes, np.exp(x[6:])


def _name_axes(
    axes: NDArray[np.float64], radii: NDArray[np.float64], hint: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Orders and signs fitted axes (rows) after the hint rows, right-handed."""
    import itertools

    h = hint / np.linalg.norm(hint, axis=1, keepdims=True)
    dots = h @ axes.T  # dots[i, j]: hint i against fitted axis j
    perm = max(itertools.permutations(range(3)), key=lambda p: sum(abs(dots[i, p[i]]) for i in range(3)))
    out = np.array([axes[perm[i]] * (1.0 if dots[i, perm[i]] >= 0 else -1.0) for i in range(3)])
    if np.linalg.det(out) < 0:
        worst = int(np.argmin([abs(dots[i, perm[i]]) for i in range(3)]))
        out[worst] = -out[worst]
    # Re-orthonormalise against round-off.
    u, _, vt = np.linalg.svd(out)
    return u @ vt, radii[list(perm)]

