"""Build: a raw capture to a 3D video, fused shape and colour-corrected texture (paper §2.2).

Per frame:

1. shape: each unit's measured surface becomes a displacement map with confidence
   (:func:`facesynth.displacement_map`), and the maps are fused by equation 1
   (:func:`facesynth.fuse_maps`);
2. texture: each colour camera is projected into the map through its calibration, lens
   distortion included, with a visibility test against the fused surface
   (:func:`project_texture`);
3. colour: each side camera's gain and offset per channel are fitted robustly on its overlap
   with the central camera and corrected (:mod:`facesynth.colour`), then the views are
   blended by their weights, which fall off smoothly with the view angle and towards the
   edge of each camera's coverage.

The ellipsoid is fitted once, to the first good frame's measured points, unless given.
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
from .colour import ColourResponse, apply_colour_response, blend_textures, fit_colour_response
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
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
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

    Returns
    -------
    textures : ndarray, float32, shape (C, H, W, 3)
        Linear RGB, 0 where the camera sees nothing.
    weights : ndarray, float32, shape (C, H, W)
        In [0, 1], 0 where the camera sees nothing.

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
    return _core.texture_project(
        ellipsoid.packed(),
        ellipsoid.extent_radians,
        d,
        imgs,
        packed,
        depth_tolerance=float(depth_tolerance),
        min_cos=float(min_cos),
        edge_ramp=ramp,
    )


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


class BuiltFrame(NamedTuple):
    """One frame's result, as :func:`build_frame` returns it."""

    displacement: NDArray[np.float32]
    confidence: NDArray[np.float32]
    texture: NDArray[np.float32]
    response: ColourResponse
    textures: NDArray[np.float32]
    """(C, H, W, 3) per-camera textures before colour correction."""
    weights: NDArray[np.float32]
    """(C, H, W) per-camera blending weights."""


def fuse_unit_maps(
    frame: CaptureFrame, *, ellipsoid: Ellipsoid, shape: tuple[int, int]
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The fused displacement and confidence of one frame's unit surfaces (equation 1):
    each surface rasterised into its own map with its per-vertex confidence
    (:func:`facesynth.displacement_map`), then the maps fused (:func:`facesynth.fuse_maps`)."""
    h, w = shape
    ds = np.full((len(frame.surfaces), h, w), np.nan, dtype=np.float32)
    ws = np.zeros((len(frame.surfaces), h, w), dtype=np.float32)
    packed, extent = ellipsoid.packed(), ellipsoid.extent_radians
    for k, s in enumerate(frame.surfaces):
        if len(s.faces) == 0:
            continue  # a unit that measured nothing contributes nothing
        ds[k], ws[k] = _core.displacement_map_mesh(packed, extent, (h, w), s.vertices, s.faces, s.confidence)
    d, c = _core.fuse_maps(ds, ws)
    return d, c


def build_frame(
    frame: CaptureFrame, cameras: Sequence[Camera], *, ellipsoid: Ellipsoid, settings: BuildSettings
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

    Returns
    -------
    BuiltFrame
    """
    d, w = fuse_unit_maps(frame, ellipsoid=ellipsoid, shape=settings.shape)
    textures, weights = project_texture(
        d,
        frame.images,
        cameras,
        ellipsoid=ellipsoid,
        depth_tolerance=settings.depth_tolerance,
        min_cos=settings.min_cos,
        edge_ramp=settings.edge_ramp,
    )
    response = fit_colour_response(
        textures,
        weights,
        reference=settings.centre,
        min_weight=settings.colour_min_weight,
        block=settings.colour_block,
    )
    corrected = apply_colour_response(textures, response)
    texture, _ = blend_textures(corrected, weights)
    np.clip(texture, 0.0, 1.0, out=texture)
    return BuiltFrame(d, w, texture, response, textures, weights)


def fit_capture_ellipsoid(frame: CaptureFrame, cameras: Sequence[Camera], *, centre: int) -> Ellipsoid:
    """The ellipsoid of a capture, fitted to one frame's measured points.

    The face looks towards the central camera and is upright in it, which fixes which way
    the fitted axes point (v3 out of the face, v2 up).
    """
    points = np.concatenate([s.vertices for s in frame.surfaces if len(s.vertices)])
    if len(points) < 10:
        raise FormatError(f"frame {frame.number}: too few measured points ({len(points)}) to fit an ellipsoid")
    weights = np.concatenate([s.confidence for s in frame.surfaces if len(s.vertices)])
    cam = cameras[centre]
    out_of_face = -cam.axis  # the face looks at the central camera...
    up = -cam.R[1]  # ...upright in its image (image rows run down)
    left = np.cross(up, out_of_face)
    orientation = np.stack([left, up, out_of_face])
    return Ellipsoid.fit(points, weights=weights, orientation=orientation)  # type: ignore[attr-defined, no-any-return]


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
    )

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
        records = _build_frames(cap, video, good, first, cameras, ellipsoid, settings, int(workers), skip_bad_frames, skipped, progress)
        if not records:
            raise FormatError(f"{cap.path}: every frame was skipped; nothing to build")
        with video.batch():
            if cap.audio_path is not None:
                video.set_audio_file(cap.audio_path)
            inputs: dict[str, Any] = {"capture": str(cap.path.resolve()), "rig.json": file_digest(cap.path / "rig.json")}
            for name in ("audio.wav", "transcript.txt"):
                if (cap.path / name).is_file():
                    inputs[name] = file_digest(cap.path / name)
            video.add_provenance(
                "build",
                {**_settings_dict(settings), "centre_unit": cap.rig.units[centre_index].name, "workers": int(workers)},
                inputs,
                ellipsoid_source="fitted to frame %d" % good[0] if fitted else "given",
                frames=records,
                skipped=sorted(skipped, key=lambda s: s["frame"]),
                seconds=round(_time.perf_counter() - started, 3),
            )
    except BaseException:
        if not existed:
            shutil.rmtree(target, ignore_errors=True)
        raise
    log.info("built %d frames of %s into %s (%d skipped)", len(records), cap.path, target, len(skipped))
    return Video3D.load(target)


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
) -> list[dict[str, Any]]:
    """Builds frames in a thread pool, a bounded window ahead, and writes them in order."""

    def job(number: int) -> tuple[CaptureFrame, BuiltFrame]:
        frame = first if first is not None and first.number == number else cap.load_frame(number, digests=True)
        return frame, build_frame(frame, cameras, ellipsoid=ellipsoid, settings=settings)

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
        "coverage": float(valid.mean()),
        "coloured": float(coloured.sum() / max(1, valid.sum())),
    }
