"""Analytic test surfaces, written independently of the kernels under test.

A head-sized ellipsoid with Gaussian bumps (nose, brows, cheeks, chin, lips), described as
a distance function r(w) of the unit direction w from its centre, so that the true
displacement along any ray is known in closed form, and meshes made from it by moving the
vertices of a trimesh icosphere onto it.
"""

from __future__ import annotations

import numpy as np
import trimesh

RADII = np.array([75.0, 100.0, 95.0])

# (direction (x, y, z) in the head frame, height mm, width rad): +x the face's left, +y up,
# +z out of the face.
BUMPS = [
    ((0.0, -0.05, 1.0), 18.0, 0.13),  # nose
    ((0.3, 0.3, 1.0), 4.0, 0.12),  # brows
    ((-0.3, 0.3, 1.0), 4.0, 0.12),
    ((0.45, -0.2, 1.0), 5.0, 0.2),  # cheeks
    ((-0.45, -0.2, 1.0), 5.0, 0.2),
    ((0.0, -0.75, 1.0), 7.0, 0.18),  # chin
    ((0.0, -0.45, 1.0), 4.0, 0.08),  # lips
]


def radius(directions: np.ndarray, rotation: np.ndarray | None = None) -> np.ndarray:
    """r(w) for unit directions (N, 3) in the world; ``rotation`` maps head to world."""
    w = np.asarray(directions, dtype=np.float64)
    if rotation is not None:
        w = w @ rotation  # world -> head frame: R^T w
    r = 1.0 / np.sqrt(np.sum((w / RADII) ** 2, axis=1))
    for centre, height, width in BUMPS:
        mu = np.asarray(centre) / np.linalg.norm(centre)
        angle = np.arccos(np.clip(w @ mu, -1.0, 1.0))
        r = r + height * np.exp(-0.5 * (angle / width) ** 2)
    return r


def head_mesh(centre=(0.0, 0.0, 0.0), rotation=None, subdivisions=6) -> trimesh.Trimesh:
    """An icosphere whose vertices are moved onto the bumpy head surface."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    w = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    vertices = np.asarray(centre) + w * radius(w, rotation)[:, None]
    return trimesh.Trimesh(vertices, sphere.faces, process=False)


def blob_mesh(subdivisions=5, seed=3) -> trimesh.Trimesh:
    """An icosphere deformed by smooth random low-order waves and an anisotropic scale."""
    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = sphere.vertices.copy()
    r = np.ones(len(v))
    for _ in range(6):
        k = rng.normal(size=3) * 2.5
        r += 0.04 * np.sin(v @ k + rng.uniform(0, 2 * np.pi))
    v = v * r[:, None] * np.array([80.0, 105.0, 92.0])
    return trimesh.Trimesh(v + np.array([4.0, -3.0, 6.0]), sphere.faces, process=False)


def farthest_hits(mesh: trimesh.Trimesh, origin: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Distance to the farthest intersection of each ray with ``mesh`` (NaN on a miss), by
    trimesh's ray casting (embree when available)."""
    dirs = rays.reshape(-1, 3).astype(np.float64)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origins = np.broadcast_to(np.asarray(origin, dtype=np.float64), dirs.shape)
    locations, index_ray, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=True)
    dist = np.einsum("ij,ij->i", locations - origins[index_ray], dirs[index_ray])
    out = np.full(len(dirs), -np.inf)
    np.maximum.at(out, index_ray, dist)
    out[~np.isfinite(out)] = np.nan
    return out.reshape(rays.shape[:-1])


def open_head():
    """The bumpy head as a 20k-triangle icosphere, tilted, moved and cut open behind the
    ears; with the ellipsoid to map it (1 mm off its centre)."""
    from scipy.spatial.transform import Rotation

    from facesynth import Ellipsoid

    rotation = Rotation.from_euler("xyz", [5, -8, 3], degrees=True).as_matrix()
    centre = np.array([3.0, -5.0, 700.0])
    m = head_mesh(centre=centre, rotation=rotation, subdivisions=5)
    keep = (m.triangles_center - centre) @ rotation[:, 2] > 10.0
    mesh = trimesh.Trimesh(m.vertices, m.faces[keep], process=False)
    return mesh, Ellipsoid(centre + [0.0, 0.0, 1.0], rotation.T, [75.0, 100.0, 95.0])
