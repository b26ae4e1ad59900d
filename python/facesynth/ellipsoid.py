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
