"""Ground truth for the temporal tests: a head-like closed mesh, ray cast with trimesh.

The head is an icosphere pushed out to an ellipsoid with a nose, brows, eye sockets, cheeks,
lips and a chin. Its displacement map on the test ellipsoid grid is measured by casting every
pixel's ray against the (moved) mesh with trimesh's embree intersector: nothing here calls
facesynth's kernels, so a kernel bug cannot cancel out in a test.
"""

from __future__ import annotations

import functools

import numpy as np
import trimesh

import facesynth

EXTENT = (-80.0, 80.0, -65.0, 60.0)


def ellipsoid() -> facesynth.Ellipsoid:
    # Deliberately not the head's own centre or radii, as a fitted ellipsoid would be.
    return facesynth.Ellipsoid([0.5, 4.0, -2.0], np.eye(3), [76.0, 104.0, 92.0], extent=EXTENT)


def _bump(u, centre, width, height):
    c = np.asarray(centre, float)
    c = c / np.linalg.norm(c)
    d2 = ((u - c) ** 2).sum(-1)
    return height * np.exp(-d2 / (2 * width**2))


@functools.lru_cache(maxsize=1)
def head() -> trimesh.Trimesh:
    """The head in its own frame (mm); vertex colours carry no meaning."""
    sphere = trimesh.creation.icosphere(subdivisions=6)
    u = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    radii = np.array([75.0, 105.0, 95.0])
    r = 1.0 / np.linalg.norm(u / radii, axis=1)
    r += _bump(u, [0, -0.05, 1], 0.10, 20.0)  # nose
    r += _bump(u, [0, 0.12, 1], 0.06, 4.0)  # nose bridge
    for side in (-1, 1):
        r += _bump(u, [side * 0.33, 0.22, 1], 0.09, -6.0)  # eye sockets
        r += _bump(u, [side * 0.33, 0.36, 1], 0.07, 3.0)  # brows
        r += _bump(u, [side * 0.55, -0.15, 1], 0.18, 4.0)  # cheeks
    r += _bump(u, [0, -0.36, 1], 0.08, 5.0)  # lips
    r += _bump(u, [0, -0.62, 1], 0.12, 6.0)  # chin
    return trimesh.Trimesh(u * r[:, None], sphere.faces, process=False)


def pose(rot_deg, axis, shift) -> np.ndarray:
    """A rigid 4x4: rotation by ``rot_deg`` about ``axis`` through the origin, then ``shift``."""
    axis = np.asarray(axis, float)
    T = trimesh.transformations.rotation_matrix(np.radians(rot_deg), axis / np.linalg.norm(axis))
    T[:3, 3] = shift
    return T


def cast(motion: np.ndarray, shape, *, e: facesynth.Ellipsoid | None = None, material: bool = False):
    """The displacement map (H, W) of the head moved by ``motion``; with ``material`` also
    (H, W, 3): the head-frame coordinates of each ray's hit.

    The rays are carried into the head's frame (by the inverse motion) and cast against the
    head as built, which is the same as casting against the moved head."""
    e = e or ellipsoid()
    inv = np.linalg.inv(motion)
    rays = e.rays(shape).reshape(-1, 3).astype(np.float64)
    origins = np.broadcast_to(inv[:3, :3] @ e.centre + inv[:3, 3], rays.shape).copy()
    directions = rays @ inv[:3, :3].T
    hits, index_ray, _ = head().ray.intersects_location(origins, directions, multiple_hits=False)
    D = np.full(rays.shape[0], np.nan)
    D[index_ray] = np.linalg.norm(hits - origins[index_ray], axis=1)
    D = D.reshape(shape).astype(np.float32)
    if not material:
        return D
    mat = np.full((rays.shape[0], 3), np.nan)
    mat[index_ray] = hits
    return D, mat.reshape(tuple(shape) + (3,)).astype(np.float32)


def noisy(D: np.ndarray, rng: np.random.Generator, *, sigma: float = 0.4, holes: int = 6) -> np.ndarray:
    """Measurement noise and a few round holes, as a stereo unit leaves them."""
    out = D + rng.normal(0.0, sigma, D.shape).astype(np.float32)
    h, w = D.shape
    yy, xx = np.mgrid[0:h, 0:w]
    for _ in range(holes):
        cy, cx = rng.uniform(0.1 * h, 0.9 * h), rng.uniform(0.1 * w, 0.9 * w)
        r = rng.uniform(0.02, 0.05) * w
        out[(yy - cy) ** 2 + (xx - cx) ** 2 < r * r] = np.nan
    return out.astype(np.float32)


def benchmark_pair(shape=(432, 544)):
    """The ICP benchmark's problem (benches/bench_temporal.py; about 111k points in the default
    mask at (432, 544)): (ellipsoid, reference map, moving map, true motion M, mask). The
    transform that registers the moving map is inv(M)."""
    e = ellipsoid()
    rng = np.random.default_rng(0)
    D0 = noisy(cast(np.eye(4), shape), rng, sigma=0.3)
    M = pose(2.0, [0.2, 1.0, 0.1], [1.0, -1.0, 1.5])
    D1 = noisy(cast(M, shape), rng, sigma=0.3)
    return e, D0, D1, M, facesynth.upper_face_mask(D0, e)


def rotation_error_deg(A: np.ndarray, B: np.ndarray) -> float:
    R = A[:3, :3].T @ B[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def translation_error(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3]))


def points(D: np.ndarray, e: facesynth.Ellipsoid, mask: np.ndarray | None = None) -> np.ndarray:
    """The surface points c + D v of a map's pixels (in ``mask``, with data), float64."""
    rays = e.rays(D.shape).astype(np.float64)
    keep = np.isfinite(D) if mask is None else (np.isfinite(D) & mask)
    return e.centre + D[keep][:, None].astype(np.float64) * rays[keep]
