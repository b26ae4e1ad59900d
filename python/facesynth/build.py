"""Build: a raw capture to a 3D video, fused shape and colour-corrected texture (paper §2.2).

Per frame:

1. shape: each unit's measured surface becomes a displacement map with confidence
   (:func:`facesynth.displacement_map`), and the maps are fused by equation 1
   (:func:`facesynth.fuse_maps`);
2. texture: each colour camera is projected into the map through its calibration, lens
   distortion included, with a visibility test against the fused surface
   (:func:`project_texture`);
3. colour: each side camera's gain and offset per channel (optionally every camera's
   vignetting) are fitted robustly on the overlaps with the central camera
   (:mod:`facesynth.colour`; by default once per capture, on a few frames spread over it),
   and the views corrected
   and blended by their weights, which fall off smoothly with the view angle and towards
   the edge of each camera's coverage (:func:`facesynth._core.texture_blend`, one pass).

The ellipsoid is fitted once, to the first good frame's measured points (see
:func:`fit_capture_ellipsoid`; a prior on the head's proportions is an option), unless given.
Frames are built in parallel threads (the kernels release the GIL) and written in order;
meta.json records the provenance of the run and of every frame (source frame, input file
hashes, colour correction).
"""

from __future__ import annotations

import logging
import os
import shutil
import time as _time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from . import _core
from ._core import FormatError
from .capture import Camera, CaptureFrame, RawCapture, file_digest
from .colour import ColourResponse, OverlapSamples, fit_response_from_samples, overlap_samples, vignetting_mode
from .ellipsoid import Ellipsoid, _shape

log = logging.getLogger("facesynth.build")


def project_texture(
    displacement: NDArray[np.float32],
    images: Sequence[NDArray[np.uint8]],
    cameras: Sequence[Camera],
    *,
    ellipsoid: Ellipsoid,
    depth_tolerance: float = 3.0,
    min_cos: float = 0.15,
    edge_ramp: float | None = None,
    shading: float = 0.0,
    return_radius: bool = False,
    return_cosine: bool = False,
) -> Any:
    """Each camera's texture map and blending weight over a displacement map.

    Every map pixel with a displacement is the point ``x = c + D v``; it is projected into
    each camera with OpenCV's pinhole and distortion model and the image sampled bilinearly
    in linear RGB. A camera contributes only where it sees the point: the surface of
    ``displacement`` is z-buffered into the camera at its resolution, and the point must lie
    within ``depth_tolerance`` of it and face the camera.

    Parameters
    ----------
    displacement : ndarray, float32, shape (H, W)
        Displacement in mm (NaN for no data), in the cameras' (rig) frame.
    images : sequence of ndarray, uint8, shape (h, w, 3)
        One 8-bit sRGB image (RGB order) per camera.
    cameras : sequence of Camera
        The calibrations, one per image; each image's size must match its camera's.
    ellipsoid : Ellipsoid
        The map's ellipsoid (and extent).
    depth_tolerance : float, optional
        How far behind the nearest surface (mm) a point may be and still count as seen.
    min_cos : float, optional
        Cosine of the view angle (between the surface normal and the ray to the camera) at
        or below which a camera contributes nothing; the weight rises as
        ``((cos - min_cos) / (1 - min_cos))^2`` above it.
    edge_ramp : float, optional
        Map pixels over which the weight rises smoothly from the edge of a camera's
        coverage; default ``max(4, W / 32)``.
    shading : float, optional
        View-dependent shading taken out of every sample, which is divided by
        ``1 - shading * (1 - cos)`` (cos that of the view angle; see
        :mod:`facesynth.colour`), in [0, 1).
    return_radius : bool, optional
        Also return where each map pixel lands in each image, for the vignetting model.
    return_cosine : bool, optional
        Also return each seen point's view cosine per camera, for the shading fit.

    Returns
    -------
    textures : ndarray, float32, shape (C, H, W, 3)
        Linear RGB, 0 where the camera sees nothing.
    weights : ndarray, float32, shape (C, H, W)
        In [0, 1], 0 where the camera sees nothing.
    radius2 : ndarray, float32, shape (C, H, W)
        Only with ``return_radius``: the squared distance from each camera's principal
        point in units of its image's half diagonal (0 where the camera sees nothing).
    cosine : ndarray, float32, shape (C, H, W)
        Only with ``return_cosine`` (after ``radius2`` if both): the cosine of the view
        angle where the camera sees the point, 0 elsewhere.

    Raises
    ------
    ValueError
        If a shape or dtype is wrong, an image's size differs from its camera's, or a
        setting is out of range.

    Examples
    --------
    >>> e = Ellipsoid([0, 0, 0], np.eye(3), [90, 90, 90], extent=(-60, 60, -45, 45))
    >>> D = np.full((24, 32), 90, np.float32)
    >>> cam = Camera(K=[[600, 0, 160], [0, 600, 120], [0, 0, 1]], dist=[0, 0, 0, 0, 0],
    ...              R=np.diag([1.0, -1, -1]), t=[0, 0, 500], size=(240, 320))
    >>> img = np.full((240, 320, 3), 188, np.uint8)
    >>> tex, w = project_texture(D, [img], [cam], ellipsoid=e)
    >>> tex.shape, w.shape, round(float(tex[0, 12, 16, 0]), 3)
    ((1, 24, 32, 3), (1, 24, 32), 0.503)
    """
    if not isinstance(ellipsoid, Ellipsoid):
        raise ValueError(f"ellipsoid: expected a facesynth.Ellipsoid, got {type(ellipsoid).__name__}")
    d = np.asarray(displacement)
    if d.dtype != np.float32 or d.ndim != 2:
        raise ValueError(f"displacement: expected a float32 array of shape (H, W), got {d.dtype} {d.shape}")
    if len(images) != len(cameras):
        raise ValueError(f"images: got {len(images)} images for {len(cameras)} cameras")
    packed = np.stack([c.packed() for c in cameras]) if cameras else np.zeros((0, 29))
    imgs = []
    for k, (img, cam) in enumerate(zip(images, cameras)):
        a = np.asarray(img)
        if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
            raise ValueError(f"images[{k}]: expected a uint8 array of shape (h, w, 3), got {a.dtype} {a.shape}")
        if a.shape[:2] != cam.size:
            raise ValueError(
                f"images[{k}]: is {a.shape[1]}x{a.shape[0]} pixels (W x H) but cameras[{k}] is calibrated for "
                f"{cam.size[1]}x{cam.size[0]}"
            )
        imgs.append(a)
    ramp = max(4.0, d.shape[1] / 32.0) if edge_ramp is None else float(edge_ramp)
    textures, weights, radius2, *cosine = _core.texture_project(
        ellipsoid.packed(),
        ellipsoid.extent_radians,
        d,
        imgs,
        packed,
        depth_tolerance=float(depth_tolerance),
        min_cos=float(min_cos),
        edge_ramp=ramp,
        shading=float(shading),
        return_cosine=bool(return_cosine),
    )
    return (textures, weights) + ((radius2,) if return_radius else ()) + tuple(cosine)


def central_camera(cameras: Sequence[Camera]) -> int:
    """The index of the camera in the middle of the rig: the one whose viewing direction is
    closest to the mean viewing direction (for units ear to ear, the frontal one)."""
    if not cameras:
        raise ValueError("cameras: need at least one")
    axes = np.stack([c.axis for c in cameras])
    mean = axes.sum(axis=0)
    if np.linalg.norm(mean) < 1e-9:
        return 0
    return int(np.argmax(axes @ (mean / np.linalg.norm(mean))))


@dataclass(frozen=True)
class BuildSettings:
    """Everything that decides how a frame is built (recorded in meta.json)."""

    shape: tuple[int, int] = (512, 512)
    centre: int = 0
    depth_tolerance: float = 3.0
    min_cos: float = 0.15
    edge_ramp: float | None = None
    colour_min_weight: float = 0.1
    colour_block: int = 4
    colour_fit: str = "capture"
    colour_frames: int = 3
    vignetting: str = "relative"
    shading: bool = True


class BuiltFrame(NamedTuple):
    """One frame's result, as :func:`build_frame` returns it."""

    displacement: NDArray[np.float32]
    confidence: NDArray[np.float32]
    texture: NDArray[np.float32]
    response: ColourResponse
    textures: NDArray[np.float32]
    """(C, H, W, 3) per-camera textures before colour correction (the view shading of
    ``response.shading`` already divided out)."""
    weights: NDArray[np.float32]
    """(C, H, W) per-camera blending weights."""
    radius2: NDArray[np.float32]
    """(C, H, W) each pixel's squared image radius per camera (the vignetting variable)."""


def fuse_unit_maps(
    frame: CaptureFrame, *, ellipsoid: Ellipsoid, shape: tuple[int, int]
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The fused displacement and confidence of one frame's unit surfaces (equation 1):
    each surface rasterised into its own map with its per-vertex confidence
    (:func:`facesynth.displacement_map`), then the maps fused (:func:`facesynth.fuse_maps`)."""
    # One kernel for all units (bitwise the per-unit maps fused by fuse_maps): the units'
    # triangles are shared out over the threads as one job and no per-unit map is kept.
    used = [s for s in frame.surfaces if len(s.faces)]  # a unit that measured nothing adds nothing
    return _core.displacement_maps_fused(
        ellipsoid.packed(),
        ellipsoid.extent_radians,
        _shape(shape),
        [s.vertices for s in used],
        [s.faces for s in used],
        [s.confidence for s in used],
    )


def camera_maps(
    frame: CaptureFrame,
    cameras: Sequence[Camera],
    *,
    ellipsoid: Ellipsoid,
    settings: BuildSettings,
    shading: float = 0.0,
    return_cosine: bool = False,
) -> tuple[NDArray[np.float32], ...]:
    """One frame's fused shape and every camera's texture, weight and image radius:
    ``(D, W, textures, weights, radius2)``, before any colour correction but with the view
    ``shading`` divided out; with ``return_cosine`` the view cosines too, last."""
    d, w = fuse_unit_maps(frame, ellipsoid=ellipsoid, shape=settings.shape)
    maps = project_texture(
        d,
        frame.images,
        cameras,
        ellipsoid=ellipsoid,
        depth_tolerance=settings.depth_tolerance,
        min_cos=settings.min_cos,
        edge_ramp=settings.edge_ramp,
        shading=shading,
        return_radius=True,
        return_cosine=return_cosine,
    )
    return (d, w, *maps)


def frame_samples(
    textures: NDArray[np.float32],
    weights: NDArray[np.float32],
    radius2: NDArray[np.float32],
    *,
    settings: BuildSettings,
    cosine: NDArray[np.float32] | None = None,
) -> list[OverlapSamples | None]:
    """The colour fit's overlap samples of one frame (see :func:`facesynth.colour.overlap_samples`)."""
    return overlap_samples(
        textures,
        weights,
        radius2 if vignetting_mode(settings.vignetting) != "off" else None,
        reference=settings.centre,
        min_weight=settings.colour_min_weight,
        block=settings.colour_block,
        cosine=cosine if settings.shading else None,
    )


def build_frame(
    frame: CaptureFrame,
    cameras: Sequence[Camera],
    *,
    ellipsoid: Ellipsoid,
    settings: BuildSettings,
    response: ColourResponse | None = None,
) -> BuiltFrame:
    """Builds one frame: fused shape, per-camera textures, colour correction, blend.

    Parameters
    ----------
    frame : CaptureFrame
        From :meth:`RawCapture.load_frame`.
    cameras : sequence of Camera
        One per unit.
    ellipsoid : Ellipsoid
    settings : BuildSettings
    response : ColourResponse, optional
        The colour correction (gain, offset, vignetting per camera) to apply; default:
        fitted on this frame alone.

    Returns
    -------
    BuiltFrame
    """
    if response is not None:
        d, w, textures, weights, radius2 = camera_maps(frame, cameras, ellipsoid=ellipsoid, settings=settings, shading=response.shading)
    else:
        d, w, textures, weights, radius2, *cosines = camera_maps(
            frame, cameras, ellipsoid=ellipsoid, settings=settings, return_cosine=settings.shading
        )
        cosine = cosines[0] if cosines else None
        response = fit_response_from_samples(
            frame_samples(textures, weights, radius2, settings=settings, cosine=cosine),
            reference=settings.centre,
            vignetting=settings.vignetting,
            shading=settings.shading,
        )
        if response.shading > 0 and cosine is not None:
            textures = (textures / (1 - response.shading * (1 - cosine))[..., None]).astype(np.float32)
    texture = _core.texture_blend(
        textures, weights, radius2, response.gain, response.offset, response.vignetting_coefficients()
    )
    return BuiltFrame(d, w, texture, response, textures, weights, radius2)


def fit_capture_response(
    cap: RawCapture,
    numbers: Sequence[int],
    cameras: Sequence[Camera],
    *,
    ellipsoid: Ellipsoid,
    settings: BuildSettings,
    first: CaptureFrame | None = None,
) -> tuple[ColourResponse, list[int]]:
    """One colour correction for a whole capture: the overlap samples of up to
    ``settings.colour_frames`` frames spread over ``numbers`` pooled and fitted together (a
    camera's response does not change during a capture; more views of the overlap pin the
    vignetting better). Frames that do not read are left out of the fit (the build itself
    reports them). Returns the response and the frames it used."""
    k = max(1, int(settings.colour_frames))
    picks = sorted({numbers[round(j * (len(numbers) - 1) / max(1, k - 1))] for j in range(k)}) if numbers else []
    parts: list[list[OverlapSamples]] = [[] for _ in cameras]
    used = []
    for number in picks:
        try:
            frame = first if first is not None and first.number == number else cap.load_frame(number)
        except (OSError, FormatError):
            continue
        _, _, textures, weights, radius2, *cosine = camera_maps(
            frame, cameras, ellipsoid=ellipsoid, settings=settings, return_cosine=settings.shading
        )
        for p, s in enumerate(frame_samples(textures, weights, radius2, settings=settings, cosine=cosine[0] if cosine else None)):
            if s is not None:
                parts[p].append(s)
        used.append(number)
    samples: list[OverlapSamples | None] = [
        None if p == settings.centre else OverlapSamples.concatenate(parts[p]) for p in range(len(cameras))
    ]
    response = fit_response_from_samples(samples, reference=settings.centre, vignetting=settings.vignetting, shading=settings.shading)
    return response, used


#: Half the head's width, height and length (mm): adult anthropometric means (head width
#: 150 mm, length 190 mm; vertex to chin about 230 mm). Only their ratios are used.
HEAD_PROPORTIONS = (75.0, 115.0, 95.0)


def fit_capture_ellipsoid(
    frame: CaptureFrame,
    cameras: Sequence[Camera],
    *,
    centre: int,
    proportions: tuple[float, float, float] | None = None,
    prior_weight: float = 4.0,
    prior_sigma: float = 0.1,
) -> Ellipsoid:
    """The ellipsoid of a capture, fitted to one frame's measured points.

    The face looks towards the central camera and is upright in it, which fixes which way
    the fitted axes point (v3 out of the face, v2 up).

    Measured points cover the face only, whose profile is flatter than the head's, so a
    free fit stretches the ellipsoid (radii like 80/200/140 mm). With ``proportions`` the
    least squares fit of :meth:`Ellipsoid.fit` (weighted mean square radial distance, mm^2)
    gets a prior on the head's shape: ``prior_weight`` mm^2 per squared ``prior_sigma``
    deviation of each of ``log(r1 / r3)`` and ``log(r2 / r3)`` from the proportions' (the
    size stays free), e.g. ``proportions=HEAD_PROPORTIONS``. The default, ``None``, is the
    free fit: the registration's accuracy on built captures was measured with it, and the
    prior's effect on registration is not measured yet.
    """
    points = np.concatenate([s.vertices for s in frame.surfaces if len(s.vertices)])
    if len(points) < 10:
        raise FormatError(f"frame {frame.number}: too few measured points ({len(points)}) to fit an ellipsoid")
    weights = np.concatenate([s.confidence for s in frame.surfaces if len(s.vertices)]).astype(np.float64)
    cam = cameras[centre]
    out_of_face = -cam.axis  # the face looks at the central camera...
    up = -cam.R[1]  # ...upright in its image (image rows run down)
    left = np.cross(up, out_of_face)
    orientation = np.stack([left, up, out_of_face])
    free: Ellipsoid = Ellipsoid.fit(points, weights=weights, orientation=orientation)  # type: ignore[attr-defined]
    if proportions is None or not np.any(weights > 0):
        return free
    return _fit_with_prior(points, weights, free, np.asarray(proportions, dtype=np.float64), prior_weight, prior_sigma)


def _fit_with_prior(
    points: NDArray[np.float64],
    weights: NDArray[np.float64],
    start: Ellipsoid,
    proportions: NDArray[np.float64],
    prior_weight: float,
    prior_sigma: float,
) -> Ellipsoid:
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    step = max(1, len(points) // 20000)
    p, w = points[::step], weights[::step]
    keep = w > 0
    p, w = p[keep], w[keep]
    sw = np.sqrt(w / w.sum())  # sum of squares = weighted mean square residual
    axes0 = np.asarray(start.axes)
    target = np.log(proportions[:2] / proportions[2])
    lam = np.sqrt(prior_weight) / prior_sigma

    def residuals(x: NDArray[np.float64]) -> NDArray[np.float64]:
        centre, rotvec, log_r = x[:3], x[3:6], x[6:]
        axes = Rotation.from_rotvec(rotvec).as_matrix() @ axes0
        q = (p - centre) @ axes.T
        norm_q = np.linalg.norm(q, axis=1)
        norm_u = np.linalg.norm(q / np.exp(log_r), axis=1)
        data = sw * norm_q * (1.0 - 1.0 / np.maximum(norm_u, 1e-12))
        return np.concatenate([data, lam * (log_r[:2] - log_r[2] - target)])

    # Start from the free fit and from a head of the prior's proportions and the free fit's
    # width, centred behind the face's points.
    size = start.radii[0] / proportions[0]
    behind = start.centre + axes0[2] * (start.radii[2] - size * proportions[2])
    best = None
    for c0, r0 in ((start.centre, start.radii), (behind, size * proportions)):
        x0 = np.concatenate([c0, np.zeros(3), np.log(r0)])
        res = least_squares(residuals, x0, method="lm", x_scale="jac")
        if best is None or res.cost < best.cost:
            best = res
    assert best is not None
    x = best.x
    axes = Rotation.from_rotvec(x[3:6]).as_matrix() @ axes0
    u, _, vt = np.linalg.svd(axes)
    axes = u @ vt
    # An ellipsoid is the same under a half turn about any of its axes, and the solver can end
    # up near one: keep v2 up and v3 out of the face as the free fit has them (two signs
    # flipped together stay right-handed).
    agreement = np.sum(axes * axes0, axis=1)
    flip = np.where(agreement < 0, -1.0, 1.0)
    if np.prod(flip) < 0:  # keep it a rotation: give way on the least determined axis
        flip[int(np.argmin(np.abs(agreement)))] *= -1.0
    return Ellipsoid(x[:3], axes * flip[:, None], np.exp(x[6:]), extent=start.extent)


def _settings_dict(settings: BuildSettings) -> dict[str, Any]:
    out = asdict(settings)
    out["shape"] = list(settings.shape)
    return out


def build_video(
    capture: str | os.PathLike[str] | RawCapture,
    out: str | os.PathLike[str],
    *,
    ellipsoid: Ellipsoid | None = None,
    shape: tuple[int, int] = (512, 512),
    skip_bad_frames: bool = False,
    workers: int | None = None,
    centre: int | str | None = None,
    depth_tolerance: float = 3.0,
    min_cos: float = 0.15,
    edge_ramp: float | None = None,
    colour_min_weight: float = 0.1,
    colour_block: int = 4,
    colour_fit: str = "capture",
    colour_frames: int = 3,
    vignetting: bool | str = "relative",
    shading: bool = True,
    overwrite: bool = False,
    progress: bool | Callable[[int, int], None] = False,
) -> Any:
    """Builds a 3D video from a raw capture (paper §2.2).

    Parameters
    ----------
    capture : str, os.PathLike or RawCapture
        The raw capture folder.
    out : str or os.PathLike
        The 3D video folder to write (its parent must exist).
    ellipsoid : Ellipsoid, optional
        The ellipsoid of the maps, in the rig frame; default: fitted to the first good
        frame's measured points.
    shape : tuple of 2 ints, optional
        (H, W) of the maps.
    skip_bad_frames : bool, optional
        Leave out, with a logged warning (logger ``facesynth.build``), frames with a missing
        or corrupt file instead of raising; missing frame numbers likewise. The video's
        frame times keep the capture's timing, and meta.json lists what was skipped.
    workers : int, optional
        Frames built at once (threads); default ``min(4, os.cpu_count())``.
    centre : int or str, optional
        The unit (index or name) whose camera the others' colour is matched to; default
        the camera in the middle of the rig (see :func:`central_camera`).
    depth_tolerance, min_cos, edge_ramp
        Visibility and weighting, as in :func:`project_texture`.
    colour_min_weight, colour_block
        Colour fit overlap threshold and block size, as in
        :func:`facesynth.colour.fit_colour_response`.
    colour_fit : {"capture", "frame"}, optional
        Fit one colour correction for the whole capture, on the overlaps of
        ``colour_frames`` frames spread over it (a camera's response does not change
        during a capture), or one per frame.
    colour_frames : int, optional
        Frames pooled by the capture-wide fit.
    vignetting : {"relative", "off", "joint"} or bool, optional
        The vignetting model (``1 + a r^2`` in the image radius), fitted with the gains
        and offsets on the overlaps (see :mod:`facesynth.colour`). ``"relative"`` (the
        default): each side camera's fall-off relative to the central camera's, which any
        overlap determines. ``"joint"`` (or True): every camera's own, the central one's
        included; only observable where two cameras see the same point at clearly
        different image radii, which a rig of units ear to ear aimed at the face does not
        give (on the virtual rig the radii correlate at 0.96). ``"off"`` (or False): none.
    shading : bool, optional
        Fit and take out the view-dependent shading (one ``s`` for the rig, textures
        divided by ``1 - s (1 - cos)``; see :mod:`facesynth.colour`) before the gains.
    overwrite : bool, optional
        Replace an existing 3D video at ``out``.
    progress : bool or callable, optional
        True for a tqdm progress bar, or a function called as ``progress(done, total)``.

    Returns
    -------
    Video3D
        The built video, opened.

    Raises
    ------
    FileNotFoundError
        If the capture, rig.json, a frame or a unit's file is missing (and
        ``skip_bad_frames`` is false).
    FormatError
        If rig.json is invalid, a PLY or PNG is corrupt, or the calibration does not match
        the images (and ``skip_bad_frames`` is false), or no frame is left to build.
    FileExistsError
        If ``out`` exists and ``overwrite`` is false.

    Nothing is left at ``out`` after an error (a previous video there is kept).

    Examples
    --------
    >>> import facesynth                                         # doctest: +SKIP
    >>> video = facesynth.build_video("capture", "video")         # doctest: +SKIP
    >>> len(video), video.shape                                   # doctest: +SKIP
    (10, (512, 512))
    """
    started = _time.perf_counter()
    cap = capture if isinstance(capture, RawCapture) else RawCapture(capture)
    cameras = cap.cameras
    shape = _shape(shape)
    if workers is None:
        workers = min(4, os.cpu_count() or 1)
    if int(workers) < 1:
        raise ValueError(f"workers: must be >= 1, got {workers}")
    if ellipsoid is not None and not isinstance(ellipsoid, Ellipsoid):
        raise ValueError(f"ellipsoid: expected a facesynth.Ellipsoid, got {type(ellipsoid).__name__}")
    centre_index = _resolve_centre(cap, centre)
    settings = BuildSettings(
        shape=shape,
        centre=centre_index,
        depth_tolerance=float(depth_tolerance),
        min_cos=float(min_cos),
        edge_ramp=None if edge_ramp is None else float(edge_ramp),
        colour_min_weight=float(colour_min_weight),
        colour_block=int(colour_block),
        colour_fit=str(colour_fit),
        colour_frames=int(colour_frames),
        vignetting=vignetting_mode(vignetting),
        shading=bool(shading),
    )
    if settings.colour_fit not in ("capture", "frame"):
        raise ValueError(f"colour_fit: expected 'capture' or 'frame', got {colour_fit!r}")
    if settings.colour_frames < 1:
        raise ValueError(f"colour_frames: must be >= 1, got {colour_frames}")

    # Check every frame's files before anything is written.
    skipped: list[dict[str, Any]] = []
    good: list[int] = []
    problems = cap.problems()
    for number, found in enumerate(problems):
        if not found and number in set(cap.frames):
            good.append(number)
            continue
        reason = "; ".join(found) if found else "frame folder missing"
        if not skip_bad_frames:
            missing = any(m.startswith("missing") or "folder missing" in m for m in found) or not found
            error = FileNotFoundError if missing else FormatError
            raise error(f"{cap.frame_dir(number)}: frame {number} is not usable: {reason}")
        log.warning("skipping frame %d: %s", number, reason)
        skipped.append({"frame": number, "reason": reason})

    # The ellipsoid: given, or fitted to the first frame that reads.
    fitted = ellipsoid is None
    first: CaptureFrame | None = None
    while ellipsoid is None:
        if not good:
            raise FormatError(f"{cap.path}: no usable frame to build")
        try:
            first = cap.load_frame(good[0], digests=True)
            ellipsoid = fit_capture_ellipsoid(first, cameras, centre=centre_index)
        except (OSError, FormatError) as err:
            if not skip_bad_frames:
                raise
            log.warning("skipping frame %d: %s", good[0], err)
            skipped.append({"frame": good[0], "reason": str(err)})
            good.pop(0)
            first = None
    if not good:
        raise FormatError(f"{cap.path}: no usable frame to build")

    from . import Video3D

    target = Path(out)
    existed = target.exists()
    video = Video3D.create(target, ellipsoid=ellipsoid, shape=shape, fps=cap.fps, transcript=cap.transcript, overwrite=overwrite)
    try:
        response: ColourResponse | None = None
        colour_source: dict[str, Any] = {"fit": "per frame"}
        if settings.colour_fit == "capture":
            response, used = fit_capture_response(cap, good, cameras, ellipsoid=ellipsoid, settings=settings, first=first)
            colour_source = {
                "fit": "capture",
                "frames": used,
                "gain": np.round(response.gain, 6).tolist(),
                "offset": np.round(response.offset, 6).tolist(),
                "vignetting": np.round(response.vignetting_coefficients(), 6).tolist(),
                "shading": round(float(response.shading), 6),
                "samples": response.samples.tolist(),
            }
        records = _build_frames(
            cap, video, good, first, cameras, ellipsoid, settings, int(workers), skip_bad_frames, skipped, progress, response
        )
        if not records:
            raise FormatError(f"{cap.path}: every frame was skipped; nothing to build")
        with video.batch():
            if cap.audio_path is not None:
                video.set_audio_file(cap.audio_path)
            inputs: dict[str, Any] = {"rig.json": file_digest(cap.path / "rig.json")}
            for name in ("audio.wav", "transcript.txt"):
                if (cap.path / name).is_file():
                    inputs[name] = file_digest(cap.path / name)
            video.add_provenance(
                "build",
                {**_settings_dict(settings), "centre_unit": cap.rig.units[centre_index].name},
                inputs,
                ellipsoid_source="fitted to frame %d" % good[0] if fitted else "given",
                colour=colour_source,
                frames=records,
                skipped=sorted(({**s, "reason": _capture_relative(s["reason"], cap.path)} for s in skipped),
                               key=lambda s: s["frame"]),
                run={"capture": str(cap.path.resolve()), "workers": int(workers),
                     "seconds": round(_time.perf_counter() - started, 3)},
            )
    except BaseException:
        if not existed:
            shutil.rmtree(target, ignore_errors=True)
        raise
    log.info("built %d frames of %s into %s (%d skipped)", len(records), cap.path, target, len(skipped))
    return Video3D.load(target)


def _capture_relative(text: str, root: Path) -> str:
    """``text`` with the capture's own path taken out of the file names it quotes, so that
    meta.json does not depend on where the capture is or on the working directory."""
    for prefix in sorted({str(root.resolve()), os.path.abspath(root), str(root)}, key=len, reverse=True):
        if prefix not in ("", "."):
            text = text.replace(prefix + os.sep, "")
    return text


def _resolve_centre(cap: RawCapture, centre: int | str | None) -> int:
    units = cap.rig.units
    if centre is None:
        return central_camera(cap.cameras)
    if isinstance(centre, str):
        names = [u.name for u in units]
        if centre not in names:
            raise ValueError(f"centre: no unit named {centre!r} (units: {names})")
        return names.index(centre)
    if not 0 <= int(centre) < len(units):
        raise ValueError(f"centre: expected a unit index in 0..{len(units) - 1}, got {centre}")
    return int(centre)


def _build_frames(
    cap: RawCapture,
    video: Any,
    numbers: list[int],
    first: CaptureFrame | None,
    cameras: list[Camera],
    ellipsoid: Ellipsoid,
    settings: BuildSettings,
    workers: int,
    skip_bad_frames: bool,
    skipped: list[dict[str, Any]],
    progress: bool | Callable[[int, int], None],
    response: ColourResponse | None = None,
) -> list[dict[str, Any]]:
    """Builds frames in a thread pool, a bounded window ahead, and writes them in order."""

    def job(number: int) -> tuple[CaptureFrame, BuiltFrame]:
        frame = first if first is not None and first.number == number and first.digests else cap.load_frame(number, digests=True)
        return frame, build_frame(frame, cameras, ellipsoid=ellipsoid, settings=settings, response=response)

    bar = None
    report: Callable[[int, int], None] | None = progress if callable(progress) else None
    if progress is True:
        from tqdm.auto import tqdm  # type: ignore[import-untyped]

        bar = tqdm(total=len(numbers), desc="build", unit="frame")
    records: list[dict[str, Any]] = []
    pending: deque[tuple[int, Future[tuple[CaptureFrame, BuiltFrame]]]] = deque()
    todo = iter(numbers)
    done = 0
    try:
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="facesynth-build") as pool, video.batch():
            for number in todo:
                pending.append((number, pool.submit(job, number)))
                if len(pending) >= 2 * workers:
                    break
            while pending:
                number, future = pending.popleft()
                nxt = next(todo, None)
                if nxt is not None:
                    pending.append((nxt, pool.submit(job, nxt)))
                try:
                    frame, built = future.result()
                except (OSError, FormatError) as err:
                    if not skip_bad_frames:
                        for _, f in pending:
                            f.cancel()
                        raise
                    log.warning("skipping frame %d: %s", number, err)
                    skipped.append({"frame": number, "reason": str(err)})
                else:
                    index = len(records)
                    video.write_frame(
                        index, built.displacement, built.confidence, built.texture, time=number / cap.fps
                    )
                    records.append(_frame_record(index, frame, built))
                done += 1
                if bar is not None:
                    bar.update(1)
                if report is not None:
                    report(done, len(numbers))
    finally:
        if bar is not None:
            bar.close()
    return records


def _frame_record(index: int, frame: CaptureFrame, built: BuiltFrame) -> dict[str, Any]:
    valid = np.isfinite(built.displacement)
    coloured = valid & np.isfinite(built.texture[..., 0])
    return {
        "index": index,
        "source": f"frames/{frame.number:06d}",
        "files": dict(frame.digests),
        "colour_gain": np.round(built.response.gain, 6).tolist(),
        "colour_offset": np.round(built.response.offset, 6).tolist(),
        "colour_samples": built.response.samples.tolist(),
        "colour_vignetting": np.round(built.response.vignetting_coefficients(), 6).tolist(),
        "colour_shading": round(float(built.response.shading), 6),
        "coverage": float(valid.mean()),
        "coloured": float(coloured.sum() / max(1, valid.sum())),
    }
