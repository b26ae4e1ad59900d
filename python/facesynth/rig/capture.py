"""The capture half of the virtual rig (paper §2.1): cameras, stereo units and their faults.

Three units stand ear to ear around the head (about -45, 0 and +45 degrees, 600-800 mm away),
each with a colour camera and an infra-red stereo pair (left, right) with a speckle projector
between them. Every camera follows OpenCV's convention: ``x_cam = R x_rig + t`` in mm, pinhole
``K`` and distortion ``k1 k2 p1 p2 k3``; PAL 720x576.

A unit measures what a real active-stereo unit would:

- a range image from its left IR camera, where a pixel is measured only if the surface it
  sees is also seen by the right camera and lit by the projector (so no depth in shadows and
  occlusions: under the chin, beside the nose, inside the nostrils);
- no measurement where the speckle's image lacks contrast: in the dark mouth cavity, on the
  glossy eyeballs, at grazing angles, plus small random speckle dropouts;
- depth noise along the viewing ray of 0.3-0.5 mm at normal incidence, growing at grazing
  angles, spatially correlated over a pixel or two as block matching gives, and a few
  outliers; a confidence in [0, 1] from the view angle and the speckle's contrast;
- the range image triangulated into a mesh (vertices in the rig frame, faces between
  adjacent measured pixels without a depth jump).

Each colour camera sees the albedo under uniform white light (at most a very mild shading),
then applies its own gain, offset and white balance per channel, vignetting, shot and read
noise, and 8-bit sRGB quantisation; its lens distortion comes from the renderer, which
inverts OpenCV's model exactly per pixel.

All the noise is counter-based (:func:`facesynth._core.rig_noise`): each pixel's draws are
a function of the keys (from seed, frame and unit) and the pixel alone, drawn inside the Rust
kernels, so any frame can be made in any order, in any number of threads.

Only the calibration goes into ``rig.json``; the faults (gains, noise levels) are the rig's
secret and go into the capture's ``truth/rig_faults.json``.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Sequence
from typing import Any, Union

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import _core

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]

#: PAL frame size (H, W).
PAL_SIZE: tuple[int, int] = (576, 720)

#: Where the units look: the middle of the face in the rig frame (mm).
FACE_TARGET = np.array([0.0, -25.0, 60.0])


def affine(points: ArrayLike, R: ArrayLike, t: ArrayLike) -> F64:
    """``points @ R.T + t`` for (N, 3) points, without BLAS: numpy's threaded matmul on
    tall-thin arrays spins its threads and is many times slower on a busy machine."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return np.einsum("ij,kj->ik", p, np.asarray(R, dtype=np.float64), optimize=False) + np.asarray(t, dtype=np.float64)


def _matrix(name: str, value: ArrayLike, shape: tuple[int, ...]) -> F64:
    arr = np.array(value, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: must be finite")
    return arr


def render(
    vertices: ArrayLike,
    faces: ArrayLike,
    *,
    K: ArrayLike,
    dist: ArrayLike,
    R: ArrayLike,
    t: ArrayLike,
    size: tuple[int, int],
    attributes: ArrayLike | None = None,
    uv: ArrayLike | None = None,
    texture: ArrayLike | None = None,
    near: float = 1.0,
    cull_backfaces: bool = False,
    barycentric: bool = True,
) -> dict[str, NDArray[Any]]:
    """Renders a triangle mesh through a pinhole camera with OpenCV's lens distortion.

    A z-buffer rasteriser in Rust (see :func:`facesynth._core.render`): pixel (row r,
    column c) has its centre where ``cv2.projectPoints`` gives (u, v) = (c, r); distortion is
    inverted exactly per pixel; shared edges are drawn once; the result is the same for any
    number of threads. Arguments are converted to the dtypes the kernel takes.

    Parameters
    ----------
    vertices : array_like, shape (N, 3)
        World (rig) coordinates in mm.
    faces : array_like of int, shape (M, 3)
    K : array_like, shape (3, 3)
    dist : array_like, shape (0,), (4,), (5,) or (8,)
        k1 k2 p1 p2 [k3 [k4 k5 k6]].
    R : array_like, shape (3, 3)
    t : array_like, shape (3,)
        ``x_cam = R x + t``.
    size : tuple of 2 ints
        (H, W).
    attributes : array_like, shape (N, C), optional
        Per-vertex values, interpolated perspective-correctly.
    uv, texture : array_like, shapes (N, 2) and (Ht, Wt, C), optional
        Texture coordinates ``(x / Wt, y / Ht)`` from the top-left corner, and the texture
        sampled bilinearly there.
    near : float
        Triangles with a vertex nearer than this (mm) are culled.
    cull_backfaces : bool
        Skip triangles facing away (counter-clockwise is the front).
    barycentric : bool
        Also return the barycentrics.

    Returns
    -------
    dict
        ``depth`` (H, W) float32 camera z (NaN background), ``triangle`` (H, W) int32 (-1),
        ``barycentric`` (H, W, 3), and ``attributes`` / ``texture`` (H, W, C) when given.

    Raises
    ------
    ValueError
        On bad shapes, non-finite vertices, indices out of range or an invalid camera.

    Examples
    --------
    >>> import numpy as np
    >>> v = np.array([[-50, -50, 500], [50, -50, 500], [0, 50, 500]], float)
    >>> out = render(v, [[0, 1, 2]], K=[[100, 0, 32], [0, 100, 24], [0, 0, 1]],
    ...              dist=[], R=np.eye(3), t=[0, 0, 0], size=(48, 64))
    >>> float(out["depth"][24, 32]), int(out["triangle"][24, 32])
    (500.0, 0)
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces: expected integer vertex indices, got dtype {f.dtype}")
    f = np.ascontiguousarray(f, dtype=np.int32).reshape(-1, 3) if f.size == 0 else np.ascontiguousarray(f, dtype=np.int32)
    H, W = (int(size[0]), int(size[1]))
    kwargs: dict[str, Any] = {}
    if attributes is not None:
        kwargs["attributes"] = np.ascontiguousarray(attributes, dtype=np.float32)
    if uv is not None or texture is not None:
        kwargs["uv"] = None if uv is None else np.ascontiguousarray(uv, dtype=np.float32)
        kwargs["texture"] = None if texture is None else np.ascontiguousarray(texture, dtype=np.float32)
    return _core.render(
        v,
        f,
        K=np.ascontiguousarray(K, dtype=np.float64),
        dist=np.ascontiguousarray(np.ravel(np.asarray(dist, dtype=np.float64))),
        R=np.ascontiguousarray(R, dtype=np.float64),
        t=np.ascontiguousarray(np.ravel(np.asarray(t, dtype=np.float64))),
        size=(H, W),
        near=float(near),
        cull_backfaces=bool(cull_backfaces),
        barycentric=bool(barycentric),
        **kwargs,
    )


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated camera in OpenCV's convention (mm): ``x_cam = R x_rig + t``.

    Parameters
    ----------
    K : array_like, shape (3, 3)
    dist : array_like, shape (5,)
        k1 k2 p1 p2 k3 (0, 4, 5 or 8 numbers accepted).
    R : array_like, shape (3, 3)
    t : array_like, shape (3,)
    size : tuple of 2 ints
        (H, W) in pixels; rig.json stores it the same way, ``[H, W]``.

    Examples
    --------
    >>> import numpy as np
    >>> cam = Camera(K=[[1000, 0, 359.5], [0, 1000, 287.5], [0, 0, 1]], dist=[0, 0, 0, 0, 0],
    ...              R=np.eye(3), t=[0, 0, 700], size=(576, 720))
    >>> cam.project([[0, 0, 0]]).round(1).tolist()
    [[359.5, 287.5]]
    """

    K: F64
    dist: F64
    R: F64
    t: F64
    size: tuple[int, int]

    def __post_init__(self) -> None:
        K = _matrix("K", self.K, (3, 3))
        dist = np.ravel(np.array(self.dist, dtype=np.float64))
        if dist.size not in (0, 4, 5, 8) or not np.all(np.isfinite(dist)):
            raise ValueError(f"dist: expected 0, 4, 5 or 8 finite numbers, got {dist.tolist()}")
        R = _matrix("R", self.R, (3, 3))
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("R: must be a rotation matrix")
        t = _matrix("t", np.ravel(np.asarray(self.t, dtype=np.float64)), (3,))
        size = tuple(int(s) for s in self.size)
        if len(size) != 2 or min(size) < 1 or max(size) > 32768:
            raise ValueError(f"size: expected (H, W) within 1..32768, got {self.size}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "size", size)

    @property
    def centre(self) -> F64:
        """The optical centre in the rig frame, ``-R^T t``."""
        return -self.R.T @ self.t

    @property
    def extrinsic(self) -> F64:
        """The 4x4 rig-to-camera matrix."""
        m = np.eye(4)
        m[:3, :3] = self.R
        m[:3, 3] = self.t
        return m

    def to_json(self) -> dict[str, Any]:
        """The rig.json form: ``{"K", "dist", "R", "t", "size"}`` as nested lists."""
        return {
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "size": list(self.size),
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Camera:
        """Reads the rig.json form; raises ValueError naming a missing or bad key."""
        missing = [k for k in ("K", "dist", "R", "t", "size") if k not in data]
        if missing:
            raise ValueError(f"camera: missing {', '.join(missing)}")
        return cls(K=data["K"], dist=data["dist"], R=data["R"], t=data["t"], size=tuple(data["size"]))  # type: ignore[arg-type]

    def to_camera(self, points: ArrayLike) -> F64:
        """Rig points (N, 3) in this camera's frame."""
        return affine(points, self.R, self.t)

    def to_rig(self, points: ArrayLike) -> F64:
        """Camera-frame points (N, 3) in the rig frame."""
        return affine(np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.t, self.R.T, np.zeros(3))

    def project_fast(self, points: ArrayLike) -> tuple[F64, F64]:
        """Pixel coordinates (N, 2) and camera depth (N,) of rig points: OpenCV's model
        evaluated in numpy (the same numbers as :meth:`project`, several times faster)."""
        pc = self.to_camera(points)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = pc[:, 0] / z, pc[:, 1] / z
        d = np.zeros(8)
        d[: self.dist.size] = self.dist
        k1, k2, p1, p2, k3, k4, k5, k6 = d
        r2 = x * x + y * y
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        K = self.K
        uv = np.stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], 1)
        return uv, z

    def project(self, points: ArrayLike) -> F64:
        """Pixel coordinates (N, 2) of rig points, as ``cv2.projectPoints`` gives them."""
        import cv2

        p = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 1, 3))
        rvec, _ = cv2.Rodrigues(self.R)
        uv, _ = cv2.projectPoints(p, rvec, self.t, self.K, self.dist)
        return uv.reshape(-1, 2)

    def rays(self) -> F32:
        """The undistorted normalised point (x, y) of every pixel, (H, W, 2) float32."""
        return _core.pixel_rays(self.K, self.dist, self.size)

    def render(self, vertices: ArrayLike, faces: ArrayLike, **options: Any) -> dict[str, NDArray[Any]]:
        """:func:`render` through this camera; ``options`` as there."""
        return render(vertices, faces, K=self.K, dist=self.dist, R=self.R, t=self.t, size=self.size, **options)


def look_at(centre: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 1.0, 0.0)) -> tuple[F64, F64]:
    """(R, t) of a camera at ``centre`` looking at ``target`` with the image's up along ``up``."""
    c = np.asarray(centre, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    down = -np.asarray(up, dtype=np.float64)
    x = np.cross(down, z)  # image x to the right, y down, z forwards: x = y cross z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ c


def _rotation_about(axis: F64, angle: float) -> F64:
    import cv2

    r, _ = cv2.Rodrigues(np.asarray(axis, dtype=np.float64) * angle)
    return np.asarray(r)


@dataclass(frozen=True, eq=False)
class ColourFaults:
    """A colour camera's response: ``gain * white_balance * vignette * radiance + offset``.

    ``vignette = 1 - vignetting * r^2``, with ``r`` the distance from the principal point
    (``K``'s cx, cy) over the half diagonal (1 at the corners). The response and the noise
    are the rig's hidden faults (``truth/rig_faults.json``), not calibration: rig.json holds
    what a calibrated real rig would (K, OpenCV ``dist``, R, t, size per camera).
    """

    gain: float
    white_balance: tuple[float, float, float]
    offset: tuple[float, float, float]
    vignetting: float
    shot_noise: float
    read_noise: float

    def to_json(self) -> dict[str, Any]:
        return {
            "gain": self.gain,
            "white_balance": list(self.white_balance),
            "offset": list(self.offset),
            "vignetting": self.vignetting,
            "shot_noise": self.shot_noise,
            "read_noise": self.read_noise,
        }


@dataclass(frozen=True, eq=False)
class StereoFaults:
    """An IR stereo unit's measurement faults (see the module docstring)."""

    depth_noise: float  # mm at normal incidence
    dropout_rate: float  # fraction of pixels lost to speckle dropouts
    outlier_rate: float  # fraction of measured pixels that are outliers

    def to_json(self) -> dict[str, Any]:
        return {"depth_noise": self.depth_noise, "dropout_rate": self.dropout_rate, "outlier_rate": self.outlier_rate}


@dataclass(frozen=True, eq=False)
class Unit:
    """One capture unit: a colour camera, an IR stereo pair and a speckle projector."""

    name: str
    colour: Camera
    ir: tuple[Camera, Camera]
    projector: Camera
    colour_faults: ColourFaults
    stereo_faults: StereoFaults

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "colour": self.colour.to_json(), "ir": [c.to_json() for c in self.ir]}


@dataclass(frozen=True, eq=False)
class Rig:
    """Three capture units and the frame rate: what ``rig.json`` holds, plus the faults.

    Examples
    --------
    >>> rig = Rig.random(0)
    >>> [u.name for u in rig.units]
    ['unit0', 'unit1', 'unit2']
    >>> rig.units[1].colour.size
    (576, 720)
    """

    fps: float
    units: tuple[Unit, ...] = field(default_factory=tuple)

    @classmethod
    def random(cls, seed: int = 0, *, fps: float = 25.0, size: tuple[int, int] = PAL_SIZE) -> Rig:
        """A rig with three units at about -45, 0 and +45 degrees, every camera a little
        different (focal length, principal point, distortion, mounting) as real ones are.

        Parameters
        ----------
        seed : int
        fps : float
        size : tuple of 2 ints
            (H, W) of every camera, PAL by default; focal lengths scale with W.

        Raises
        ------
        ValueError
            If ``fps`` is not positive or ``size`` is too small (below 32 x 32) or too large.
        """
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps: must be > 0, got {fps}")
        H, W = (int(size[0]), int(size[1]))
        if H < 32 or W < 32 or H > 8192 or W > 8192:
            raise ValueError(f"size: (H, W) must be within 32..8192, got {size}")
        rng = np.random.default_rng([seed, 0xCA97])
        scale = W / 720.0
        units = []
        for k, angle_deg in enumerate((-45.0, 0.0, 45.0)):
            angle = math.radians(angle_deg + rng.normal(0, 1.5))
            distance = rng.uniform(650, 750)
            heading = np.array([math.sin(angle), 0.0, math.cos(angle)])
            # At about eye level, looking a little down at the middle of the face.
            centre = FACE_TARGET + distance * heading + np.array([0.0, 90.0 + rng.normal(0, 8), 0.0])
            R0, _ = look_at(centre, FACE_TARGET)
            x_axis, y_axis = R0[0], R0[1]

            def cam(offset: F64, focal: float, dist_scale: float) -> Camera:
                c = centre + offset[0] * x_axis + offset[1] * y_axis
                R, _ = look_at(c, FACE_TARGET + rng.normal(0, 5, 3))
                R = _rotation_about(rng.normal(0, 1, 3), math.radians(rng.uniform(0, 0.4))) @ R
                f = focal * scale * rng.uniform(0.98, 1.02)
                K = np.array(
                    [
                        [f, 0.0, (W - 1) / 2 + rng.normal(0, 4) * scale],
                        [0.0, f * rng.uniform(0.998, 1.002), (H - 1) / 2 + rng.normal(0, 4) * scale],
                        [0.0, 0.0, 1.0],
                    ]
                )
                dist = np.array(
                    [
                        dist_scale * rng.uniform(-0.18, -0.06),
                        dist_scale * rng.uniform(0.0, 0.12),
                        rng.normal(0, 6e-4),
                        rng.normal(0, 6e-4),
                        0.0,
                    ]
                )
                return Camera(K=K, dist=dist, R=R, t=-R @ c, size=(H, W))

            baseline = rng.uniform(70, 90)
            colour = cam(np.array([0.0, -45.0]), 1350.0, 1.0)  # above the IR pair
            left = cam(np.array([-baseline / 2, 0.0]), 1250.0, 0.6)
            right = cam(np.array([baseline / 2, 0.0]), 1250.0, 0.6)
            pR, pt = look_at(centre - 30 * y_axis, FACE_TARGET)  # 30 mm above the pair
            ph, pw = max(H // 2, 16), max(W // 2, 16)
            projector = Camera(
                K=[[600.0 * pw / 360, 0, (pw - 1) / 2], [0, 600.0 * pw / 360, (ph - 1) / 2], [0, 0, 1]],
                dist=[],
                R=pR,
                t=pt,
                size=(ph, pw),
            )
            wb = rng.uniform(0.85, 1.15, 3)
            wb /= wb[1]
            colour_faults = ColourFaults(
                gain=float(rng.uniform(0.85, 1.15)),
                white_balance=(float(wb[0]), float(wb[1]), float(wb[2])),
                offset=tuple(float(v) for v in rng.uniform(0.005, 0.03, 3)),  # type: ignore[arg-type]
                vignetting=float(rng.uniform(0.15, 0.35)),
                shot_noise=float(rng.uniform(4e-4, 1e-3)),
                read_noise=float(rng.uniform(2e-3, 5e-3)),
            )
            stereo_faults = StereoFaults(
                depth_noise=float(rng.uniform(0.3, 0.45)),
                dropout_rate=float(rng.uniform(0.01, 0.03)),
                outlier_rate=float(rng.uniform(2e-4, 8e-4)),
            )
            units.append(Unit(f"unit{k}", colour, (left, right), projector, colour_faults, stereo_faults))
        return cls(fps=float(fps), units=tuple(units))

    def to_json(self) -> dict[str, Any]:
        """``{"fps", "units": [{"name", "colour", "ir": [left, right]}]}`` (DESIGN.md)."""
        return {"fps": self.fps, "units": [u.to_json() for u in self.units]}

    def faults_json(self) -> dict[str, Any]:
        """The hidden part: every unit's colour response and stereo faults, and projectors."""
        return {
            "units": [
                {
                    "name": u.name,
                    "colour": u.colour_faults.to_json(),
                    "stereo": u.stereo_faults.to_json(),
                    "projector": u.projector.to_json(),
                }
                for u in self.units
            ]
        }

    def save(self, path: str | os.PathLike[str]) -> None:
        """Writes ``rig.json`` atomically."""
        write_json_atomic(path, self.to_json())


@dataclass(frozen=True)
class Calibration:
    """What ``rig.json`` holds: the frame rate and per unit its colour and IR cameras."""

    fps: float
    units: tuple[tuple[str, Camera, tuple[Camera, Camera]], ...]

    def colour(self, unit: int) -> Camera:
        return self.units[unit][1]

    def ir(self, unit: int) -> tuple[Camera, Camera]:
        return self.units[unit][2]


def load_rig(path: str | os.PathLike[str]) -> Calibration:
    """Reads a capture's ``rig.json`` (or the capture folder holding it).

    Returns
    -------
    Calibration
        ``fps`` and ``units``: (name, colour camera, (left IR, right IR)) per unit.

    Raises
    ------
    ValueError
        If the file is not a rig.json of the documented form.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "rig.json"
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{p}: not valid JSON ({err})") from None
    try:
        units = []
        for u in data["units"]:
            ir = u["ir"]
            if len(ir) != 2:
                raise ValueError(f"{p}: unit {u.get('name')!r} must have two IR cameras")
            units.append((str(u["name"]), Camera.from_json(u["colour"]), (Camera.from_json(ir[0]), Camera.from_json(ir[1]))))
        return Calibration(fps=float(data["fps"]), units=tuple(units))
    except (KeyError, TypeError) as err:
        raise ValueError(f"{p}: not a rig.json ({err!r} missing or malformed)") from None


def write_json_atomic(path: str | os.PathLike[str], data: Any) -> None:
    """Writes JSON to a temporary file beside ``path``, then renames it into place."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(data, fh, indent=1)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ---------------------------------------------------------------------------- measurement

#: IR reflectance of each layer of the person model (skin, eyeball, upper teeth, lower teeth,
#: tongue, mouth cavity): the speckle's contrast on it. The glossy eyeball and the dark,
#: soft cavity give the stereo matcher little to lock on.
IR_ALBEDO = np.array([0.85, 0.05, 0.8, 0.8, 0.45, 0.06], dtype=np.float32)


@dataclass
class SceneMesh:
    """A mesh in the rig frame as the units see it: vertices (N, 3) float64, faces (M, 3)
    int32, uv (N, 2) into ``texture`` (top-left origin), per-vertex layer (N,) uint8."""

    vertices: F64
    faces: NDArray[np.int32]
    uv: F32 | None = None
    texture: F32 | None = None
    layer: NDArray[np.uint8] | None = None
    #: A coarser mesh of the same surface (vertices, faces) for the occlusion passes (the
    #: right IR camera's and the projector's z-buffers): a few tenths of a mm of chord
    #: error do not change what is hidden at their 2.5 and 4 mm tolerances.
    occluder: tuple[F64, NDArray[np.int32]] | None = None

    def face_normals(self) -> F64:
        """Unit normals (M, 3) of the triangles (computed once)."""
        cached = self.__dict__.get("_normals")
        if cached is None:
            v = self.vertices
            f = self.faces
            n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
            norm = np.sqrt(np.einsum("ij,ij->i", n, n))[:, None]
            cached = self.__dict__["_normals"] = n / np.maximum(norm, 1e-20)
        return cached

    def face_ir_albedo(self) -> F32:
        """IR reflectance (M,) of each triangle (:data:`IR_ALBEDO` of its layer), computed once."""
        cached = self.__dict__.get("_ir_albedo")
        if cached is None:
            layer = np.minimum(self.face_layer(), len(IR_ALBEDO) - 1)
            cached = self.__dict__["_ir_albedo"] = np.ascontiguousarray(IR_ALBEDO[layer])
        return cached

    def face_layer(self) -> NDArray[np.uint8]:
        if self.layer is None:
            return np.zeros(len(self.faces), np.uint8)
        return np.asarray(self.layer)[self.faces[:, 0]]


@dataclass
class RangeScan:
    """A unit's measured surface: a triangulated range image from its left IR camera."""

    vertices: F32  # (N, 3) rig frame, mm
    confidence: F32  # (N,)
    faces: NDArray[np.int32]  # (M, 3)
    depth: F32  # (H, W) measured camera z (NaN where not measured)
    pixel: NDArray[np.int32]  # (N, 2) (row, col) of each vertex


_RAY_CACHE: dict[tuple[Any, ...], Any] = {}


def _cached(kind: str, cam: Camera, make: Any) -> Any:
    key = (kind, cam.K.tobytes(), cam.dist.tobytes(), cam.R.tobytes(), cam.t.tobytes(), cam.size)
    r = _RAY_CACHE.get(key)
    if r is None:
        r = make()
        if len(_RAY_CACHE) > 64:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = r
    return r


def _rays(cam: Camera) -> F32:
    """The undistorted normalised point (x, y) of every pixel, (H, W, 2) float32."""
    return _cached("rays", cam, cam.rays)  # type: ignore[no-any-return]


def _ray3(cam: Camera) -> F32:
    """(x, y, 1) of every pixel, (H, W, 3) float32: camera-frame point at depth z is z * ray."""
    def make() -> F32:
        r = _rays(cam)
        return np.concatenate([r, np.ones(r.shape[:2] + (1,), np.float32)], axis=2)

    return _cached("ray3", cam, make)  # type: ignore[no-any-return]


def _unit_rays_rig(cam: Camera) -> F32:
    """Unit viewing ray of every pixel in the rig frame, (H, W, 3) float32."""
    def make() -> F32:
        r = _ray3(cam).reshape(-1, 3).astype(np.float64)
        r /= np.linalg.norm(r, axis=1, keepdims=True)
        return (r @ cam.R).astype(np.float32).reshape(cam.size + (3,))

    return _cached("unit_rig", cam, make)  # type: ignore[no-any-return]


def _packed(cam: Camera) -> F64:
    """K (9), dist (8), R (9), t (3): the camera as the Rust kernels take it."""
    def make() -> F64:
        d = np.zeros(8)
        d[: cam.dist.size] = cam.dist
        return np.concatenate([cam.K.ravel(), d, cam.R.ravel(), cam.t])

    return _cached("packed", cam, make)  # type: ignore[no-any-return]


def warm_caches(rig: Rig) -> None:
    """Makes every per-camera table the units' kernels use (the renderer's inverted lens
    model, the viewing rays, the colour response) for all of ``rig``'s cameras, so that
    processes forked afterwards inherit them instead of each making its own."""
    # one triangle in front of the camera is enough for the renderer to make its table
    tri_cam = np.array([[0.0, 0.0, 600.0], [1.0, 0.0, 600.0], [0.0, 1.0, 600.0]])
    faces = np.array([[0, 1, 2]], dtype=np.int32)
    for unit in rig.units:
        for cam in (*unit.ir, unit.projector, unit.colour):
            _packed(cam)
            cam.render((tri_cam - cam.t) @ cam.R, faces, barycentric=False)
        _ray3(unit.ir[0])
        _unit_rays_rig(unit.colour)
        _response(unit.colour, unit.colour_faults)


def _visible_from(cam: Camera, depth_image: F32, points_rig: F64, tolerance: float) -> NDArray[np.bool_]:
    """Whether rig points are the nearest surface seen by ``cam`` (to ``tolerance`` mm): the
    surface seen at the nearest pixel, one pixel being what block matching resolves."""
    return _core.rig_visible_from(_packed(cam), depth_image, np.ascontiguousarray(points_rig, dtype=np.float64), float(tolerance))


#: What seeds a unit's noise: a numpy Generator (keys drawn from it) or integers (the
#: entropy of the keys, e.g. ``[seed, frame, unit]``).
Noise = Union[np.random.Generator, int, Sequence[int]]


def noise_keys(noise: Noise, tag: int, count: int) -> list[int]:
    """``count`` 64-bit keys of the counter-based noise (:func:`facesynth._core.rig_noise`)
    for one purpose (``tag``): drawn from a Generator, or hashed from integers by numpy's
    SeedSequence, so (seed, frame, unit) give the same noise in any order."""
    if isinstance(noise, np.random.Generator):
        return [int(k) for k in noise.integers(0, 2**64, size=count, dtype=np.uint64)]
    entropy = [int(noise)] if isinstance(noise, (int, np.integer)) else [int(v) for v in noise]
    if any(v < 0 for v in entropy):
        raise ValueError(f"noise: expected non-negative integers, got {entropy}")
    return [int(k) for k in np.random.SeedSequence(entropy + [tag]).generate_state(count, np.uint64)]


def _gaussian_kernel_norm(sigma: float) -> float:
    """1 / std of white unit noise after ``cv2.GaussianBlur`` with ``sigma`` (float32)."""
    import cv2

    k = cv2.getGaussianKernel(int(round(sigma * 8 + 1)) | 1, sigma, cv2.CV_64F).ravel()
    return float(1.0 / (k @ k))


def _smooth_noise(key: int, shape: tuple[int, int], window: tuple[int, int, int, int], sigma: float) -> F32:
    """Exactly unit-variance Gaussian noise correlated over ``sigma`` pixels, over
    ``window`` (r0, r1, c0, c1) of an image of ``shape``; the same there as the whole
    image's field wherever the window's border lies 4 sigma or more away."""
    import cv2

    white = _core.rig_noise(key, shape, window=window)
    if sigma <= 0:
        return white
    smooth = cv2.GaussianBlur(white, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    smooth *= np.float32(_gaussian_kernel_norm(sigma))
    return smooth


#: Pixels around the rendered ones that the neighbourhood filters (the 31 x 31 opening, the
#: blurs) need for their values there to be those of the whole image.
_MARGIN = 32


def measure_unit(unit: Unit, scene: SceneMesh, noise: Noise) -> RangeScan:
    """The unit's IR stereo measurement of ``scene`` (see the module docstring).

    ``noise`` seeds the unit's faults (see :data:`Noise`).
    """
    import cv2
    from statistics import NormalDist

    left, right = unit.ir
    faults = unit.stereo_faults
    H, W = left.size
    v, f = scene.vertices, scene.faces
    L = left.render(v, f, barycentric=False)
    ov, of = scene.occluder if scene.occluder is not None else (v, f)
    right_depth = right.render(ov, of, barycentric=False)["depth"]
    projector_depth = unit.projector.render(ov, of, barycentric=False)["depth"]
    depth = L["depth"]
    tri = L["triangle"]
    hit = tri >= 0
    rows, cols = np.nonzero(hit.any(1))[0], np.nonzero(hit.any(0))[0]
    if rows.size == 0:
        rows, cols = np.zeros(1, np.intp), np.zeros(1, np.intp)
    # The fields are made over the rendered pixels' bounding box plus a margin, and cut to
    # the box: the same values as over the whole image, at a fraction of the cost.
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    R0, R1, C0, C1 = max(r0 - _MARGIN, 0), min(r1 + _MARGIN, H), max(c0 - _MARGIN, 0), min(c1 + _MARGIN, W)
    inner = (slice(r0 - R0, r1 - R0), slice(c0 - C0, c1 - C0))
    d = depth[R0:R1, C0:C1]
    h = hit[R0:R1, C0:C1]

    # Cavities: how far a pixel lies behind the surface closing over it (mm).
    far = np.where(h, d, np.float32(depth[hit].max() + 200.0 if hit.any() else 1e4))
    lid = cv2.morphologyEx(far, cv2.MORPH_OPEN, np.ones((31, 31), np.uint8))
    # Block matching fails across depth discontinuities: lose a pixel beside each jump.
    box = np.ones((3, 3), np.uint8)
    local_range = cv2.dilate(far, box) - cv2.erode(far, box)
    # Random speckle dropouts: small blobs (a unit field above its quantile) and single
    # pixels; depth noise correlated over a pixel or two as block matching gives, plus
    # white noise and outliers (drawn per pixel in the kernel).
    k_blobs, k_corr, k_pixel = noise_keys(noise, 1, 3)
    blobs = _smooth_noise(k_blobs, (H, W), (R0, R1, C0, C1), 1.6)
    correlated = _smooth_noise(k_corr, (H, W), (R0, R1, C0, C1), 1.0)
    threshold = NormalDist().inv_cdf(1.0 - faults.dropout_rate * 0.7)
    # Visibility from the right camera and the projector, speckle contrast, the view angle,
    # noise along the viewing ray and confidence, per pixel.
    vertices, confidence, pixel, measured = _core.rig_stereo_measure(
        _packed(left),
        _packed(right),
        _packed(unit.projector),
        depth,
        tri,
        _ray3(left),
        right_depth,
        projector_depth,
        scene.face_normals(),
        scene.face_ir_albedo(),
        np.ascontiguousarray(lid[inner]),
        np.ascontiguousarray(local_range[inner]),
        np.ascontiguousarray(blobs[inner]),
        np.ascontiguousarray(correlated[inner]),
        window=(r0, c0),
        blob_threshold=float(threshold),
        pixel_dropout=float(faults.dropout_rate * 0.3),
        key=k_pixel,
        depth_noise=float(faults.depth_noise),
        outlier_rate=float(faults.outlier_rate),
    )
    return RangeScan(
        vertices=vertices,
        confidence=confidence,
        faces=grid_faces(measured, max_jump=4.0),
        depth=measured,
        pixel=pixel,
    )


def grid_faces(depth: F32, *, max_jump: float = 4.0) -> NDArray[np.int32]:
    """Triangles between adjacent valid pixels of a range image, numbered as the valid
    pixels in row-major order; a triangle is dropped if its depths span more than
    ``max_jump`` mm. Counter-clockwise seen from the camera (normals point at it)."""
    return _core.rig_grid_faces(np.ascontiguousarray(depth, dtype=np.float32), max_jump=float(max_jump))


# ---------------------------------------------------------------------------- colour


def linear_to_srgb(x: F32) -> F32:
    """The sRGB transfer function on linear values in [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def srgb_to_linear(x: ArrayLike) -> F32:
    """The inverse of :func:`linear_to_srgb`."""
    s = np.asarray(x, dtype=np.float32)
    return np.where(s <= 0.04045, s / 12.92, ((s + 0.055) / 1.055) ** 2.4).astype(np.float32)


#: Linear albedo of the studio backdrop behind the head.
BACKDROP = np.array([0.09, 0.1, 0.12], dtype=np.float32)


def colour_image(unit: Unit, scene: SceneMesh, noise: Noise) -> NDArray[np.uint8]:
    """The unit's colour image of ``scene`` (H, W, 3) uint8 sRGB (RGB order); ``noise``
    seeds its sensor noise (see :data:`Noise`)."""
    if scene.uv is None or scene.texture is None:
        raise ValueError("scene: the colour cameras need uv and texture")
    cam = unit.colour
    faults = unit.colour_faults
    out = cam.render(scene.vertices, scene.faces, uv=scene.uv, texture=scene.texture, barycentric=False)
    (key,) = noise_keys(noise, 2, 1)
    # Uniform white light from all round the camera: at most a mild fall-off at grazing;
    # then the response, offset, shot and read noise and 8-bit sRGB, per pixel.
    return _core.rig_colour_image(  # type: ignore[no-any-return]
        out["texture"],
        out["triangle"],
        _unit_rays_rig(cam),
        scene.face_normals(),
        _response(cam, faults),
        _SRGB_LUT,
        offset=tuple(float(v) for v in faults.offset),
        backdrop=tuple(float(v) for v in BACKDROP),
        shot_noise=float(faults.shot_noise),
        read_noise=float(faults.read_noise),
        key=key,
    )


def _response(cam: Camera, faults: ColourFaults) -> F32:
    """gain x white balance x vignetting, (H, W, 3) float32 (made once per camera)."""
    def make() -> F32:
        gain = np.float32(faults.gain) * np.asarray(faults.white_balance, np.float32)
        return np.ascontiguousarray(_vignette(cam, faults.vignetting)[..., None] * gain)

    return _cached(f"response{faults.to_json()}", cam, make)  # type: ignore[no-any-return]


_SRGB_LUT = np.rint(linear_to_srgb(np.arange(65536, dtype=np.float32) / 65535.0) * 255.0).astype(np.uint8)


def _srgb8(linear: F32) -> NDArray[np.uint8]:
    """8-bit sRGB of linear values, through a 16-bit table (exact to the code value)."""
    index = np.clip(linear * np.float32(65535.0) + np.float32(0.5), 0, 65535).astype(np.uint16)
    return _SRGB_LUT[index]


_VIGNETTE: dict[tuple[Any, ...], F32] = {}


def _vignette(cam: Camera, strength: float) -> F32:
    """Relative illumination (H, W): 1 - strength r^2, r = 1 at the corners."""
    key = (cam.K.tobytes(), cam.size, strength)
    v = _VIGNETTE.get(key)
    if v is None:
        H, W = cam.size
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        r2 = ((xx - cam.K[0, 2]) ** 2 + (yy - cam.K[1, 2]) ** 2) / np.float32((W / 2) ** 2 + (H / 2) ** 2)
        v = (1.0 - strength * r2).astype(np.float32)
        if len(_VIGNETTE) > 32:
            _VIGNETTE.clear()
        _VIGNETTE[key] = v
    return v
