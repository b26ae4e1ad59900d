"""Exporting a 3D video's animation: mesh sequences, vertex arrays, and a user's own mesh (§5).

- :func:`export_meshes`: one PLY (vertex colours) or OBJ (UVs, normals, texture PNG) per
  frame, through trimesh.
- :func:`export_vertices_npy`: a (frames, V, 3) float32 array of vertex positions with one
  fixed topology, as FaceFormer and VOCA store their animations.
- :func:`animate_mesh`: the animation carried over to any mesh placed in the ellipsoid's
  frame (e.g. a FLAME or BIWI template): each vertex moves along its own ray from the
  ellipsoid's centre to the synthesised surface.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from . import _atomic

if TYPE_CHECKING:
    import trimesh

    from .video import Video3D

__all__ = ["animate_mesh", "common_pixels", "export_meshes", "export_vertices_npy"]


def _video(video: Any) -> Video3D:
    from .video import Video3D

    if not isinstance(video, Video3D):
        raise TypeError(f"video: expected a facesynth.Video3D, got {type(video).__name__}")
    if len(video) == 0:
        raise ValueError(f"{video.path}: the 3D video has no frames")
    return video


def _srgb_colours(mesh: trimesh.Trimesh, texture: NDArray[np.float32]) -> NDArray[np.uint8]:
    from ._core import texture_to_srgb8

    pixels = np.asarray(mesh.metadata["pixels"], dtype=np.int64)
    rgb = texture_to_srgb8(np.ascontiguousarray(texture, dtype=np.float32)).reshape(-1, 3)[pixels]
    return np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)


def export_meshes(
    video: Video3D,
    folder: str | os.PathLike[str],
    *,
    format: str = "ply",
    posed: bool = False,
) -> list[Path]:
    """Writes each frame's mesh as ``NNNNNN.ply`` or ``NNNNNN.obj`` in ``folder``.

    Parameters
    ----------
    video : Video3D
    folder : str or os.PathLike
        Created if missing (its parent must exist).
    format : {"ply", "obj"}, optional
        PLY: binary, vertex positions, normals and sRGB vertex colours from the texture.
        OBJ: positions, normals and UVs, with ``NNNNNN.mtl`` and the texture as
        ``NNNNNN.png`` beside it.
    posed : bool, optional
        Move each mesh back to where the head was in the capture (see
        :meth:`facesynth.Video3D.mesh`).

    Returns
    -------
    list of pathlib.Path
        The mesh files, in frame order.

    Raises
    ------
    ValueError
        On an unknown format or a video with no frames.
    FileNotFoundError
        If the parent of ``folder`` does not exist.

    Examples
    --------
    >>> import numpy as np, tempfile, trimesh
    >>> import facesynth
    >>> e = facesynth.Ellipsoid([0, 0, 0], np.eye(3), [80, 80, 80])
    >>> v = facesynth.Video3D.create(tempfile.mkdtemp() + "/v", ellipsoid=e, shape=(8, 8))
    >>> v.write_frame(0, np.full((8, 8), 80.0), np.ones((8, 8)), np.full((8, 8, 3), 0.5))
    >>> files = export_meshes(v, tempfile.mkdtemp() + "/meshes")
    >>> files[0].name, len(trimesh.load(files[0], process=False).vertices)
    ('000000.ply', 64)
    """
    import trimesh

    video = _video(video)
    fmt = str(format).lower()
    if fmt not in ("ply", "obj"):
        raise ValueError(f"format: expected 'ply' or 'obj', got {format!r}")
    out = Path(folder)
    if not out.parent.is_dir():
        raise FileNotFoundError(f"{out}: its parent folder {out.parent} does not exist")
    out.mkdir(exist_ok=True)
    files = []
    for i in range(len(video)):
        mesh = video.mesh(i, posed=posed)
        stem = f"{i:06d}"
        path = out / f"{stem}.{fmt}"
        if fmt == "ply":
            plain = trimesh.Trimesh(
                vertices=mesh.vertices,
                faces=mesh.faces,
                vertex_normals=mesh.vertex_normals,
                vertex_colors=_srgb_colours(mesh, video.texture(i)),
                process=False,
            )
            data = plain.export(file_type="ply", encoding="binary")
            _atomic.write_bytes(path, data if isinstance(data, bytes) else str(data).encode())
        else:
            text, textures = trimesh.exchange.obj.export_obj(
                mesh, include_normals=True, include_texture=True, return_texture=True, mtl_name=f"{stem}.mtl"
            )
            with _atomic.Staged() as staged:
                for name, data in textures.items():
                    if name.endswith(".mtl"):
                        data = data.replace(b"material_0.png", f"{stem}.png".encode())
                        name = f"{stem}.mtl"
                    elif name.endswith(".png"):
                        name = f"{stem}.png"
                    staged.path_for(out / name).write_bytes(data)
                staged.path_for(path).write_text(text, encoding="utf-8")
                staged.commit()
        files.append(path)
    return files


def common_pixels(video: Video3D, *, step: int = 1) -> NDArray[np.int64]:
    """Flat pixel indices ``y * W + x`` valid (finite D > 0) in every frame, on a grid of ``step``.

    This is the fixed topology of :func:`export_vertices_npy`: pixels on every ``step``-th
    row and column whose displacement is valid in all frames, in row-major order.

    Examples
    --------
    >>> import numpy as np, tempfile, facesynth
    >>> e = facesynth.Ellipsoid([0, 0, 0], np.eye(3), [80, 80, 80])
    >>> v = facesynth.Video3D.create(tempfile.mkdtemp() + "/v", ellipsoid=e, shape=(4, 4))
    >>> d = np.full((4, 4), 80.0); d[0, 0] = np.nan
    >>> v.write_frame(0, d, np.ones((4, 4)), np.zeros((4, 4, 3)))
    >>> common_pixels(v, step=2).tolist()
    [2, 8, 10]
    """
    video = _video(video)
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 1:
        raise ValueError(f"step: expected a positive integer, got {step!r}")
    h, w = video.shape
    valid = np.zeros((h, w), bool)
    valid[::step, ::step] = True
    for i in range(len(video)):
        d = video.displacement(i)
        valid &= np.isfinite(d) & (d > 0)
    return np.flatnonzero(valid)


def export_vertices_npy(
    video: Video3D, path: str | os.PathLike[str] | None, *, step: int = 1
) -> NDArray[np.float32]:
    """Vertex positions of every frame with one topology, as a (frames, V, 3) float32 NPY.

    The vertices are the pixels of :func:`common_pixels` (valid in all frames, every
    ``step``-th row and column, row-major), at ``x = c + D v`` in the reference pose (mm),
    the layout FaceFormer and VOCA use for their vertex animations.

    Parameters
    ----------
    video : Video3D
    path : str or os.PathLike or None
        The .npy to write (atomically); None to only return the array.
    step : int, optional
        Subsampling of the map's rows and columns.

    Returns
    -------
    ndarray, float32, shape (frames, V, 3)

    Raises
    ------
    ValueError
        On a bad step, a video with no frames, or no pixel valid in all frames.
    FileNotFoundError
        If the folder of ``path`` does not exist.

    Examples
    --------
    >>> import numpy as np, tempfile, facesynth
    >>> e = facesynth.Ellipsoid([0, 0, 0], np.eye(3), [80, 80, 80])
    >>> v = facesynth.Video3D.create(tempfile.mkdtemp() + "/v", ellipsoid=e, shape=(4, 4))
    >>> v.write_frame(0, np.full((4, 4), 80.0), np.ones((4, 4)), np.zeros((4, 4, 3)))
    >>> export_vertices_npy(v, None, step=2).shape
    (1, 4, 3)
    """
    video = _video(video)
    target = None if path is None else Path(path)
    if target is not None and not target.parent.is_dir():
        raise FileNotFoundError(f"{target}: its folder {target.parent} does not exist")
    pixels = common_pixels(video, step=step)
    if len(pixels) == 0:
        raise ValueError(f"{video.path}: no pixel has data in every frame")
    e = video.ellipsoid
    rays = e.rays(video.shape).reshape(-1, 3)[pixels].astype(np.float64)
    out = np.empty((len(video), len(pixels), 3), np.float32)
    for i in range(len(video)):
        d = video.displacement(i).reshape(-1)[pixels].astype(np.float64)
        out[i] = e.centre + d[:, None] * rays
    if target is not None:
        with _atomic.atomic_path(target) as temp:
            np.save(temp, out)
    return out


def animate_mesh(video: Video3D, mesh: Any, *, out: str | os.PathLike[str] | None = None) -> NDArray[np.float32]:
    """The video's animation resampled onto a user's mesh: (frames, V, 3) vertex positions.

    ``mesh`` must be placed in the ellipsoid's frame (the maps' reference pose, mm). Each
    vertex p is projected onto the map (:meth:`facesynth.Ellipsoid.project`), the frame's
    displacement is sampled bilinearly there, and the vertex is put at ``c + D u`` with u
    its own unit ray ``(p - c) / |p - c|``. A vertex outside the map, or next to a pixel
    with no data, keeps its own position.

    Parameters
    ----------
    video : Video3D
    mesh : trimesh.Trimesh or array_like (V, 3)
        The mesh (only its vertices are used; the faces stay as they are).
    out : str or os.PathLike, optional
        Also write the result as an NPY (atomically).

    Returns
    -------
    ndarray, float32, shape (frames, V, 3)

    Raises
    ------
    ValueError
        On an empty or non-finite mesh, a vertex at the ellipsoid's centre, or a video with
        no frames.

    Examples
    --------
    >>> import numpy as np, tempfile, trimesh, facesynth
    >>> e = facesynth.Ellipsoid([0, 0, 0], np.eye(3), [80, 80, 80])
    >>> v = facesynth.Video3D.create(tempfile.mkdtemp() + "/v", ellipsoid=e, shape=(16, 16))
    >>> v.write_frame(0, np.full((16, 16), 85.0), np.ones((16, 16)), np.zeros((16, 16, 3)))
    >>> a = animate_mesh(v, [[0.0, 0.0, 70.0]])
    >>> a.shape, np.round(a[0, 0], 3).tolist()
    ((1, 1, 3), [0.0, 0.0, 85.0])
    """
    import cv2

    video = _video(video)
    vertices = np.asarray(getattr(mesh, "vertices", mesh), dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise ValueError(f"mesh: expected a trimesh mesh or vertices of shape (V, 3), got shape {vertices.shape}")
    if not np.all(np.isfinite(vertices)):
        raise ValueError("mesh: vertices must be finite")
    target = None if out is None else Path(out)
    if target is not None and not target.parent.is_dir():
        raise FileNotFoundError(f"{target}: its folder {target.parent} does not exist")
    e = video.ellipsoid
    h, w = video.shape
    offset = vertices - e.centre
    length = np.linalg.norm(offset, axis=1)
    if np.any(length < 1e-9):
        raise ValueError("mesh: a vertex lies at the ellipsoid's centre and has no ray")
    direction = offset / length[:, None]
    where = e.project(vertices, (h, w))
    col = where[:, 0].astype(np.float32).reshape(-1, 1)
    row = where[:, 1].astype(np.float32).reshape(-1, 1)
    inside = np.isfinite(col[:, 0]) & np.isfinite(row[:, 0])
    inside &= (col[:, 0] >= 0) & (col[:, 0] <= w - 1) & (row[:, 0] >= 0) & (row[:, 0] <= h - 1)
    col = np.where(inside[:, None], col, -10.0).astype(np.float32)
    row = np.where(inside[:, None], row, -10.0).astype(np.float32)
    result = np.empty((len(video), len(vertices), 3), np.float32)
    for i in range(len(video)):
        d = video.displacement(i)
        # cv2.remap's bilinear sampling carries NaN from any of the four neighbours.
        sampled = cv2.remap(d, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
        s = sampled[:, 0].astype(np.float64)
        ok = inside & np.isfinite(s) & (s > 0)
        result[i] = np.where(ok[:, None], e.centre + s[:, None] * direction, vertices)
    if target is not None:
        with _atomic.atomic_path(target) as temp:
            np.save(temp, result)
    return result
