"""Binary PLY meshes with a per-vertex ``confidence``: the raw capture's surface format.

Written as ``binary_little_endian 1.0`` with vertex properties ``float x, y, z, confidence``
and faces ``list uchar int vertex_indices``, which trimesh, Open3D, MeshLab and Blender all
open. Reading accepts any PLY whose vertices have float x, y, z (and optionally
``confidence``) and whose faces are triangles, in binary (either endianness) or ASCII, and
refuses truncated or inconsistent files with a :class:`facesynth.FormatError`.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._core import FormatError

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def write_ply(
    path: str | os.PathLike[str],
    vertices: ArrayLike,
    faces: ArrayLike,
    confidence: ArrayLike | None = None,
) -> None:
    """Writes a triangle mesh with per-vertex confidence as binary PLY, atomically.

    Parameters
    ----------
    path : str or path
    vertices : array_like, shape (N, 3)
        Stored as float32.
    faces : array_like of int, shape (M, 3)
    confidence : array_like, shape (N,), optional
        In [0, 1]; 1 if omitted.

    Raises
    ------
    ValueError
        On a wrong shape, a non-finite value or an index out of range.

    Examples
    --------
    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "tri.ply")
    >>> write_ply(p, [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], [1.0, 0.5, 0.25])
    >>> v, f, c = read_ply(p)
    >>> v.shape, f.tolist(), c.tolist()
    ((3, 3), [[0, 1, 2]], [1.0, 0.5, 0.25])
    """
    v = np.asarray(vertices, dtype=np.float32)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices: expected shape (N, 3), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("vertices: must be finite")
    f = np.asarray(faces)
    if f.size == 0:
        f = np.zeros((0, 3), np.int32)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces: expected integer array of shape (M, 3), got {f.dtype} {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"faces: vertex index out of range for {len(v)} vertices")
    c = np.ones(len(v), np.float32) if confidence is None else np.asarray(confidence, dtype=np.float32)
    if c.shape != (len(v),):
        raise ValueError(f"confidence: expected shape ({len(v)},), got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError("confidence: must be finite")

    vert = np.empty(len(v), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("confidence", "<f4")])
    vert["x"], vert["y"], vert["z"], vert["confidence"] = v[:, 0], v[:, 1], v[:, 2], c
    face = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = f
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment facesynth virtual rig: range scan, mm, rig frame\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property float confidence\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(header.encode("ascii"))
            fh.write(vert.tobytes())
            fh.write(face.tobytes())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def read_ply(path: str | os.PathLike[str]) -> tuple[NDArray[np.float32], NDArray[np.int32], NDArray[np.float32]]:
    """Reads a triangle mesh and its per-vertex confidence from a PLY file.

    Returns
    -------
    vertices : ndarray, float32, shape (N, 3)
    faces : ndarray, int32, shape (M, 3)
    confidence : ndarray, float32, shape (N,)
        1 where the file has no ``confidence`` property.

    Raises
    ------
    FormatError
        If the file is not a PLY, is truncated, has non-triangle faces, indices out of range,
        or lacks x, y, z.
    OSError
        If it cannot be read.
    """
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise FormatError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    nl = data.find(b"\n", end)
    if nl < 0:
        raise FormatError(f"{path}: truncated header")
    body = data[nl + 1 :]
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, ...]]]] = []
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) >= 2:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3:
            try:
                count = int(words[2])
            except ValueError:
                raise FormatError(f"{path}: bad element count {words[2]!r}") from None
            if count < 0:
                raise FormatError(f"{path}: negative element count")
            elements.append((words[1], count, []))
        elif words[0] == "property" and elements:
            elements[-1][2].append(tuple(words[1:]))
        else:
            raise FormatError(f"{path}: unexpected header line {line!r}")
    if fmt not in ("binary_little_endian", "binary_big_endian", "ascii"):
        raise FormatError(f"{path}: unsupported PLY format {fmt!r}")
    if fmt == "ascii":
        return _read_ascii(path, body, elements)
    order = "<" if fmt == "binary_little_endian" else ">"
    offset = 0
    vertices = faces = confidence = None
    for name, count, props in elements:
        if any(p[0] == "list" for p in props):
            if name != "face":
                raise FormatError(f"{path}: list property on element {name!r} is not supported")
            if len(props) != 1 or len(props[0]) != 4:
                raise FormatError(f"{path}: faces must have one list property")
            _, count_type, index_type, _ = props[0]
            if count_type not in _PLY_TYPES or index_type not in _PLY_TYPES:
                raise FormatError(f"{path}: unknown type in {props[0]}")
            dtype = np.dtype([("n", order + _PLY_TYPES[count_type]), ("i", order + _PLY_TYPES[index_type], (3,))])
            size = dtype.itemsize * count
            if offset + size > len(body):
                raise FormatError(f"{path}: truncated face data ({count} faces declared)")
            arr = np.frombuffer(body, dtype=dtype, count=count, offset=offset)
            if count and np.any(arr["n"] != 3):
                raise FormatError(f"{path}: only triangle faces are supported")
            faces = arr["i"].astype(np.int32)
            offset += size
            continue
        try:
            dtype = np.dtype([(p[1], order + _PLY_TYPES[p[0]]) for p in props])
        except (KeyError, IndexError):
            raise FormatError(f"{path}: bad property in element {name!r}: {props}") from None
        size = dtype.itemsize * count
        if offset + size > len(body):
            raise FormatError(f"{path}: truncated {name} data ({count} declared)")
        arr = np.frombuffer(body, dtype=dtype, count=count, offset=offset)
        offset += size
        if name == "vertex":
            vertices, confidence = _vertex_fields(path, arr)
    if offset != len(body):
        raise FormatError(f"{path}: {len(body) - offset} bytes of trailing data after the elements")
    return _finish(path, vertices, faces, confidence)


def _vertex_fields(path: Path, arr: NDArray) -> tuple[NDArray[np.float32], NDArray[np.float32]]:  # type: ignore[type-arg]
    names = arr.dtype.names or ()
    if not all(k in names for k in ("x", "y", "z")):
        raise FormatError(f"{path}: vertices lack x, y, z")
    v = np.stack([arr["x"], arr["y"], arr["z"]], 1).astype(np.float32)
    c = arr["confidence"].astype(np.float32) if "confidence" in names else np.ones(len(v), np.float32)
    return v, c


def _read_ascii(path: Path, body: bytes, elements: list[tuple[str, int, list[tuple[str, ...]]]]) -> tuple[NDArray[np.float32], NDArray[np.int32], NDArray[np.float32]]:
    tokens = body.split()
    pos = 0
    vertices = faces = confidence = None
    try:
        for name, count, props in elements:
            if name == "face":
                rows = []
                for _ in range(count):
                    n = int(tokens[pos])
                    if n != 3:
                        raise FormatError(f"{path}: only triangle faces are supported")
                    rows.append([int(t) for t in tokens[pos + 1 : pos + 4]])
                    pos += 4
                faces = np.array(rows, np.int32).reshape(-1, 3)
            else:
                k = len(props)
                vals = np.array([float(t) for t in tokens[pos : pos + k * count]], np.float64)
                if vals.size != k * count:
                    raise FormatError(f"{path}: truncated {name} data")
                pos += k * count
                if name == "vertex":
                    names = [p[-1] for p in props]
                    table = vals.reshape(count, k)
                    rec = np.rec.fromarrays([table[:, i] for i in range(k)], names=names)
                    vertices, confidence = _vertex_fields(path, rec)
    except (IndexError, ValueError):
        raise FormatError(f"{path}: truncated or malformed ASCII data") from None
    return _finish(path, vertices, faces, confidence)


def _finish(path: Path, vertices, faces, confidence):  # type: ignore[no-untyped-def]
    if vertices is None:
        raise FormatError(f"{path}: no vertex element")
    if faces is None:
        faces = np.zeros((0, 3), np.int32)
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise FormatError(f"{path}: face index out of range for {len(vertices)} vertices")
    return vertices, faces, confidence
