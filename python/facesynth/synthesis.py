"""Synthesis of a new 3D video from speech (paper §4.2, equations 6-9).

The audio is aligned (:func:`facesynth.align_speech`) to viseme segments
``[t_i^s, t_i^e]``, with centres ``t_i = (t_i^s + t_i^e) / 2``. The output is sampled at
``fps`` over ``[0, t_{N-1}^e]``: ``round(fps * t_{N-1}^e)`` frames at ``n / fps``.

**Convention.** The paper's indices disagree between equation 6 (W(t_j) = 0, W(t_k^s) =
0.5, W(t_k) = 1) and equation 9 (D^t = W D~_j + (1 - W) D~_k would show V_k at t_j). Here
``alpha = W(t)`` of equation 6 is the weight of V_k, and for t in [t_j, t_k]:

- V_j is moved onto the frame by ``alpha (F_j - F_k)`` and V_k by
  ``(1 - alpha) (F_k - F_j)`` (equations 7-8, with F_i = F_i0);
- ``D^t = (1 - alpha) D~_j + alpha D~_k``, the same for T (and the confidence W), and
  ``F^t = F_j - alpha (F_j - F_k)`` (equation 9),

so the frame is exactly V_j at t_j and exactly V_k at t_k. Moving uses backward warping with
the field at the output pixel by default (``warp="backward"``; the paper's forward splatting
is ``warp="forward"``, much slower); see :mod:`facesynth._core` ``synthesize_frames``.

**Depth discontinuities.** At the lips' edges the displacement jumps from the lips to the
mouth's inside (teeth, tongue, cavity, 8-50 mm deeper). A bilinear sample across such a jump
makes up a surface that is not there, so by default a sample whose taps span more than
``edge = 5`` mm takes the nearest tap (all channels alike).

**Regions without correspondence** (default ``occlusion = 5`` mm, :data:`OCCLUSION_MM`).
Where one viseme shows the lips and the other the inside of the mouth, no flow can align
them: the paper's Fig. 5 shows such a region (the dark centre of the mouth, "where there is
no correspondence") staying as it is in one viseme. Equation 9 would average the two
surfaces there into one 4-20 mm from anything real. So where the two moved visemes'
displacements differ by more than ``occlusion`` mm at a pixel, the frame takes one of them
whole (all channels) instead of the blend: the most weighted one, i.e. the viseme whose
surface the interpolation position (alpha below or above 1/2) says is visible; at equal
weights (alpha = 1/2 exactly) the front surface (the larger displacement, which hides the
other), so the rule does not depend on which viseme is j and which k. Elsewhere the frame is
equation 9's blend. 5 mm is about half the depth from the lips' front to the upper incisors
(8.5 mm on the rig; the nearest inner surface) and above the residual of surfaces that do
correspond after the warps; on the rig's held-out sentences every threshold from 2.5 to 20 mm
scores within 0.2 mm of the 5 mm one in the largest lip error. ``occlusion=None`` is the
literal equations 6-9 (the blend everywhere).

**How it compares** (:mod:`facesynth.evaluate`, ``tests/test_heldout.py``: a person of the
rig, a library from the true maps of the paper's sentence at 96 x 96 with the hybrid flow,
the held-out sentence aligned from its audio). The default (equations 6-9 with the rule
above) beats the cross-dissolve in the largest lip error and in both sharpness ratios on
both held-out pairs tested; the literal equations 6-9 tie it:

==================================  ======================  =======================
LVE mm / sharpness / sharpness LoG  seed 3, "The birch..."  seed 11, "Glue the..."
==================================  ======================  =======================
default (occlusion 5 mm)            7.12 / 1.143 / 1.091    7.68 / 0.819 / 0.867
literal eqs. 6-9 (occlusion=None)   11.50 / 0.915 / 0.883   12.25 / 0.637 / 0.687
cross-dissolve                      11.38 / 0.901 / 0.861   11.85 / 0.620 / 0.630
nearest viseme                      6.85 / 1.084 / 1.042    7.54 / 0.661 / 0.644
==================================  ======================  =======================

The default's largest lip error is still that of the nearest viseme (within 0.3 mm): the
rig holds each mouth shape and moves fast between them, so a frame's largest error is set by
whether it shows the right layer (the lips or the inside), not by the blend. Why the literal
equations tie the cross-dissolve (measured at 128 x 128 on the first pair):

- *Eq. 9 averages surfaces that do not correspond.* Where one viseme shows the lips and the
  other the inside of the mouth (the teeth are hidden behind closed lips: no flow can align
  them), the blend puts a surface a fraction ``alpha`` of the way to the inside, 10-20 mm from
  anything true; the cross-dissolve does the same. These synthesised points far from the true
  surface set the largest lip error in 55 of 71 frames. Even against a truth that *is* the
  interpolation (the rig at ``(1 - alpha) s_j + alpha s_k``) and with the rig's true flow,
  the largest lip error is 12.0 mm against the cross-dissolve's 12.8 mm, while the mean lip
  error drops from 1.46 to 1.08 mm: the warps do put the lips where they are.
- *Eq. 6 does not follow the rig's timing.* The rig's coarticulation holds each target and
  moves fast between them: over the transition frames the truth's position between V_j and
  V_k is below 0.1 or above 0.9 in 38 of 65 frames, and W(t) is on average 0.23 from it, no
  closer than the nearest viseme's step (0.22). With that position as the weight (an oracle)
  every blend's largest error falls to about 6.8 mm, still tied with the cross-dissolve.
- *The flow.* With the rig's true flow instead of the hybrid flow the mean lip error falls
  from 1.45 to 1.32 mm (cross-dissolve 1.47) and the feature sharpness ``sharpness_log`` rises
  from 0.80 to 0.87 (cross-dissolve 0.78); the largest error stays 11.5 mm.
- *The pixel-scale sharpness charges resampling:* a sub-pixel bilinear shift of the truth
  scores 0.17 on it, a 50/50 double image 0.51, so the warps pay for their sub-pixel samples
  whether or not they ghost (see :mod:`facesynth.evaluate`).

Before the first centre and after the last one the first/last viseme is held
(``lead="hold"``, default). ``lead="neutral"`` (beyond the paper) adds a neutral segment of
``lead_time`` seconds before the first and after the last viseme when they are not silence,
so the face starts from and returns to V_0 by equation 6.

Methods (``method=``):

- ``"paper"``: equations 6-9 (with the rule for regions without correspondence unless
  ``occlusion=None``).
- ``"dominance"`` (beyond the paper): coarticulation over more than two visemes with
  Cohen-Massaro dominance functions ``exp(-theta_i |t - t_i|)``, ``theta_i = ln 2 /
  (d_i / 2 + 0.04 s)`` (the dominance halves 40 ms beyond the segment's edge), normalised;
  the four largest are kept, less the fifth largest (so the weights stay continuous), and
  renormalised; the visemes are moved and blended
  by the same general rule (F^t = sum w_i F_i, V_i moved by F_i - F^t).
- ``"nearest"`` (baseline): the viseme whose half of the interval the frame lies in
  (alpha < 0.5: V_j, else V_k), no blending.
- ``"crossfade"`` (baseline): the weights of ``"paper"``, blended without flow.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
import weakref
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _core
from .library import VisemeLibrary
from .visemes import NUM_VISEMES

__all__ = ["Timeline", "blend_weight", "frame_weights", "synthesize", "synthesize_maps", "viseme_timeline"]

METHODS = ("paper", "dominance", "nearest", "crossfade")
#: Default ``edge`` (mm): bilinear taps spanning more take the nearest tap.
EDGE_MM = 5.0
#: Default ``occlusion`` (mm): moved visemes whose displacements differ by more show
#: different surfaces (no correspondence) and are not blended (see the module notes).
OCCLUSION_MM = 5.0
#: Largest number of visemes blended in a frame by the dominance model.
DOMINANCE_KEEP = 4


def blend_weight(t: ArrayLike, t_j: float, t_k_start: float, t_k: float) -> NDArray[np.float64]:
    """Equation 6: the piecewise-linear weight W(t) of V_k for t in [t_j, t_k].

    Parameters
    ----------
    t : array_like
        Times in seconds (clipped to [t_j, t_k]).
    t_j, t_k_start, t_k : float
        The centre of viseme j, the start of viseme k and the centre of viseme k,
        ``t_j < t_k_start < t_k``.

    Returns
    -------
    ndarray, float64, the shape of ``t``
        W(t_j) = 0, W(t_k^s) = 0.5, W(t_k) = 1, continuous and nondecreasing.

    Raises
    ------
    ValueError
        If the times are not finite and strictly increasing.

    Examples
    --------
    >>> blend_weight([0.1, 0.2, 0.25, 0.4], 0.1, 0.2, 0.4).tolist()
    [0.0, 0.5, 0.625, 1.0]
    """
    tj, ts, tk = float(t_j), float(t_k_start), float(t_k)
    if not (math.isfinite(tj) and math.isfinite(ts) and math.isfinite(tk) and tj < ts < tk):
        raise ValueError(f"t_j < t_k_start < t_k expected, got {tj!r}, {ts!r}, {tk!r}")
    x = np.clip(np.asarray(t, dtype=np.float64), tj, tk)
    first = (x - tj) / (2.0 * (ts - tj))
    second = 0.5 + (x - ts) / (2.0 * (tk - ts))
    return np.clip(np.where(x <= ts, first, second), 0.0, 1.0)


class Timeline(NamedTuple):
    """The viseme timing of an utterance, sampled at the output frame rate.

    Attributes
    ----------
    times : ndarray, float64, shape (T,)
        Frame times n / fps.
    visemes : ndarray, int, shape (N,)
        Viseme of each segment (after any neutral lead-in/out).
    starts, ends, centres : ndarray, float64, shape (N,)
        t_i^s, t_i^e, t_i.
    j, k : ndarray, int, shape (T,)
        Per frame, the segments whose centres bracket it (j == k when held).
    alpha : ndarray, float64, shape (T,)
        W(t), the weight of segment k (equation 6); 0 for held frames (j == k).
    """

    times: NDArray[np.float64]
    visemes: NDArray[np.int64]
    starts: NDArray[np.float64]
    ends: NDArray[np.float64]
    centres: NDArray[np.float64]
    j: NDArray[np.int64]
    k: NDArray[np.int64]
    alpha: NDArray[np.float64]


def viseme_timeline(
    segments: Any, *, fps: float = 25.0, lead: str = "hold", lead_time: float = 0.1
) -> Timeline:
    """Viseme segments -> output frames with their bracketing visemes and W(t).

    Parameters
    ----------
    segments : Segments, dict or list of dict
        Viseme segments (``{"viseme", "start", "end"}``), contiguous, in time order.
    fps : float, optional
        Output frame rate.
    lead : {"hold", "neutral"}, optional
        Before the first and after the last centre: hold the first/last viseme, or add a
        neutral segment of ``lead_time`` s where the speech does not start/end in silence.
    lead_time : float, optional
        Seconds of the neutral lead-in/out segments.

    Returns
    -------
    Timeline

    Raises
    ------
    ValueError
        If there are no segments, a segment is empty or out of order, or an option is bad.

    Examples
    --------
    >>> tl = viseme_timeline([{"viseme": 0, "start": 0.0, "end": 0.2},
    ...                       {"viseme": 1, "start": 0.2, "end": 0.4}], fps=20)
    >>> tl.alpha.round(3).tolist()
    [0.0, 0.0, 0.0, 0.25, 0.5, 0.75, 1.0, 0.0]
    >>> int(tl.j[7]), int(tl.k[7])      # after the last centre: held (j == k)
    (1, 1)
    """
    items = _viseme_items(segments)
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps: expected a positive frame rate, got {fps!r}")
    if lead not in ("hold", "neutral"):
        raise ValueError(f'lead: expected "hold" or "neutral", got {lead!r}')
    vis = [int(v) for v, _, _ in items]
    st = [float(s) for _, s, _ in items]
    en = [float(e) for _, _, e in items]
    t_end = en[-1]
    if lead == "neutral":
        if not (math.isfinite(lead_time) and lead_time > 0):
            raise ValueError(f"lead_time: expected a positive number of seconds, got {lead_time!r}")
        if vis[0] != 0:
            vis.insert(0, 0)
            st.insert(0, st[0] - lead_time)
            en.insert(0, st[1])
        if vis[-1] != 0:
            vis.append(0)
            st.append(en[-1])
            en.append(en[-1] + lead_time)
    starts, ends = np.array(st), np.array(en)
    centres = 0.5 * (starts + ends)
    n = max(1, int(math.floor(fps * t_end + 0.5)))
    times = np.arange(n, dtype=np.float64) / fps
    i = np.searchsorted(centres, times, side="right") - 1
    j = np.clip(i, 0, len(centres) - 1)
    k = np.clip(i + 1, 0, len(centres) - 1)
    held = (i < 0) | (i + 1 >= len(centres))
    k = np.where(held, j, k)
    alpha = np.zeros(n)
    for f in np.flatnonzero(~held):
        alpha[f] = float(blend_weight(times[f], centres[j[f]], starts[k[f]], centres[k[f]]))
    # A frame within rounding of a centre is that viseme exactly.
    alpha[alpha < 1e-9] = 0.0
    alpha[alpha > 1 - 1e-9] = 1.0
    return Timeline(times, np.array(vis, dtype=np.int64), starts, ends, centres, j.astype(np.int64),
                    k.astype(np.int64), alpha)  # fmt: skip


def frame_weights(timeline: Timeline, method: str = "paper") -> NDArray[np.float32]:
    """Per-frame weights over the 17 visemes for a synthesis method.

    Parameters
    ----------
    timeline : Timeline
        From :func:`viseme_timeline`.
    method : {"paper", "dominance", "nearest", "crossfade"}, optional

    Returns
    -------
    ndarray, float32, shape (T, 17)
        Non-negative, each row summing to 1.

    Examples
    --------
    >>> tl = viseme_timeline([{"viseme": 0, "start": 0.0, "end": 0.2},
    ...                       {"viseme": 1, "start": 0.2, "end": 0.4}], fps=20)
    >>> frame_weights(tl)[3, :2].tolist()
    [0.75, 0.25]
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    T = len(timeline.times)
    w = np.zeros((T, NUM_VISEMES), np.float64)
    rows = np.arange(T)
    vj, vk = timeline.visemes[timeline.j], timeline.visemes[timeline.k]
    if method in ("paper", "crossfade"):
        np.add.at(w, (rows, vj), 1.0 - timeline.alpha)
        np.add.at(w, (rows, vk), timeline.alpha)
    elif method == "nearest":
        w[rows, np.where(timeline.alpha < 0.5, vj, vk)] = 1.0
    else:
        dur = timeline.ends - timeline.starts
        theta = math.log(2.0) / (0.5 * dur + 0.04)
        dom = np.exp(-theta[None, :] * np.abs(timeline.times[:, None] - timeline.centres[None, :]))
        for f in range(T):
            order = np.argsort(-dom[f], kind="stable")
            top = order[:DOMINANCE_KEEP]
            # Subtracting the first dominance left out keeps the weights continuous in t.
            floor = dom[f, order[DOMINANCE_KEEP]] if len(order) > DOMINANCE_KEEP else 0.0
            kept = dom[f, top] - floor
            if kept.sum() <= 0:
                kept = np.ones(len(top))
            np.add.at(w[f], timeline.visemes[top], kept / kept.sum())
    w /= w.sum(axis=1, keepdims=True)
    return w.astype(np.float32)


def synthesize_maps(
    library: VisemeLibrary,
    weights: ArrayLike,
    *,
    warp: str = "backward",
    max_gap: int = 2,
    edge: float | None = EDGE_MM,
    occlusion: float | None = OCCLUSION_MM,
    buffers: tuple[NDArray[np.float32], NDArray[np.float32]] | None = None,
) -> dict[str, NDArray[np.float32]]:
    """Frames from per-frame viseme weights (equations 7-9), in memory.

    Parameters
    ----------
    library : VisemeLibrary
    weights : array_like, shape (T, 17)
        From :func:`frame_weights` (rows non-negative, summing to 1).
    warp : {"backward", "forward", "none"}, optional
        How visemes are moved onto the frame ("none": cross-dissolve).
    max_gap : int, optional
        Gap filling of the forward warp, in pixels.
    edge : float or None, optional
        Bilinear taps spanning more than this (mm) take the nearest tap (see the module notes).
    occlusion : float or None, optional
        Visemes whose moved displacements differ by more than this (mm) show surfaces that do
        not correspond and are not blended: the most weighted one is taken, at equal weights
        the front surface (see the module notes; None: the literal equation 9 everywhere).
        It applies with any ``warp``: the plain cross-dissolve baseline is ``warp="none",
        occlusion=None``.
    buffers : tuple of 2 ndarray, optional
        C-contiguous float32 (T', H, W, 5) and (T', H, W, 2) arrays with T' >= T to make the
        frames in (reused across calls; the returned arrays are views of them).

    Returns
    -------
    dict
        ``"D"`` (T, H, W), ``"W"`` (T, H, W), ``"T"`` (T, H, W, 3), ``"F"`` (T, H, W, 2): the
        displacement, confidence, texture and field to the neutral viseme of each frame.
    """
    n = len(np.asarray(weights)) if buffers is not None else 0
    if buffers is not None and (len(buffers) != 2 or any(len(b) < n for b in buffers)):
        raise ValueError(f"buffers: expected two arrays of at least {n} frames")
    frames, fields = _frames(library, weights, warp=warp, max_gap=max_gap, edge=edge, occlusion=occlusion,
                             out=None if buffers is None else (buffers[0][:n], buffers[1][:n]))  # fmt: skip
    return {"D": np.ascontiguousarray(frames[..., 0]), "W": np.ascontiguousarray(frames[..., 1]),
            "T": np.ascontiguousarray(frames[..., 2:5]), "F": fields}  # fmt: skip


def _frames(
    library: VisemeLibrary,
    weights: ArrayLike,
    *,
    warp: str,
    max_gap: int,
    edge: float | None,
    occlusion: float | None,
    out: tuple[NDArray[np.float32], NDArray[np.float32]] | None,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The kernel's (T, H, W, 5) frames and (T, H, W, 2) fields, the confidence made 0 where
    there is no data and clipped to [0, 1] in place."""
    if not isinstance(library, VisemeLibrary):
        raise ValueError(f"library: expected a VisemeLibrary, got {type(library).__name__}")
    wts = np.ascontiguousarray(weights, dtype=np.float32)
    if wts.ndim != 2 or wts.shape[1] != NUM_VISEMES:
        raise ValueError(f"weights: expected shape (T, {NUM_VISEMES}), got {wts.shape}")
    maps, flows = library.packed()
    kw = {} if out is None else {"out": out[0], "out_flow": out[1]}
    frames, fields = _core.synthesize_frames(maps, flows, wts, warp=warp, max_gap=max_gap, edge=edge,
                                             occlusion=occlusion, **kw)  # fmt: skip
    W = frames[..., 1]
    W[np.isnan(W) | np.isnan(frames[..., 0])] = 0.0
    np.clip(W, 0.0, 1.0, out=W)
    return frames, fields


#: The float16 library of :func:`_half_library`, kept while its library and packed maps live.
_HALF_LIBRARIES: weakref.WeakKeyDictionary[VisemeLibrary, tuple[Any, tuple[Any, Any, Any]]] = weakref.WeakKeyDictionary()


def _half_library(library: VisemeLibrary) -> tuple[NDArray[np.float32], NDArray[np.float16], NDArray[np.float16]]:
    """The library as ``_core.synthesize_frames_half`` reads it: D float32 (17, H, W), W R G B
    float16 (17, H, W, 4), fields float16 (17, H, W, 2), rounded to nearest from
    :meth:`VisemeLibrary.packed` (made again if the packed maps are made again)."""
    maps, flows = library.packed()
    kept = _HALF_LIBRARIES.get(library)
    if kept is not None and kept[0] is maps:
        return kept[1]
    half = _core.synthesis_half_library(maps, flows)
    _HALF_LIBRARIES[library] = (maps, half)
    return half


def synthesize(
    library: VisemeLibrary | str | os.PathLike[str],
    audio: str | os.PathLike[str] | ArrayLike,
    *,
    transcript: str | None = None,
    rate: float | None = None,
    segments: Any = None,
    fps: float = 25.0,
    method: str = "paper",
    warp: str | None = None,
    lead: str = "hold",
    lead_time: float = 0.1,
    edge: float | None = EDGE_MM,
    occlusion: float | None = OCCLUSION_MM,
    out: str | os.PathLike[str] | None = None,
    overwrite: bool = False,
    chunk: int = 8,
    half: bool = True,
    compression: str = "rle",
    workers: int = 2,
    progress: bool = False,
    timings: dict[str, float] | None = None,
) -> Any:
    """A new 3D video of the library's person saying ``audio`` (paper §4.2).

    Parameters
    ----------
    library : VisemeLibrary or path
        The viseme library (or its folder).
    audio : str, path-like or array_like
        A WAV file, or samples (N,) / (N, C) with ``rate``.
    transcript : str, optional
        What is said (forced alignment); without it phones are recognised (less accurate).
    rate : float, optional
        Sample rate of an array ``audio``.
    segments : Segments or dict, optional
        Use these viseme segments instead of aligning the audio.
    fps : float, optional
        Output frame rate (paper: 25).
    method : {"paper", "dominance", "nearest", "crossfade"}, optional
        See the module notes.
    warp : {"backward", "forward"}, optional
        For "paper" and "dominance"; default backward. "nearest"/"crossfade" never warp.
    lead, lead_time : optional
        Before the first and after the last viseme centre (see :func:`viseme_timeline`).
    edge, occlusion : float or None, optional
        Depth-discontinuity rules in mm (see the module notes and :func:`synthesize_maps`);
        ``occlusion=None`` gives the literal equations 6-9. The baselines "nearest" and
        "crossfade" never use ``occlusion`` (the cross-dissolve blends everywhere).
    out : str or os.PathLike, optional
        The new 3D video folder; default a new temporary folder.
    overwrite : bool, optional
        Replace an existing 3D video at ``out``.
    chunk : int, optional
        Frames synthesised per kernel call (memory: two chunks of about 28 bytes per pixel
        per frame).
    half : bool, optional
        Store the confidence and texture as float16 (D stays float32; see
        :meth:`Video3D.write_frame`): frames half the size, written in half the time.
        The frames are then made by the float16-library kernel
        (``_core.synthesize_frames_half``: the library's W, T and fields rounded to float16,
        D float32, all arithmetic float32), about a quarter faster; the stored W and T differ
        from the float32 kernel's rounded to float16 by at most one float16 step, D by the
        fields' rounding (about 1e-4 mm). ``half=False`` (``--float32``) runs the float32
        kernel, as :func:`synthesize_maps` does (not with ``warp="forward"``, which is
        always the float32 kernel).
    compression : str, optional
        The frames' EXR compression (:meth:`Video3D.write_frame`); "rle" (default) takes
        about 0.4 of the CPU time of "zip" for files about 12 % larger.
    workers : int, optional
        Threads writing frames while the next ones are made (:meth:`Video3D.frame_writer`).
    progress : bool, optional
        Show a progress bar.
    timings : dict, optional
        Filled with the wall seconds of each stage: ``"align"``, ``"synthesis"`` (the
        kernel calls), ``"write"`` (waiting for the writers, and the audio and meta.json),
        ``"total"``.

    Returns
    -------
    Video3D
        With the frames, their times, the audio, the transcript, segments.json and
        provenance (the method, the convention, the source library).

    Raises
    ------
    ValueError
        On bad options, or if the alignment finds no speech.
    """
    from .segment import Segments, align_speech
    from .video import Video3D

    if not isinstance(library, VisemeLibrary):
        library = VisemeLibrary.load(library)
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    if warp is None:
        warp = "backward"
    if warp not in ("backward", "forward"):
        raise ValueError(f'warp: expected "backward" or "forward", got {warp!r}')
    if not (isinstance(chunk, int) and chunk > 0):
        raise ValueError(f"chunk: expected a positive int, got {chunk!r}")
    baseline = method in ("nearest", "crossfade")
    mode = "none" if baseline else warp
    if baseline:
        occlusion = None
    clock = {"align": 0.0, "synthesis": 0.0, "write": 0.0}
    started = time.perf_counter()
    samples, sr = _audio(audio, rate)
    if segments is None:
        segments = align_speech(samples, transcript, rate=sr)
    elif not isinstance(segments, Segments):
        segments = Segments.from_dict(segments) if isinstance(segments, Mapping) else Segments(
            phones=[], visemes=[dict(v) for v in segments])  # fmt: skip
    timeline = viseme_timeline(segments, fps=fps, lead=lead, lead_time=lead_time)
    weights = frame_weights(timeline, method)
    clock["align"] = time.perf_counter() - started
    if out is None:
        out = Path(tempfile.mkdtemp(prefix="facesynth-synth-")) / "video"
    h, w = library.shape
    video = Video3D.create(out, ellipsoid=library.ellipsoid, shape=(h, w), fps=fps,
                           transcript=transcript or getattr(segments, "transcript", None), overwrite=overwrite)  # fmt: skip
    starts = range(0, len(weights), chunk)
    bar: Any = starts
    if progress:
        from tqdm import tqdm  # type: ignore[import-untyped]

        bar = tqdm(starts, desc="synth", unit="chunk", total=len(starts))
    packed = library.packed()[0]
    size = min(chunk, len(weights))
    # The float16 library when the frames are stored so: a quarter faster, and its rounding
    # is below the storage's own.
    halved = _half_library(library) if half and mode != "forward" else None
    # Two sets of buffers: the writers read one while the kernel fills the other (float16
    # library: D (T, H, W) float32 and W R G B (T, H, W, 4) float16, rounded once by the
    # kernel as the writer would round them, and stored as they are).
    buffers: list[tuple[NDArray[np.float32], NDArray[Any]]]
    if halved is None:
        buffers = [(np.empty((size,) + packed.shape[1:], np.float32), np.empty((size, h, w, 2), np.float32))
                   for _ in range(2)]  # fmt: skip
    else:
        buffers = [(np.empty((size, h, w), np.float32), np.empty((size, h, w, 4), np.float16)) for _ in range(2)]
    pending: list[list[Any]] = [[], []]
    with video.frame_writer(workers=workers, half=half, compression=compression) as writer:
        for c, s in enumerate(bar):
            b = c % 2
            t0 = time.perf_counter()
            for fut in pending[b]:
                fut.result()
            t1 = time.perf_counter()
            n = min(chunk, len(weights) - s)
            if halved is None:
                frames, _ = _frames(library, weights[s : s + n], warp=mode, max_gap=2, edge=edge, occlusion=occlusion,
                                    out=(buffers[b][0][:n], buffers[b][1][:n]))  # fmt: skip
                depth, conf, tex = frames[..., 0], frames[..., 1], frames[..., 2:5]
            else:
                # confidence=True: W made 0 where it or D is NaN and clipped to [0, 1], as _frames does.
                depth, rest = buffers[b][0][:n], buffers[b][1][:n]
                _core.synthesize_frames_half(*halved, np.ascontiguousarray(weights[s : s + n], np.float32), warp=mode,
                                             edge=edge, occlusion=occlusion, confidence=True, out_depth=depth,
                                             out_rest=rest)  # fmt: skip
                conf, tex = rest[..., 0], rest[..., 1:4]
            t2 = time.perf_counter()
            pending[b] = [writer.write(s + m, depth[m], conf[m], tex[m],
                                       time=float(timeline.times[s + m])) for m in range(n)]  # fmt: skip
            clock["write"] += t1 - t0
            clock["synthesis"] += t2 - t1
        t0 = time.perf_counter()
        video.set_audio(samples, int(sr))
        video.set_segments(segments.to_dict())
        from .capture import file_digest

        video.add_provenance(
            "synth",
            {"method": method, "warp": mode, "fps": fps, "lead": lead, "lead_time": lead_time,
             "edge_mm": edge, "occlusion_mm": occlusion, "half": half, "compression": compression,
             "kernel": "float32" if halved is None else "float16 library (W, T, fields float16; D float32)",
             "convention": "alpha = W(t) (eq. 6) weighs V_k; D^t = (1-alpha) D~_j + alpha D~_k; "
                           "V_j moved by alpha (F_j - F_k), V_k by (1-alpha) (F_k - F_j); where the moved "
                           "displacements differ by more than occlusion_mm, the most weighted viseme (equal "
                           "weights: the front surface) instead of the blend"},
            inputs={"library": library.provenance[0].get("inputs") if library.provenance else None,
                    "audio": file_digest(audio) if isinstance(audio, (str, os.PathLike)) else "array"},
            run={"audio": str(Path(audio).resolve())} if isinstance(audio, (str, os.PathLike)) else None,
            frames=len(weights), visemes=len(timeline.visemes),
        )  # fmt: skip
    clock["write"] += time.perf_counter() - t0
    clock["total"] = time.perf_counter() - started
    if timings is not None:
        timings.update(clock)
    return video


def _viseme_items(segments: Any) -> list[tuple[int, float, float]]:
    vis: Sequence[Any]
    if hasattr(segments, "visemes"):
        vis = segments.visemes
    elif isinstance(segments, Mapping):
        vis = segments.get("visemes") or []
    else:
        vis = list(segments) if segments is not None else []
    if not vis:
        raise ValueError("segments: no visemes (empty segments); nothing to synthesise")
    out = []
    prev_end = -math.inf
    for n, v in enumerate(vis):
        try:
            i, s, e = int(v["viseme"]), float(v["start"]), float(v["end"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"segments: viseme {n} is not a {{'viseme', 'start', 'end'}} dict: {v!r}") from None
        if not (0 <= i < NUM_VISEMES):
            raise ValueError(f"segments: viseme {n} has index {i}, expected 0..{NUM_VISEMES - 1}")
        if not (math.isfinite(s) and math.isfinite(e) and e > s):
            raise ValueError(f"segments: viseme {n} is empty or not finite ([{s}, {e}])")
        if s < prev_end - 1e-9:
            raise ValueError(f"segments: viseme {n} starts at {s} before the previous one ends ({prev_end})")
        prev_end = e
        out.append((i, s, e))
    return out


def _audio(audio: Any, rate: float | None) -> tuple[NDArray[np.float32], float]:
    if isinstance(audio, (str, os.PathLike)):
        from .audio import read_wav

        samples, sr = read_wav(audio)
        return np.asarray(samples, np.float32), float(sr)
    if rate is None:
        raise ValueError("rate: required when audio is an array of samples")
    return np.asarray(audio, np.float32), float(rate)
