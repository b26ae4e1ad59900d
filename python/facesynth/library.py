"""The viseme library (paper §4.2): V_i = {D_i, T_i, F_i0} for the 17 visemes of Table 1.

:meth:`VisemeLibrary.from_video` picks one frame per viseme from a registered, filtered,
segmented 3D video:

- **which occurrence**: where a viseme is said several times, its longest segment (the most
  video frames; ties go to the first) stands for it, as the clearest articulation;
- **which frame** (``choice``): ``"middle"`` (the paper) takes the frame nearest the middle
  of that segment; ``"strongest"`` takes, over all frames of all its segments, the frame of
  strongest articulation, defined as the largest mean |D - D_0| (mm) over the lower face
  (the pixels with data below the nose-tip rows, the complement of
  :func:`facesynth.upper_face_mask` of D_0); ties go to the first frame;
- **the neutral viseme V_0** is the middle frame of the longest silence segment (viseme 0),
  or ``neutral_frame=``;
- **F_i0** = :func:`facesynth.hybrid_flow` (D_i, T_i, D_0, T_0) (F_00 = 0): pixel x of V_i
  corresponds to x + F_i0(x) in V_0, with the options :data:`LIBRARY_FLOW` (the paper's
  settings, stated here so a change of the flow's defaults does not change libraries) updated
  by ``flow_options``. On the rig's held-out sentence (:mod:`facesynth.evaluate`, library
  from the truth at 128 x 128) the rig's true flow instead of this one lowers the synthesis's
  mean lip error (1.32 against 1.45 mm) and sharpens the lips' features (``sharpness_log``
  0.87 against 0.80), but not the literal equations' largest lip error (11.5 mm either way):
  that comes from equation 9 averaging the lips with the mouth's inside (which the default
  synthesis does not do) and from the timing of equation 6 (see :mod:`facesynth.synthesis`). The refined flow (``refine=True, fraction=0.5``) gives a
  blurrier mouth. ``choice="strongest"`` scores worse than the middle frame there (largest
  lip error 11.7 against 11.5 mm, mean 1.79 against 1.45 mm).

A viseme the video never shows is filled by the **fallback**: the first present viseme in
:data:`FALLBACK` (visemes of similar mouth shape, by place of articulation and lip
rounding), else the neutral viseme. Fallbacks are listed in :attr:`VisemeLibrary.missing`
and in each source entry.

On disk (``save``), a folder (by convention ``VIDEO/library/``)::

    library.json           schema "facesynth.library", version 1: shape, ellipsoid,
                           per viseme its source (frame, time, segment, occurrences, choice,
                           fallback), the missing visemes, provenance
    visemes/00.exr ...     one EXR per viseme: D, W, R, G, B and the flow FX, FY
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import _atomic, _core
from ._core import FormatError
from .ellipsoid import Ellipsoid
from .visemes import NUM_VISEMES, VISEMES

__all__ = ["FALLBACK", "LIBRARY_FLOW", "VisemeLibrary"]

#: Options of :func:`facesynth.hybrid_flow` for F_i0 (the paper's: 10 px windows, 5 % of them
#: as features, shape and colour weighed alike, no variational refinement).
LIBRARY_FLOW: dict[str, Any] = {
    "window": 10,
    "fraction": 0.05,
    "shape_weight": 0.5,
    "search": 4,
    "sigma": 3.0,
    "consistency": True,
    "refine": False,
}

SCHEMA = "facesynth.library"
VERSION = 1
CHANNELS = ("D", "W", "R", "G", "B", "FX", "FY")

#: Fallback order for a missing viseme: visemes of similar mouth shape (then neutral).
FALLBACK: dict[int, tuple[int, ...]] = {
    1: (),  # p, b, m: closed lips, closest to the neutral mouth
    2: (3, 4, 1),
    3: (4, 7, 2),
    4: (8, 7, 3),
    5: (4, 8, 11),
    6: (7, 9, 15),
    7: (4, 6, 8),
    8: (4, 7, 3),
    9: (15, 6, 13),
    10: (11, 16),
    11: (10, 12),
    12: (11, 7),
    13: (15, 16),
    14: (9, 11),
    15: (13, 9),
    16: (13, 10),
}


def _label(i: int) -> str:
    return VISEMES[i][0]


class VisemeLibrary:
    """The 17 visemes of one person: displacement, confidence, texture and flow to neutral.

    Parameters
    ----------
    displacement : ndarray, float32, shape (17, H, W)
        D_i in mm, NaN for no data.
    confidence : ndarray, float32, shape (17, H, W)
        W_i in [0, 1].
    texture : ndarray, float32, shape (17, H, W, 3)
        T_i, linear RGB.
    flow : ndarray, float32, shape (17, H, W, 2)
        F_i0 (OpenCV convention); F_00 must be zero.
    ellipsoid : Ellipsoid
        The maps' ellipsoid.
    sources : list of dict, optional
        Where each viseme came from (one entry per viseme).
    provenance : list of dict, optional

    Attributes
    ----------
    missing : list of int
        Visemes filled by the fallback.

    Raises
    ------
    ValueError
        On wrong shapes or dtypes, or a nonzero F_00.

    Examples
    --------
    >>> import numpy as np
    >>> e = Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95])
    >>> D = np.full((4, 5), 100.0, np.float32); T = np.full((4, 5, 3), 0.5, np.float32)
    >>> lib = VisemeLibrary.from_visemes({0: (D, np.ones_like(D), T, np.zeros((4, 5, 2), np.float32))}, ellipsoid=e)
    >>> lib.shape, lib.missing[:3]
    ((4, 5), [1, 2, 3])
    """

    def __init__(
        self,
        displacement: NDArray[np.float32],
        confidence: NDArray[np.float32],
        texture: NDArray[np.float32],
        flow: NDArray[np.float32],
        *,
        ellipsoid: Ellipsoid,
        sources: Sequence[Mapping[str, Any]] | None = None,
        provenance: Sequence[Mapping[str, Any]] | None = None,
    ) -> None:
        if not isinstance(ellipsoid, Ellipsoid):
            raise ValueError(f"ellipsoid: expected a facesynth.Ellipsoid, got {type(ellipsoid).__name__}")
        D = _stack("displacement", displacement, 3, None)
        h, w = D.shape[1:]
        self.displacement = D
        self.confidence = _stack("confidence", confidence, 3, (h, w))
        self.texture = _stack("texture", texture, 4, (h, w, 3))
        self.flow = _stack("flow", flow, 4, (h, w, 2))
        if np.isinf(D).any() or not np.isfinite(self.flow).all():
            raise ValueError("displacement/flow: must not contain inf (flow must be finite)")
        if np.any(self.flow[0] != 0):
            raise ValueError("flow: F_00 (the neutral viseme's flow to itself) must be zero")
        if not np.isfinite(D[0]).any():
            raise ValueError("displacement: the neutral viseme V_0 has no data")
        self.ellipsoid = ellipsoid
        self.sources = [dict(s) for s in sources] if sources is not None else [
            {"viseme": i, "label": _label(i)} for i in range(NUM_VISEMES)
        ]
        if len(self.sources) != NUM_VISEMES:
            raise ValueError(f"sources: expected {NUM_VISEMES} entries, got {len(self.sources)}")
        self.provenance = [dict(p) for p in provenance or []]
        self._packed: tuple[NDArray[np.float32], NDArray[np.float32]] | None = None

    # ---------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of every map."""
        return (int(self.displacement.shape[1]), int(self.displacement.shape[2]))

    @property
    def missing(self) -> list[int]:
        """The visemes that were missing from the source and filled by the fallback."""
        return [i for i, s in enumerate(self.sources) if s.get("fallback") is not None]

    def __len__(self) -> int:
        return NUM_VISEMES

    def __repr__(self) -> str:
        h, w = self.shape
        return f"VisemeLibrary({NUM_VISEMES} visemes, {h}x{w}, {len(self.missing)} missing)"

    def packed(self) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """The maps as the synthesis kernel takes them: ((17, H, W, 5) D, W, R, G, B; flows).

        Cached; do not modify the library's arrays after calling it.
        """
        if self._packed is None:
            maps = np.concatenate(
                [self.displacement[..., None], self.confidence[..., None], self.texture], axis=-1
            )
            self._packed = (np.ascontiguousarray(maps, np.float32), np.ascontiguousarray(self.flow, np.float32))
        return self._packed

    # ---------------------------------------------------------------------------------
    @classmethod
    def from_visemes(
        cls,
        visemes: Mapping[int, tuple[Any, Any, Any, Any]],
        *,
        ellipsoid: Ellipsoid,
        sources: Mapping[int, Mapping[str, Any]] | None = None,
        provenance: Sequence[Mapping[str, Any]] | None = None,
    ) -> VisemeLibrary:
        """A library from some visemes ``{i: (D, W, T, F_i0)}``; the rest by the fallback.

        Parameters
        ----------
        visemes : mapping int -> (D (H, W), W (H, W), T (H, W, 3), F (H, W, 2))
            Must include the neutral viseme 0 (its F is ignored and taken as zero).
        ellipsoid : Ellipsoid
        sources : mapping int -> dict, optional
            Where each given viseme came from.
        provenance : list of dict, optional

        Returns
        -------
        VisemeLibrary

        Raises
        ------
        ValueError
            If viseme 0 is missing, an index is not in 0..16, or shapes differ.
        """
        if not visemes:
            raise ValueError("visemes: empty; a library needs at least the neutral viseme 0")
        bad = [i for i in visemes if not (isinstance(i, (int, np.integer)) and 0 <= int(i) < NUM_VISEMES)]
        if bad:
            raise ValueError(f"visemes: indices must be in 0..{NUM_VISEMES - 1}, got {bad}")
        if 0 not in visemes:
            raise ValueError("visemes: the neutral viseme 0 (silence) is missing; it is needed for every flow")
        D0 = np.asarray(visemes[0][0])
        if D0.ndim != 2:
            raise ValueError(f"visemes[0]: D expected shape (H, W), got {D0.shape}")
        h, w = D0.shape
        Ds, Ws, Ts, Fs = [], [], [], []
        out_sources: list[dict[str, Any]] = []
        for i in range(NUM_VISEMES):
            src = i if i in visemes else _fallback(i, visemes)
            d, c, t, f = visemes[src]
            d = np.asarray(d, np.float32)
            c = np.asarray(c, np.float32)
            t = np.asarray(t, np.float32)
            f = np.zeros((h, w, 2), np.float32) if src == 0 else np.asarray(f, np.float32)
            for name, a, shp in (("D", d, (h, w)), ("W", c, (h, w)), ("T", t, (h, w, 3)), ("F", f, (h, w, 2))):
                if a.shape != shp:
                    raise ValueError(f"visemes[{src}]: {name} expected shape {shp} like viseme 0's, got {a.shape}")
            Ds.append(d)
            Ws.append(c)
            Ts.append(t)
            Fs.append(f)
            entry: dict[str, Any] = {"viseme": i, "label": _label(i)}
            entry.update(dict((sources or {}).get(src, {})))
            entry["viseme"], entry["label"] = i, _label(i)
            entry["fallback"] = None if src == i else ({"from": src, "rule": "similar mouth shape"} if src else
                                                       {"from": 0, "rule": "neutral"})  # fmt: skip
            out_sources.append(entry)
        return cls(np.stack(Ds), np.stack(Ws), np.stack(Ts), np.stack(Fs), ellipsoid=ellipsoid,
                   sources=out_sources, provenance=provenance)  # fmt: skip

    @classmethod
    def from_video(
        cls,
        video: Any,
        *,
        segments: Any = None,
        choice: str = "middle",
        neutral_frame: int | None = None,
        flow_options: Mapping[str, Any] | None = None,
        progress: bool = False,
    ) -> VisemeLibrary:
        """Builds the library from a registered, filtered, segmented 3D video.

        Parameters
        ----------
        video : Video3D or path
            The 3D video.
        segments : Segments or dict, optional
            Viseme segments; default the video's segments.json.
        choice : {"middle", "strongest"}, optional
            The frame standing for a viseme (see the module notes).
        neutral_frame : int, optional
            The frame of V_0, instead of the middle of the longest silence.
        flow_options : mapping, optional
            Keyword arguments of :func:`facesynth.hybrid_flow`, over :data:`LIBRARY_FLOW`.
        progress : bool, optional
            Show a progress bar (tqdm) over the flows.

        Returns
        -------
        VisemeLibrary

        Raises
        ------
        ValueError
            If there are no segments, no silence (and no ``neutral_frame``), or a bad option.
        """
        from .flow import hybrid_flow
        from .segment import Segments
        from .video import Video3D

        if not isinstance(video, Video3D):
            video = Video3D.load(video)
        if choice not in ("middle", "strongest"):
            raise ValueError(f'choice: expected "middle" or "strongest", got {choice!r}')
        if segments is None:
            segments = video.segments
            if segments is None:
                raise ValueError(f"{video.path}: no segments.json; run `facesynth segment` first or pass segments=")
        if not isinstance(segments, Segments):
            segments = Segments.from_dict(segments)
        n = len(video)
        if n == 0:
            raise ValueError(f"{video.path}: the video has no frames")
        ranges = segments.frame_ranges(video.fps, times=video.times)
        ranges = [r for r in ranges if r["first_frame"] < min(r["stop_frame"], n)]
        if not ranges:
            raise ValueError("segments: no viseme segment covers a frame of the video")

        def length(r: Mapping[str, Any]) -> int:
            return int(min(r["stop_frame"], n) - r["first_frame"])

        by_viseme: dict[int, list[dict[str, Any]]] = {}
        for r in ranges:
            by_viseme.setdefault(int(r["viseme"]), []).append(r)

        def longest(rs: list[dict[str, Any]]) -> dict[str, Any]:
            return max(rs, key=lambda r: (length(r), -r["first_frame"]))

        if neutral_frame is not None:
            if not (isinstance(neutral_frame, (int, np.integer)) and 0 <= neutral_frame < n):
                raise ValueError(f"neutral_frame: expected a frame index in 0..{n - 1}, got {neutral_frame!r}")
            f0, seg0 = int(neutral_frame), None
        elif 0 in by_viseme:
            seg0 = longest(by_viseme[0])
            f0 = int(min(seg0["mid_frame"], n - 1))
        else:
            raise ValueError("segments: no silence (viseme 0) to take the neutral viseme from; pass neutral_frame=")
        D0, W0, T0 = video.frame(f0)[:3]
        lower = _lower_face(D0, video.ellipsoid)

        chosen: dict[int, tuple[int, dict[str, Any]]] = {0: (f0, seg0 or {})}
        strength: dict[int, float] = {}
        for v, rs in sorted(by_viseme.items()):
            if v == 0:
                continue
            if choice == "middle":
                r = longest(rs)
                chosen[v] = (int(min(r["mid_frame"], n - 1)), r)
            else:
                best: tuple[float, int, dict[str, Any]] | None = None
                for r in rs:
                    for k in range(r["first_frame"], min(r["stop_frame"], n)):
                        a = _articulation(video.displacement(k), D0, lower)
                        if best is None or a > best[0]:
                            best = (a, k, r)
                assert best is not None
                strength[v] = best[0]
                chosen[v] = (best[1], best[2])

        options = {**LIBRARY_FLOW, **dict(flow_options or {})}
        visemes: dict[int, tuple[Any, Any, Any, Any]] = {0: (D0, W0, T0, None)}
        sources: dict[int, dict[str, Any]] = {}
        items = sorted(chosen.items())
        bar = _progress(items, progress, "flows")
        for v, (k, r) in bar:
            D, W, T = (video.frame(k)[:3]) if v else (D0, W0, T0)
            F = hybrid_flow(D, T, D0, T0, **options) if v else None
            visemes[v] = (D, W, T, F)
            src: dict[str, Any] = {
                "frame": k,
                "time": float(video.time(k)),
                "choice": "neutral" if v == 0 else choice,
                "segment": [float(r["start"]), float(r["end"])] if r else None,
                "occurrences": len(by_viseme.get(v, [])),
            }
            if v in strength:
                src["articulation_mm"] = strength[v]
            sources[v] = src
        prov = [{
            "stage": "library",
            "facesynth_version": _core.__version__,
            "settings": {"choice": choice, "neutral_frame": neutral_frame, "flow_options": options,
                         "occurrence": "longest segment, ties by first"},
            "inputs": _video_inputs(video, segments),
        }]  # fmt: skip
        return cls.from_visemes(visemes, ellipsoid=video.ellipsoid, sources=sources, provenance=prov)

    # ---------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str], *, overwrite: bool = True) -> Path:
        """Writes the library folder (atomically: built beside it, then renamed into place).

        Parameters
        ----------
        path : str or os.PathLike
            The folder, e.g. ``video.library_path``.
        overwrite : bool, optional
            Replace an existing library folder (only one with a library.json).

        Returns
        -------
        Path
            The folder.

        Raises
        ------
        FileExistsError
            If ``path`` exists and ``overwrite`` is false, or it is not a library folder.
        """
        target = Path(path)
        existing = target.exists()
        if existing:
            empty = target.is_dir() and not any(target.iterdir())
            if not empty and (not overwrite or not (target / "library.json").is_file()):
                raise FileExistsError(f"{target}: exists and is not a library folder to replace")
        h, w = self.shape
        meta = {
            "schema": SCHEMA,
            "version": VERSION,
            "shape": [h, w],
            "units": "mm",
            "ellipsoid": self.ellipsoid.to_dict(),
            "channels": list(CHANNELS),
            "visemes": [dict(s, file=f"visemes/{i:02d}.exr") for i, s in enumerate(self.sources)],
            "missing": self.missing,
            "provenance": self.provenance,
        }
        text = _atomic.to_json(meta)
        staging = _atomic.temp_path_for(target)
        staging.mkdir(parents=False)
        try:
            (staging / "visemes").mkdir()
            for i in range(NUM_VISEMES):
                t, f = self.texture[i], self.flow[i]
                channels = [("D", self.displacement[i]), ("W", self.confidence[i]), ("R", t[..., 0]),
                            ("G", t[..., 1]), ("B", t[..., 2]), ("FX", f[..., 0]), ("FY", f[..., 1])]  # fmt: skip
                _core.write_exr(staging / "visemes" / f"{i:02d}.exr",
                                [(n, np.ascontiguousarray(a, np.float32)) for n, a in channels], compression="zip")  # fmt: skip
            (staging / "library.json").write_text(text, encoding="utf-8")
            _atomic.replace_folder(staging, target, replace=existing)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        return target

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> VisemeLibrary:
        """Reads a library folder written by :meth:`save` (no video needed).

        ``path`` may also be a 3D video folder, whose ``library/`` is read.

        Raises
        ------
        FileNotFoundError
            If there is no library.json.
        FormatError
            If library.json or an EXR is corrupt, of another schema, or of the wrong shape.
        """
        folder = Path(path)
        if not (folder / "library.json").is_file() and (folder / "library" / "library.json").is_file():
            folder = folder / "library"
        meta_path = folder / "library.json"
        if not meta_path.is_file():
            raise FileNotFoundError(f"{folder}: not a viseme library (no library.json)")
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as err:
            raise FormatError(f"{meta_path}: not valid JSON ({err})") from None
        if not isinstance(meta, dict) or meta.get("schema") != SCHEMA:
            raise FormatError(f"{meta_path}: not a {SCHEMA} file")
        if not isinstance(meta.get("version"), int) or meta["version"] > VERSION:
            raise FormatError(f"{meta_path}: version {meta.get('version')!r} is newer than this facesynth reads")
        try:
            h, w = (int(x) for x in meta["shape"])
            ellipsoid = Ellipsoid.from_dict(meta["ellipsoid"])
            entries = list(meta["visemes"])
        except (KeyError, TypeError, ValueError) as err:
            raise FormatError(f"{meta_path}: bad field ({err})") from None
        if len(entries) != NUM_VISEMES:
            raise FormatError(f"{meta_path}: expected {NUM_VISEMES} visemes, got {len(entries)}")
        Ds, Ws, Ts, Fs = [], [], [], []
        for i, entry in enumerate(entries):
            exr = folder / str(entry.get("file", f"visemes/{i:02d}.exr"))
            if not exr.is_file():
                what = "the neutral viseme 0" if i == 0 else f"viseme {i}"
                raise FormatError(f"{exr}: {what} is missing from the library")
            ch = _core.read_exr(exr)
            lacking = [c for c in CHANNELS if c not in ch]
            if lacking:
                raise FormatError(f"{exr}: lacks channels {lacking}")
            if ch["D"].shape != (h, w):
                raise FormatError(f"{exr}: shape {ch['D'].shape}, library.json says {(h, w)}")
            Ds.append(ch["D"])
            Ws.append(ch["W"])
            Ts.append(np.stack([ch["R"], ch["G"], ch["B"]], axis=-1))
            Fs.append(np.stack([ch["FX"], ch["FY"]], axis=-1))
        sources = [{k: v for k, v in e.items() if k != "file"} for e in entries]
        try:
            return cls(np.stack(Ds), np.stack(Ws), np.stack(Ts), np.stack(Fs), ellipsoid=ellipsoid,
                       sources=sources, provenance=meta.get("provenance") or [])  # fmt: skip
        except ValueError as err:
            raise FormatError(f"{folder}: {err}") from None


def _video_inputs(video: Any, segments: Any) -> dict[str, str]:
    """The library's inputs by content: the video's meta.json as on disk (it records every
    stage that made the frames) and the segments used, not the video's path."""
    import hashlib

    from .capture import file_digest

    text = json.dumps(segments.to_dict(), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return {"meta.json": file_digest(video.path / "meta.json"),
            "segments": "sha256:" + hashlib.sha256(text.encode()).hexdigest()}  # fmt: skip


def _stack(name: str, a: Any, ndim: int, tail: tuple[int, ...] | None) -> NDArray[np.float32]:
    arr = np.asarray(a)
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"{name}: expected a floating-point array, got {arr.dtype}")
    if arr.ndim != ndim or arr.shape[0] != NUM_VISEMES or (tail is not None and arr.shape[1:] != tail):
        want = f"({NUM_VISEMES}, " + (", ".join(map(str, tail)) if tail else "H, W") + ")"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    return np.ascontiguousarray(arr, np.float32)


def _fallback(i: int, present: Mapping[int, Any]) -> int:
    for j in FALLBACK.get(i, ()):
        if j in present:
            return j
    return 0


def _lower_face(D0: NDArray[np.float32], ellipsoid: Ellipsoid) -> NDArray[np.bool_]:
    from .register import upper_face_mask

    finite = np.isfinite(D0)
    try:
        upper = upper_face_mask(D0, ellipsoid, margin=0)
    except ValueError:
        return finite
    lower = finite & ~upper
    return lower if lower.any() else finite


def _articulation(D: NDArray[np.float32], D0: NDArray[np.float32], mask: NDArray[np.bool_]) -> float:
    diff = np.abs(D - D0)[mask]
    diff = diff[np.isfinite(diff)]
    return float(diff.mean()) if diff.size else -math.inf


def _progress(items: list[Any], show: bool, what: str) -> Any:
    if not show:
        return items
    from tqdm import tqdm  # type: ignore[import-untyped]

    return tqdm(items, desc=what, unit="viseme")
