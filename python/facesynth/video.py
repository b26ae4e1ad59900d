"""The on-disk 3D video: a folder every pipeline stage reads and writes (DESIGN.md).

Layout::

    VIDEO/
      meta.json          schema "facesynth.video3d", version 1 (see below)
      frames/000000.exr  one multi-channel float32 OpenEXR per frame: D, W, R, G, B
      audio.wav          optional
      segments.json      optional (phones and visemes with times; the segment stage)
      library/           optional (visemes with their flows; the library stage)
      log.jsonl          the run log (see below; may be missing)

``meta.json`` holds ``resolution`` [H, W], ``fps``, ``units`` ("mm"), the ``ellipsoid``
(:meth:`facesynth.Ellipsoid.to_dict`), ``frames`` (a list of ``{"index", "file", "time",
"pose"}``; ``pose`` a 4x4 nested list), ``audio`` (file name or null), ``transcript``
(text or null) and ``provenance`` (one entry per stage run: ``{"stage",
"facesynth_version", "settings", "inputs", ...}``).

Reproducibility: the same inputs and settings give byte-identical files, whatever the thread
or worker count, the working directory and the time. So the provenance holds only what
determines the output: the stage, the facesynth version, the settings that change the
result, the inputs named relative to the video or by content hash (``"sha256:<hex>"``), and
results such as an RMS. The facts of a run (when, on which host, with how many threads and
workers, in how many seconds, from which absolute paths) go to ``log.jsonl`` instead, the
run log: one JSON object a line, oldest first, appended (the file is rewritten atomically
with the new line, in the same commit as meta.json) and never read by any stage. Each line
is ``{"stage", "time" (ISO 8601, UTC), "host", "threads" (facesynth's thread count),
"facesynth_version", "provenance" (the index of the provenance entry it belongs to, or
null), ...}`` plus the stage's own facts (``seconds``, ``workers``, ``capture``...). Read it
with :attr:`Video3D.run_log`. A video made again by ``create(..., overwrite=True)`` starts a
new log.

Frame channels: ``D`` the displacement in mm along each pixel's ray (NaN: no data), ``W``
the confidence in [0, 1], ``R``, ``G``, ``B`` the texture, linear RGB, nominally in [0, 1].
By convention D is NaN exactly where W == 0; this is documented, not enforced (a filled
hole may have data with zero confidence).

Poses: ``pose(i)`` is the rigid 4x4 (float64) that maps the frame's capture (rig)
coordinates to the reference pose, x_ref = P x_rig, as the register stage finds it and as
the rig's ``truth/poses.npy`` stores it; identity until registered. The maps are stored in
the reference pose, so ``mesh(i, posed=True)`` applies the inverse, P^-1, to move the mesh
back to where the head was in the capture.

Every write is atomic: files are written to hidden temporary names in their folder and
renamed into place only when complete; ``meta.json`` is replaced last. An exception leaves
the previous state. Inside ``with video.batch():`` all writes are held back and committed
together when the block ends without an exception (and discarded if it raises).
"""

from __future__ import annotations

import contextlib
import copy
import datetime as _dt
import json
import math
import os
import shutil
import socket
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _atomic, _core
from ._core import FormatError
from .ellipsoid import Ellipsoid, _shape

SCHEMA = "facesynth.video3d"
#: The meta.json schema version this facesynth writes and the newest it reads.
VERSION = 1
FRAME_CHANNELS = ("D", "W", "R", "G", "B")
#: The channels stored as float16 when a frame is written with ``half=True``.
HALF_CHANNELS = ("W", "R", "G", "B")


class Frame(NamedTuple):
    """One frame's maps, as :meth:`Video3D.frame` returns them."""

    displacement: NDArray[np.float32]
    """(H, W) mm along each ray, NaN where there is no data."""
    confidence: NDArray[np.float32]
    """(H, W) in [0, 1]."""
    texture: NDArray[np.float32]
    """(H, W, 3) linear RGB."""


def _frame_file(index: int) -> str:
    return f"frames/{index:06d}.exr"


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


#: The run log's file name inside a 3D video folder (see the module notes).
LOG_NAME = "log.jsonl"


def _float_array(name: str, value: Any, shape: tuple[int, ...], text: str) -> NDArray[np.floating[Any]]:
    """``value`` checked, as float32; float16 as it is (written without a float32 copy)."""
    if not isinstance(value, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array of shape {text}, got {type(value).__name__}")
    if value.dtype.kind != "f":
        raise ValueError(f"{name}: expected a float32 (or float64, float16) array, got {value.dtype}")
    if value.shape != shape:
        raise ValueError(f"{name}: expected shape {text} = {shape}, got {value.shape}")
    if value.dtype == np.float16:
        return value
    return np.asarray(value, dtype=np.float32)


def _pose(name: str, value: ArrayLike) -> NDArray[np.float64]:
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: must be finite")
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise ValueError(f"{name}: expected a rigid transform (rotation, translation, last row 0 0 0 1)")
    return T


def _json_ready(name: str, value: Any) -> Any:
    try:
        return json.loads(_atomic.to_json(value, indent=None))
    except ValueError as err:
        raise ValueError(f"{name}: {err}") from None


class Video3D:
    """A 3D video folder: per-frame displacement, confidence and texture maps with poses.

    Open one with :meth:`load` or make one with :meth:`create`; the constructor is not
    meant to be called directly.

    Examples
    --------
    >>> import numpy as np, tempfile
    >>> import facesynth
    >>> e = facesynth.Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95])
    >>> folder = tempfile.mkdtemp() + "/clip"
    >>> video = facesynth.Video3D.create(folder, ellipsoid=e, shape=(4, 6), fps=25.0)
    >>> D = np.full((4, 6), 90.0, np.float32); W = np.ones((4, 6), np.float32)
    >>> T = np.full((4, 6, 3), 0.5, np.float32)
    >>> video.write_frame(0, D, W, T)
    >>> video = facesynth.Video3D.load(folder)
    >>> len(video), video.shape, video.fps, float(video.displacement(0)[0, 0])
    (1, (4, 6), 25.0, 90.0)
    """

    def __init__(self, path: Path, meta: dict[str, Any]) -> None:
        self._path = path
        self._meta = meta
        self._ellipsoid = Ellipsoid.from_dict(meta["ellipsoid"])
        self._staged: _atomic.Staged | None = None
        self._cache: tuple[int, Frame] | None = None

    # ---------------------------------------------------------------------------------
    # Opening and creating

    @classmethod
    def create(
        cls,
        path: str | os.PathLike[str],
        *,
        ellipsoid: Ellipsoid,
        shape: tuple[int, int],
        fps: float = 25.0,
        transcript: str | None = None,
        overwrite: bool = False,
    ) -> Video3D:
        """Makes a new, empty 3D video folder.

        Parameters
        ----------
        path : str or os.PathLike
            The folder. Its parent must exist. An existing empty folder is used.
        ellipsoid : Ellipsoid
            The ellipsoid of every map.
        shape : tuple of 2 ints
            (H, W) of every map.
        fps : float, optional
            Frame rate; frame i's default time is i / fps.
        transcript : str, optional
            What is said, if known.
        overwrite : bool, optional
            Replace an existing 3D video folder at ``path`` (only a folder with a facesynth
            meta.json, or an empty one, is ever replaced).

        Returns
        -------
        Video3D

        Raises
        ------
        FileExistsError
            If ``path`` exists (and is not an empty folder) and ``overwrite`` is false.
        ValueError
            If an argument is invalid, or ``overwrite`` would delete a folder that is not a
            3D video.

        Examples
        --------
        >>> import numpy as np, tempfile
        >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95])
        >>> v = Video3D.create(tempfile.mkdtemp() + "/v", ellipsoid=e, shape=(8, 8), fps=30)
        >>> len(v), v.fps
        (0, 30.0)
        """
        if not isinstance(ellipsoid, Ellipsoid):
            raise ValueError(f"ellipsoid: expected a facesynth.Ellipsoid, got {type(ellipsoid).__name__}")
        h, w = _shape(shape)
        fps = float(fps)
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps: expected a positive number, got {fps}")
        if transcript is not None and not isinstance(transcript, str):
            raise ValueError(f"transcript: expected str or None, got {type(transcript).__name__}")
        target = Path(path)
        meta: dict[str, Any] = {
            "schema": SCHEMA,
            "version": VERSION,
            "resolution": [h, w],
            "fps": fps,
            "units": "mm",
            "ellipsoid": ellipsoid.to_dict(),
            "frames": [],
            "audio": None,
            "transcript": transcript,
            "provenance": [],
        }
        existing = target.exists() or target.is_symlink()
        if existing:
            if target.is_dir() and not any(target.iterdir()):
                target.rmdir()
                existing = False
            elif not overwrite:
                raise FileExistsError(f"{target}: already exists (pass overwrite=True to replace a 3D video)")
            elif not cls._is_video_folder(target):
                raise ValueError(f"{target}: is not a 3D video folder (no facesynth meta.json); refusing to delete it")
        # Build the new folder beside the target, then swap it in.
        staging = _atomic.temp_path_for(target)
        staging.mkdir()
        try:
            (staging / "frames").mkdir()
            _atomic.write_json(staging / "meta.json", meta)
            _atomic.replace_folder(staging, target, replace=existing)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        return cls(target, meta)

    @staticmethod
    def _is_video_folder(path: Path) -> bool:
        try:
            with open(path / "meta.json", encoding="utf-8") as f:
                return bool(json.load(f).get("schema") == SCHEMA)
        except (OSError, ValueError, AttributeError):
            return False

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Video3D:
        """Opens an existing 3D video folder.

        Only ``meta.json`` is read and checked here; frame files are read when accessed
        (use :meth:`verify` to check them all now).

        Parameters
        ----------
        path : str or os.PathLike
            The folder.

        Returns
        -------
        Video3D

        Raises
        ------
        FileNotFoundError
            If the folder does not exist.
        FormatError
            If meta.json is missing, not JSON, of another schema, of a newer schema
            version than this facesynth reads, or inconsistent; the message names the file.

        Examples
        --------
        >>> import numpy as np, tempfile
        >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95])
        >>> folder = tempfile.mkdtemp() + "/v"
        >>> _ = Video3D.create(folder, ellipsoid=e, shape=(8, 8))
        >>> Video3D.load(folder).shape
        (8, 8)
        """
        folder = Path(path)
        if not folder.is_dir():
            if folder.exists():
                raise NotADirectoryError(f"{folder}: a 3D video is a folder, this is a file")
            raise FileNotFoundError(f"{folder}: no such 3D video folder")
        meta_path = folder / "meta.json"
        try:
            text = meta_path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise FormatError(f"{meta_path}: missing; {folder} is not a 3D video folder") from None
        except UnicodeDecodeError as err:
            raise FormatError(f"{meta_path}: not UTF-8 text ({err})") from None
        try:
            meta = json.loads(text)
        except json.JSONDecodeError as err:
            raise FormatError(f"{meta_path}: not valid JSON ({err})") from None
        cls._check_meta(meta_path, meta)
        return cls(folder, meta)

    @staticmethod
    def _check_meta(meta_path: Path, meta: Any) -> None:
        def bad(message: str) -> FormatError:
            return FormatError(f"{meta_path}: {message}")

        if not isinstance(meta, dict):
            raise bad(f"expected a JSON object, got {type(meta).__name__}")
        if meta.get("schema") != SCHEMA:
            raise bad(f"schema is {meta.get('schema')!r}, expected {SCHEMA!r}")
        version = meta.get("version")
        if not isinstance(version, int) or isinstance(version, bool) or version < 1:
            raise bad(f"version must be a positive integer, got {version!r}")
        if version > VERSION:
            raise bad(
                f"schema version {version} is newer than this facesynth reads (version {VERSION}); "
                "upgrade facesynth to open it"
            )
        for key in ("resolution", "fps", "ellipsoid", "frames"):
            if key not in meta:
                raise bad(f"missing key {key!r}")
        res = meta["resolution"]
        if (
            not isinstance(res, list)
            or len(res) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in res)
        ):
            raise bad(f"resolution must be [H, W] positive integers, got {res!r}")
        fps = meta["fps"]
        if not isinstance(fps, (int, float)) or isinstance(fps, bool) or not (math.isfinite(fps) and fps > 0):
            raise bad(f"fps must be a positive number, got {fps!r}")
        if meta.get("units", "mm") != "mm":
            raise bad(f"units must be 'mm', got {meta.get('units')!r}")
        try:
            Ellipsoid.from_dict(meta["ellipsoid"])
        except (ValueError, TypeError) as err:
            raise bad(f"ellipsoid is invalid ({err})") from None
        frames = meta["frames"]
        if not isinstance(frames, list):
            raise bad("frames must be a list")
        for position, entry in enumerate(frames):
            where = f"frames[{position}]"
            if not isinstance(entry, dict):
                raise bad(f"{where} must be an object")
            if entry.get("index") != position:
                raise bad(f"{where} has index {entry.get('index')!r}, expected {position}")
            file = entry.get("file")
            if not isinstance(file, str) or os.path.isabs(file) or ".." in Path(file).parts:
                raise bad(f"{where}.file must be a relative path inside the folder, got {file!r}")
            t = entry.get("time")
            if not isinstance(t, (int, float)) or isinstance(t, bool) or not math.isfinite(t):
                raise bad(f"{where}.time must be a finite number, got {t!r}")
            try:
                _pose("pose", entry["pose"])
            except (KeyError, ValueError, TypeError) as err:
                raise bad(f"{where}.pose is invalid ({err})") from None
        for key in ("audio", "transcript"):
            if meta.get(key) is not None and not isinstance(meta[key], str):
                raise bad(f"{key} must be a string or null, got {meta[key]!r}")
        audio = meta.get("audio")
        if audio is not None and (os.path.isabs(audio) or ".." in Path(audio).parts):
            raise bad(f"audio must be a file name inside the folder, got {audio!r}")
        if not isinstance(meta.get("provenance", []), list):
            raise bad("provenance must be a list")

    # ---------------------------------------------------------------------------------
    # Properties

    @property
    def path(self) -> Path:
        """The folder."""
        return self._path

    @property
    def fps(self) -> float:
        """Frame rate in Hz."""
        return float(self._meta["fps"])

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of every map."""
        h, w = self._meta["resolution"]
        return (int(h), int(w))

    @property
    def ellipsoid(self) -> Ellipsoid:
        """The ellipsoid of the maps (in the reference pose)."""
        return self._ellipsoid

    @property
    def transcript(self) -> str | None:
        """What is said, if known."""
        value = self._meta.get("transcript")
        return None if value is None else str(value)

    @property
    def times(self) -> NDArray[np.float64]:
        """(T,) time of each frame in seconds."""
        return np.array([f["time"] for f in self._meta["frames"]], dtype=np.float64)

    @property
    def poses(self) -> NDArray[np.float64]:
        """(T, 4, 4) pose of each frame (rig to reference; identity until registered)."""
        return np.array([f["pose"] for f in self._meta["frames"]], dtype=np.float64).reshape(-1, 4, 4)

    @property
    def provenance(self) -> list[dict[str, Any]]:
        """A copy of the provenance entries, oldest first."""
        return copy.deepcopy(list(self._meta.get("provenance", [])))

    @property
    def run_log(self) -> list[dict[str, Any]]:
        """The run log (``log.jsonl``): one dict per stage run, oldest first.

        Run facts only (time, host, threads, workers, seconds, absolute paths); see the
        module notes. Empty if there is no log; a line that is not a JSON object is skipped.

        Examples
        --------
        >>> import numpy as np, tempfile
        >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95])
        >>> v = Video3D.create(tempfile.mkdtemp() + "/v", ellipsoid=e, shape=(2, 3))
        >>> v.add_provenance("register", {"iterations": 30}, run={"seconds": 1.5})
        >>> line = v.run_log[-1]
        >>> line["stage"], line["provenance"], line["seconds"], "time" in v.provenance[-1]
        ('register', 0, 1.5, False)
        """
        return _read_log(self._log_path())

    @property
    def meta(self) -> dict[str, Any]:
        """A copy of the parsed meta.json."""
        return copy.deepcopy(self._meta)

    @property
    def library_path(self) -> Path:
        """``library/`` inside the folder (the library stage's output; may not exist)."""
        return self._path / "library"

    @property
    def segments_path(self) -> Path:
        """``segments.json`` inside the folder (may not exist)."""
        return self._path / "segments.json"

    def __len__(self) -> int:
        return len(self._meta["frames"])

    def __repr__(self) -> str:
        h, w = self.shape
        audio = "audio" if self._meta.get("audio") else "no audio"
        return f"Video3D({str(self._path)!r}, {len(self)} frames, {h}x{w}, {self.fps:g} fps, {audio})"

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)

    # ---------------------------------------------------------------------------------
    # Reading frames

    def _index(self, i: int) -> int:
        n = len(self)
        if not isinstance(i, (int, np.integer)) or isinstance(i, bool):
            raise TypeError(f"frame index must be an integer, got {type(i).__name__}")
        j = int(i) + n if i < 0 else int(i)
        if not 0 <= j < n:
            raise IndexError(f"frame {i} out of range: the video has {n} frames")
        return j

    def frame_path(self, i: int) -> Path:
        """The EXR file of frame ``i``."""
        return self._path / self._meta["frames"][self._index(i)]["file"]

    def _readable_path(self, j: int) -> Path:
        path = self._path / self._meta["frames"][j]["file"]
        if self._staged is not None:
            staged = self._staged.staged(path)
            if staged is not None:
                return staged
        return path

    def frame(self, i: int) -> Frame:
        """Frame ``i``'s displacement, confidence and texture, from one read of its EXR.

        Parameters
        ----------
        i : int
            Frame index (negative counts from the end).

        Returns
        -------
        Frame
            ``(displacement (H, W), confidence (H, W), texture (H, W, 3))``, float32.

        Raises
        ------
        IndexError
            If there is no frame ``i``.
        FormatError
            If the frame file is missing, damaged, lacks a channel or has the wrong size.

        Examples
        --------
        >>> import numpy as np, tempfile
        >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95])
        >>> v = Video3D.create(tempfile.mkdtemp() + "/v", ellipsoid=e, shape=(2, 3))
        >>> v.write_frame(0, np.ones((2, 3)), np.ones((2, 3)), np.zeros((2, 3, 3)))
        >>> D, W, T = v.frame(0)
        >>> D.dtype, T.shape
        (dtype('float32'), (2, 3, 3))
        """
        j = self._index(i)
        if self._cache is None or self._cache[0] != j:
            self._cache = (j, self._read_frame(j))
        d, w, t = self._cache[1]
        return Frame(d.copy(), w.copy(), t.copy())

    def _read_frame(self, j: int) -> Frame:
        path = self._readable_path(j)
        shown = self._path / self._meta["frames"][j]["file"]
        try:
            planes = _core.read_exr(path)
        except FileNotFoundError:
            raise FormatError(f"{shown}: frame {j} is listed in meta.json but its file is missing") from None
        missing = [c for c in FRAME_CHANNELS if c not in planes]
        if missing:
            raise FormatError(f"{shown}: frame {j} lacks channel(s) {', '.join(missing)} (has {', '.join(planes)})")
        got = planes["D"].shape
        if got != self.shape:
            raise FormatError(f"{shown}: frame {j} is {got[0]}x{got[1]}, meta.json says {self.shape[0]}x{self.shape[1]}")
        texture = np.stack([planes["R"], planes["G"], planes["B"]], axis=-1)
        return Frame(planes["D"], planes["W"], texture)

    def displacement(self, i: int) -> NDArray[np.float32]:
        """(H, W) float32 displacement of frame ``i`` in mm, NaN where there is no data."""
        return self.frame(i).displacement

    def confidence(self, i: int) -> NDArray[np.float32]:
        """(H, W) float32 confidence of frame ``i`` in [0, 1]."""
        return self.frame(i).confidence

    def texture(self, i: int) -> NDArray[np.float32]:
        """(H, W, 3) float32 linear RGB texture of frame ``i``."""
        return self.frame(i).texture

    def time(self, i: int) -> float:
        """Time of frame ``i`` in seconds."""
        return float(self._meta["frames"][self._index(i)]["time"])

    def pose(self, i: int) -> NDArray[np.float64]:
        """The 4x4 pose of frame ``i``: rig (capture) to reference; identity until registered.

        Examples
        --------
        >>> import numpy as np, tempfile
        >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95])
        >>> v = Video3D.create(tempfile.mkdtemp() + "/v", ellipsoid=e, shape=(2, 3))
        >>> v.write_frame(0, np.ones((2, 3)), np.ones((2, 3)), np.zeros((2, 3, 3)))
        >>> bool(np.array_equal(v.pose(0), np.eye(4)))
        True
        """
        return np.array(self._meta["frames"][self._index(i)]["pose"], dtype=np.float64)

    def mesh(self, i: int, *, posed: bool = False) -> Any:
        """The textured triangle mesh of frame ``i``'s map.

        Parameters
        ----------
        i : int
            Frame index.
        posed : bool, optional
            False (default): the mesh as stored, in the reference pose. True: moved by the
            inverse of ``pose(i)`` (which maps rig to reference) back to where the head was
            in the capture.

        Returns
        -------
        trimesh.Trimesh
            From :func:`facesynth.mesh.map_to_mesh` with the frame's texture and confidence.
        """
        from .mesh import map_to_mesh  # the representation module; imported when used

        d, w, t = self.frame(i)
        mesh = map_to_mesh(d, ellipsoid=self._ellipsoid, texture=t, confidence=w)
        if posed:
            mesh.apply_transform(np.linalg.inv(self.pose(i)))
        return mesh

    @property
    def audio(self) -> tuple[NDArray[np.float32], int] | None:
        """``(samples (N, C) float32, rate)`` of the audio, or None if there is none.

        Raises
        ------
        FormatError
            If meta.json names an audio file that is missing or not a WAV.
        """
        name = self._meta.get("audio")
        if not name:
            return None
        from .audio import read_wav  # the speech module; imported when used

        path = self._path / name
        if self._staged is not None and self._staged.staged(path) is not None:
            path = self._staged.staged(path)  # type: ignore[assignment]
        if not path.exists():
            raise FormatError(f"{self._path / name}: listed as the audio in meta.json but missing")
        samples, rate = read_wav(path)
        return samples, rate

    @property
    def segments(self) -> Any:
        """The parsed segments.json, or None if the segment stage has not run.

        Raises
        ------
        FormatError
            If segments.json is not valid JSON.
        """
        path = self.segments_path
        if self._staged is not None and self._staged.staged(path) is not None:
            path = self._staged.staged(path)  # type: ignore[assignment]
        if not path.exists():
            return None
        try:
            return json.loads(path.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as err:
            raise FormatError(f"{self.segments_path}: not valid JSON ({err})") from None

    def verify(self, *, pixels: bool = True) -> None:
        """Checks every frame file listed in meta.json: present, readable, right channels and size.

        Parameters
        ----------
        pixels : bool, optional
            Decode every frame (default), which finds truncated or corrupt pixel data; with
            False only the file headers are read, which is quick but finds only missing,
            foreign or mis-sized files.

        Raises
        ------
        FormatError
            Naming every frame file that is missing or wrong.

        Examples
        --------
        >>> import numpy as np, tempfile
        >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95])
        >>> v = Video3D.create(tempfile.mkdtemp() + "/v", ellipsoid=e, shape=(2, 3))
        >>> v.write_frame(0, np.ones((2, 3)), np.ones((2, 3)), np.zeros((2, 3, 3)))
        >>> v.verify()
        """
        problems = []
        for j, entry in enumerate(self._meta["frames"]):
            path = self._readable_path(j)
            shown = self._path / entry["file"]
            try:
                if pixels:
                    planes = _core.read_exr(path)
                    found = {name: tuple(p.shape) for name, p in planes.items()}
                    del planes
                    channels, shape = list(found), next(iter(found.values()))
                else:
                    info = _core.exr_info(path)
                    channels, shape = list(info["channels"]), tuple(info["shape"])
            except FileNotFoundError:
                problems.append(f"{shown}: missing")
                continue
            except (FormatError, OSError) as err:
                problems.append(str(err))
                continue
            missing = [c for c in FRAME_CHANNELS if c not in channels]
            if missing:
                problems.append(f"{shown}: lacks channel(s) {', '.join(missing)}")
            if shape != self.shape:
                problems.append(f"{shown}: is {shape[0]}x{shape[1]}, expected {self.shape[0]}x{self.shape[1]}")
        if problems:
            more = f" (and {len(problems) - 10} more)" if len(problems) > 10 else ""
            raise FormatError(f"{self._path}: {len(problems)} bad frame file(s): " + "; ".join(problems[:10]) + more)

    # ---------------------------------------------------------------------------------
    # Writing

    @contextlib.contextmanager
    def batch(self) -> Iterator[Video3D]:
        """Holds every write back until the block ends, then commits them all at once.

        Frame files are written to hidden temporary files meanwhile (and read back from
        there), and meta.json is written once at the end, which is much faster for many
        frames. If the block raises, nothing is committed: files and meta.json keep their
        previous state, and so does this object.

        Examples
        --------
        >>> import numpy as np, tempfile
        >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95])
        >>> v = Video3D.create(tempfile.mkdtemp() + "/v", ellipsoid=e, shape=(2, 3))
        >>> with v.batch():
        ...     for i in range(3):
        ...         v.write_frame(i, np.ones((2, 3)), np.ones((2, 3)), np.zeros((2, 3, 3)))
        >>> len(Video3D.load(v.path))
        3
        """
        if self._staged is not None:
            yield self  # nested: the outer batch commits
            return
        before = copy.deepcopy(self._meta)
        staged = _atomic.Staged()
        self._staged = staged
        try:
            yield self
            _atomic.to_json(self._meta)  # refuse before touching any file
            with open(staged.path_for(self._path / "meta.json"), "x", encoding="utf-8") as f:
                f.write(_atomic.to_json(self._meta))
            staged.commit()
        except BaseException:
            self._meta = before
            raise
        finally:
            staged.discard()
            self._staged = None
            self._cache = None

    @contextlib.contextmanager
    def _transaction(self) -> Iterator[_atomic.Staged]:
        """One change: staged files plus meta.json, committed together unless in a batch."""
        if self._staged is not None:
            before = copy.deepcopy(self._meta)
            try:
                yield self._staged
            except BaseException:
                self._meta = before
                raise
            return
        before = copy.deepcopy(self._meta)
        with _atomic.Staged() as staged:
            try:
                yield staged
                text = _atomic.to_json(self._meta)
                with open(staged.path_for(self._path / "meta.json"), "x", encoding="utf-8") as f:
                    f.write(text)
                staged.commit()
            except BaseException:
                self._meta = before
                raise
            finally:
                self._cache = None

    def save(self) -> None:
        """Writes meta.json now (atomically). Every method that changes the video already
        does so; this is for after editing outside them, and it is a no-op in a batch."""
        if self._staged is None:
            _atomic.write_json(self._path / "meta.json", self._meta)

    def write_frame(
        self,
        i: int,
        displacement: NDArray[np.floating[Any]],
        confidence: NDArray[np.floating[Any]],
        texture: NDArray[np.floating[Any]],
        *,
        time: float | None = None,
        pose: ArrayLike | None = None,
        half: bool = False,
        compression: str = "zip",
    ) -> None:
        """Writes frame ``i`` (a new frame at the end, or a replacement).

        Parameters
        ----------
        i : int
            ``len(self)`` to append, or an existing index to replace.
        displacement : ndarray, float32 or float64, shape (H, W)
            mm along each ray; NaN where there is no data (by convention where
            confidence is 0). inf is refused.
        confidence : ndarray, float32 or float64, shape (H, W)
            In [0, 1], finite.
        texture : ndarray, float32 or float64, shape (H, W, 3)
            Linear RGB, nominally in [0, 1]; NaN allowed (no colour), inf refused.
        time : float, optional
            Seconds; default ``i / fps`` for a new frame, the stored time for a replaced one.
        pose : array_like, shape (4, 4), optional
            Rigid rig-to-reference transform; default identity for a new frame, the stored
            pose for a replaced one.
        half : bool, optional
            Store the confidence and texture (W, R, G, B) as float16, rounded to nearest (at
            most 2.5e-4 off in [0, 1]), D stays float32; the file is about a quarter of the
            size and quicker to write, and reads back as float32 like any other. float16
            arrays are stored as they are (no float32 copy; float16 D is widened exactly).

        Raises
        ------
        ValueError
            If an array has the wrong dtype (not floating point) or shape, or bad values,
            naming the argument; or ``i`` would leave a gap.

        Notes
        -----
        Float64 input is converted to float32. The EXR is written to a temporary file and
        renamed into place together with the updated meta.json: after an exception the
        folder and this object are as before.
        """
        entry, channels = self._frame_entry(i, displacement, confidence, texture, time, pose)
        with self._transaction() as staged:
            target = self._path / entry["file"]
            target.parent.mkdir(parents=True, exist_ok=True)
            _core.write_exr(staged.path_for(target), channels, compression=compression, half=HALF_CHANNELS if half else None)
            self._set_entry(entry)

    @contextlib.contextmanager
    def frame_writer(self, *, workers: int = 2, half: bool = False, compression: str = "zip") -> Iterator[FrameWriter]:
        """Writes many frames in parallel: encoding and disk writes run in ``workers``
        threads (without the GIL) while the caller goes on, e.g. making the next frames.

        The block is one :meth:`batch`: nothing is committed before it ends, and if it raises
        (or any frame's write fails) nothing is. Frames written through it can be read back
        once the block has ended.

        Parameters
        ----------
        workers : int, optional
            Frames written at the same time.
        half, compression : optional
            As :meth:`write_frame`.

        Yields
        ------
        FrameWriter
            ``write(i, displacement, confidence, texture, *, time=None, pose=None)`` checks
            the index, dtypes and shapes at once and the values (as :meth:`write_frame`) in
            the writer thread, and returns a ``concurrent.futures.Future``; the arrays must
            not change until it is done. A bad value fails the block: nothing is committed.

        Examples
        --------
        >>> import numpy as np, tempfile
        >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95])
        >>> v = Video3D.create(tempfile.mkdtemp() + "/v", ellipsoid=e, shape=(2, 3))
        >>> with v.frame_writer() as out:
        ...     for i in range(4):
        ...         _ = out.write(i, np.ones((2, 3)), np.ones((2, 3)), np.zeros((2, 3, 3)))
        >>> len(Video3D.load(v.path))
        4
        """
        from concurrent.futures import ThreadPoolExecutor

        if not (isinstance(workers, int) and workers > 0):
            raise ValueError(f"workers: expected a positive int, got {workers!r}")
        with self.batch(), ThreadPoolExecutor(max_workers=workers, thread_name_prefix="facesynth-exr") as pool:
            writer = FrameWriter(self, pool, half, compression)
            try:
                yield writer
            finally:
                errors = [f.exception() for f in writer._futures]
            failed = next((e for e in errors if e is not None), None)
            if failed is not None:
                raise failed

    def _frame_entry(self, i: int, displacement: Any, confidence: Any, texture: Any, time: float | None,
                     pose: ArrayLike | None, check: bool = True) -> tuple[dict[str, Any], list[tuple[str, NDArray[np.floating[Any]]]]]:  # fmt: skip
        """Checks a frame for :meth:`write_frame`: its meta.json entry and its channels (the
        values too unless ``check`` is False: then :func:`_check_values` is the caller's)."""
        n = len(self)
        if not isinstance(i, (int, np.integer)) or isinstance(i, bool) or not 0 <= int(i) <= n:
            raise ValueError(f"i: expected a frame index in 0..{n} (append at {n}), got {i!r}")
        i = int(i)
        h, w = self.shape
        d = _float_array("displacement", displacement, (h, w), "(H, W)")
        c = _float_array("confidence", confidence, (h, w), "(H, W)")
        t = _float_array("texture", texture, (h, w, 3), "(H, W, 3)")
        if check:
            _check_values(d, c, [t])
        old = self._meta["frames"][i] if i < n else None
        if time is None:
            when = float(old["time"]) if old else i / self.fps
        else:
            when = float(time)
            if not math.isfinite(when):
                raise ValueError(f"time: must be finite, got {time!r}")
        if pose is None:
            T = np.array(old["pose"], dtype=np.float64) if old else np.eye(4)
        else:
            T = _pose("pose", pose)
        entry = {"index": i, "file": old["file"] if old else _frame_file(i), "time": when, "pose": T.tolist()}
        channels = [("D", d), ("W", c), ("R", t[..., 0]), ("G", t[..., 1]), ("B", t[..., 2])]
        return entry, channels

    def _set_entry(self, entry: dict[str, Any]) -> None:
        i = int(entry["index"])
        if i < len(self._meta["frames"]):
            self._meta["frames"][i] = entry
        else:
            self._meta["frames"].append(entry)
        if self._cache is not None and self._cache[0] == i:
            self._cache = None

    def set_pose(self, i: int, pose: ArrayLike) -> None:
        """Sets frame ``i``'s 4x4 rig-to-reference pose (written to meta.json).

        Raises
        ------
        ValueError
            If ``pose`` is not a finite rigid 4x4 transform.
        """
        j = self._index(i)
        T = _pose("pose", pose)
        with self._transaction():
            self._meta["frames"][j]["pose"] = T.tolist()

    def set_poses(self, poses: ArrayLike) -> None:
        """Sets every frame's pose at once from a (T, 4, 4) array (one meta.json write).

        Raises
        ------
        ValueError
            If the count differs from ``len(self)`` or a pose is not rigid.
        """
        P = np.asarray(poses, dtype=np.float64)
        if P.shape != (len(self), 4, 4):
            raise ValueError(f"poses: expected shape ({len(self)}, 4, 4), got {P.shape}")
        checked = [_pose(f"poses[{k}]", P[k]).tolist() for k in range(len(self))]
        with self._transaction():
            for entry, T in zip(self._meta["frames"], checked):
                entry["pose"] = T

    def set_times(self, times: ArrayLike) -> None:
        """Sets every frame's time in seconds from a (T,) array.

        Raises
        ------
        ValueError
            If the count differs from ``len(self)`` or a time is not finite.
        """
        t = np.asarray(times, dtype=np.float64)
        if t.shape != (len(self),) or not np.all(np.isfinite(t)):
            raise ValueError(f"times: expected {len(self)} finite numbers, got shape {t.shape}")
        with self._transaction():
            for entry, value in zip(self._meta["frames"], t.tolist()):
                entry["time"] = value

    def set_transcript(self, transcript: str | None) -> None:
        """Sets (or clears, with None) the transcript."""
        if transcript is not None and not isinstance(transcript, str):
            raise ValueError(f"transcript: expected str or None, got {type(transcript).__name__}")
        with self._transaction():
            self._meta["transcript"] = transcript

    def set_audio(self, samples: ArrayLike, rate: int) -> None:
        """Stores audio as ``audio.wav`` (16-bit PCM) and lists it in meta.json.

        Parameters
        ----------
        samples : array_like, shape (N,) or (N, C)
            Float samples in [-1, 1] (or integer PCM), as :func:`facesynth.audio.write_wav`
            takes them.
        rate : int
            Sample rate in Hz.
        """
        from .audio import write_wav  # the speech module; imported when used

        with self._transaction() as staged:
            write_wav(staged.path_for(self._path / "audio.wav"), samples, rate)
            self._meta["audio"] = "audio.wav"

    def set_audio_file(self, path: str | os.PathLike[str]) -> None:
        """Copies an existing WAV file in as ``audio.wav`` and lists it in meta.json.

        Raises
        ------
        ValueError
            If the file is not a RIFF/WAVE file.
        OSError
            If it cannot be read.
        """
        source = Path(path)
        with open(source, "rb") as f:
            head = f.read(12)
        if len(head) < 12 or head[:4] not in (b"RIFF", b"RF64") or head[8:12] != b"WAVE":
            raise ValueError(f"path: {source} is not a WAV (RIFF/WAVE) file")
        with self._transaction() as staged:
            shutil.copyfile(source, staged.path_for(self._path / "audio.wav"))
            self._meta["audio"] = "audio.wav"

    def set_segments(self, segments: Any) -> None:
        """Writes ``segments.json`` (any JSON-ready object; NaN refused)."""
        text = _atomic.to_json(_json_ready("segments", segments))
        with self._transaction() as staged:
            staged.path_for(self.segments_path).write_text(text, encoding="utf-8")

    def add_provenance(
        self,
        stage: str,
        settings: Mapping[str, Any] | None = None,
        inputs: Sequence[str] | Mapping[str, Any] | None = None,
        *,
        run: Mapping[str, Any] | None = None,
        **extra: Any,
    ) -> None:
        """Records that a stage ran on this video, with what settings and inputs.

        The entry goes into meta.json's provenance, and a line of run facts into the run
        log (:attr:`run_log`), in one commit. Only what determines the output belongs in
        ``settings``, ``inputs`` and ``extra``; the facts of this run belong in ``run``.

        Parameters
        ----------
        stage : str
            E.g. "build", "register".
        settings : mapping, optional
            The stage's parameters that change its result (JSON-ready).
        inputs : sequence or mapping, optional
            What it read, named relative to the video or by content hash (not by an
            absolute path).
        run : mapping, optional, keyword-only
            Facts of this run for the run log (e.g. ``{"seconds": 2.5, "workers": 4}``);
            the time, host and thread count are added.
        **extra
            More JSON-ready fields of the result (e.g. ``rms_mm=0.48``).

        Raises
        ------
        ValueError
            If something is not JSON-ready.

        Examples
        --------
        >>> import numpy as np, tempfile
        >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95])
        >>> v = Video3D.create(tempfile.mkdtemp() + "/v", ellipsoid=e, shape=(2, 3))
        >>> v.add_provenance("register", {"iterations": 30}, inputs=["capture/"])
        >>> v.provenance[-1]["stage"], v.provenance[-1]["settings"]
        ('register', {'iterations': 30})
        """
        if not isinstance(stage, str) or not stage:
            raise ValueError(f"stage: expected a non-empty string, got {stage!r}")
        entry: dict[str, Any] = {
            "stage": stage,
            "facesynth_version": _core.__version__,
            "settings": _json_ready("settings", dict(settings or {})),
            "inputs": _json_ready("inputs", list(inputs) if isinstance(inputs, (list, tuple)) else inputs),
        }
        for key, value in extra.items():
            if key in entry:
                raise ValueError(f"{key}: is set by add_provenance itself")
            entry[key] = _json_ready(key, value)
        facts = _json_ready("run", dict(run or {}))
        with self._transaction() as staged:
            provenance = self._meta.setdefault("provenance", [])
            provenance.append(entry)
            self._append_log(staged, stage, facts, len(provenance) - 1)

    def log_run(self, stage: str, facts: Mapping[str, Any] | None = None) -> None:
        """Appends a line of run facts to the run log, with no provenance entry.

        For a stage whose provenance is kept elsewhere (the library stage's, in
        ``library/library.json``). The time, host and thread count are added.

        Parameters
        ----------
        stage : str
            E.g. "batch".
        facts : mapping, optional
            JSON-ready facts of the run (seconds, threads, absolute paths...).

        Raises
        ------
        ValueError
            If ``stage`` is empty or a fact is not JSON-ready.

        Examples
        --------
        >>> import numpy as np, tempfile
        >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95])
        >>> v = Video3D.create(tempfile.mkdtemp() + "/v", ellipsoid=e, shape=(2, 3))
        >>> v.log_run("library", {"seconds": 0.25})
        >>> v.run_log[-1]["seconds"], v.run_log[-1]["provenance"], v.provenance
        (0.25, None, [])
        """
        if not isinstance(stage, str) or not stage:
            raise ValueError(f"stage: expected a non-empty string, got {stage!r}")
        facts = _json_ready("facts", dict(facts or {}))
        with self._transaction() as staged:
            self._append_log(staged, stage, facts, None)

    def _log_path(self) -> Path:
        return self._path / LOG_NAME

    def _append_log(self, staged: _atomic.Staged, stage: str, facts: dict[str, Any], index: int | None) -> None:
        """Stages the run log with one more line (the old lines, or the lines staged so far)."""
        line: dict[str, Any] = {
            "stage": stage,
            "time": _now(),
            "host": socket.gethostname(),
            "threads": int(_core.get_num_threads()),
            "facesynth_version": _core.__version__,
            "provenance": index,
        }
        for key, value in facts.items():
            if key in line:
                raise ValueError(f"run: {key} is set by the run log itself")
            line[key] = value
        target = self._log_path()
        pending = staged.staged(target)
        source = pending if pending is not None and pending.exists() else target
        try:
            old = source.read_bytes()
        except FileNotFoundError:
            old = b""
        if old and not old.endswith(b"\n"):
            old += b"\n"  # a torn last line (an old crash) stays on a line of its own
        text = _atomic.to_json(line, indent=None).encode()
        temp = staged.path_for(target)
        temp.write_bytes(old + text)

    # ---------------------------------------------------------------------------------
    # Previews

    def preview(
        self, i: int, *, depth_range: tuple[float, float] | None = None
    ) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        """8-bit images of frame ``i``: the displacement as grey and the texture as sRGB.

        Parameters
        ----------
        i : int
            Frame index.
        depth_range : (float, float), optional
            Displacement in mm shown as darkest (1) and brightest (255) grey; default the
            frame's own valid min and max. No-data pixels are 0 (black).

        Returns
        -------
        depth : ndarray, uint8, shape (H, W)
        texture : ndarray, uint8, shape (H, W, 3)
            sRGB-encoded (IEC 61966-2-1), RGB order, NaN shown black.

        Examples
        --------
        >>> import numpy as np, tempfile
        >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95])
        >>> v = Video3D.create(tempfile.mkdtemp() + "/v", ellipsoid=e, shape=(2, 2))
        >>> D = np.array([[80, 90], [85, np.nan]]); T = np.full((2, 2, 3), 0.5)
        >>> v.write_frame(0, D, np.ones((2, 2)), T)
        >>> grey, rgb = v.preview(0)
        >>> grey.tolist(), rgb[0, 0].tolist()
        ([[1, 255], [128, 0]], [188, 188, 188])
        """
        d, _, t = self.frame(i)
        return _grey(d, depth_range), _srgb8(t)

    def write_previews(
        self,
        folder: str | os.PathLike[str],
        *,
        frames: Sequence[int] | None = None,
        depth_range: tuple[float, float] | None = None,
    ) -> list[Path]:
        """Writes ``NNNNNN_depth.png`` and ``NNNNNN_texture.png`` for each frame.

        Parameters
        ----------
        folder : str or os.PathLike
            Created if missing.
        frames : sequence of int, optional
            Which frames (default all).
        depth_range : (float, float), optional
            Grey scale of the displacement in mm; default the valid min and max of the
            first frame written, shared by all so that the images do not flicker.

        Returns
        -------
        list of Path
            The files written.
        """
        out = Path(folder)
        out.mkdir(parents=True, exist_ok=True)
        written: list[Path] = []
        for i in range(len(self)) if frames is None else frames:
            j = self._index(i)
            d, _, t = self.frame(j)
            if depth_range is None:
                depth_range = _valid_range(d)
            for suffix, image in (("depth", _grey(d, depth_range)), ("texture", _srgb8(t))):
                path = out / f"{j:06d}_{suffix}.png"
                _core.write_png(path, image)
                written.append(path)
        return written


def _read_log(path: Path) -> list[dict[str, Any]]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return []
    lines: list[dict[str, Any]] = []
    for raw in text.splitlines():
        try:
            value = json.loads(raw)
        except ValueError:
            continue
        if isinstance(value, dict):
            lines.append(value)
    return lines


def _valid_range(d: NDArray[np.float32]) -> tuple[float, float]:
    valid = d[np.isfinite(d)]
    if valid.size == 0:
        return (0.0, 1.0)
    return (float(valid.min()), float(valid.max()))


def _grey(d: NDArray[np.float32], depth_range: tuple[float, float] | None) -> NDArray[np.uint8]:
    lo, hi = _valid_range(d) if depth_range is None else (float(depth_range[0]), float(depth_range[1]))
    span = hi - lo if hi > lo else 1.0
    with np.errstate(invalid="ignore"):
        scaled = np.clip((d.astype(np.float64) - lo) / span, 0.0, 1.0) * 254.0 + 1.0
    out = np.where(np.isfinite(d), np.rint(scaled), 0.0)
    return out.astype(np.uint8)


def _srgb8(linear: NDArray[np.float32]) -> NDArray[np.uint8]:
    # IEC 61966-2-1 encoding, clipped to [0, 1], NaN as 0 (the Rust kernel of the mesh module)
    return _core.texture_to_srgb8(np.ascontiguousarray(linear, dtype=np.float32))


class FrameWriter:
    """Parallel frame writes of :meth:`Video3D.frame_writer` (not made directly)."""

    def __init__(self, video: Video3D, pool: Any, half: bool, compression: str) -> None:
        self._video = video
        self._pool = pool
        self._half = half
        self._compression = compression
        self._futures: list[Any] = []

    def write(self, i: int, displacement: NDArray[np.floating[Any]], confidence: NDArray[np.floating[Any]],
              texture: NDArray[np.floating[Any]], *, time: float | None = None, pose: ArrayLike | None = None) -> Any:  # fmt: skip
        """Starts writing frame ``i``; see :meth:`Video3D.frame_writer`.

        Returns
        -------
        concurrent.futures.Future
            Done when the file is written (its exception, if any, is raised at the end of the
            block as well).
        """
        video = self._video
        staged = video._staged
        if staged is None:
            raise RuntimeError("FrameWriter.write: the frame_writer block has ended")
        entry, channels = video._frame_entry(i, displacement, confidence, texture, time, pose, check=False)
        target = video._path / entry["file"]
        target.parent.mkdir(parents=True, exist_ok=True)
        path = staged.path_for(target)
        half = HALF_CHANNELS if self._half else None
        future = self._pool.submit(_checked_write, path, channels, half, self._compression)
        self._futures.append(future)
        video._set_entry(entry)
        return future


def _check_values(d: NDArray[np.floating[Any]], c: NDArray[np.floating[Any]], texture: Sequence[NDArray[np.floating[Any]]]) -> None:
    """The value rules of :meth:`Video3D.write_frame` (``texture``: the (H, W, 3) array, or its planes)."""
    if np.isinf(d).any():
        raise ValueError("displacement: must not contain inf (use NaN for no data)")
    if not np.isfinite(c).all():
        raise ValueError("confidence: must be finite (0 where there is no data)")
    if c.min() < 0 or c.max() > 1:
        raise ValueError(f"confidence: must be in [0, 1], got [{c.min():g}, {c.max():g}]")
    if any(np.isinf(p).any() for p in texture):
        raise ValueError("texture: must not contain inf")


def _checked_write(path: Path, channels: list[tuple[str, NDArray[np.floating[Any]]]], half: Sequence[str] | None,
                   compression: str) -> None:  # fmt: skip
    """A writer thread's job: the value checks (numpy releases the GIL), then the file."""
    _check_values(channels[0][1], channels[1][1], [p for _, p in channels[2:]])
    _core.write_exr(path, channels, compression=compression, half=half)
