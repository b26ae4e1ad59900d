"""The model's own truth: displacement, texture and material maps, and the true flow.

Everything here is computed from the rig's model (:class:`~facesynth.rig.person.Person`),
never through the project's mapping or flow kernels:

- for every pixel ray ``c + t v`` of a target :class:`~facesynth.Ellipsoid` (in the head
  frame, any centre near the head's), the outermost intersection with each layer: the skin
  by a vectorised Newton solve in material coordinates of ``X_t(m) on the ray`` (``X_t`` the
  forward warp), per sheet of the lip and lid cuts; eyeballs, teeth, tongue and cavity in
  closed form (spheres, elliptic cylinders, an ellipsoid);
- ``D`` is the largest ``t`` found, the texture the albedo of that point, the material its
  coordinate on its layer;
- :func:`true_flow` moves the material seen at each pixel of frame p with frame q's state
  and projects it back with :meth:`Ellipsoid.project`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .person import CAVITY, EYEBALL, LOWER_TEETH, SKIN, TONGUE, UPPER_TEETH, FrameState, Person, _apply
from .shape import LAT_MAX, LAT_MIN
from .texture import sample

if TYPE_CHECKING:
    from ..ellipsoid import Ellipsoid

F64 = NDArray[np.float64]
NO_LAYER = 255


@dataclass
class TruthMaps:
    """True maps of one frame on a target ellipsoid's grid.

    Attributes
    ----------
    displacement : ndarray, float32, (H, W)
        Distance (mm) from the ellipsoid's centre along each pixel's unit ray to the outermost
        surface of the posed model; NaN where the ray meets none.
    confidence : ndarray, float32, (H, W)
        1 where ``displacement`` is defined, 0 elsewhere.
    texture : ndarray, float32, (H, W, 3)
        Albedo (linear RGB) of the surface seen; 0 where none.
    material : ndarray, float32, (H, W, 2)
        The material coordinate seen, on its layer (NaN where none).
    layer : ndarray, uint8, (H, W)
        0 skin, 1 eyeball, 2 upper teeth, 3 lower teeth, 4 tongue, 5 cavity, 255 none.
    sheet : ndarray, uint8, (H, W)
        For skin pixels, the side of the lip/lid cuts the material lies on (0 upper, 1 lower).
    """

    displacement: NDArray[np.float32]
    confidence: NDArray[np.float32]
    texture: NDArray[np.float32]
    material: NDArray[np.float32]
    layer: NDArray[np.uint8]
    sheet: NDArray[np.uint8]


class _RayCache:
    """Per (person, ellipsoid, shape): the rays, the neutral skin hits, the static albedo."""

    def __init__(self, person: Person, ellipsoid: Ellipsoid, shape: tuple[int, int]) -> None:
        self.shape = shape
        rays = ellipsoid.rays(shape).reshape(-1, 3).astype(np.float64)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        self.d = rays
        self.c = np.asarray(ellipsoid.centre, dtype=np.float64)
        up = np.where(np.abs(rays[:, 1:2]) < 0.9, np.array([[0.0, 1.0, 0.0]]), np.array([[1.0, 0.0, 0.0]]))
        e1 = np.cross(up, rays)
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        self.e1 = e1
        self.e2 = np.cross(rays, e1)
        self.t_n, self.m_n, self.ok_n = _neutral_hits(person, self.c, rays)
        lon, lat = self.m_n[:, 0], self.m_n[:, 1]
        u, v, L = person._cut_coords(lon, lat, "mouth")
        mobile = (np.abs(u) < L + 70.0) & (v < 45.0)
        for which in ("eye_left", "eye_right"):
            ue, ve, _ = person._cut_coords(lon, lat, which)
            mobile |= (np.abs(ue) < 30.0) & (np.abs(ve - 4.0) < 26.0)
        self.active = np.nonzero(mobile & self.ok_n)[0]
        act = self.active
        self.d_act, self.e1_act, self.e2_act = rays[act], e1[act], self.e2[act]
        self.m_act = self.m_n[act]
        # the solves' starts on each sheet: the neutral hits, moved to the sheet's side of a cut
        self.start_act = (_onto_sheet(person, self.m_act, 0), _onto_sheet(person, self.m_act, 1))
        # pixels whose rays can meet the inner layers: through the mouth or an eye region
        lon_r, lat_r = _ref_angles(person, self.c[None, :] + 100.0 * rays)
        box = person.mouth_geometry["box"]
        pad = 0.06
        self.mouth_px = np.nonzero(
            (lon_r > box[0] - pad) & (lon_r < box[1] + pad) & (lat_r > box[2] - pad) & (lat_r < box[3] + pad)
        )[0]
        eye_px = np.zeros(len(rays), dtype=bool)
        for which in ("eye_left", "eye_right"):
            ue, ve, _ = person._cut_coords(lon_r, lat_r, which)
            eye_px |= (np.abs(ue) < 30.0) & (np.abs(ve) < 26.0)
        self.eye_px = np.nonzero(eye_px)[0]
        self.d_eye, self.d_mouth = rays[self.eye_px], rays[self.mouth_px]
        self.eye_t, self.eye_m = _eyeball_hits(person, self.c, self.d_eye)
        self.static_tex: NDArray[np.float32] | None = None
        self.changed = np.zeros(0, np.intp)


def _ref_angles(person: Person, pts: F64) -> tuple[F64, F64]:
    lon, lat, _ = person.shape.angles(pts)
    return lon, lat


def _neutral_hits(person: Person, c: F64, d: F64) -> tuple[F64, F64, NDArray[np.bool_]]:
    """Neutral skin hit along each ray: 1-D Newton on |P(t)| - r0(angles(P(t)))."""

    def f(t: F64, rays: F64) -> F64:
        P = c + t[:, None] * rays
        lon, lat, dist = person.shape.angles(P)
        return dist - person.r0(lon, lat)

    # a march inwards from just outside a first guess finds the outermost crossing
    lon0, lat0, _ = person.shape.angles(d)
    guess = person.r0(lon0, lat0) - d @ c
    found = np.zeros(len(d), dtype=bool)
    lo = np.zeros(len(d))
    hi = np.zeros(len(d))
    for offsets in (np.arange(30.0, -45.0, -3.0), None):
        todo = np.nonzero(~found)[0]
        if todo.size == 0:
            break
        steps = offsets if offsets is not None else np.arange(300.0, 10.0, -4.0)
        base = guess[todo] if offsets is not None else np.zeros(todo.size)
        prev = f(base + steps[0], d[todo])
        got = np.zeros(todo.size, dtype=bool)
        for a_, b_ in zip(steps[:-1], steps[1:]):
            cur = f(base + b_, d[todo])
            hit = (~got) & (prev > 0) & (cur <= 0)
            lo[todo[hit]] = base[hit] + b_
            hi[todo[hit]] = base[hit] + a_
            got |= hit
            prev = cur
            if got.all():
                break
        found[todo] = got
    # bisection then secant polish inside [lo, hi]
    a, b = lo.copy(), hi.copy()
    fa, fb = f(a, d), f(b, d)
    for _ in range(16):
        m = 0.5 * (a + b)
        fm = f(m, d)
        left = fm > 0  # outside: root is below m
        b = np.where(left, m, b)
        fb = np.where(left, fm, fb)
        a = np.where(left, a, m)
        fa = np.where(left, fa, fm)
    t = np.where(np.abs(fb - fa) > 1e-12, a - fa * (b - a) / (fb - fa), 0.5 * (a + b))
    P = c + t[:, None] * d
    lon, lat, _ = person.shape.angles(P)
    ok = found & (lat >= LAT_MIN) & (lat <= LAT_MAX)
    return t, np.stack([lon, lat], -1), ok


def _solve_skin(
    person: Person, state: FrameState, c: F64, d: F64, e1: F64, e2: F64, m0: F64, sheet: int, iters: int = 14
) -> tuple[F64, F64, NDArray[np.bool_]]:
    """Newton solve of ``X(m)`` on the rays (c, d): returns (t, material, converged).

    The same solve as :func:`_solve_skin_reference`, per ray in Rust
    (``facesynth._core.rig_solve_skin``, the warp of :meth:`Person.skin_points`).
    """
    from .. import _core

    if len(d) == 0:
        return np.zeros(0), np.zeros((0, 2)), np.zeros(0, dtype=bool)
    t, m, ok = _core.rig_solve_skin(
        *_skin_arguments(person, state, c, d, e1, e2, m0),
        sheet=int(sheet),
        iters=int(iters),
    )
    return t, m, ok


def _skin_arguments(person: Person, state: FrameState, c: F64, d: F64, e1: F64, e2: F64, m0: F64) -> tuple[Any, ...]:
    """The positional arguments the two Rust skin solves share."""
    f64 = np.float64
    return (person.packed_skin_cached(), person.table[2], skin_state(state), (float(c[0]), float(c[1]), float(c[2])),
            *(np.ascontiguousarray(a, dtype=f64) for a in (d, e1, e2, m0)))  # fmt: skip


def _solve_skin_grid(
    person: Person,
    state: FrameState,
    c: F64,
    d: F64,
    e1: F64,
    e2: F64,
    m0: F64,
    sheet: int,
    pixels: NDArray[np.intp],
    width: int,
    iters: int = 14,
) -> tuple[F64, F64, NDArray[np.bool_]]:
    """:func:`_solve_skin` for rays on the map's pixel grid (flat indices ``pixels``,
    increasing), coarse to fine: every 4th row and column solved cold from ``m0``, the rest
    warm from their solved neighbours (``facesynth._core.rig_solve_skin_lattice``). Still a
    function of the state alone; it lands on the cold solve's points to the solve's
    tolerance, with about a third of the warp evaluations."""
    from .. import _core

    if len(d) == 0:
        return np.zeros(0), np.zeros((0, 2)), np.zeros(0, dtype=bool)
    t, m, ok = _core.rig_solve_skin_lattice(
        *_skin_arguments(person, state, c, d, e1, e2, m0),
        np.ascontiguousarray(pixels, dtype=np.int64),
        width=int(width),
        sheet=int(sheet),
        iters=int(iters),
    )
    return t, m, ok


def skin_state(state: FrameState) -> F64:
    """The 10 numbers of a state the Rust skin kernels take: mouth parameters, blink."""
    return np.append(state.mouth.to_array(), state.blink).astype(np.float64)


def _solve_skin_reference(
    person: Person, state: FrameState, c: F64, d: F64, e1: F64, e2: F64, m0: F64, sheet: int, iters: int = 14
) -> tuple[F64, F64, NDArray[np.bool_]]:
    """Newton solve of ``X(m)`` on the rays (c, d) in numpy: (t, material, converged).

    Each step evaluates the warp once; the Jacobian (finite differences) is refreshed on the
    first two steps and every third one after (a chord method in between).
    """
    m = m0.copy()
    n = len(m)
    h = 1e-6
    J = np.zeros((n, 4))
    X_last = np.zeros((n, 3))
    prev_res = np.full(n, np.inf)
    todo = np.arange(n)

    def residual(idx: NDArray[np.intp], lon: F64, lat: F64) -> tuple[F64, F64, F64]:
        X = person.skin_points(lon, lat, sheet, state)
        rel = X - c
        return (rel * e1[idx]).sum(1), (rel * e2[idx]).sum(1), X

    for it in range(iters):
        if todo.size == 0:
            break
        mm = m[todo]
        R1, R2, X = residual(todo, mm[:, 0], mm[:, 1])
        X_last[todo] = X
        res = np.hypot(R1, R2)
        conv = res < 1e-4
        # rays with no solution on this sheet (between parted lips) stall: stop them early
        hopeless = (res > 2.0) if it >= 5 else np.zeros(len(res), dtype=bool)
        if it >= 4:
            hopeless |= res > 0.9 * prev_res[todo]
        prev_res[todo] = res
        keep = ~conv & ~hopeless
        todo, mm, R1, R2 = todo[keep], mm[keep], R1[keep], R2[keep]
        if todo.size == 0:
            break
        if it < 2 or it % 3 == 0:
            lon = np.concatenate([mm[:, 0] + h, mm[:, 0]])
            lat = np.concatenate([mm[:, 1], mm[:, 1] + h])
            idx2 = np.concatenate([todo, todo])
            a1, a2, _ = residual(idx2, lon, lat)
            k = len(todo)
            J[todo] = np.stack([(a1[:k] - R1) / h, (a1[k:] - R1) / h, (a2[:k] - R2) / h, (a2[k:] - R2) / h], -1)
        J11, J12, J21, J22 = J[todo].T
        det = J11 * J22 - J12 * J21
        det = np.where(np.abs(det) < 1e-9, 1e-9, det)
        dl = -(J22 * R1 - J12 * R2) / det
        db = -(-J21 * R1 + J11 * R2) / det
        scale = np.minimum(1.0, 0.08 / np.maximum(np.hypot(dl, db), 1e-15))
        mm[:, 0] += dl * scale
        mm[:, 1] += db * scale
        m[todo] = mm
    if todo.size:
        X_last[todo] = person.skin_points(m[todo, 0], m[todo, 1], sheet, state)
    rel = X_last - c
    t = (rel * d).sum(1)
    miss = np.hypot((rel * e1).sum(1), (rel * e2).sum(1))
    ok = (miss < 1e-3) & (t > 0)
    return t, m, ok


def _onto_sheet(person: Person, m: F64, sheet: int) -> F64:
    """Start points moved to the sheet's side of every cut they sit next to."""
    m = m.copy()
    for which in ("mouth", "eye_left", "eye_right"):
        u, v, L = person._cut_coords(m[:, 0], m[:, 1], which)
        ky = person.mouth_ky if which == "mouth" else person.eye_frames[1 if which == "eye_left" else -1][3]
        near = (np.abs(u) < L) & (np.abs(v) < 3.0)
        wrong = near & ((v < 0.05) if sheet == 0 else (v > -0.05))
        target = 0.3 if sheet == 0 else -0.3
        m[:, 1] = np.where(wrong, m[:, 1] + (target - v) / ky, m[:, 1])
    return m


def _eyeball_hits(person: Person, c: F64, d: F64, gaze: F64 | None = None) -> tuple[F64, F64]:
    """Outer hit with either eyeball: (t (NaN if none), material (side*10 + az, el))."""
    G = np.eye(3) if gaze is None else gaze
    t_best = np.full(len(d), np.nan)
    mat = np.full((len(d), 2), np.nan)
    R = person.eye_radius
    for side, centre in enumerate(person.eye_centres):
        oc = centre - c
        b = d @ oc
        disc = b * b - float(oc @ oc) + R * R
        t = b + np.sqrt(np.maximum(disc, 0.0))
        hit = disc > 0
        better = hit & ~(t_best >= t)
        q = ((c + t[:, None] * d - centre) / R) @ G
        az = np.arctan2(q[:, 0], q[:, 2])
        el = np.arcsin(np.clip(q[:, 1], -1, 1))
        t_best = np.where(better, t, t_best)
        mat[better] = np.stack([az + 10.0 * side, el], -1)[better]
    return t_best, mat


def _cylinder_hits(o: F64, d: F64, A: float, C: float, z0: float) -> tuple[F64, F64]:
    """Far intersection of rays with the elliptic cylinder x^2/A^2 + (z - z0)^2/C^2 = 1."""
    ox, oz = o[:, 0], o[:, 2] - z0
    dx, dz = d[:, 0], d[:, 2]
    qa = (dx / A) ** 2 + (dz / C) ** 2
    qb = 2 * (ox * dx / A**2 + oz * dz / C**2)
    qc = (ox / A) ** 2 + (oz / C) ** 2 - 1
    disc = qb * qb - 4 * qa * qc
    t = (-qb + np.sqrt(np.maximum(disc, 0.0))) / (2 * qa)
    return np.where(disc > 0, t, np.nan), o + t[:, None] * d


def _inner_hits(person: Person, state: FrameState, c: F64, d: F64) -> list[tuple[int, F64, F64]]:
    """(layer, t, material) of the mouth layers for rays (c, d); t NaN where invalid."""
    g = person.mouth_geometry
    out = []
    o = np.broadcast_to(c, d.shape)
    for layer, key, T in (
        (UPPER_TEETH, "upper", np.eye(4)),
        (LOWER_TEETH, "lower", person.jaw_rotation(state.mouth)),
    ):
        tg = g[key]
        Ti = np.linalg.inv(T)
        ol = _apply(Ti, o)
        dl = d @ Ti[:3, :3].T
        t, P = _cylinder_hits(ol, dl, tg["A"], tg["C"], tg["z0"])
        a = np.arctan2(P[:, 0] / tg["A"], (P[:, 2] - tg["z0"]) / tg["C"])
        b = P[:, 1] - tg["edge"]
        ok = np.isfinite(t) & (np.abs(a) <= 1.3) & ((b >= 0) & (b <= 16) if layer == UPPER_TEETH else (b <= 0) & (b >= -16))
        out.append((layer, np.where(ok, t, np.nan), np.stack([a, b], -1)))
    # tongue: an ellipsoid moved by the jaw and the tip
    tg = g["tongue"]
    T = person.tongue_motion(state.mouth)
    Ti = np.linalg.inv(T)
    ol = (_apply(Ti, o) - tg["centre"]) / tg["radii"]
    dl = (d @ Ti[:3, :3].T) / tg["radii"]
    qa = (dl * dl).sum(1)
    qb = 2 * (ol * dl).sum(1)
    qc = (ol * ol).sum(1) - 1
    disc = qb * qb - 4 * qa * qc
    t = (-qb + np.sqrt(np.maximum(disc, 0.0))) / (2 * qa)
    q = ol + t[:, None] * dl
    lon = np.arctan2(q[:, 0], q[:, 2])
    lat = np.arctan2(q[:, 1], np.hypot(q[:, 0], q[:, 2]))
    ok = (disc > 0) & (np.abs(lon) <= 1.7) & (lat >= -0.4) & (lat <= 1.5)
    out.append((TONGUE, np.where(ok, t, np.nan), np.stack([lon, lat], -1)))
    # cavity back wall: a sphere about the origin, within the mouth box
    Rc = g["cavity"]["radius"]
    b = -(d @ c)
    disc = b * b - float(c @ c) + Rc * Rc
    t = b + np.sqrt(np.maximum(disc, 0.0))
    lon, lat = _ref_angles(person, c + t[:, None] * d)
    box = g["box"]
    ok = (disc > 0) & (lon >= box[0] - 0.05) & (lon <= box[1] + 0.05) & (lat >= box[2] - 0.05) & (lat <= box[3] + 0.05)
    out.append((CAVITY, np.where(ok, t, np.nan), np.stack([lon, lat], -1)))
    return out


def _cache(person: Person, ellipsoid: Ellipsoid, shape: tuple[int, int]) -> _RayCache:
    from ..ellipsoid import _shape

    shape = _shape(shape)
    key = (ellipsoid.packed().tobytes(), tuple(ellipsoid.extent), shape)
    caches: dict[Any, _RayCache] = person.__dict__.setdefault("_truth_caches", {})
    hit = caches.get(key)
    if hit is None:
        if len(caches) >= 4:
            caches.pop(next(iter(caches)))
        hit = caches[key] = _RayCache(person, ellipsoid, shape)
    return hit


def truth_maps(person: Person, state: FrameState, ellipsoid: Ellipsoid, shape: tuple[int, int]) -> TruthMaps:
    """True maps of the posed model (head frame, reference pose) on ``ellipsoid``'s grid.

    Parameters
    ----------
    person : Person
    state : FrameState
    ellipsoid : facesynth.Ellipsoid
        In the head frame; its centre must lie inside the head.
    shape : tuple of 2 ints
        (H, W) of the maps.

    Returns
    -------
    TruthMaps

    Raises
    ------
    ValueError
        If ``shape`` is not a valid map size or ``state`` is not a FrameState.

    Examples
    --------
    >>> import numpy as np, facesynth
    >>> from facesynth.rig import Person, FrameState
    >>> p = Person.random(0)
    >>> e = facesynth.Ellipsoid([0, -20, 0], np.eye(3), [80, 110, 100])
    >>> t = truth_maps(p, FrameState(), e, (24, 32))
    >>> t.displacement.shape, bool(np.isfinite(t.displacement[12, 16]))
    ((24, 32), True)
    """
    if not isinstance(state, FrameState):
        raise ValueError(f"state: expected a FrameState, got {type(state).__name__}")
    if not isinstance(person, Person):
        raise ValueError(f"person: expected a Person, got {type(person).__name__}")
    rc = _cache(person, ellipsoid, shape)
    n = len(rc.d)
    best_t = np.where(rc.ok_n, rc.t_n, np.nan)
    mat = rc.m_n.copy()
    layer = np.where(rc.ok_n, SKIN, NO_LAYER).astype(np.uint8)
    sheet = np.zeros(n, np.uint8)
    act = rc.active
    if act.size:
        best_t[act] = np.nan
        layer[act] = NO_LAYER
        c, d, e1, e2, m_act = rc.c, rc.d_act, rc.e1_act, rc.e2_act, rc.m_act
        cand = []
        for s in (0, 1):
            if s == 0:
                # start from the neutral hit: the result is a function of the state alone
                t, m, ok = _solve_skin_grid(person, state, c, d, e1, e2, rc.start_act[0], s, act, rc.shape[1])
                ok &= person.sheet_valid(m[:, 0], m[:, 1], np.zeros(len(m), np.uint8))
                bad = ~np.isfinite(m[:, 0])
                if bad.any():
                    m[bad] = m_act[bad]
                cand.append((t, m, ok))
                continue
            # the lower sheet matters only where the upper failed or near a cut
            m_up, ok_up = cand[0][1], cand[0][2]
            u, v, L = person._cut_coords(m_up[:, 0], m_up[:, 1], "mouth")
            near = (np.abs(u) < L + 10.0) & (np.abs(v) < 30.0)
            for which in ("eye_left", "eye_right"):
                ue, ve, Le = person._cut_coords(m_up[:, 0], m_up[:, 1], which)
                near |= (np.abs(ue) < Le + 6.0) & (np.abs(ve) < 16.0)
            idx = np.nonzero(near | ~ok_up)[0]
            m0 = rc.start_act[1][idx]
            t, m, ok = _solve_skin_grid(person, state, c, d[idx], e1[idx], e2[idx], m0, s, act[idx], rc.shape[1])
            ok &= person.sheet_valid(m[:, 0], m[:, 1], np.ones(len(m), np.uint8))
            full_t = np.full(len(act), np.nan)
            full_m = m_act.copy()
            full_ok = np.zeros(len(act), dtype=bool)
            full_t[idx], full_ok[idx] = t, ok
            good = np.isfinite(m[:, 0])
            full_m[idx[good]] = m[good]
            cand.append((full_t, full_m, full_ok))
        bt = np.full(len(act), np.nan)
        bm = np.full((len(act), 2), np.nan)
        bs = np.zeros(len(act), np.uint8)
        for s, (t, m, ok) in enumerate(cand):
            better = ok & ~(bt >= t)
            bt = np.where(better, t, bt)
            bm[better] = m[better]
            bs[better] = s
        best_t[act] = bt
        mat[act] = bm
        sheet[act] = bs
        layer[act] = np.where(np.isfinite(bt), SKIN, NO_LAYER)
    # eyeballs (fixed gaze)
    ep = rc.eye_px
    if ep.size:
        t, eye_m = rc.eye_t, rc.eye_m
        if state.gaze != (0.0, 0.0):
            t, eye_m = _eyeball_hits(person, rc.c, rc.d_eye, state.gaze_rotation())
        better = np.isfinite(t) & ~(best_t[ep] >= t)
        sel = ep[better]
        best_t[sel] = t[better]
        mat[sel] = eye_m[better]
        layer[sel] = EYEBALL
    mp = rc.mouth_px
    if mp.size:
        for lay, t, m in _inner_hits(person, state, rc.c, rc.d_mouth):
            better = np.isfinite(t) & ~(best_t[mp] >= t)
            sel = mp[better]
            best_t[sel] = t[better]
            mat[sel] = m[better]
            layer[sel] = lay
    # albedo: the pixels that never change keep the neutral skin's, sampled once
    static_tex = rc.static_tex
    if static_tex is None:
        # threads may share the cache: publish `changed` before the albedo that signals it
        rc.changed = np.unique(np.concatenate([rc.active, rc.eye_px, rc.mouth_px]))
        static_tex = sample(person.texture, person.skin_uv(rc.m_n[:, 0], rc.m_n[:, 1]))
        rc.static_tex = static_tex
    tex = static_tex.copy()
    ch = rc.changed
    lay_c, mat_c = layer[ch], mat[ch]
    uv = np.zeros((len(ch), 2))
    for lay in (SKIN, EYEBALL, UPPER_TEETH, LOWER_TEETH, TONGUE, CAVITY):
        sel = lay_c == lay
        if sel.any():
            if lay == SKIN:
                uv[sel] = person.skin_uv(mat_c[sel, 0], mat_c[sel, 1])
            else:
                uv[sel] = person.layer_uv(lay, mat_c[sel, 0], mat_c[sel, 1])
    tex[ch] = sample(person.texture, uv)
    none = layer == NO_LAYER
    tex[none] = 0.0
    mat[none] = np.nan
    best_t[none] = np.nan
    H, W = rc.shape
    return TruthMaps(
        displacement=best_t.reshape(H, W).astype(np.float32),
        confidence=(~none).reshape(H, W).astype(np.float32),
        texture=tex.reshape(H, W, 3),
        material=mat.reshape(H, W, 2).astype(np.float32),
        layer=layer.reshape(H, W),
        sheet=sheet.reshape(H, W),
    )


#: Layers whose material carries flow: they move as material (skin) or rigidly.
FLOW_LAYERS = (SKIN, EYEBALL, UPPER_TEETH, LOWER_TEETH, TONGUE)


def material_positions(person: Person, layer: F64, material: F64, sheet: F64, state: FrameState) -> F64:
    """Posed positions (N, 3) of material points given with their layer (and skin sheet)."""
    out = np.full((len(layer), 3), np.nan)
    skin = layer == SKIN
    if skin.any():
        out[skin] = person.skin_points(material[skin, 0], material[skin, 1], sheet[skin], state)
    for lay in (EYEBALL, UPPER_TEETH, LOWER_TEETH, TONGUE, CAVITY):
        sel = layer == lay
        if sel.any():
            out[sel] = person.layer_points(lay, material[sel, 0], material[sel, 1], state)
    return out


def true_flow(
    person: Person,
    state_p: FrameState,
    state_q: FrameState,
    ellipsoid: Ellipsoid,
    shape: tuple[int, int],
    *,
    tolerance: float = 0.3,
) -> NDArray[np.float32]:
    """True flow from frame p to frame q on ``ellipsoid``'s grid, in OpenCV's convention.

    Pixel ``(x, y)`` of frame p goes to ``(x, y) + F[y, x]`` in frame q: the material seen
    there in p (skin, eyeball, teeth or tongue: :data:`FLOW_LAYERS`) is moved with q's
    state and projected. NaN where p sees nothing or the cavity, where the material leaves
    the map, or where it is hidden in q (its distance is more than ``tolerance`` mm, plus
    the local relief, inside q's surface).

    Returns
    -------
    ndarray, float32, shape (H, W, 2)
    """
    tp = truth_maps(person, state_p, ellipsoid, shape)
    tq = truth_maps(person, state_q, ellipsoid, shape)
    H, W = tp.layer.shape
    layer = tp.layer.ravel()
    carry = np.isin(layer, FLOW_LAYERS)
    idx = np.nonzero(carry)[0]
    flow = np.full((H * W, 2), np.nan, np.float32)
    if idx.size == 0:
        return flow.reshape(H, W, 2)
    X = material_positions(
        person, layer[idx], tp.material.reshape(-1, 2)[idx].astype(np.float64), tp.sheet.ravel()[idx], state_q
    )
    proj = ellipsoid.project(X, (H, W))
    col, row, dist = proj[:, 0], proj[:, 1], proj[:, 2]
    inside = (col >= 0) & (col <= W - 1) & (row >= 0) & (row <= H - 1)
    Dq = tq.displacement.astype(np.float64)
    c0 = np.clip(np.floor(col).astype(np.intp), 0, W - 2)
    r0 = np.clip(np.floor(row).astype(np.intp), 0, H - 2)
    fx, fy = col - c0, row - r0
    corners = np.stack([Dq[r0, c0], Dq[r0, c0 + 1], Dq[r0 + 1, c0], Dq[r0 + 1, c0 + 1]], -1)
    wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    good = np.isfinite(corners)
    Dint = (np.where(good, corners, 0) * wts).sum(-1) / np.maximum((good * wts).sum(-1), 1e-12)
    hi_c = np.where(good, corners, -np.inf).max(-1)
    lo_c = np.where(good, corners, np.inf).min(-1)
    relief = np.where(good.any(-1), hi_c - lo_c, 0.0)
    visible = inside & good.any(-1) & (dist >= Dint - tolerance - relief)
    y, x = np.divmod(idx, W)
    fl = np.stack([col - x, row - y], -1)
    fl[~visible] = np.nan
    flow[idx] = fl.astype(np.float32)
    return flow.reshape(H, W, 2)
