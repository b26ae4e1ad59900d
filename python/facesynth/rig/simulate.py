"""The virtual rig end to end: a person says a sentence, three units capture it, with the truth.

:func:`simulate` writes a raw capture folder exactly as the real rig would (DESIGN.md,
"On-disk formats")::

    OUT/
      rig.json                   calibration, OpenCV convention, mm
      audio.wav                  48 kHz 16-bit mono
      transcript.txt
      frames/NNNNNN/unitK.ply    unit K's measured surface (rig frame, per-vertex confidence)
      frames/NNNNNN/unitK.png    unit K's colour image (8-bit sRGB)
      truth/                     a 3D video folder (facesynth.Video3D.load opens it):
        meta.json, frames/NNNNNN.exr   true registered D, W, R, G, B in the reference pose
        poses.npy                (T, 4, 4) rig -> reference, per frame
        phones.json              {"phones": [...], "words": [...]} in seconds
        person.json              the person, voice, seeds and blinks: enough to rebuild it
        states.npy               (T, 12) the person model's state per frame: the 9 mouth
                                 parameters, blink, gaze yaw and pitch (radians)
        rig_faults.json          the hidden camera responses and stereo faults

The whole folder is built beside ``OUT`` and renamed into place at the end, so an
interrupted run leaves nothing half-written. The frames' scans and images are made in
forked worker processes while the main process makes the truth; everything is seeded by
(seed, frame, unit), so the same arguments give the same files for any number of workers.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import _atomic
from .capture import PAL_SIZE, Rig, SceneMesh, affine, colour_image, measure_unit, warm_caches, write_json_atomic
from .ply import write_ply

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class CaptureSummary:
    """What :func:`simulate` wrote."""

    path: Path
    frames: int
    units: int
    duration: float
    voice: str
    seconds: float


def default_voice(seed: int, sex: str) -> str:
    """The voice a person of ``seed`` and ``sex`` speaks with (matching sex, accent by seed)."""
    from .speech import VOICES

    names = sorted(VOICES)
    own = [v for v in names if v.endswith("-" + sex)] or names
    return own[seed % len(own)]


def _placement(seed: int) -> F64:
    """Where the head sits in the rig at rest: a few mm and degrees off the rig's axes."""
    import cv2

    rng = np.random.default_rng([seed, 0x51A7])
    r, _ = cv2.Rodrigues(np.radians(rng.normal(0, 1.5, 3)))
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = rng.normal(0, 4.0, 3)
    return m


#: Angular extent (degrees) of the truth maps: the face from ear to ear, brow to chin.
TRUTH_EXTENT = (-90.0, 90.0, -70.0, 60.0)


def reference_ellipsoid(person: Any) -> Any:
    """The person's reference ellipsoid (head frame, reference pose): centred a little below
    and in front of the head's centre, radii a few mm outside the head's half sizes."""
    from ..ellipsoid import Ellipsoid

    for name in ("reference_ellipsoid", "ellipsoid"):
        found = getattr(person, name, None)
        if found is not None:
            e = found() if callable(found) else found
            if isinstance(e, Ellipsoid):
                return e
    s = float(person.b) / 115.0
    return Ellipsoid(
        centre=[0.0, -20.0 * s, 4.0 * s],
        axes=np.eye(3),
        radii=[float(person.a) + 5.0, float(person.b) - 3.0, float(person.c) + 3.0],
        extent=TRUTH_EXTENT,
    )


def _check_shape(name: str, value: Any, low: int, high: int) -> tuple[int, int]:
    try:
        h, w = (int(value[0]), int(value[1]))
        if len(value) != 2:
            raise TypeError
    except (TypeError, ValueError, IndexError):
        raise ValueError(f"{name}: expected (H, W), got {value!r}") from None
    if not (low <= h <= high and low <= w <= high):
        raise ValueError(f"{name}: (H, W) must be within {low}..{high}, got {(h, w)}")
    return h, w


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() or out.is_symlink():
        if out.is_dir() and not any(out.iterdir()):
            return
        if not overwrite:
            raise FileExistsError(f"{out}: already exists (pass overwrite=True to replace a capture)")
        if not (out / "rig.json").is_file():
            raise ValueError(f"{out}: is not a raw capture folder (no rig.json); refusing to replace it")
    if not out.parent.exists():
        raise FileNotFoundError(f"{out.parent}: the output's parent folder does not exist")


def simulate(
    out: str | os.PathLike[str],
    *,
    seed: int = 0,
    text: str | None = None,
    voice: str | None = None,
    fps: float = 25.0,
    map_shape: tuple[int, int] = (512, 512),
    frames: int | None = None,
    size: tuple[int, int] = PAL_SIZE,
    mesh_resolution: float = 1.0,
    workers: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> CaptureSummary:
    """Simulates a raw capture of one person saying ``text``, with its truth.

    Parameters
    ----------
    out : str or path
        The capture folder to write (its parent must exist).
    seed : int, keyword-only
        The person (``Person.random(seed)``), the rig's calibration and every noise.
    text : str, optional
        What is said; default the paper's sentence (about 8 s).
    voice : str, optional
        One of :data:`facesynth.rig.VOICES`; default by the person's sex and seed.
    fps : float
        Frame rate (PAL: 25).
    map_shape : tuple of 2 ints
        (H, W) of the truth maps.
    frames : int, optional
        Capture only the first ``frames`` frames (the audio stays whole).
    size : tuple of 2 ints
        (H, W) of every camera (PAL 576 x 720).
    mesh_resolution : float
        Scale of the person's mesh density (1.0: about 100k triangles).
    workers : int, optional
        Worker processes capturing frames while this one makes the truth (default: the
        number of CPUs, at most 4); the files are the same for any number.
    progress : bool
        Show a tqdm progress bar.
    overwrite : bool
        Replace an existing capture at ``out``.

    Returns
    -------
    CaptureSummary

    Raises
    ------
    ValueError
        Empty text, unknown voice, impossible resolution or frame count.
    FileExistsError
        If ``out`` exists and ``overwrite`` is false.

    Examples
    --------
    >>> import tempfile
    >>> s = simulate(tempfile.mkdtemp() + "/cap", text="Hello.", frames=2, size=(144, 180),
    ...              map_shape=(64, 64), progress=False)  # doctest: +SKIP
    >>> s.frames, s.units  # doctest: +SKIP
    (2, 3)
    """
    started = time.perf_counter()
    from .speech import PAPER_SENTENCE, VOICES, speak

    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    seed = int(seed)
    text = PAPER_SENTENCE if text is None else text
    if not isinstance(text, str) or not any(ch.isalnum() for ch in text):
        raise ValueError(f"text: nothing to say in {text!r}")
    if voice is not None and voice not in VOICES:
        raise ValueError(f"voice: {voice!r} is not a rig voice; choose one of {', '.join(VOICES)}")
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and 1 <= fps <= 240):
        raise ValueError(f"fps: expected 1..240, got {fps!r}")
    map_shape = _check_shape("map_shape", map_shape, 8, 8192)
    size = _check_shape("size", size, 32, 8192)
    if frames is not None and (isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1):
        raise ValueError(f"frames: expected a positive integer, got {frames!r}")
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers: expected a positive integer, got {workers!r}")
    out = Path(out)
    _check_out(out, overwrite)

    from .motion import performance
    from .person import cached_person

    person = cached_person(seed)
    voice = voice or default_voice(seed, person.sex)
    count = workers or min(os.cpu_count() or 1, 4)
    rig = Rig.random(seed, fps=float(fps), size=size)
    # The speech, the skin texture and the cameras' tables do not depend on each other:
    # with workers to spare they are made at once, and before the capture workers fork.
    with _Beside(count > 1, speak, text, voice=voice) as speech:
        with _Beside(count > 1, warm_caches, rig, thread=True):
            person.texture
        utterance = speech.result()
    perf = performance(utterance.phones, utterance.duration, fps=float(fps), seed=seed)
    n = len(perf) if frames is None else min(int(frames), len(perf))
    placement = _placement(seed)
    ellipsoid = reference_ellipsoid(person)

    staging = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".partial"))
    try:
        rig.save(staging / "rig.json")
        utterance.write_wav(staging / "audio.wav")
        (staging / "transcript.txt").write_text(text.strip() + "\n")
        (staging / "frames").mkdir()
        from ..video import Video3D

        truth_dir = staging / "truth"
        video = Video3D.create(truth_dir, ellipsoid=ellipsoid, shape=map_shape, fps=float(fps), transcript=text)
        utterance.write_phones(truth_dir / "phones.json")
        head_to_rig = np.stack([placement @ perf.head_pose[i] for i in range(n)])
        rig_to_reference = np.linalg.inv(head_to_rig)
        states = np.concatenate([perf.mouth[:n], perf.blink[:n, None], perf.gaze[:n]], axis=1)
        np.save(truth_dir / "poses.npy", rig_to_reference)
        np.save(truth_dir / "states.npy", states)
        write_json_atomic(
            truth_dir / "person.json",
            {
                "person": person.to_dict(),
                "seed": seed,
                "voice": voice,
                "text": text,
                "placement": placement.tolist(),
                "performance": perf.to_dict(),
                "mesh_resolution": mesh_resolution,
            },
        )
        write_json_atomic(truth_dir / "rig_faults.json", rig.faults_json())

        job = FrameJob(
            person=person,
            perf=perf,
            rig=rig,
            head_to_rig=head_to_rig,
            ellipsoid=ellipsoid,
            map_shape=map_shape,
            mesh_resolution=mesh_resolution,
            seed=seed,
            frames_dir=staging / "frames",
        )
        with video.frame_writer(workers=1, compression="rle") as writer:
            _run_frames(job, n, count, progress, out.name, lambda i, truth: writer.write(
                i, truth.displacement, truth.confidence, truth.texture, time=float(perf.times[i]), pose=rig_to_reference[i]))
        _atomic.replace_folder(staging, out, replace=out.exists())
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return CaptureSummary(
        path=out,
        frames=n,
        units=len(rig.units),
        duration=utterance.duration,
        voice=voice,
        seconds=time.perf_counter() - started,
    )


class _Beside:
    """``with _Beside(on, f, *args) as job:`` runs ``f(*args)`` in a forked process (or a
    thread if ``thread``) while the block runs; ``job.result()`` is its value. Off (or no
    ``fork``), ``f`` runs at once, here. A thread is joined when the block ends."""

    def __init__(self, on: bool, f: Any, *args: Any, thread: bool = False, **kwargs: Any) -> None:
        import multiprocessing

        self.call = (f, args, kwargs)
        self.thread = thread
        self.on = on and (thread or "fork" in multiprocessing.get_all_start_methods())
        self.future: Any = None
        self.pool: Any = None

    def __enter__(self) -> _Beside:
        f, args, kwargs = self.call
        if not self.on:
            self.value = f(*args, **kwargs)
            return self
        if self.thread:
            from concurrent.futures import ThreadPoolExecutor

            self.pool = ThreadPoolExecutor(max_workers=1)
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self.pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("fork"))
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r".*use of fork\(\) may lead to deadlocks", category=DeprecationWarning)
            self.future = self.pool.submit(f, *args, **kwargs)
        return self

    def result(self) -> Any:
        return self.value if self.future is None else self.future.result()

    def __exit__(self, kind: Any, *_: Any) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=kind is not None)
            if kind is None:
                self.future.result()  # a thread's error


#: Scale of the coarse mesh the occlusion passes (right IR camera, projector) render.
OCCLUDER_RESOLUTION = 0.3


@dataclass
class FrameJob:
    """Captures one frame: the posed mesh, every unit's scan and image (written to
    ``frames_dir``), and the truth maps (returned). Each frame's noise is seeded by
    (seed, frame, unit), so frames can be made in any order, by any number of threads."""

    person: Any
    perf: Any
    rig: Rig
    head_to_rig: F64
    ellipsoid: Any
    map_shape: tuple[int, int]
    mesh_resolution: float
    seed: int
    frames_dir: Path

    def __call__(self, i: int, times: dict[str, list[float]] | None = None) -> Any:
        """Frame ``i``: :meth:`capture` then :meth:`truth` (returned); ``times`` (stage ->
        [cpu s, wall s]) accumulates the stages' cost."""
        self.capture(i, times)
        return self.truth(i, times)

    def capture(self, i: int, times: dict[str, list[float]] | None = None) -> None:
        """Writes frame ``i``'s scans and images (frames/NNNNNN/unitK.{ply,png})."""
        clock = _Clock(times)
        state = self.perf.state(i)
        m = self.head_to_rig[i]
        with clock("mesh"):
            mesh = self.person.mesh(state, resolution=self.mesh_resolution)
            coarse = self.person.mesh(state, resolution=self.mesh_resolution * OCCLUDER_RESOLUTION)
            scene = SceneMesh(
                vertices=affine(mesh.vertices, m[:3, :3], m[:3, 3]),
                faces=mesh.faces,
                uv=mesh.uv,
                texture=self.person.texture,
                layer=mesh.layer,
                occluder=(affine(coarse.vertices, m[:3, :3], m[:3, 3]), coarse.faces),
            )
            scene.face_normals()
        folder = self.frames_dir / f"{i:06d}"
        folder.mkdir(exist_ok=True)
        for k, unit in enumerate(self.rig.units):
            noise = (self.seed, i, k, 0xCA9)
            with clock("stereo"):
                scan = measure_unit(unit, scene, noise)
            with clock("ply"):
                write_ply(folder / f"unit{k}.ply", scan.vertices, scan.faces, scan.confidence)
            with clock("colour"):
                image = colour_image(unit, scene, noise)
            with clock("png"):
                _write_png(folder / f"unit{k}.png", image)

    def truth(self, i: int, times: dict[str, list[float]] | None = None) -> Any:
        """Frame ``i``'s true maps (a :class:`facesynth.rig.TruthMaps`)."""
        with _Clock(times)("truth"):
            return self.person.truth(self.perf.state(i), self.ellipsoid, self.map_shape)


def _run_frames(job: FrameJob, n: int, workers: int, progress: bool, name: str, emit: Any) -> None:
    """Makes frames 0..n-1 of ``job``: the captures in ``workers`` forked processes (each
    frame's files depend on (seed, frame, unit) only, so any split gives the same bytes)
    while this process makes the truth and hands frame i's to ``emit(i, truth)`` in order.

    Processes rather than threads: the frame job runs a good deal of numpy and Python
    between its kernels, and threads sharing the GIL used about a fifth more CPU per frame.
    The truth stays here because its per-person tables (the neutral hits, a few seconds to
    make) are then made once, while the workers already capture. One worker, one frame, or
    no ``fork`` (the person would have to be pickled): everything on this thread.
    """
    import multiprocessing

    if workers <= 1 or n <= 1 or "fork" not in multiprocessing.get_all_start_methods():
        bar = _Bar(n, progress, name)
        try:
            for i in range(n):
                job.capture(i)
                emit(i, job.truth(i))
                bar.update(i + 1)
        finally:
            bar.close()
        return

    from concurrent.futures import ProcessPoolExecutor, wait

    global _WORKER_JOB
    threads = max(1, (os.cpu_count() or 1) // workers)
    bar = _Bar(0, False, name)
    _WORKER_JOB = job
    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("fork"),
        initializer=_worker_init,
        initargs=(threads,),
    )
    try:
        with warnings.catch_warnings():
            # Python >= 3.12 warns about forking a process with threads (tqdm's monitor,
            # a finished executor's); the children only run the frame job.
            warnings.filterwarnings("ignore", message=r".*use of fork\(\) may lead to deadlocks", category=DeprecationWarning)
            captures = [pool.submit(_capture_in_worker, i) for i in range(n)]
        _WORKER_JOB = None
        bar = _Bar(n, progress, name)  # after the fork: tqdm starts a monitor thread
        for i in range(n):
            emit(i, job.truth(i))
            bar.update(min(i + 1, sum(f.done() for f in captures)))
            failed = next((f for f in captures if f.done() and f.exception() is not None), None)
            if failed is not None:
                failed.result()
        for k, f in enumerate(captures):
            f.result()
            bar.update(min(n, max(k + 1, sum(g.done() for g in captures))))
        wait(captures)
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        _WORKER_JOB = None
        bar.close()
    pool.shutdown(wait=True)


#: The frame job the forked capture workers inherit (set only while their pool starts).
_WORKER_JOB: FrameJob | None = None
_INHERITED: FrameJob | None = None


def _worker_init(threads: int) -> None:
    global _INHERITED
    from .. import set_num_threads

    _INHERITED = _WORKER_JOB
    set_num_threads(threads)


def _capture_in_worker(i: int) -> None:
    if _INHERITED is None:
        raise RuntimeError("simulate: a capture worker started without its frame job")
    _INHERITED.capture(i)


class _Bar:
    """A tqdm bar over frames, or nothing."""

    def __init__(self, total: int, show: bool, name: str) -> None:
        self.bar = None
        if show:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, desc=f"simulate {name}", unit="frame")

    def update(self, done: int) -> None:
        if self.bar is not None and done > self.bar.n:
            self.bar.update(done - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class _Clock:
    """``with clock(name):`` adds the block's CPU (whole process) and wall time to ``times``."""

    def __init__(self, times: dict[str, list[float]] | None) -> None:
        self.times = times

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        if self.times is None:
            yield
            return
        cpu, wall = time.process_time(), time.perf_counter()
        try:
            yield
        finally:
            entry = self.times.setdefault(name, [0.0, 0.0])
            entry[0] += time.process_time() - cpu
            entry[1] += time.perf_counter() - wall


def _write_png(path: Path, rgb: NDArray[np.uint8]) -> None:
    from .. import _core

    _core.write_png(path, np.ascontiguousarray(rgb))


# ---------------------------------------------------------------------------- the truth


class CaptureTruth:
    """The truth of a simulated capture: the person model and its per-frame states.

    Parameters
    ----------
    capture : str or path
        A folder written by :func:`simulate`.
    """

    def __init__(self, capture: str | os.PathLike[str]) -> None:
        from ..video import Video3D
        from .person import Person

        root = Path(capture)
        truth = root / "truth"
        if not (truth / "person.json").is_file():
            raise ValueError(f"{root}: not a simulated capture (no truth/person.json)")
        info = json.loads((truth / "person.json").read_text())
        self.path = root
        from .person import cached_person

        # The cached person of that seed (its texture and tables are made already) if it is
        # the one recorded, else the recorded one rebuilt.
        person = cached_person(int(info["seed"]))
        self.person = person if person.to_dict() == info["person"] else Person.from_dict(info["person"])
        self.video = Video3D.load(truth)
        self.poses: F64 = np.load(truth / "poses.npy")
        self.states = [_state_of(row) for row in np.load(truth / "states.npy")]
        self.info = info

    def __len__(self) -> int:
        return len(self.states)

    def mesh(self, i: int, *, resolution: float | None = None) -> Any:
        """The true surface of frame ``i`` in the rig frame: a RigMesh moved by the pose."""
        m = self.person.mesh(self.states[i], resolution=resolution or self.info.get("mesh_resolution", 1.0))
        to_rig = np.linalg.inv(self.poses[i])
        m.vertices = affine(m.vertices, to_rig[:3, :3], to_rig[:3, 3])
        return m

    def flow(self, p: int, q: int) -> NDArray[np.float32]:
        """True flow between truth frames ``p`` and ``q``, (H, W, 2) float32."""
        from .truth import true_flow as model_flow

        n = len(self.states)
        for name, i in (("p", p), ("q", q)):
            if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < n:
                raise IndexError(f"{name}: expected a frame index in 0..{n - 1}, got {i!r}")
        return model_flow(self.person, self.states[p], self.states[q], self.video.ellipsoid, self.video.shape)


def _state_of(row: F64) -> Any:
    """A FrameState from a row of states.npy: 9 mouth parameters, blink, gaze yaw, gaze
    pitch (captures made before the gaze was recorded have 10 columns and a fixed gaze)."""
    from .articulation import MouthState
    from .person import FrameState

    gaze = (float(row[10]), float(row[11])) if len(row) >= 12 else (0.0, 0.0)
    return FrameState(MouthState.from_array(row[:9]), float(row[9]), gaze)


def true_flow(capture: str | os.PathLike[str] | CaptureTruth, p: int, q: int) -> NDArray[np.float32]:
    """The exact flow between truth frames ``p`` and ``q`` of a simulated capture.

    Pixel ``(x, y)`` of truth frame p goes to ``(x, y) + F[y, x]`` in frame q (OpenCV's
    convention), computed from the person model's material points, never from the maps.

    Parameters
    ----------
    capture : str, path or CaptureTruth
        A folder written by :func:`simulate` (or its loaded truth, to reuse it).
    p, q : int
        Frame indices.

    Returns
    -------
    ndarray, float32, shape (H, W, 2)
        NaN where p sees nothing that q shows.

    Raises
    ------
    ValueError
        If ``capture`` is not a simulated capture.
    IndexError
        If a frame index is out of range.
    """
    truth = capture if isinstance(capture, CaptureTruth) else CaptureTruth(capture)
    return truth.flow(p, q)
