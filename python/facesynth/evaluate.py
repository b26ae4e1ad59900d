"""Held-out evaluation of synthesis against the virtual rig's truth (paper §4.2, §5).

A viseme library made from one capture of a person synthesises another sentence that the rig
also captured; the synthesised frames are compared with that capture's ``truth/`` (true maps
in the person's reference frame, on the truth ellipsoid's grid):

- **lip vertex error** (VOCA, FaceFormer): per frame the largest L2 distance over the lip
  region between synthesised and true surface points, averaged over frames (mm). The maps
  share no vertices, so a point's counterpart is the nearest point of the other surface
  (both ways: true lip points to the synthesised surface and synthesised lip points to the
  true surface; the larger of the two maxima counts). With true and synthesised maps on the
  same rays this is a point-to-point distance whose sampling error is below half the grid
  spacing (about 1 mm at 128 x 128). The region is a set of rays, not of lip vertices: where
  the mouth is open it sees the teeth and the cavity, and the synthesised-to-true half counts
  any surface made up between the lips, which a vertex error over true lip vertices would
  not see. On the rig's held-out sentence (library from the truth, 128 x 128) that half sets
  the largest error of the blends (the literal equations 6-9 and the cross-dissolve) in 55 of
  71 frames; the true-to-synthesised half alone gives 6.1 mm (literal), 6.0 mm
  (cross-dissolve) and 3.8 mm (nearest viseme). The default synthesis does not blend
  surfaces that do not correspond (see :mod:`facesynth.synthesis`), so it makes up no such
  surface.
- ``lve_squared`` (CodeTalker, FaceDiffuser): the same with squared distances, mm².
- ``lve_centred``: each frame's synthesised surface is first translated by the mean offset
  of its lip points to the true surface (a translation-only ICP of the lips), so an offset
  of the whole mouth does not count, only its shape (the mean-removed reading of the lip
  error; with vertex correspondences it is the error after subtracting each frame's mean
  lip offset).
- ``lip_mean``: the mean (not maximum) of those distances, mm.
- ``psnr``: mouth-region PSNR of the texture (linear RGB, peak 1), dB, after a per-channel
  gain and offset fitted on a ring about the mouth (camera colour versus albedo).
- ``sharpness``: mean squared Laplacian of the luminance in the mouth, synthesised over true
  (1 is as sharp as the truth). It is dominated by the rig's pixel-scale skin detail, so it
  measures resampling more than ghosting: on the rig's mouth a bilinear shift of the truth by
  (0.5, 0.5) px scores 0.17 and by (0.25, 0.25) px 0.34, while a 50/50 double image 3 px
  apart scores 0.51. Any method that warps (eqs. 7-8) pays for its sub-pixel bilinear samples
  here, whether or not it ghosts.
- ``sharpness_log``: the same ratio on the Laplacian of a Gaussian (sigma
  :data:`LOG_SIGMA` = 1.5 px), the scale of the lips' edges and lines rather than of pixel
  noise: the (0.5, 0.5) px shift scores 0.80, the 3 px double image 0.27, a 2 px one 0.46.

The lip region is the truth grid's pixels whose neutral surface lies on the lips (within
the mouth's width plus 3 mm of the stomion, 10 mm above to 14 mm below it); the mouth
region extends that by 7 mm sideways and about 10 mm up and down. Both come from the
rig's person model (its stomion and mouth width), never from the maps under test.

**A library from a built capture** (:func:`facesynth.build_video` and the rest of the
pipeline) cannot see inside the mouth: the stereo units find no surface between open lips,
and the filter closes such holes smoothly. Where the true mouth is open, its teeth and
cavity (20-40 mm behind the lips) are then far from the synthesised surface, which sets the
largest lip error of every method alike (about 40 mm in open-mouth frames of the demo); the
lip mean and the oracle library of :func:`truth_library` (the true maps, which see the mouth's
inside) compare the methods. Built textures are also much blurrier than the rig's albedo (the
cameras see the skin's pores at well under a pixel), so their sharpness ratios are small.

Frames are paired by time (synthesised frame n at n / fps with the truth frame nearest it);
:attr:`MethodScore.best_shift` reports the frame shift that would minimise the lip error (on the truth grid), a
check of the timing of the alignment against the rig's phone timeline.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .ellipsoid import Ellipsoid
from .library import VisemeLibrary

__all__ = [
    "HeldoutReport",
    "MethodScore",
    "Regions",
    "evaluate_heldout",
    "mouth_regions",
    "score_frames",
    "truth_library",
]

METRICS = ("lve", "lve_squared", "lve_centred", "lip_mean", "psnr", "sharpness", "sharpness_log")
#: Scale (px) of the Laplacian of Gaussian of ``sharpness_log``.
LOG_SIGMA = 1.5
_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


@dataclass(frozen=True)
class Regions:
    """Lip and mouth regions on the truth grid, (H, W) bool each."""

    lip: NDArray[np.bool_]
    mouth: NDArray[np.bool_]


def mouth_regions(
    capture: str | os.PathLike[str],
    *,
    lip_margin: float = 3.0,
    lip_above: float = 10.0,
    lip_below: float = 14.0,
    mouth_margin: float = 10.0,
    mouth_above: float = 20.0,
    mouth_below: float = 25.0,
) -> Regions:
    """The lip and mouth regions of a simulated capture's truth grid, from its person model.

    A truth pixel belongs to the lip region when the person's neutral surface along its ray
    lies within ``mouth_width / 2 + lip_margin`` mm of the stomion sideways and between
    ``lip_below`` mm below and ``lip_above`` mm above it (the mouth region likewise, wider).

    Parameters
    ----------
    capture : path
        A folder written by :func:`facesynth.rig.simulate`.
    lip_margin, lip_above, lip_below, mouth_margin, mouth_above, mouth_below : float
        The regions' extents in mm (reference frame: x ear to ear, y up).

    Returns
    -------
    Regions

    Raises
    ------
    ValueError
        If ``capture`` is not a simulated capture, or a region is empty.

    Examples
    --------
    >>> reg = mouth_regions("test")  # doctest: +SKIP
    >>> bool((reg.lip <= reg.mouth).all())  # doctest: +SKIP
    True
    """
    from .rig.person import FrameState
    from .rig.simulate import CaptureTruth

    truth = CaptureTruth(capture)
    e, shape = truth.video.ellipsoid, truth.video.shape
    person = truth.person
    D = person.truth(FrameState(), e, shape).displacement.astype(np.float64)
    P = e.centre + D[..., None] * e.rays(shape).astype(np.float64)
    stomion = np.asarray(person.shape.lm.stomion, dtype=np.float64)
    half = float(person.Lc)
    dx, dy = np.abs(P[..., 0] - stomion[0]), P[..., 1] - stomion[1]
    finite = np.isfinite(D)
    with np.errstate(invalid="ignore"):
        lip = finite & (dx <= half + lip_margin) & (dy <= lip_above) & (dy >= -lip_below)
        mouth = finite & (dx <= half + mouth_margin) & (dy <= mouth_above) & (dy >= -mouth_below)
    if not lip.any() or not mouth.any():
        raise ValueError(f"{capture}: the lip or mouth region is empty on the truth grid {shape}")
    return Regions(lip=lip, mouth=mouth | lip)


@dataclass
class MethodScore:
    """One method's scores: the means over frames, and per-frame arrays."""

    method: str
    lve: float
    lve_squared: float
    lve_centred: float
    lip_mean: float
    psnr: float
    sharpness: float
    sharpness_log: float
    frames: int
    #: Frame shift of the truth that minimises the lip error (same grid only; else None).
    best_shift: int | None
    per_frame: dict[str, NDArray[np.float64]] = field(default_factory=dict, repr=False)

    def as_dict(self) -> dict[str, float | int | str | None]:
        return {"method": self.method, **{m: float(getattr(self, m)) for m in METRICS},
                "frames": self.frames, "best_shift": self.best_shift}  # fmt: skip


@dataclass
class HeldoutReport:
    """Scores of several methods on one held-out utterance (same run, same frames)."""

    scores: dict[str, MethodScore]
    settings: dict[str, Any]

    def __getitem__(self, method: str) -> MethodScore:
        return self.scores[method]

    def table(self) -> str:
        """A markdown table: one row per method."""
        head = ("method", "LVE mm", "LVE² mm²", "LVE centred mm", "lip mean mm", "mouth PSNR dB",
                "sharpness", "sharpness LoG", "best shift")  # fmt: skip
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for s in self.scores.values():
            lines.append(f"| {s.method} | {s.lve:.2f} | {s.lve_squared:.1f} | {s.lve_centred:.2f} | "
                         f"{s.lip_mean:.2f} | {s.psnr:.2f} | {s.sharpness:.3f} | {s.sharpness_log:.3f} | "
                         f"{'n/a' if s.best_shift is None else format(s.best_shift, '+d')} |")  # fmt: skip
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {"settings": self.settings, "scores": [s.as_dict() for s in self.scores.values()]}


# ------------------------------------------------------------------------------ scoring


class _Truth:
    """The held-out truth frames and everything fixed over a run."""

    def __init__(self, capture: Path, regions: Regions) -> None:
        from .video import Video3D

        self.video = Video3D.load(capture / "truth")
        self.ellipsoid = self.video.ellipsoid
        self.shape = self.video.shape
        self.times = np.asarray(self.video.times, dtype=np.float64)
        n = len(self.video)
        self.D = np.stack([self.video.displacement(i) for i in range(n)])
        self.T = np.stack([self.video.texture(i) for i in range(n)])
        self.regions = regions
        rays = self.ellipsoid.rays(self.shape).astype(np.float64)
        self.rays = rays
        # Truth points matched against: the mouth region and a band around it.
        self.wide = _dilate(regions.mouth, 4)
        # The colour fit's ring about the mouth, and where textures are compared.
        self.around = _dilate(regions.mouth, 12)
        self.ring = self.around & ~_dilate(regions.mouth, 3) & (self.video.confidence(0) > 0)
        self.points = [self.ellipsoid.centre + self.D[i][..., None] * rays for i in range(n)]


def _dilate(mask: NDArray[np.bool_], r: int) -> NDArray[np.bool_]:
    import cv2

    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), k).astype(bool)


def _erode(mask: NDArray[np.bool_], r: int) -> NDArray[np.bool_]:
    import cv2

    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    return cv2.erode(mask.astype(np.uint8), k).astype(bool)


def _lip_distances(S: NDArray[np.float64], s_lip: NDArray[np.bool_], Q: NDArray[np.float64],
                   q_lip: NDArray[np.bool_], centred: bool) -> NDArray[np.float64]:  # fmt: skip
    """Nearest-surface distances of the lip points of both sets (S: synthesised, Q: true).

    ``centred``: S is first translated by the mean offset of its lip points to their
    nearest true points (three rounds, a translation-only ICP of the lips).
    """
    from scipy.spatial import cKDTree  # type: ignore[import-untyped]

    S_lip, Q_lip = S[s_lip], Q[q_lip]
    if len(S_lip) == 0 or len(Q_lip) == 0:
        return np.array([np.nan])
    tree_q = cKDTree(Q)
    if centred:
        offset = np.zeros(3)
        for _ in range(3):
            _, idx = tree_q.query(S_lip + offset)
            offset += (Q[idx] - (S_lip + offset)).mean(axis=0)
        S, S_lip = S + offset, S_lip + offset
    d1, _ = cKDTree(S).query(Q_lip)
    d2, _ = tree_q.query(S_lip)
    return np.concatenate([d1, d2])


def _colour_fit(synth: NDArray[np.float32], truth: NDArray[np.float32], mask: NDArray[np.bool_]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-channel gain and offset taking synthesised colour to the truth's (least squares)."""
    gain, offset = np.ones(3), np.zeros(3)
    s = synth[:, mask].reshape(-1, 3).astype(np.float64)
    t = truth[:, mask].reshape(-1, 3).astype(np.float64)
    ok = np.all(np.isfinite(s), axis=1) & np.all(np.isfinite(t), axis=1)
    s, t = s[ok], t[ok]
    if len(s) < 10:
        return gain, offset
    for c in range(3):
        A = np.stack([s[:, c], np.ones(len(s))], axis=1)
        (g, o), *_ = np.linalg.lstsq(A, t[:, c], rcond=None)
        gain[c], offset[c] = g, o
    return gain, offset


def _laplacian_energy(T: NDArray[np.float32], mask: NDArray[np.bool_], sigma: float = 0.0) -> float:
    """Mean squared Laplacian of the luminance over ``mask`` (of a Gaussian of ``sigma`` px
    first when ``sigma > 0``), away from missing data by the filter's reach."""
    import cv2

    total, count = 0.0, 0
    reach = 1 + (int(math.ceil(2 * sigma)) if sigma > 0 else 0)
    for t in T:
        lum = np.nan_to_num(t @ _LUMA, nan=0.0).astype(np.float32)
        valid = _erode(np.isfinite(t).all(axis=-1) & mask, reach)
        if sigma > 0:
            lum = cv2.GaussianBlur(lum, (0, 0), sigma)
        lap = cv2.Laplacian(lum, cv2.CV_32F, ksize=1)
        total += float(np.sum(lap[valid].astype(np.float64) ** 2))
        count += int(valid.sum())
    return total / max(count, 1)


def score_frames(
    D: NDArray[np.float32],
    T: NDArray[np.float32],
    times: NDArray[np.float64],
    *,
    ellipsoid: Ellipsoid,
    truth: Any,
    to_reference: NDArray[np.float64] | None = None,
    method: str = "",
    colour: bool = True,
    max_shift: int = 3,
) -> MethodScore:
    """Scores synthesised frames against a held-out truth (see the module notes).

    Parameters
    ----------
    D : ndarray, float32, shape (N, H, W)
        Synthesised displacement maps (mm, NaN for no data).
    T : ndarray, float32, shape (N, H, W, 3)
        Synthesised textures.
    times : ndarray, shape (N,)
        Their times in seconds.
    ellipsoid : Ellipsoid
        The synthesised maps' ellipsoid.
    truth : path or internal truth
        A capture folder (with ``truth/``) or the object :func:`evaluate_heldout` shares.
    to_reference : ndarray, shape (4, 4), optional
        Rigid map frame -> truth reference frame; default identity.
    method : str
        A name for the report.
    colour : bool
        Fit a per-channel gain and offset outside the mouth before the PSNR.
    max_shift : int
        Frame shifts tried for :attr:`MethodScore.best_shift`.

    Returns
    -------
    MethodScore

    Raises
    ------
    ValueError
        On mismatched shapes, or if no synthesised frame falls on a truth frame.

    Examples
    --------
    >>> truth = facesynth.Video3D.load("test/truth")  # doctest: +SKIP
    >>> D = np.stack([truth.displacement(i) for i in range(len(truth))])  # doctest: +SKIP
    >>> T = np.stack([truth.texture(i) for i in range(len(truth))])  # doctest: +SKIP
    >>> score_frames(D, T, truth.times, ellipsoid=truth.ellipsoid, truth="test").lve  # doctest: +SKIP
    0.0
    """

    if not isinstance(truth, _Truth):
        cap = Path(truth)
        truth = _Truth(cap, mouth_regions(cap))
    D = np.asarray(D, np.float32)
    T = np.asarray(T, np.float32)
    if D.ndim != 3 or T.shape != D.shape + (3,) or len(times) != len(D):
        raise ValueError(f"D, T, times: expected (N, H, W), (N, H, W, 3), (N,), got {D.shape}, {T.shape}, {len(times)}")
    pose = np.eye(4) if to_reference is None else np.asarray(to_reference, np.float64)
    e_ref = ellipsoid.transformed(pose)
    shape = (int(D.shape[1]), int(D.shape[2]))
    same_grid = shape == truth.shape and _same(e_ref, truth.ellipsoid)
    rays = e_ref.rays(shape).astype(np.float64)
    reg = truth.regions
    # Truth frame of each synthesised frame: the nearest in time.
    nearest = np.clip(np.searchsorted(truth.times, times), 0, len(truth.times) - 1)
    prev = np.clip(nearest - 1, 0, len(truth.times) - 1)
    closer = np.abs(truth.times[prev] - times) <= np.abs(truth.times[nearest] - times)
    pair = np.where(closer, prev, nearest)
    keep = np.abs(truth.times[pair] - times) <= 0.5 / max(1e-9, _fps(truth.times))
    frames = np.flatnonzero(keep)
    if frames.size == 0:
        raise ValueError("times: no synthesised frame falls on a truth frame")

    def synth_on_truth(f: int) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_], NDArray[np.float32]]:
        """Synthesised points (M, 3), which are lip / matchable, and the texture on the truth grid."""
        S = e_ref.centre + D[f][..., None] * rays
        if same_grid:
            lip, wide, tex = reg.lip, truth.wide, T[f]
        else:
            flat = S.reshape(-1, 3)
            ok = np.isfinite(flat).all(axis=1) & near.ravel()
            proj = np.full((len(flat), 3), np.nan)
            if ok.any():
                proj[ok] = truth.ellipsoid.project(flat[ok], truth.shape)
            col, row = np.rint(proj[:, 0]), np.rint(proj[:, 1])
            inside = ok & (col >= 0) & (col < truth.shape[1]) & (row >= 0) & (row < truth.shape[0])
            ci, ri = np.where(inside, col, 0).astype(np.intp), np.where(inside, row, 0).astype(np.intp)
            lip = (inside & reg.lip[ri, ci]).reshape(shape)
            wide = (inside & truth.wide[ri, ci]).reshape(shape)
            tex = _texture_on_truth(T[f], e_ref, np.where(truth.around[..., None], truth.points[pair[f]], np.nan), shape)
        return S, lip, wide, tex

    if not same_grid:
        # The synthesised pixels that can fall near the mouth: those whose rays pass within
        # a margin of the truth's mouth band in the first frame (a bounding box).
        first = truth.points[pair[frames[0]]][truth.wide]
        first = first[np.isfinite(first).all(axis=1)]
        cr = e_ref.project(first, shape)
        c0, c1 = np.floor(cr[:, 0].min()) - 12, np.ceil(cr[:, 0].max()) + 12
        r0, r1 = np.floor(cr[:, 1].min()) - 12, np.ceil(cr[:, 1].max()) + 12
        yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
        near = (xx >= c0) & (xx <= c1) & (yy >= r0) & (yy <= r1)

    lve, lve_c, lip_mean = [], [], []
    tex_s, tex_t = [], []
    cache: dict[int, tuple[Any, ...]] = {}
    for f in frames:
        S, s_lip, s_wide, tex = synth_on_truth(int(f))
        cache[int(f)] = (S, s_lip, s_wide)
        Q = truth.points[pair[f]]
        q_ok = np.isfinite(Q).all(axis=-1)
        s_ok = np.isfinite(S).all(axis=-1)
        s_sel, q_sel = s_wide & s_ok, truth.wide & q_ok
        d = _lip_distances(S[s_sel], s_lip[s_sel], Q[q_sel], reg.lip[q_sel], centred=False)
        dc = _lip_distances(S[s_sel], s_lip[s_sel], Q[q_sel], reg.lip[q_sel], centred=True)
        lve.append(float(np.nanmax(d)))
        lve_c.append(float(np.nanmax(dc)))
        lip_mean.append(float(np.nanmean(d)))
        tex_s.append(tex)
        tex_t.append(truth.T[pair[f]])
    Ts, Tt = np.stack(tex_s), np.stack(tex_t)
    if colour:
        gain, offset = _colour_fit(Ts, Tt, truth.ring)
        Ts = (Ts * gain + offset).astype(np.float32)
    mouth = reg.mouth
    err = (Ts - Tt)[:, mouth]
    mse = float(np.nanmean(err.astype(np.float64) ** 2))
    psnr = 10 * math.log10(1.0 / max(mse, 1e-12))
    sharp = _laplacian_energy(Ts, mouth) / max(_laplacian_energy(Tt, mouth), 1e-20)
    sharp_log = _laplacian_energy(Ts, mouth, LOG_SIGMA) / max(_laplacian_energy(Tt, mouth, LOG_SIGMA), 1e-20)

    # Timing check: the lip error at small frame shifts (along-ray error: cheap).
    best: int | None = None
    best_err = math.inf
    if same_grid:
        for s in range(-max_shift, max_shift + 1):
            q = np.clip(pair[frames] + s, 0, len(truth.times) - 1)
            diff = np.abs(D[frames][:, reg.lip] - truth.D[q][:, reg.lip])
            e = float(np.nanmean(diff))
            if e < best_err - 1e-9:
                best, best_err = s, e
    lve_a = np.array(lve)
    return MethodScore(
        method=method,
        lve=float(np.mean(lve_a)),
        lve_squared=float(np.mean(lve_a**2)),
        lve_centred=float(np.mean(lve_c)),
        lip_mean=float(np.mean(lip_mean)),
        psnr=psnr,
        sharpness=float(sharp),
        sharpness_log=float(sharp_log),
        frames=int(frames.size),
        best_shift=best,
        per_frame={"lve": lve_a, "lve_centred": np.array(lve_c), "lip_mean": np.array(lip_mean),
                   "truth_frame": pair[frames].astype(np.float64)},  # fmt: skip
    )


def _fps(times: NDArray[np.float64]) -> float:
    return 1.0 / float(np.median(np.diff(times))) if len(times) > 1 else 25.0


def _same(a: Ellipsoid, b: Ellipsoid) -> bool:
    return bool(np.allclose(a.packed(), b.packed(), atol=1e-6) and np.allclose(a.extent_radians, b.extent_radians))


def _texture_on_truth(T: NDArray[np.float32], e_ref: Ellipsoid, Q: NDArray[np.float64], shape: tuple[int, int]) -> NDArray[np.float32]:
    """The synthesised texture where the synthesised map's rays through the true points meet
    its surface (Lanczos-4 resampling), on the truth grid."""
    import cv2

    h, w = Q.shape[:2]
    flat = Q.reshape(-1, 3)
    ok = np.isfinite(flat).all(axis=1)
    mx = np.full(len(flat), -1.0, np.float32)
    my = np.full(len(flat), -1.0, np.float32)
    if ok.any():
        proj = e_ref.project(flat[ok], shape)
        mx[ok], my[ok] = proj[:, 0], proj[:, 1]
    valid = np.asarray(np.isfinite(T).all(axis=-1), dtype=np.float32)
    src: NDArray[np.float32] = np.nan_to_num(T, nan=0.0).astype(np.float32)
    out = cv2.remap(src, mx.reshape(h, w), my.reshape(h, w), cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    cover = cv2.remap(valid, mx.reshape(h, w), my.reshape(h, w), cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    out[(cover < 0.999) | ~ok.reshape(h, w)] = np.nan
    return out.astype(np.float32)


# ------------------------------------------------------------------------------ the run


def truth_library(
    capture: str | os.PathLike[str],
    *,
    flows: str = "hybrid",
    choice: str = "middle",
    flow_options: Mapping[str, Any] | None = None,
) -> VisemeLibrary:
    """A viseme library from a capture's truth: the true maps and the rig's phone timeline.

    It isolates synthesis from capture, registration, filtering and alignment errors (an
    oracle front end), for diagnosis; :func:`evaluate_heldout` also takes any library.

    Parameters
    ----------
    capture : path
        A folder written by :func:`facesynth.rig.simulate`.
    flows : {"hybrid", "true"}
        F_i0 by :func:`facesynth.hybrid_flow` (``flow_options``, default
        :data:`facesynth.library.LIBRARY_FLOW`), or the rig's true flow (an upper bound of
        what flow can give; NaN where material is hidden is filled by normalised Gaussian
        smoothing).
    choice : {"middle", "strongest"}
        See :meth:`VisemeLibrary.from_video`.

    Returns
    -------
    VisemeLibrary

    Raises
    ------
    ValueError
        If ``flows`` is neither "hybrid" nor "true", or the capture has no truth.

    Examples
    --------
    >>> lib = truth_library("train", flows="true")  # doctest: +SKIP
    >>> lib.missing  # doctest: +SKIP
    []
    """
    from .segment import Segments
    from .video import Video3D

    root = Path(capture)
    if flows not in ("hybrid", "true"):
        raise ValueError(f'flows: expected "hybrid" or "true", got {flows!r}')
    video = Video3D.load(root / "truth")
    phones = json.loads((root / "truth" / "phones.json").read_text())["phones"]
    segments = Segments(phones=[{k: p[k] for k in ("phone", "start", "end")} for p in phones])
    if flows == "hybrid":
        return VisemeLibrary.from_video(video, segments=segments, choice=choice, flow_options=flow_options)
    lib = VisemeLibrary.from_video(video, segments=segments, choice=choice, flow_options={"levels": 1, "fraction": 0.01})
    from .rig.simulate import CaptureTruth

    ct = CaptureTruth(root)
    F = np.zeros_like(lib.flow)
    f0 = int(lib.sources[0]["frame"])  # type: ignore[arg-type]
    done: dict[int, NDArray[np.float32]] = {}
    for i, src in enumerate(lib.sources):
        fb = src.get("fallback")
        origin = int(fb["from"]) if fb else i
        if origin == 0:
            continue
        if origin not in done:
            done[origin] = _fill_nan(ct.flow(int(lib.sources[origin]["frame"]), f0))  # type: ignore[arg-type]
        F[i] = done[origin]
    return VisemeLibrary(lib.displacement, lib.confidence, lib.texture, F, ellipsoid=lib.ellipsoid,
                         sources=lib.sources, provenance=lib.provenance + [{"stage": "library", "flows": "true (rig)"}])  # fmt: skip


def _fill_nan(flow: NDArray[np.float32], sigma: float = 4.0) -> NDArray[np.float32]:
    import cv2

    m = np.asarray(np.isfinite(flow).all(axis=-1), dtype=np.float32)
    f: NDArray[np.float32] = np.nan_to_num(flow, nan=0.0).astype(np.float32)
    out = f.copy()
    s = sigma
    while True:
        num = cv2.GaussianBlur(f * m[..., None], (0, 0), s)
        den = cv2.GaussianBlur(m, (0, 0), s)[..., None]
        fill = np.where(den > 1e-4, num / np.maximum(den, 1e-12), 0.0)
        hole = m < 0.5
        out[hole] = fill[hole]
        if (den[..., 0][hole] > 1e-4).all() or s > 4 * max(flow.shape):
            return out.astype(np.float32)
        s *= 4


def evaluate_heldout(
    library: VisemeLibrary | str | os.PathLike[str],
    capture: str | os.PathLike[str],
    *,
    methods: Sequence[str] | Mapping[str, Mapping[str, Any]] = ("paper", "crossfade", "nearest"),
    segments: Any = "align",
    to_reference: NDArray[np.float64] | str | os.PathLike[str] | None = None,
    fps: float = 25.0,
    lead: str = "hold",
    warp: str = "backward",
    colour: bool = True,
    regions: Regions | None = None,
) -> HeldoutReport:
    """Synthesises a held-out capture's sentence with ``library`` and scores each method.

    Parameters
    ----------
    library : VisemeLibrary or path
        Made from another capture of the same person.
    capture : path
        The held-out capture (its ``audio.wav``, ``transcript.txt`` and ``truth/``).
    methods : sequence of str, or mapping name -> options
        Methods of :func:`facesynth.synthesize` to compare (same timeline, same frames), or
        named variants: ``{"paper, literal": {"method": "paper", "occlusion": None}}``
        (options ``method``, ``edge``, ``occlusion`` of :func:`facesynth.synthesis.synthesize_maps`;
        unset options take the defaults of :func:`facesynth.synthesize`, so "crossfade" is the
        plain cross-dissolve unless given an ``occlusion``).
    segments : "align", "truth" or Segments
        The new sentence's viseme timing: aligned from its audio and transcript (what a user
        gets), the rig's true phone timeline, or given.
    to_reference : ndarray (4, 4), path or None
        The library's map frame -> the truth's reference frame. A path is the library's
        source capture: its ``truth/poses.npy`` frame 0 (the frame registration keeps).
        None: identity (a library from :func:`truth_library`).
    fps, lead : optional
        As :func:`facesynth.synthesize`.
    warp : {"backward", "forward"}
        For the methods that warp.
    colour : bool
        Per-channel colour fit before the PSNR (see the module notes).
    regions : Regions, optional
        Default :func:`mouth_regions` of ``capture``.

    Returns
    -------
    HeldoutReport

    Raises
    ------
    ValueError
        On an unknown method or option, or segments that are not "align", "truth" or Segments.

    Examples
    --------
    >>> from facesynth.rig import PAPER_SENTENCE, simulate
    >>> simulate("train", seed=3, text=PAPER_SENTENCE)  # doctest: +SKIP
    >>> simulate("test", seed=3, text="The birch canoe slid on the smooth planks.")  # doctest: +SKIP
    >>> report = evaluate_heldout(truth_library("train"), "test")  # doctest: +SKIP
    >>> print(report.table())  # doctest: +SKIP
    """
    from .segment import Segments, align_speech
    from .synthesis import frame_weights, synthesize_maps, viseme_timeline

    if not isinstance(library, VisemeLibrary):
        library = VisemeLibrary.load(library)
    cap = Path(capture)
    if isinstance(to_reference, (str, os.PathLike)):
        to_reference = np.load(Path(to_reference) / "truth" / "poses.npy")[0]
    if isinstance(segments, str):
        if segments == "truth":
            phones = json.loads((cap / "truth" / "phones.json").read_text())["phones"]
            segments = Segments(phones=[{k: p[k] for k in ("phone", "start", "end")} for p in phones])
        elif segments == "align":
            from .audio import read_wav

            samples, sr = read_wav(cap / "audio.wav")
            text = (cap / "transcript.txt").read_text().strip() if (cap / "transcript.txt").is_file() else None
            segments = align_speech(samples, text, rate=sr)
        else:
            raise ValueError(f'segments: expected "align", "truth" or Segments, got {segments!r}')
    truth = _Truth(cap, regions or mouth_regions(cap))
    timeline = viseme_timeline(segments, fps=fps, lead=lead)
    variants: dict[str, dict[str, Any]] = (
        {str(k): dict(v) for k, v in methods.items()} if isinstance(methods, Mapping) else {m: {"method": m} for m in methods}
    )
    scores: dict[str, MethodScore] = {}
    for name, opts in variants.items():
        m = str(opts.pop("method", name))
        unknown = set(opts) - {"edge", "occlusion"}
        if unknown:
            raise ValueError(f"methods[{name!r}]: unknown options {sorted(unknown)}")
        w = frame_weights(timeline, m)
        mode = "none" if m in ("nearest", "crossfade") else warp
        if mode == "none":
            opts.setdefault("occlusion", None)
        maps = synthesize_maps(library, w, warp=mode, **opts)
        scores[name] = score_frames(maps["D"], maps["T"], timeline.times, ellipsoid=library.ellipsoid, truth=truth,
                                    to_reference=None if to_reference is None else np.asarray(to_reference),
                                    method=name, colour=colour)  # fmt: skip
    settings = {"capture": str(cap), "segments": getattr(segments, "method", "given"), "fps": fps, "lead": lead,
                "warp": warp, "frames": len(timeline.times), "truth_frames": len(truth.times)}  # fmt: skip
    return HeldoutReport(scores=scores, settings=settings)
