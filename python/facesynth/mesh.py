"""Displacement maps back to textured triangle meshes (paper §2.2)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _core
from .ellipsoid import Ellipsoid

if TYPE_CHECKING:
    import trimesh

__all__ = ["map_to_mesh", "texture_image"]


def _map(name: str, value: ArrayLike, ndim: int, shape_text: str) -> NDArray[np.float32]:
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu" or arr.dtype == np.bool_:
        raise TypeError(f"{name}: expected a float array of shape {shape_text}, got dtype {arr.dtype}")
    if arr.ndim != ndim or (ndim == 3 and arr.shape[2] != 3):
        raise ValueError(f"{name}: expected shape {shape_text}, got {arr.shape}")
    return np.ascontiguousarray(arr, dtype=np.float32)


def texture_image(texture: ArrayLike) -> NDArray[np.uint8]:
    """A linear-RGB texture (H, W, 3) in [0, 1] as 8-bit sRGB (H, W, 3), NaN as black.

    Examples
    --------
    >>> texture_image(np.array([[[0.0, 0.5, 1.0]]])).tolist()
    [[[0, 188, 255]]]
    """
    return _core.texture_to_srgb8(_map("texture", texture, 3, "(H, W, 3)"))


def map_to_mesh(
    displacement: ArrayLike,
    *,
    ellipsoid: Ellipsoid,
    texture: ArrayLike | None = None,
    confidence: ArrayLike | None = None,
    max_jump: float = 5.0,
    min_confidence: float = 0.0,
) -> trimesh.Trimesh:
    """Triangulates a displacement map into a textured mesh.

    Every valid pixel (finite D > 0, confidence >= ``min_confidence``) that belongs to a
    triangle becomes a vertex at ``x = c + D v``. Each 2x2 cell of pixels gives two
    triangles (split along the diagonal with the smaller depth difference), or one when a
    corner is missing; a triangle whose corners' D differ by more than ``max_jump`` is left
    out, so holes and depth jumps stay open. Faces are wound counter-clockwise seen from
    outside (normals point away from the centre); vertex normals are area-weighted. UVs sit
    at the pixel centres, ``u = (x + 0.5) / W``, ``v = 1 - (y + 0.5) / H``, so the texture map
    applies as it is.

    Parameters
    ----------
    displacement : array_like, shape (H, W)
        D in mm, NaN for no data.
    ellipsoid : Ellipsoid
        The ellipsoid the map was made with.
    texture : array_like, shape (H, W, 3), optional
        Linear RGB in [0, 1]; attached as the mesh's texture image (converted to 8-bit sRGB).
    confidence : array_like, shape (H, W), optional
        With ``min_confidence``, marks low-confidence pixels as holes.
    max_jump : float, optional
        Largest depth difference in mm within one triangle.
    min_confidence : float, optional

    Returns
    -------
    trimesh.Trimesh
        Built with ``process=False``; ``vertex_normals`` set; ``visual`` a
        ``TextureVisuals`` with the UVs (and the image if a texture is given);
        ``metadata["pixels"]`` the flat pixel index ``y * W + x`` of each vertex.

    Raises
    ------
    ValueError
        If shapes disagree or ``max_jump`` is not positive.

    Examples
    --------
    >>> import numpy as np
    >>> from facesynth import Ellipsoid
    >>> e = Ellipsoid([0, 0, 0], np.eye(3), [80, 100, 90])
    >>> m = map_to_mesh(np.full((4, 5), 90.0, np.float32), ellipsoid=e)
    >>> len(m.vertices), len(m.faces)
    (20, 24)
    """
    import trimesh
    from PIL import Image

    if not isinstance(ellipsoid, Ellipsoid):
        raise TypeError(f"ellipsoid: expected a facesynth.Ellipsoid, got {type(ellipsoid).__name__}")
    d = _map("displacement", displacement, 2, "(H, W)")
    c = None if confidence is None else _map("confidence", confidence, 2, "(H, W)")
    if c is not None and c.shape != d.shape:
        raise ValueError(f"confidence: expected the shape of displacement {d.shape}, got {c.shape}")
    image = None
    if texture is not None:
        t = _map("texture", texture, 3, "(H, W, 3)")
        if t.shape[:2] != d.shape:
            raise ValueError(f"texture: expected (H, W) = {d.shape} like displacement, got {t.shape[:2]}")
        image = Image.fromarray(_core.texture_to_srgb8(t), mode="RGB")
    vertices, faces, normals, uv, pixels = _core.map_to_mesh_arrays(
        ellipsoid.packed(),
        ellipsoid.extent_radians,
        d,
        c,
        max_jump=float(max_jump),
        min_confidence=float(min_confidence),
    )
    if len(vertices) == 0:
        mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    else:
        visual = trimesh.visual.TextureVisuals(uv=uv, image=image)
        mesh = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_normals=normals, visual=visual, process=False)
    mesh.metadata["pixels"] = pixels
    return mesh
