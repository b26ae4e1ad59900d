"""Procedural skin albedo of a virtual person, with detail at every scale.

The atlas is (2048, 2048, 3) float32 linear RGB. Its top 1792 rows are the skin in material
coordinates (columns: lon from -180 to 180 degrees; rows: lat from the crown down to the
neck, linear), about 0.3 x 0.16 mm per texel on the face; the bottom strip holds tiles for
the eyeballs, upper and lower teeth, tongue and the mouth cavity (see
:data:`facesynth.rig.person.TILES`).

Layers of detail: skin tone (per person), broad mottling and blotches, redness of cheeks,
nose and chin, freckles, pores, wrinkles with age, eyebrows of hair strokes, lash line,
scalp hair, stubble for some men, lips darker and redder with vertical lip lines and a
darker inner lip, dark nostrils. Everything is FFT-filtered noise and vectorised masks.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .shape import LAT_MAX, LAT_MIN, bump, smoothstep

if TYPE_CHECKING:
    from .person import Person

F32 = NDArray[np.float32]

#: Linear-RGB albedo anchors from pale to dark skin.
_TONES = np.array(
    [
        [0.62, 0.43, 0.34],
        [0.52, 0.34, 0.24],
        [0.40, 0.25, 0.16],
        [0.27, 0.16, 0.10],
        [0.14, 0.08, 0.05],
    ]
)


def random_skin(rng: np.random.Generator, *, sex: str, age: float) -> dict[str, Any]:
    """Texture parameters of one person."""
    tone_pos = float(np.clip(rng.beta(1.6, 2.2) * 4.0, 0.0, 4.0))
    i = min(int(tone_pos), 3)
    f = tone_pos - i
    tone = (1 - f) * _TONES[i] + f * _TONES[i + 1]
    tone = tone * np.exp(rng.normal(0, 0.04, 3))
    light = tone_pos < 1.6
    hair_dark = float(rng.uniform(0.01, 0.08)) if not light or rng.random() < 0.6 else float(rng.uniform(0.08, 0.35))
    hair = np.array([1.0, 0.75, 0.5]) * hair_dark * (1.0 + (rng.random() < 0.15) * np.array([1.2, 0.2, -0.3]))
    if age > 55:
        grey = float(rng.uniform(0.2, 0.9))
        hair = (1 - grey) * hair + grey * np.array([0.45, 0.44, 0.42])
    lip = tone * np.array([1.15, 0.62, 0.66]) * float(rng.uniform(0.75, 1.0))
    iris_choice = rng.integers(0, 4) if light else 0
    iris = [np.array([0.10, 0.05, 0.02]), np.array([0.18, 0.26, 0.35]), np.array([0.20, 0.22, 0.12]), np.array([0.28, 0.17, 0.06])][
        int(iris_choice)
    ] * float(rng.uniform(0.7, 1.2))
    return {
        "tone": tuple(np.round(tone, 4).tolist()),
        "lip": tuple(np.round(lip, 4).tolist()),
        "hair": tuple(np.round(hair, 4).tolist()),
        "iris": tuple(np.round(iris, 4).tolist()),
        "freckles": float(rng.uniform(0.0, 1.0) * (1.0 if light else 0.25)) ** 1.5,
        "redness": float(rng.uniform(0.2, 1.0)),
        "beard": float(rng.uniform(0.2, 1.0)) if sex == "male" and rng.random() < 0.6 else 0.0,
        "brow_density": float(rng.uniform(0.5, 1.0) * (1.2 if sex == "male" else 0.9)),
        "hairline": float(rng.uniform(-3.0, 10.0) + (rng.uniform(0, 25) if sex == "male" and age > 40 else 0.0)),
        "noise_seed": int(rng.integers(0, 2**31)),
    }


def _noise(shape: tuple[int, int], rng: np.random.Generator, sy: float, sx: float) -> F32:
    """Unit-variance Gaussian noise smoothed by a Gaussian of sigma (sy, sx) pixels (periodic)."""
    h, w = shape
    white = rng.standard_normal(shape).astype(np.float32)
    fy = np.fft.fftfreq(h).astype(np.float32)[:, None]
    fx = np.fft.rfftfreq(w).astype(np.float32)[None, :]
    k = np.exp(-2 * math.pi**2 * ((fy * sy) ** 2 + (fx * sx) ** 2)).astype(np.float32)
    out = np.fft.irfft2(np.fft.rfft2(white) * k, s=shape).astype(np.float32)
    out -= out.mean()
    out /= max(float(out.std()), 1e-12)
    return out


def make_texture(person: Person) -> F32:
    """The (2048, 2048, 3) float32 linear-RGB albedo atlas of ``person``."""
    from .person import ATLAS_SIZE, SKIN_ROWS

    skin = person.skin
    rng = np.random.default_rng(skin["noise_seed"])
    out = np.zeros((ATLAS_SIZE, ATLAS_SIZE, 3), np.float32)
    out[:SKIN_ROWS] = _skin(person, rng, (SKIN_ROWS, ATLAS_SIZE))
    _inner_tiles(person, rng, out)
    np.clip(out, 0.0, 1.0, out=out)
    return out


def _skin(person: Person, rng: np.random.Generator, shape: tuple[int, int]) -> F32:
    sk = person.skin
    sh = person.shape
    p = person.params
    h, w = shape
    lon = ((np.arange(w) + 0.5) / w * 2 * math.pi - math.pi).astype(np.float32)
    lat = (LAT_MAX - (np.arange(h) + 0.5) / h * (LAT_MAX - LAT_MIN)).astype(np.float32)
    R = sh.R_ANG
    X = (R * lon[None, :] * np.cos(lat)[:, None]).astype(np.float32)
    Y = np.broadcast_to((R * lat)[:, None], shape).astype(np.float32)
    # mm per texel: x ~ 0.31 mm, y ~ 0.16 mm on the face
    mx, my = 2 * math.pi * R / w, (LAT_MAX - LAT_MIN) * R / h
    lm = sh.lm
    y_eye = sh._y(lm.eye_centre)
    y_sn = sh._y(lm.subnasale)
    y_st = sh._y(lm.stomion)
    y_nasion = sh._y(lm.nasion)
    e_lon, e_lat = sh.angles_of(lm.eye_centre)
    ex = R * e_lon * math.cos(e_lat)
    front = np.cos(lon)[None, :] > 0.0

    tone = np.array(sk["tone"], np.float32)
    broad = _noise(shape, rng, 25 / my, 25 / mx)
    mid = _noise(shape, rng, 4 / my, 4 / mx)
    fine = _noise(shape, rng, 0.9 / my, 0.9 / mx)
    pores = _noise(shape, rng, 0.25 / my, 0.25 / mx)
    lum = 1.0 + 0.06 * broad + 0.035 * mid
    col = tone[None, None, :] * lum[..., None]
    # hue drift: a little more red or yellow in patches
    col[..., 0] *= 1.0 + 0.03 * broad
    col[..., 2] *= 1.0 - 0.03 * broad
    # redness: cheeks, nose, chin, plus blotches
    red = np.zeros(shape, np.float32)
    for side in (1.0, -1.0):
        red += bump(np.hypot((X - side * 36.0) / 22.0, (Y - y_sn - 8.0) / 16.0))
    red += 0.8 * bump(np.hypot(X / 12.0, (Y - y_sn - 8.0) / 10.0))
    red += 0.4 * bump(np.hypot(X / 20.0, (Y - y_st + 35.0) / 14.0))
    red = red * front + 0.6 * np.clip(mid - 0.6, 0, None)
    red *= sk["redness"]
    col[..., 0] *= 1.0 + 0.10 * red
    col[..., 1] *= 1.0 - 0.10 * red
    col[..., 2] *= 1.0 - 0.06 * red
    # pores (strongest on nose and cheeks) and fine texture
    porous = 0.6 + 0.8 * (bump(np.hypot(X / 45.0, (Y - y_sn - 5.0) / 25.0)) * front)
    col *= (1.0 + 0.045 * pores * porous + 0.02 * fine)[..., None]
    # freckles: dark spots where band-passed noise peaks
    if sk["freckles"] > 0.02:
        spots = _noise(shape, rng, 0.6 / my, 0.6 / mx) - 0.5 * mid
        where = bump(np.hypot(X / 55.0, (Y - y_sn - 10.0) / 30.0)) * front
        thr = 2.9 - 0.9 * sk["freckles"]
        fr = smoothstep((spots - thr) / 0.5) * where * sk["freckles"]
        col *= (1.0 - 0.35 * fr)[..., None]
        col[..., 2] *= 1.0 - 0.15 * fr
    # wrinkles (age): forehead lines and crow's feet darken slightly
    if p.wrinkles > 0:
        yb = y_eye + 12.0
        wr = np.maximum(np.sin((Y - yb) * (2 * math.pi / 9.0)), 0) ** 6 * bump((Y - yb - 25.0) / 18.0) * bump(X / 40.0)
        col *= (1.0 - 0.12 * p.wrinkles * wr * front)[..., None]
    hair = np.array(sk["hair"], np.float32)
    # scalp hair above the hairline and at the back
    strands = _noise(shape, rng, 6.0 / my, 0.35 / mx)
    y_hair = y_nasion + 62.0 + sk["hairline"]
    hairmask = np.where(
        front,
        smoothstep((Y - y_hair + 3.0 * np.abs(X) / 20.0 - 6.0 * (np.abs(X) > 55)) / 4.0),
        smoothstep((Y - (y_eye - 10.0)) / 6.0),
    )
    hairmask = hairmask * smoothstep((Y - (y_sn - 30.0)) / 5.0)
    side_burn = front & (np.abs(X) > 62)
    hairmask = np.where(side_burn, np.maximum(hairmask, smoothstep((Y - (y_eye - 15.0)) / 5.0)), hairmask)
    hair_col = hair[None, None, :] * (1.0 + 0.35 * strands)[..., None]
    col = col * (1.0 - hairmask[..., None]) + hair_col * hairmask[..., None]
    # eyebrows: hair strokes along an arch above each eye
    for side in (1.0, -1.0):
        xb = (X - side * ex) * side  # positive laterally
        arch = y_eye + 11.0 + 3.0 * np.cos(np.clip(xb / 24.0, -1.5, 1.5) * 1.2) - 1.0
        thick = 3.2 * (1.0 - 0.5 * smoothstep((xb - 5.0) / 20.0)) + 0.6
        inside = bump((Y - arch) / thick) * smoothstep((xb + 21.0) / 4.0) * smoothstep((26.0 - xb) / 5.0)
        hairs = _noise(shape, rng, 0.25 / my, 2.2 / mx)
        stroke = smoothstep((hairs + 0.2 - 1.2 * (1.0 - inside)) / 0.8) * sk["brow_density"] * (inside > 0)
        col = col * (1.0 - 0.85 * stroke[..., None]) + hair[None, None, :] * 0.85 * stroke[..., None]
    # lash line and lid margins
    for side in (1, -1):
        u, v = sh.eye_coords(np.broadcast_to(lon[None, :], shape), np.broadcast_to(lat[:, None], shape), side)
        L = sh.EYE_HALF_WIDTH
        xc = np.clip(u / L, -1, 1)
        base = np.clip(1 - xc * xc, 0, 1)
        top = sh.EYE_UPPER * base**0.75 * (1 + 0.25 * xc)
        bottom = -sh.EYE_LOWER * base**0.9
        lash = np.exp(-(((v - top) / 0.7) ** 2)) * (np.abs(u) < L + 1.5)
        lash += 0.5 * np.exp(-(((v - bottom) / 0.5) ** 2)) * (np.abs(u) < L)
        inner = sh.eyelid_aperture(u, v)
        col *= (1.0 - 0.8 * np.clip(lash, 0, 1) - 0.3 * inner)[..., None] * 1.0
        crease = np.exp(-(((v - sh.EYE_UPPER - 3.5) / 1.2) ** 2)) * bump(u / 16.0)
        col *= (1.0 - 0.15 * crease)[..., None]
        lid = bump(np.hypot(u / 18.0, (v - 6.0) / 7.0)) * (v > top)
        col[..., 0] *= 1.0 + 0.06 * lid
        col[..., 2] *= 1.0 + 0.02 * lid
    # nostrils and alar creases
    for side in (1.0, -1.0):
        nos = bump(np.hypot((X - side * 5.5) / 3.4, (Y - y_sn - 2.0) / 2.0))
        col *= (1.0 - 0.8 * nos)[..., None]
        ala = bump(np.hypot((X - side * (p.nose_width / 2 - 5.0)) / 3.0, (Y - y_sn - 6.5) / 3.0))
        col *= (1.0 - 0.15 * ala)[..., None]
    # stubble
    if sk["beard"] > 0:
        dots = _noise(shape, rng, 0.22 / my, 0.22 / mx)
        beard = (
            smoothstep((y_sn - 3.0 - Y) / 4.0)
            * smoothstep((Y - (y_st - 95.0)) / 10.0)
            * smoothstep((75.0 - np.abs(X)) / 10.0)
            * front
        )
        # keep the lips and a band around them clean
        lipzone = bump(np.hypot(X / (p.mouth_width / 2 + 1.0), (Y - y_st + 1.5) / 9.5))
        beard *= 1.0 - smoothstep(lipzone / 0.3)
        stub = smoothstep((dots - 0.4) / 0.8) * beard * sk["beard"]
        col = col * (1.0 - 0.55 * stub[..., None]) + hair[None, None, :] * 0.55 * stub[..., None]
    # lips: vermilion darker and redder, lip lines, darker inner lip
    lc = p.mouth_width / 2.0
    th = p.lip_thickness * (1.0 - 0.25 * p.sag)
    across = np.clip(1.0 - (X / lc) ** 2, 0.0, 1.0)
    v = Y - y_st
    bow = 1.2 * np.exp(-(((np.abs(X) - 5.5) / 3.0) ** 2)) - 0.8 * np.exp(-((X / 2.0) ** 2))
    up_border = (7.5 * th + 1.0) * (0.45 + 0.55 * np.sqrt(across)) + bow * across
    lo_border = (9.5 * th + 1.0) * (0.35 + 0.65 * np.sqrt(across))
    inside = (np.abs(X) < lc) & (v < up_border) & (v > -lo_border)
    edge = np.minimum(up_border - v, v + lo_border)
    verm = smoothstep(edge / 0.5) * inside * front
    verm *= smoothstep((lc - np.abs(X)) / 1.5)
    lipcol = np.array(sk["lip"], np.float32)
    lines = _noise(shape, rng, 1.6 / my, 0.18 / mx)
    lipshade = lipcol[None, None, :] * (1.0 + 0.10 * lines + 0.05 * mid)[..., None]
    innerlip = np.exp(-np.abs(v) / 1.2)[..., None] * inside[..., None]
    lipshade = lipshade * (1.0 - 0.45 * innerlip)
    col = col * (1.0 - verm[..., None]) + lipshade * verm[..., None]
    # the white roll above the upper border
    roll = np.exp(-(((v - up_border) / 0.6) ** 2)) * (np.abs(X) < lc) * front
    col *= (1.0 + 0.08 * roll)[..., None]
    return col.astype(np.float32)


def _inner_tiles(person: Person, rng: np.random.Generator, out: F32) -> None:
    from .person import ATLAS_SIZE, CAVITY, EYEBALL, LOWER_TEETH, SKIN_ROWS, TILES, TONGUE, UPPER_TEETH

    h = ATLAS_SIZE - SKIN_ROWS
    sk = person.skin
    rows = slice(SKIN_ROWS, ATLAS_SIZE)
    fy = ((np.arange(h) + 0.5) / h)[:, None]

    def tile(layer: int) -> tuple[slice, NDArray[np.float64]]:
        c0, c1 = TILES[layer]
        fx = ((np.arange(c1 - c0) + 0.5) / (c1 - c0))[None, :]
        return slice(c0, c1), fx

    # eyeball: sclera, limbus, iris with radial fibres, pupil
    cols, fx = tile(EYEBALL)
    az = (fx - 0.5) * math.pi
    el = (0.5 - fy) * math.pi
    ang = np.arccos(np.clip(np.cos(az) * np.cos(el), -1, 1))
    phi = np.arctan2(el, az)
    sclera = np.array([0.72, 0.68, 0.62]) * (1 + 0.04 * _noise((h, fx.shape[1]), rng, 3, 3))[..., None]
    veins = smoothstep((_noise((h, fx.shape[1]), rng, 0.6, 0.6) - 2.0) / 0.5) * smoothstep((ang - 0.8) / 0.4)
    sclera[..., 1:] *= (1 - 0.35 * veins)[..., None]
    iris = np.array(sk["iris"]) * (1 + 0.35 * np.sin(phi * 37) * np.sin(phi * 11 + 1.0))[..., None]
    iris *= (0.75 + 0.5 * smoothstep((ang - 0.2) / 0.25))[..., None]
    c = sclera
    ir = smoothstep((0.54 - ang) / 0.04)[..., None]
    c = c * (1 - ir) + iris * ir
    limb = np.exp(-(((ang - 0.52) / 0.04) ** 2))[..., None]
    c *= 1 - 0.5 * limb
    pupil = smoothstep((0.2 - ang) / 0.02)[..., None]
    c = c * (1 - pupil) + 0.01 * pupil
    out[rows, cols] = c
    # teeth: enamel with dark gaps between teeth, gums above (upper) / below (lower)
    for layer, sign in ((UPPER_TEETH, 1.0), (LOWER_TEETH, -1.0)):
        cols, fx = tile(layer)
        a = (fx - 0.5) * 3.0
        b = (0.5 - fy) * 34.0 * 1.0  # mm from the incisal edge, + up
        g = person.mouth_geometry["upper" if layer == UPPER_TEETH else "lower"]
        x = g["A"] * np.sin(a)
        edges = np.array([0.0, 8.5, 15.0, 20.5, 24.0, 30.0]) * (0.95 if layer == LOWER_TEETH else 1.0)
        dist = np.min(np.abs(np.abs(x)[..., None] - edges[None, None, :]), axis=-1)
        gap = np.exp(-((dist / 0.35) ** 2))
        depth = sign * b  # distance into the tooth from the edge
        gum_line = 9.5 - 1.8 * np.cos(np.clip(dist / 4.5, 0, 1) * math.pi)
        enamel = np.array([0.66, 0.62, 0.52]) * (1 + 0.03 * _noise((h, fx.shape[1]), rng, 2, 2))[..., None]
        enamel = enamel * (1.0 - 0.12 * smoothstep((depth - 2.0) / 6.0))[..., None]
        enamel = enamel * (1.0 - 0.7 * gap)[..., None]
        enamel = enamel * (1.0 - 0.35 * smoothstep((np.abs(a) - 0.5) / 0.6))[..., None]
        gum = np.array([0.48, 0.17, 0.16])
        gm = smoothstep((depth - gum_line) / 0.6)[..., None]
        ctile = enamel * (1 - gm) + gum * gm
        out[rows, cols] = ctile
    cols, fx = tile(TONGUE)
    pap = _noise((h, fx.shape[1]), rng, 0.8, 0.8)
    tongue = np.array([0.50, 0.17, 0.16]) * (1 + 0.08 * pap)[..., None]
    mid = np.exp(-(((fx - 0.5) / 0.04) ** 2))[..., None]
    out[rows, cols] = tongue * (1 - 0.2 * mid)
    cols, fx = tile(CAVITY)
    dark = np.array([0.06, 0.018, 0.016]) * (1 + 0.2 * _noise((h, fx.shape[1]), rng, 6, 6))[..., None]
    out[rows, cols] = dark


def sample(texture: F32, uv: NDArray[np.float64]) -> F32:
    """Bilinear texture lookup at ``uv`` (..., 2) (the :class:`RigMesh` convention)."""
    h, w = texture.shape[:2]
    x = np.clip(uv[..., 0] * w - 0.5, 0.0, w - 1.000001)
    y = np.clip(uv[..., 1] * h - 0.5, 0.0, h - 1.000001)
    ix = x.astype(np.intp)
    iy = y.astype(np.intp)
    tx = (x - ix)[..., None].astype(np.float32)
    ty = (y - iy)[..., None].astype(np.float32)
    t00 = texture[iy, ix]
    t01 = texture[iy, ix + 1]
    t10 = texture[iy + 1, ix]
    t11 = texture[iy + 1, ix + 1]
    return ((t00 * (1 - tx) + t01 * tx) * (1 - ty) + (t10 * (1 - tx) + t11 * tx) * ty).astype(np.float32)
