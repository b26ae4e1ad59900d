"""The interim demo: a built-in analytic head through the displacement-map representation.

An ellipsoid with head-sized Gaussian bumps (nose, brows, cheeks, chin, lips) and a
procedural skin texture is made into a triangle mesh, mapped at 512x512 with
:func:`~facesynth.displacement_map`, written as a short 3D video (a few frames of an
opening jaw, with PNG previews), and rebuilt as meshes (PLY and textured OBJ) whose
accuracy is checked against the source mesh by trimesh's closest-point query. The virtual
capture rig replaces this head once it lands.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import _atomic
from .ellipsoid import Ellipsoid
from .mapping import displacement_map
from .mesh import map_to_mesh

__all__ = ["DemoResult", "analytic_head", "head_texture", "run_demo"]

#: Radii of the head's ellipsoid (mm): ear to ear, chin to crown, back to front.
HEAD_RADII = (76.0, 102.0, 96.0)


def _angles(w: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Longitude (towards the face's left) and latitude of unit directions, in degrees."""
    lon = np.degrees(np.arctan2(w[..., 0], w[..., 2]))
    lat = np.degrees(np.arcsin(np.clip(w[..., 1], -1.0, 1.0)))
    return lon, lat


def _blob(lon: NDArray[np.float64], lat: NDArray[np.float64], at: tuple[float, float], width: tuple[float, float]) -> NDArray[np.float64]:
    """An anisotropic Gaussian over (lon, lat), peak 1 at ``at``, widths in degrees."""
    return np.exp(-0.5 * (((lon - at[0]) / width[0]) ** 2 + ((lat - at[1]) / width[1]) ** 2))


def _features(jaw: float) -> list[tuple[tuple[float, float], tuple[float, float], float]]:
    """(centre (lon, lat) deg, widths deg, height mm) of each feature; ``jaw`` in [0, 1]
    swings the chin and lower lip down and opens the mouth."""
    drop = 6.0 * jaw
    return [
        ((0.0, -4.0), (6.0, 10.0), 19.0),  # nose
        ((0.0, -12.0), (4.0, 3.0), 4.0),  # nose tip
        ((17.0, 17.0), (11.0, 3.0), 4.0),  # brows
        ((-17.0, 17.0), (11.0, 3.0), 4.0),
        ((18.0, 8.0), (8.0, 4.5), -5.0),  # eye sockets
        ((-18.0, 8.0), (8.0, 4.5), -5.0),
        ((28.0, -10.0), (13.0, 11.0), 6.0),  # cheeks
        ((-28.0, -10.0), (13.0, 11.0), 6.0),
        ((0.0, -21.0), (14.0, 3.2), 5.0),  # upper lip
        ((0.0, -27.0 - drop), (13.0, 3.2), 4.5),  # lower lip
        ((0.0, -24.0 - 0.5 * drop), (11.0, 1.0 + 2.0 * jaw), -8.0 * jaw),  # mouth opening
        ((0.0, -42.0 - drop), (14.0, 9.0), 8.0),  # chin
    ]


def analytic_head(directions: NDArray[np.float64], *, jaw: float = 0.0) -> NDArray[np.float64]:
    """Distance (mm) from the head's centre to its surface along unit ``directions`` (N, 3).

    Examples
    --------
    >>> float(analytic_head(np.array([[1.0, 0.0, 0.0]]))[0]) > 70
    True
    """
    w = np.asarray(directions, dtype=np.float64)
    r = 1.0 / np.sqrt(np.sum((w / np.asarray(HEAD_RADII)) ** 2, axis=-1))
    lon, lat = _angles(w)
    for at, width, height in _features(jaw):
        r = r + height * _blob(lon, lat, at, width)
    return r


def head_texture(directions: NDArray[np.float64], *, jaw: float = 0.0, seed: int = 0) -> NDArray[np.float32]:
    """Linear-RGB skin colour (..., 3) for unit directions (..., 3): tone variation, pores,
    freckles, reddish lips and cheeks, darker brows, a dark mouth when it opens."""
    w = np.asarray(directions, dtype=np.float64)
    shape = w.shape[:-1]
    lon, lat = _angles(w)
    rng = np.random.default_rng(seed)
    # Smooth tone variation from a few random waves, then fine pores and sparse freckles.
    tone = np.zeros(shape)
    for _ in range(8):
        k = rng.normal(size=3) * 6.0
        tone += np.sin(w @ k + rng.uniform(0, 2 * np.pi))
    colour = np.array([0.56, 0.34, 0.25]) * (1.0 + 0.04 * tone[..., None])
    colour *= (1.0 - 0.06 * np.clip(rng.normal(size=shape), -2, 2))[..., None]
    colour[rng.uniform(size=shape) > 0.997] *= 0.7
    drop = 6.0 * jaw

    def mix(amount: NDArray[np.float64], tint: tuple[float, float, float]) -> None:
        nonlocal colour
        a = np.clip(amount, 0.0, 1.0)[..., None]
        colour = colour * (1 - a) + a * np.asarray(tint)

    mix(0.3 * (_blob(lon, lat, (28, -10), (12, 9)) + _blob(lon, lat, (-28, -10), (12, 9))), (0.62, 0.27, 0.24))
    lips = _blob(lon, lat, (0, -21), (12, 2.2)) + _blob(lon, lat, (0, -27 - drop), (11, 2.2))
    mix(1.6 * lips, (0.42, 0.12, 0.11))
    brows = _blob(lon, lat, (17, 18), (10, 1.8)) + _blob(lon, lat, (-17, 18), (10, 1.8))
    mix(1.5 * brows, (0.09, 0.06, 0.04))
    eyes = _blob(lon, lat, (18, 9), (5, 1.6)) + _blob(lon, lat, (-18, 9), (5, 1.6))
    mix(1.4 * eyes, (0.7, 0.7, 0.68))
    irises = _blob(lon, lat, (18, 9), (1.5, 1.5)) + _blob(lon, lat, (-18, 9), (1.5, 1.5))
    mix(1.5 * irises, (0.08, 0.05, 0.03))
    mix(2.0 * jaw * _blob(lon, lat, (0, -24 - 0.5 * drop), (10, 0.5 + 1.8 * jaw)), (0.03, 0.01, 0.01))
    return np.clip(colour, 0.0, 1.0).astype(np.float32)


def head_mesh(*, jaw: float = 0.0, subdivisions: int = 6) -> Any:
    """The analytic head as a trimesh icosphere (subdivisions 6: 81920 triangles)."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    w = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    return trimesh.Trimesh(w * analytic_head(w, jaw=jaw)[:, None], sphere.faces, process=False)


@dataclass(frozen=True)
class DemoResult:
    """What :func:`run_demo` wrote and measured."""

    video: Path
    meshes: list[Path]
    previews: list[Path]
    frames: int
    shape: tuple[int, int]
    #: Reconstructed vertices of frame 0 vs the source mesh (trimesh closest point), mm.
    max_error_mm: float
    rms_error_mm: float
    checked_vertices: int
    seconds: float


def run_demo(
    out: str | Path,
    *,
    frames: int = 5,
    shape: tuple[int, int] = (512, 512),
    overwrite: bool = False,
    progress: bool = False,
) -> DemoResult:
    """Runs the demo into folder ``out``: ``video/`` (a 3D video), ``previews/`` (PNG) and
    ``meshes/`` (PLY, textured OBJ).

    Parameters
    ----------
    out : str or Path
        Output folder (created; its parent must exist).
    frames : int, optional
        Frames of the jaw opening and closing.
    shape : tuple of 2 ints, optional
        (H, W) of the maps.
    overwrite : bool, optional
        Replace an earlier demo's 3D video in ``out``.
    progress : bool, optional
        Show a progress bar.

    Returns
    -------
    DemoResult
    """
    import trimesh

    from .video import Video3D

    start = time.perf_counter()
    if frames < 1:
        raise ValueError(f"frames: expected at least 1, got {frames}")
    out = Path(out)
    out.mkdir(exist_ok=True)
    ellipsoid = Ellipsoid(np.zeros(3), np.eye(3), np.array(HEAD_RADII))
    video = Video3D.create(out / "video", ellipsoid=ellipsoid, shape=shape, fps=25.0, overwrite=overwrite)
    rays = ellipsoid.rays(shape).astype(np.float64)
    jaws = [0.5 - 0.5 * math.cos(2 * math.pi * i / frames) for i in range(frames)]

    iterator: Any = enumerate(jaws)
    if progress:
        from tqdm import tqdm  # type: ignore[import-untyped]

        iterator = tqdm(iterator, total=frames, desc="demo frames", unit="frame")
    source0 = None
    for i, jaw in iterator:
        source = head_mesh(jaw=jaw)
        if i == 0:
            source0 = source
        D, W = displacement_map(source, ellipsoid=ellipsoid, shape=shape)
        T = head_texture(rays, jaw=jaw)
        T[~np.isfinite(D)] = np.nan
        video.write_frame(i, D, W, T)
    video.add_provenance("demo", {"model": "analytic head", "frames": frames, "shape": list(shape)})
    previews = video.write_previews(out / "previews")

    # Frame 0 back to a mesh, checked against its source.
    assert source0 is not None
    mesh = video.mesh(0)
    step = max(1, len(mesh.vertices) // 20000)
    _, dist, _ = trimesh.proximity.closest_point(source0, mesh.vertices[::step])
    meshes_dir = out / "meshes"
    meshes_dir.mkdir(exist_ok=True)
    written = []
    ply = meshes_dir / "frame000000.ply"
    _atomic.write_bytes(ply, mesh.export(file_type="ply"))
    written.append(ply)
    source_ply = meshes_dir / "source000000.ply"
    _atomic.write_bytes(source_ply, source0.export(file_type="ply"))
    written.append(source_ply)
    obj_text, files = trimesh.exchange.obj.export_obj(
        mesh, include_texture=True, return_texture=True, mtl_name="frame000000.mtl"
    )
    for name, data in files.items():
        _atomic.write_bytes(meshes_dir / name, data)
        written.append(meshes_dir / name)
    obj = meshes_dir / "frame000000.obj"
    _atomic.write_text(obj, obj_text)
    written.append(obj)
    return DemoResult(
        video=out / "video",
        meshes=written,
        previews=previews,
        frames=frames,
        shape=shape,
        max_error_mm=float(dist.max()),
        rms_error_mm=float(np.sqrt(np.mean(dist**2))),
        checked_vertices=len(dist),
        seconds=time.perf_counter() - start,
    )


@dataclass
class PipelineDemoResult:
    """What :func:`run_pipeline_demo` wrote and measured."""

    capture: Path
    video: Path
    library: Path
    #: The synthesised 3D videos and their MP4s: {"hello": ..., "sentence": ...}.
    synthesised: dict[str, Path]
    mp4s: dict[str, Path]
    meshes: list[Path]
    frames: int
    shape: tuple[int, int]
    rotation_error_deg: float
    translation_error_mm: float
    registration_rms_mm: float
    shape_median_mm: float
    shape_p95_mm: float
    boundaries_within_40ms: float
    #: Held-out scores of the longer sentence against the rig's truth (markdown table and data).
    heldout_table: str
    heldout: dict[str, dict[str, float]]
    missing_visemes: list[int]
    #: Wall-clock seconds of each stage, and CPU seconds (all threads of this process).
    seconds: dict[str, float]
    cpu_seconds: dict[str, float]
    #: Registration in the best gauge (absolute trajectory error, :func:`facesynth.pose_errors`):
    #: median rotation (deg) and translation (mm) error with the best-aligning rigid transform removed.
    rotation_ate_deg: float = float("nan")
    translation_ate_mm: float = float("nan")


#: The library's source sentence: the paper's (every viseme of Table 1).
DEMO_TEXT = (
    "She put the red textbook on top of the cold bed and said with a loud voice, "
    "sir do not park that car in the gap and please give me a tip."
)
#: What the synthesised person then says: a word, and a held-out sentence the rig also captures.
HELLO_TEXT = "Hello."
SENTENCE_TEXT = "The birch canoe slid on the smooth planks."


def run_pipeline_demo(
    out: str | os.PathLike[str],
    *,
    text: str = DEMO_TEXT,
    new_text: str = SENTENCE_TEXT,
    seed: int = 0,
    shape: tuple[int, int] = (256, 256),
    camera_size: tuple[int, int] = (576, 720),
    view_size: tuple[int, int] = (240, 320),
    overwrite: bool = False,
    progress: bool = True,
) -> PipelineDemoResult:
    """The whole system on the virtual rig: capture, process, learn visemes, speak anew.

    A person of the virtual rig (``seed``) says ``text`` (the paper's sentence); the raw
    capture (three stereo units and colour cameras) is built into a 3D video (§2.2),
    registered by displacement-map ICP and filtered (§3.1-3.2), segmented into visemes from
    its audio (§4.1) and made into a viseme library (§4.2). The same person then says
    "Hello." and ``new_text`` in the rig's voice (eSpeak NG): each is aligned and synthesised
    by equations 6-9, rendered from three views into an MP4 with its audio, and the longer
    one's frames are written as meshes. The rig also captures the person saying
    ``new_text``, so the synthesis is scored against that truth (held out: never seen by the
    library), with the cross-dissolve and nearest-viseme baselines in the same run
    (:func:`facesynth.evaluate.evaluate_heldout`). Each processing stage is measured against
    the rig's truth too.

    Parameters
    ----------
    out : path
        Output folder: ``capture/`` (raw capture with ``truth/``), ``video/`` (3D video with
        ``library/``), ``heldout/`` (the rig's capture of ``new_text``, for its truth),
        ``hello/`` and ``sentence/`` (synthesised 3D videos), ``hello.mp4``,
        ``sentence.mp4``, ``meshes/``.
    text : str, keyword-only
        What the person says for the library.
    new_text : str, keyword-only
        The held-out sentence to synthesise.
    seed : int, keyword-only
        The person.
    shape : tuple of 2 ints, keyword-only
        Map size (H, W).
    camera_size : tuple of 2 ints, keyword-only
        (H, W) of the rig's cameras: PAL, as the paper's rig. Smaller cameras make the demo
        shorter and its maps noisier (at 288 x 360 the registration error in the best gauge is
        about twice as large: each frame's map is about 0.05 degree off instead of 0.02).
    view_size : tuple of 2 ints, keyword-only
        (H, W) of each rendered view.
    overwrite : bool, keyword-only
        Replace the results of an earlier demo in ``out``.
    progress : bool, keyword-only
        Progress bars.

    Returns
    -------
    PipelineDemoResult

    Raises
    ------
    FileExistsError
        If ``out`` holds an earlier demo and ``overwrite`` is False.

    Examples
    --------
    >>> result = run_pipeline_demo("out")  # doctest: +SKIP
    """
    import json

    import trimesh

    from .build import build_video
    from .evaluate import evaluate_heldout
    from .export import export_meshes
    from .filter import filter_video
    from .library import VisemeLibrary
    from .register import register_video
    from .render import render_video
    from .rig.simulate import CaptureTruth, simulate
    from .rig.speech import speak
    from .segment import boundary_errors, segment_video
    from .synthesis import synthesize

    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    capture, video_dir, heldout = root / "capture", root / "video", root / "heldout"
    if not overwrite and (capture.exists() or video_dir.exists()):
        raise FileExistsError(f"{root}: holds an earlier demo; pass overwrite=True (--overwrite)")
    seconds: dict[str, float] = {}
    cpu_seconds: dict[str, float] = {}

    def timed(stage: str, fn: Any) -> Any:
        start, cpu = time.perf_counter(), time.process_time()
        value = fn()
        seconds[stage] = seconds.get(stage, 0.0) + time.perf_counter() - start
        cpu_seconds[stage] = cpu_seconds.get(stage, 0.0) + time.process_time() - cpu
        return value

    summary = timed("simulate", lambda: simulate(capture, seed=seed, text=text, map_shape=shape, size=camera_size,
                                                 progress=progress, overwrite=True))  # fmt: skip
    video = timed("build", lambda: build_video(capture, video_dir, shape=shape, progress=progress, overwrite=True))
    results = timed("register", lambda: register_video(video, progress=progress))
    timed("filter", lambda: filter_video(video, progress=progress))
    segments = timed("segment", lambda: segment_video(video, on_mismatch="warn"))
    library = timed("library", lambda: VisemeLibrary.from_video(video, segments=segments, progress=progress))
    timed("library", lambda: library.save(video.library_path))

    # The new speech: "Hello." from the rig's voice alone; the sentence captured by the rig
    # too (small cameras: only its truth is used), so its synthesis can be scored.
    hello_wav = root / "hello.wav"
    timed("speak", lambda: speak(HELLO_TEXT, voice=summary.voice).write_wav(hello_wav))
    timed("simulate", lambda: simulate(heldout, seed=seed, text=new_text, voice=summary.voice, map_shape=shape,
                                       size=(48, 60), mesh_resolution=0.3, progress=progress, overwrite=True))  # fmt: skip
    synthesised = {
        "hello": timed("synth", lambda: synthesize(library, hello_wav, transcript=HELLO_TEXT, out=root / "hello",
                                                  overwrite=True)),  # fmt: skip
        "sentence": timed("synth", lambda: synthesize(library, heldout / "audio.wav", transcript=new_text,
                                                     out=root / "sentence", overwrite=True)),  # fmt: skip
    }
    mp4s = {}
    for name, v in synthesised.items():
        mp4s[name] = root / f"{name}.mp4"
        timed("render", lambda: render_video(v, mp4s[name], size=view_size, progress=progress))
    meshes = timed("meshes", lambda: export_meshes(synthesised["sentence"], root / "meshes"))
    report = timed("evaluate", lambda: evaluate_heldout(
        library, heldout, to_reference=capture,
        methods={"paper": {"method": "paper"}, "paper, literal eqs. 6-9": {"method": "paper", "occlusion": None},
                 "crossfade": {"method": "crossfade"}, "nearest": {"method": "nearest"}}))  # fmt: skip

    # Registration against the true poses: x_ref = P_i x_rig(i) for every frame, so frame i
    # registered to frame 0 is P_0^-1 P_i; in frame 0's gauge and in the best one (ATE).
    from .register import pose_errors

    true_poses = np.load(capture / "truth" / "poses.npy")
    true_rel = np.linalg.inv(true_poses[0]) @ true_poses
    first = pose_errors(video.poses, true_rel, gauge="first").summary()
    ate = pose_errors(video.poses, true_rel, gauge="best").summary()
    rms = float(np.median([r.rms for r in results]))

    # Shape of the middle frame against the rig's true surface of that frame (trimesh proximity).
    truth = CaptureTruth(capture)
    mid = len(video) // 2
    rig_mesh = truth.mesh(mid)
    true_mesh = trimesh.Trimesh(rig_mesh.vertices, rig_mesh.faces, process=False)
    built = video.mesh(mid, posed=True)
    sample = built.vertices[:: max(1, len(built.vertices) // 20000)]
    _, dist, _ = trimesh.proximity.closest_point(true_mesh, sample)

    # Phone boundaries against eSpeak's timeline.
    phones = json.loads((capture / "truth" / "phones.json").read_text())["phones"]
    errors = np.abs(np.asarray(boundary_errors(segments.phones, phones), dtype=np.float64))

    return PipelineDemoResult(
        capture=capture,
        video=video_dir,
        library=video.library_path,
        synthesised={k: Path(v.path) for k, v in synthesised.items()},
        mp4s=mp4s,
        meshes=meshes,
        frames=len(video),
        shape=video.shape,
        rotation_error_deg=first["rotation_median_deg"],
        translation_error_mm=first["translation_median_mm"],
        registration_rms_mm=rms,
        shape_median_mm=float(np.median(dist)),
        shape_p95_mm=float(np.percentile(dist, 95)),
        boundaries_within_40ms=float(np.mean(errors <= 0.040)) if errors.size else float("nan"),
        heldout_table=report.table(),
        heldout={name: {k: v for k, v in sc.as_dict().items() if k != "method"} for name, sc in report.scores.items()},  # type: ignore[misc]
        missing_visemes=library.missing,
        seconds=seconds,
        cpu_seconds=cpu_seconds,
        rotation_ate_deg=ate["rotation_median_deg"],
        translation_ate_mm=ate["translation_median_mm"],
    )
