"""The neutral head of a virtual person: a radial heightfield over a reference ellipsoid.

The head frame is in millimetres: +x towards the face's left, +y up, +z out of the face,
origin at the centre of the model's reference ellipsoid (roughly between the ears). A
material point of the skin is a pair of the reference ellipsoid's parametric angles
``(lon, lat)`` (radians); its neutral position is ``r0(lon, lat) * dir(lon, lat)`` with

    dir(lon, lat) = normalize(a cos(lat) sin(lon), b sin(lat), c cos(lat) cos(lon))

(the :class:`facesynth.Ellipsoid` convention). ``r0`` is built from smooth analytic parts:
a union of ellipsoids (cranium, face mass, mandible) and an elliptic neck cylinder, plus
localised features (brows, eye sockets and lids, nose, cheeks, folds, philtrum, lips, chin),
all placed from anthropometric landmarks of the person.

Inner layers have closed forms: the eyeballs are spheres, the teeth two arches of elliptic
cylinders, the tongue an ellipsoid and the mouth cavity's back wall a sphere; see
:mod:`facesynth.rig.person` for how they move.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

#: Latitude range of the skin's material domain (radians); longitude covers (-pi, pi].
LAT_MIN = math.radians(-80.0)
LAT_MAX = math.radians(86.0)


@dataclass(frozen=True)
class ShapeParams:
    """Shape of one person's head, in millimetres unless stated (means from adult anthropometry).

    Every field varies per person (about 10%); :meth:`facesynth.rig.Person.random` draws them
    with sex and age effects.
    """

    head_width: float = 150.0  #: euryon to euryon
    head_length: float = 190.0  #: glabella to opisthocranion
    head_height: float = 230.0  #: vertex to menton (chin)
    face_width: float = 135.0  #: bizygomatic
    ipd: float = 63.0  #: interpupillary distance
    nose_height: float = 50.0  #: nasion to subnasale
    nose_protrusion: float = 20.0  #: subnasale to pronasale (tip), forwards
    nose_width: float = 34.0  #: alar width
    mouth_width: float = 50.0  #: corner to corner
    upper_lip_height: float = 22.0  #: subnasale to stomion
    lip_thickness: float = 1.0  #: scale of the vermilion's bulk (1 = average)
    lower_face_height: float = 70.0  #: subnasale to menton
    chin_protrusion: float = 5.0  #: chin prominence ahead of the labiomental fold, mm
    jaw_width: float = 102.0  #: bigonial
    brow_ridge: float = 4.0  #: supraorbital prominence, mm
    cheek_fullness: float = 1.0  #: malar/buccal fat (1 = average)
    eye_depth: float = 1.0  #: how deep-set the eyes are (1 = average)
    sag: float = 0.0  #: 0 young .. 1 old: soft tissue drops, folds deepen
    wrinkles: float = 0.0  #: 0 .. 1 depth of forehead/crow's-feet lines

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ShapeParams:
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"shape: unknown parameters {sorted(unknown)}")
        return cls(**{k: float(v) for k, v in data.items()})


def smoothstep(x: F64) -> F64:
    """C1 step: 0 for x <= 0, 1 for x >= 1."""
    t = np.clip(x, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def bump(x: F64) -> F64:
    """Compact C2 bump (1 - x^2)^3 on |x| < 1, 0 outside."""
    t = np.clip(1.0 - x * x, 0.0, 1.0)
    return t * t * t


def smax(values: list[F64], k: float) -> F64:
    """Smooth maximum (log-sum-exp with softness k in mm)."""
    stack = np.stack(values)
    top = stack.max(axis=0)
    return top + k * np.log(np.exp((stack - top) / k).sum(axis=0))


def ray_ellipsoid(d: F64, centre: F64, radii: F64) -> F64:
    """Outer distance along unit rays ``d`` (..., 3) from the origin to an ellipsoid.

    Where a ray misses, a continuous smaller value (inside the rest of the head) is returned.
    """
    dr = d / radii
    cr = np.asarray(centre, dtype=np.float64) / radii
    a = (dr * dr).sum(-1)
    b = -2.0 * (dr * cr).sum(-1)
    c = float((cr * cr).sum()) - 1.0
    disc = b * b - 4 * a * c
    root = np.sqrt(np.abs(disc))
    return np.where(disc >= 0, (-b + root) / (2 * a), (-b - root) / (2 * a))


@dataclass(frozen=True)
class Landmarks:
    """Derived anthropometric landmarks of a head (head frame, mm)."""

    vertex_y: float
    menton_y: float
    nasion: tuple[float, float, float]
    subnasale: tuple[float, float, float]
    pronasale: tuple[float, float, float]
    stomion: tuple[float, float, float]
    eye_centre: tuple[float, float, float]  #: the left eye (+x); the right one mirrors x
    eye_radius: float
    hinge: tuple[float, float, float]  #: the jaw's rotation axis passes here, along x


class HeadShape:
    """The neutral skin radius ``r0(lon, lat)`` and the inner layers of one person.

    Parameters
    ----------
    params : ShapeParams
    """

    R_ANG = 100.0  # angular millimetres: feature coordinates are R_ANG * angle

    def __init__(self, params: ShapeParams) -> None:
        self.params = p = params
        self.a = p.head_width / 2.0
        self.c = p.head_length / 2.0
        self.b = 0.5 * p.head_height - 5.0
        s = p.head_height / 230.0
        sag = p.sag
        # Vertical layout: origin near ear level; eyes a little above it.
        vertex_y = 0.53 * p.head_height - 2.0
        menton_y = vertex_y - p.head_height
        subnasale_y = menton_y + p.lower_face_height
        nasion_y = subnasale_y + p.nose_height
        stomion_y = subnasale_y - p.upper_lip_height * (1.0 + 0.04 * sag)
        eye_y = nasion_y - 4.0 * s
        front = self.c  # glabella depth
        self.glabella_z = front
        self.lm = Landmarks(
            vertex_y=vertex_y,
            menton_y=menton_y,
            nasion=(0.0, nasion_y, front - 6.0),
            subnasale=(0.0, subnasale_y, front - 5.0),
            pronasale=(0.0, subnasale_y + 9.0, front - 5.0 + p.nose_protrusion),
            stomion=(0.0, stomion_y, front - 7.5),
            eye_centre=(p.ipd / 2.0, eye_y, front - 23.0 - 3.0 * (p.eye_depth - 1.0)),
            eye_radius=12.0,
            hinge=(0.0, eye_y - 32.0 * s, -8.0),
        )
        self._angles_cache: dict[str, tuple[float, float]] = {}

    # ---- frames ----------------------------------------------------------------------------
    def direction(self, lon: F64, lat: F64) -> F64:
        """Unit ray directions (..., 3) of parametric angles."""
        cl = np.cos(lat)
        v = np.stack([self.a * cl * np.sin(lon), self.b * np.sin(lat), self.c * cl * np.cos(lon)], -1)
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    def angles(self, points: F64) -> tuple[F64, F64, F64]:
        """(lon, lat, distance) of head-frame points (..., 3)."""
        u = points[..., 0] / self.a
        v = points[..., 1] / self.b
        w = points[..., 2] / self.c
        return np.arctan2(u, w), np.arctan2(v, np.hypot(u, w)), np.linalg.norm(points, axis=-1)

    def angles_of(self, point: tuple[float, float, float]) -> tuple[float, float]:
        lon, lat, _ = self.angles(np.asarray(point, dtype=np.float64))
        return float(lon), float(lat)

    # ---- mouth and eye local coordinates (the cuts) -----------------------------------------
    @property
    def mouth_frame(self) -> tuple[float, float, float, float]:
        """(lon0, lat0, mm per radian of lon, mm per radian of lat) of the mouth system."""
        lon0, lat0 = self.angles_of(self.lm.stomion)
        r = float(np.linalg.norm(self.lm.stomion))
        return lon0, lat0, r * math.cos(lat0), r

    @property
    def mouth_half_width(self) -> float:
        return self.params.mouth_width / 2.0

    def eye_frame(self, side: int) -> tuple[float, float, float, float]:
        """(lon0, lat0, mm/rad lon, mm/rad lat) at the eye's canthal line; side +1 left, -1 right."""
        ex, ey, ez = self.lm.eye_centre
        front = (side * ex, ey - 1.0, ez + self.lm.eye_radius + 1.0)
        lon0, lat0 = self.angles_of(front)
        r = float(np.linalg.norm(front))
        return lon0, lat0, r * math.cos(lat0), r

    EYE_HALF_WIDTH = 14.5  # palpebral fissure half length, mm
    EYE_UPPER = 5.5  # upper lid margin above the canthal line at the centre, mm
    EYE_LOWER = 3.6  # lower lid margin below it

    # ---- the inner layers' surfaces along rays from the origin ------------------------------
    def eyeball_centres(self) -> F64:
        ex, ey, ez = self.lm.eye_centre
        return np.array([[ex, ey, ez], [-ex, ey, ez]])

    def eyeball_radius_along(self, d: F64) -> F64:
        """Distance to the outer surface of the nearer-side eyeball along rays from the origin."""
        centres = self.eyeball_centres()
        rad = self.lm.eye_radius
        out = np.full(d.shape[:-1], -np.inf)
        for c in centres:
            bdot = (d * c).sum(-1)
            disc = bdot * bdot - float(c @ c) + rad * rad
            t = bdot + np.sqrt(np.maximum(disc, 0.0))
            out = np.where(disc > 0, np.maximum(out, t), out)
        return out

    # ---- the neutral skin -------------------------------------------------------------------
    def base_radius(self, d: F64) -> F64:
        """The head's bulk (no features) along unit rays ``d`` (..., 3)."""
        p = self.params
        lm = self.lm
        a, c = self.a, self.c
        cranium = ray_ellipsoid(d, np.array([0.0, lm.vertex_y - 112.0, -2.0]), np.array([a, 112.0, c]))
        fw = p.face_width / 2.0
        fz = self.glabella_z - 4.0
        face = ray_ellipsoid(
            d, np.array([0.0, lm.subnasale[1] + 12.0, fz - 78.0]), np.array([fw - 1.0, 58.0, 78.0])
        )
        jw = p.jaw_width / 2.0
        jaw_front = lm.stomion[2] - 2.0
        mand = ray_ellipsoid(
            d,
            np.array([0.0, lm.menton_y + 42.0 + 2.0 * p.sag, jaw_front - 84.0]),
            np.array([jw, 44.0, 84.0]),
        )
        # Neck: an elliptic cylinder, active only for downward rays.
        nz0 = -12.0
        nx, nzr = 0.37 * p.head_width, 0.33 * p.head_length
        dx, dz = d[..., 0], d[..., 2]
        A = (dx / nx) ** 2 + (dz / nzr) ** 2
        B = -2.0 * dz * nz0 / nzr**2
        C = (nz0 / nzr) ** 2 - 1.0
        neck = (-B + np.sqrt(np.maximum(B * B - 4 * A * C, 0.0))) / (2 * A + 1e-12)
        lat_dir = np.arcsin(np.clip(d[..., 1], -1, 1))
        gate = smoothstep((-lat_dir - math.radians(28.0)) / math.radians(14.0))
        neck = np.minimum(neck, 400.0) * gate
        return smax([cranium, face, mand, neck], 3.0)

    def radius(self, lon: F64, lat: F64) -> F64:
        """The neutral skin radius r0 at material angles (any matching shapes), in mm."""
        lon = np.asarray(lon, dtype=np.float64)
        lat = np.asarray(lat, dtype=np.float64)
        shape = np.broadcast_shapes(lon.shape, lat.shape)
        lon = np.broadcast_to(lon, shape).ravel()
        lat = np.broadcast_to(lat, shape).ravel()
        d = self.direction(lon, lat)
        r = self.base_radius(d)
        front = d[:, 2] > 0.25
        idx = np.nonzero(front)[0]
        if idx.size:
            gate = smoothstep((d[idx, 2] - 0.25) / 0.4)
            r[idx] += gate * self.features(lon[idx], lat[idx])
            r[idx] = self.eyelids(lon[idx], lat[idx], d[idx], r[idx])
        return r.reshape(shape)

    def _y(self, point: tuple[float, float, float]) -> float:
        return self.R_ANG * self.angles_of(point)[1]

    def features(self, lon: F64, lat: F64) -> F64:
        """Radial offsets of the facial features (mm) at material angles (1-D arrays)."""
        p, lm = self.params, self.lm
        R = self.R_ANG
        X = R * lon * np.cos(lat)
        Y = R * lat
        s = p.head_height / 230.0
        y_nasion, y_sn, y_st = self._y(lm.nasion), self._y(lm.subnasale), self._y(lm.stomion)
        y_eye = self._y(lm.eye_centre)
        y_menton = R * self.angles_of((0.0, lm.menton_y, 60.0))[1]
        e_lon, e_lat = self.angles_of(lm.eye_centre)
        ex = R * e_lon * math.cos(e_lat)
        sag = p.sag
        h = np.zeros_like(X)

        def local(mask: NDArray[np.bool_], fn: Any) -> None:
            idx = np.nonzero(mask)[0]
            if idx.size:
                h[idx] += fn(X[idx], Y[idx])

        yb = y_eye + 12.0 * s

        def brow(X: F64, Y: F64) -> F64:
            out = p.brow_ridge * bump((Y - yb) / 9.0) * bump(X / 52.0) * (1.0 - 0.35 * bump(X / 10.0))
            out -= 3.0 * bump((Y - yb - 25.0) / 30.0) * bump((np.abs(X) - 55.0) / 20.0)
            if p.wrinkles > 0:
                wr = np.sin((Y - yb) * (2 * math.pi / 9.0)) * bump((Y - yb - 25.0) / 18.0) * bump(X / 40.0)
                out -= 0.35 * p.wrinkles * np.maximum(wr, 0.0) ** 4
            return out

        local((np.abs(Y - yb - 20) < 40) & (np.abs(X) < 75), brow)

        def sockets(X: F64, Y: F64) -> F64:
            out = np.zeros_like(X)
            for side in (1.0, -1.0):
                out -= (7.0 * p.eye_depth + 2.0) * bump(np.hypot((X - side * ex) / 22.0, (Y - y_eye) / 17.0))
            return out

        local((np.abs(Y - y_eye) < 17) & (np.abs(np.abs(X) - ex) < 22), sockets)

        def nose(X: F64, Y: F64) -> F64:
            t = (Y - y_sn) / (y_nasion - y_sn)  # 0 at subnasale, 1 at nasion
            tip_t = 9.0 / (y_nasion - y_sn)
            up = np.clip((t - tip_t) / (1.0 - tip_t), 0.0, None)
            prof = np.where(
                t < tip_t,
                smoothstep((t + 0.06) / (tip_t + 0.06)) ** 0.7,
                1.0 - (1.0 - 0.16) * up**0.85,
            )
            prof = np.where((t > -0.06) & (t < 1.15), prof, 0.0) * smoothstep((1.15 - t) / 0.15)
            w_tip = 0.5 * p.nose_width * 0.42
            width = np.maximum(np.where(t < tip_t, w_tip, 5.0 + (w_tip - 5.0) * (1 - t)), 4.0)
            out = p.nose_protrusion * prof * bump(X / (width * 1.9)) ** 0.8
            for side in (1.0, -1.0):
                ax = side * (p.nose_width / 2.0 - 5.0)
                out += 7.0 * bump(np.hypot((X - ax) / 7.5, (Y - y_sn - 5.0) / 7.0))
                out -= 2.2 * bump(np.hypot((X - ax) / 3.0, (Y - y_sn - 6.5) / 3.0))  # alar crease
                out -= 3.0 * bump(np.hypot((X - side * 5.5) / 3.8, (Y - y_sn - 2.0) / 2.2))  # nostril
            return out

        local((Y > y_sn - 4) & (Y < y_nasion + 12) & (np.abs(X) < p.nose_width / 2 + 5), nose)

        def cheeks(X: F64, Y: F64) -> F64:
            out = np.zeros_like(X)
            for side in (1.0, -1.0):
                out += 5.0 * p.cheek_fullness * bump(
                    np.hypot((X - side * 38.0) / 26.0, (Y - y_sn - 8.0 + 4 * sag) / 22.0)
                )
                x0, y0 = side * (p.nose_width / 2.0 + 1.0), y_sn + 4.0
                x1, y1 = side * (p.mouth_width / 2.0 + 6.0), y_st - 10.0 - 3 * sag
                vx, vy = x1 - x0, y1 - y0
                L = math.hypot(vx, vy)
                along = ((X - x0) * vx + (Y - y0) * vy) / (L * L)
                across = ((X - x0) * vy - (Y - y0) * vx) / L * side
                depth = 1.2 + 2.5 * sag
                out -= depth * bump((along - 0.5) / 0.6) * np.exp(-(((across - 0.5) / 2.2) ** 2))
                out += 1.5 * p.cheek_fullness * bump((along - 0.5) / 0.6) * bump((across - 5.0) / 6.0)
            return out

        local((Y > y_st - 25) & (Y < y_sn + 32) & (np.abs(X) < 66), cheeks)
        local((np.abs(X) < p.mouth_width / 2 + 6) & (Y > y_st - 20) & (Y < y_sn + 3), lambda X, Y: self.lips(X, Y, y_st, y_sn))
        y_lmf = y_st - 19.0 * s
        y_pog = y_menton + 14.0 * s

        def chin(X: F64, Y: F64) -> F64:
            out = -3.0 * bump((Y - y_lmf) / 7.0) * bump(X / 24.0)
            return out + (p.chin_protrusion + 1.0) * bump(np.hypot(X / 22.0, (Y - y_pog) / 15.0))

        local((np.abs(X) < 24) & (Y > y_pog - 15) & (Y < y_lmf + 7), chin)
        return h

    def lips(self, X: F64, Y: F64, y_st: float, y_sn: float) -> F64:
        """The lips' relief (mm): vermilion bulges with a sharp border, rolled in at the seam."""
        p = self.params
        lc = p.mouth_width / 2.0
        th = p.lip_thickness * (1.0 - 0.25 * p.sag)
        xu = X / lc
        across = np.clip(1.0 - xu * xu, 0.0, 1.0)
        v = Y - y_st
        # Upper lip: skin part from subnasale to the vermilion border (cupid's bow), philtrum.
        hu_border = (7.5 * th + 1.0) * (0.45 + 0.55 * np.sqrt(across))
        bow = 1.2 * np.exp(-((np.abs(X) - 5.5) / 3.0) ** 2) - 0.8 * np.exp(-(X / 2.0) ** 2)
        v_border = hu_border + bow * across  # height of the upper border above the seam
        up = v > 0
        # vermilion: rises from the seam to a peak just below the border, sharp edge at the border
        s_up = np.clip(v / np.maximum(v_border, 1e-3), 0.0, 1.3)
        verm_u = (2.6 * th + 0.8) * np.where(s_up <= 1.0, np.sin(s_up * math.pi * 0.55) ** 0.8, 0.0)
        ridge_u = 0.9 * np.exp(-((v - v_border) / 0.7) ** 2)  # white roll at the border
        skin_u = np.where(s_up > 1.0, 1.2 * bump((v - v_border) / (y_sn - y_st - v_border + 2.0)), 0.0)
        phil = 0.7 * np.exp(-((np.abs(X) - 5.0) / 1.6) ** 2) * bump((v - v_border) / 14.0) * (v > v_border)
        upper = (verm_u + ridge_u + skin_u + phil) * np.sqrt(across)
        # Lower lip: fuller vermilion, softer border.
        hl_border = (9.5 * th + 1.0) * (0.35 + 0.65 * np.sqrt(across))
        s_lo = np.clip(-v / np.maximum(hl_border, 1e-3), 0.0, 1.6)
        verm_l = (3.4 * th + 1.0) * np.where(s_lo <= 1.0, np.sin(s_lo * math.pi * 0.6) ** 0.9, 0.0)
        verm_l += np.where(s_lo > 1.0, (3.4 * th + 1.0) * np.sin(math.pi * 0.6) ** 0.9 * bump((s_lo - 1.0) / 0.6), 0.0)
        ridge_l = 0.5 * np.exp(-((-v - hl_border) / 1.0) ** 2)
        lower = (verm_l + ridge_l) * np.sqrt(across)
        relief = np.where(up, upper, lower) * bump(X / (lc + 4.0)) ** 0.3
        # Roll-in along the seam: the lips turn into the mouth within ~1.5 mm of the seam.
        roll = 4.0 * np.exp(-np.abs(v) / 0.9) * across**1.5
        # Mouth corners: small depression (commissure).
        corner = 1.2 * (np.exp(-(((np.abs(X) - lc) / 2.5) ** 2) - (v / 2.5) ** 2))
        return relief - roll - corner

    def eyelid_aperture(self, u: F64, v: F64) -> F64:
        """Smooth indicator (0..1) of the open palpebral fissure in eye coordinates (mm)."""
        L = self.EYE_HALF_WIDTH
        x = np.clip(u / L, -1.0, 1.0)
        base = np.clip(1.0 - x * x, 0.0, 1.0)
        skew = 1.0 + 0.25 * x  # the upper lid peaks medially of centre for side +1 (mirrored)
        top = self.EYE_UPPER * base**0.75 * skew
        bottom = -self.EYE_LOWER * base**0.9
        inside = np.minimum(top - v, v - bottom)
        return smoothstep(inside / 0.6 + 0.5) * (np.abs(u) < L)

    def eye_coords(self, lon: F64, lat: F64, side: int) -> tuple[F64, F64]:
        lon0, lat0, kx, ky = self.eye_frame(side)
        u = (lon - lon0) * kx * side  # positive towards the lateral canthus
        v = (lat - lat0) * ky
        return u, v

    def eyelids(self, lon: F64, lat: F64, d: F64, r: F64) -> F64:
        """The skin near the eyes: lids hugging the eyeball, sunk below it in the fissure."""
        out = r.copy()
        for side in (1, -1):
            u, v = self.eye_coords(lon, lat, side)
            region = (np.abs(u) < 24.0) & (np.abs(v - 1.0) < 16.0)
            idx = np.nonzero(region)[0]
            if not idx.size:
                continue
            u, v = u[idx], v[idx]
            w = bump(np.hypot(u / 24.0, (v - 1.0) / 16.0))
            ball = self.eyeball_radius_along(d[idx])
            has_ball = np.isfinite(ball) & (w > 0)
            ap = self.eyelid_aperture(u, v)
            crease = 0.6 * np.exp(-(((v - self.EYE_UPPER - 3.5) / 1.0) ** 2)) * bump(u / 16.0)
            lid = np.where(has_ball, np.where(has_ball, ball, 0.0) + 1.1 - 4.5 * ap - crease, -1e3)
            out[idx] = np.where(has_ball, smax([out[idx], lid], 0.8), out[idx])
        return out
