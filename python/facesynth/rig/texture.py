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


def _noise_tiled(shape: tuple[int, int], rng: np.random.Generator, sy: float, sx: float, tile: int = 512) -> F32:
    """Fine noise from one periodic tile repeated (seamless; the period is ~15 cm on the face)."""
    t = _noise((tile, tile), rng, sy, sx)
    reps = (-(-shape[0] // tile), -(-shape[1] // tile))
    return np.tile(t, reps)[: shape[0], : shape[1]]


def _noise_coarse(shape: tuple[int, int], rng: np.random.Generator, sy: float, sx: float, factor: int) -> F32:
    """Smooth noise made at 1/factor resolution and upsampled bilinearly (periodic)."""
    from scipy.ndimage import zoom

    small = _noise((shape[0] // factor, shape[1] // factor), rng, sy / factor, sx / factor)
    big = zoom(small, factor, order=1, mode="grid-wrap", grid_mode=True)
    return big[: shape[0], : shape[1]].astype(np.float32)


def _skin(person: Person, rng: np.random.Generator, shape: tuple[int, int]) -> F32:
    sk = person.skin
    sh = person.shape
    p = person.params
    h, w = shape
    lon_all = ((np.arange(w) + 0.5) / w * 2 * math.pi - math.pi).astype(np.float32)
    lat_all = (LAT_MAX - (np.arange(h) + 0.5) / h * (LAT_MAX - LAT_MIN)).astype(np.float32)
    R = sh.R_ANG
    mx, my = 2 * math.pi * R / w, (LAT_MAX - LAT_MIN) * R / h  # mm per texel on the face
    lm = sh.lm
    y_eye = sh._y(lm.eye_centre)
    y_sn = sh._y(lm.subnasale)
    y_st = sh._y(lm.stomion)
    y_nasion = sh._y(lm.nasion)
    e_lon, e_lat = sh.angles_of(lm.eye_centre)
    ex = R * e_lon * math.cos(e_lat)

    # ---- whole head: tone, broad mottling, fine texture, pores, scalp hair
    tone = np.array(sk["tone"], np.float32)
    broad = _noise_coarse(shape, rng, 25 / my, 25 / mx, 8)
    mid = _noise_coarse(shape, rng, 4 / my, 4 / mx, 2)
    fine = _noise_tiled(shape, rng, 0.9 / my, 0.9 / mx)
    pores = _noise_tiled(shape, rng, 0.25 / my, 0.25 / mx)
    lum = 1.0 + 0.06 * broad + 0.035 * mid + 0.02 * fine + 0.035 * pores
    col = np.empty((h, w, 3), np.float32)
    col[..., 0] = tone[0] * lum * (1.0 + 0.03 * broad)
    col[..., 1] = tone[1] * lum
    col[..., 2] = tone[2] * lum * (1.0 - 0.03 * broad)
    hair = np.array(sk["hair"], np.float32)
    LONd = np.degrees(np.abs(lon_all))[None, :]
    LATd = np.degrees(lat_all)[:, None]
    front_line = math.degrees((y_nasion + 46.0 + sk["hairline"]) / R)
    temple = 1.0 + 0.6 * (person.sex == "male") * smoothstep((np.float32(sk["hairline"]) - 5.0) / 10.0)
    line = front_line + 6.0 * temple * smoothstep((LONd - 8.0) / 30.0)  # receding at the temples
    line = line - (front_line + 8.0) * smoothstep((LONd - 55.0) / 30.0)  # down over the ears
    line = line - 25.0 * smoothstep((LONd - 110.0) / 50.0)  # to the nape
    hairmask = smoothstep((LATd - line) / 2.5)
    ear = bump(np.hypot((LONd - 90.0) / 10.0, (LATd - 0.0) / 9.0))  # keep the ears bare
    hairmask = hairmask * (1.0 - ear)
    strands = _noise_tiled(shape, rng, 5.0 / my, 0.35 / mx)
    hairlum = 1.0 + 0.2 * strands + 0.1 * mid
    col = col + hairmask[..., None] * (hair[None, None, :] * hairlum[..., None] - col)

    # ---- the face: everything else lives within this crop
    r1 = int(h * (LAT_MAX - math.radians(-80.0)) / (LAT_MAX - LAT_MIN))
    r0 = int(h * (LAT_MAX - math.radians(60.0)) / (LAT_MAX - LAT_MIN))
    c0 = int(w * (math.pi - math.radians(85.0)) / (2 * math.pi))
    c1 = w - c0
    lon = lon_all[c0:c1]
    lat = lat_all[r0:r1]
    fshape = (r1 - r0, c1 - c0)
    X = (R * lon[None, :] * np.cos(lat)[:, None]).astype(np.float32)
    Y = np.broadcast_to((R * lat)[:, None], fshape).astype(np.float32)
    fc = col[r0:r1, c0:c1]
    fmid = mid[r0:r1, c0:c1]
    front = np.cos(lon)[None, :] > 0.0
    # redness: cheeks, nose, chin, plus blotches
    red = np.zeros(fshape, np.float32)
    for side in (1.0, -1.0):
        red += bump(np.hypot((X - side * 36.0) / 22.0, (Y - y_sn - 8.0) / 16.0))
    red += 0.8 * bump(np.hypot(X / 12.0, (Y - y_sn - 8.0) / 10.0))
    red += 0.4 * bump(np.hypot(X / 20.0, (Y - y_st + 35.0) / 14.0))
    red = (red + 0.6 * np.clip(fmid - 0.6, 0, None)) * sk["redness"] * (1.0 - hairmask[r0:r1, c0:c1])
    fc[..., 0] *= 1.0 + 0.10 * red
    fc[..., 1] *= 1.0 - 0.10 * red
    fc[..., 2] *= 1.0 - 0.06 * red
    porous = bump(np.hypot(X / 45.0, (Y - y_sn - 5.0) / 25.0))
    fc *= (1.0 + 0.03 * pores[r0:r1, c0:c1] * porous)[..., None]
    if sk["freckles"] > 0.02:
        spots = _noise_tiled(fshape, rng, 0.6 / my, 0.6 / mx) - 0.5 * fmid
        where = bump(np.hypot(X / 55.0, (Y - y_sn - 10.0) / 30.0))
        fr = smoothstep((spots - (2.9 - 0.9 * sk["freckles"])) / 0.5) * where * sk["freckles"]
        fc *= (1.0 - 0.35 * fr)[..., None]
        fc[..., 2] *= 1.0 - 0.15 * fr
    if p.wrinkles > 0:
        yb = y_eye + 12.0
        wr = np.maximum(np.sin((Y - yb) * (2 * math.pi / 9.0)), 0) ** 6 * bump((Y - yb - 25.0) / 18.0) * bump(X / 40.0)
        fc *= (1.0 - 0.12 * p.wrinkles * wr)[..., None]
    # eyebrows: dense hair strokes along an arch above each eye
    hairs = _noise_tiled(fshape, rng, 0.22 / my, 2.0 / mx, tile=256)
    for side in (1.0, -1.0):
        xb = (X - side * ex) * side  # positive laterally
        arch = y_eye + 11.5 + 2.5 * np.cos(np.clip(xb / 22.0, -1.5, 1.5) * 1.3) - 1.0
        thick = 3.4 * (1.0 - 0.55 * smoothstep((xb - 4.0) / 20.0)) + 0.8
        inside = bump((Y - arch) / thick) * smoothstep((xb + 22.0) / 4.0) * smoothstep((25.0 - xb) / 5.0)
        cover = np.clip(1.6 * inside, 0, 1) * sk["brow_density"]
        stroke = smoothstep((hairs + 1.2 * cover - 0.6) / 0.7) * (inside > 0) * np.clip(cover * 1.5, 0, 1)
        stroke = np.clip(stroke, 0, 0.92)
        fc += stroke[..., None] * (hair[None, None, :] * 0.8 - fc)
    # lash line, lid margins and crease
    LON, LAT = np.broadcast_to(lon[None, :], fshape), np.broadcast_to(lat[:, None], fshape)
    for side in (1, -1):
        u, v = sh.eye_coords(LON, LAT, side)
        box = (np.abs(u) < 26) & (np.abs(v) < 22)
        rows = np.nonzero(box.any(1))[0]
        cols = np.nonzero(box.any(0))[0]
        if not rows.size:
            continue
        rs, cs = slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)
        u, v = u[rs, cs], v[rs, cs]
        L = sh.EYE_HALF_WIDTH
        xc = np.clip(u / L, -1, 1)
        base = np.clip(1 - xc * xc, 0, 1)
        top = sh.EYE_UPPER * base**0.75 * (1 + 0.25 * xc)
        bottom = -sh.EYE_LOWER * base**0.9
        lash = np.exp(-(((v - top) / 0.8) ** 2)) * smoothstep((L + 2.0 - np.abs(u)) / 1.5)
        lash += 0.5 * np.exp(-(((v - bottom) / 0.5) ** 2)) * (np.abs(u) < L)
        inner = sh.eyelid_aperture(u, v)
        crease = np.exp(-(((v - sh.EYE_UPPER - 3.5) / 1.2) ** 2)) * bump(u / 16.0)
        sub = fc[rs, cs]
        sub *= (1.0 - 0.85 * np.clip(lash, 0, 1) - 0.3 * inner - 0.15 * crease)[..., None]
        lid = bump(np.hypot(u / 18.0, (v - 6.0) / 7.0)) * (v > top)
        sub[..., 0] *= 1.0 + 0.06 * lid
        under = bump(np.hypot(u / 14.0, (v + 7.0) / 4.0))  # a little shadow-coloured skin under the eye
        sub *= (1.0 - 0.08 * under * (0.5 + p.sag))[..., None]
    # nostrils and alar creases
    for side in (1.0, -1.0):
        nos = bump(np.hypot((X - side * 5.5) / 3.4, (Y - y_sn - 2.0) / 2.0))
        fc *= (1.0 - 0.8 * nos)[..., None]
        ala = bump(np.hypot((X - side * (p.nose_width / 2 - 5.0)) / 3.0, (Y - y_sn - 6.5) / 3.0))
        fc *= (1.0 - 0.15 * ala)[..., None]
    # stubble
    if sk["beard"] > 0:
        dots = _noise_tiled(fshape, rng, 0.22 / my, 0.22 / mx)
        beard = (
            smoothstep((y_sn - 3.0 - Y) / 4.0)
            * smoothstep((Y - (y_st - 95.0)) / 10.0)
            * smoothstep((75.0 - np.abs(X)) / 10.0)
        )
        lipzone = bump(np.hypot(X / (p.mouth_width / 2 + 1.0), (Y - y_st + 1.5) / 9.5))
        beard *= 1.0 - smoothstep(lipzone / 0.3)
        stub = smoothstep((dots - 0.4) / 0.8) * beard * sk["beard"]
        fc += (0.55 * stub)[..., None] * (hair[None, None, :] - fc)
    # lips: vermilion darker and redder, vertical lip lines, darker inner lip
    lc = p.mouth_width / 2.0
    th = p.lip_thickness * (1.0 - 0.25 * p.sag)
    across = np.clip(1.0 - (X / lc) ** 2, 0.0, 1.0)
    v = Y - y_st
    bow = 1.2 * np.exp(-(((np.abs(X) - 5.5) / 3.0) ** 2)) - 0.8 * np.exp(-((X / 2.0) ** 2))
    up_border = (7.5 * th + 1.0) * (0.45 + 0.55 * np.sqrt(across)) + bow * across
    lo_border = (8.5 * th + 1.0) * (0.35 + 0.65 * np.sqrt(across))
    inside = (np.abs(X) < lc) & (v < up_border) & (v > -lo_border)
    edge = np.minimum(up_border - v, v + lo_border)
    verm = smoothstep(edge / 0.5) * inside * smoothstep((lc - np.abs(X)) / 1.5)
    lipcol = np.array(sk["lip"], np.float32)
    lines = _noise_tiled(fshape, rng, 1.6 / my, 0.18 / mx)
    lipshade = lipcol[None, None, :] * (1.0 + 0.10 * lines + 0.05 * fmid)[..., None]
    innerlip = (np.exp(-np.abs(v) / 1.2) * inside)[..., None]
    lipshade = lipshade * (1.0 - 0.45 * innerlip)
    fc += verm[..., None] * (lipshade - fc)
    roll = np.exp(-(((v - up_border) / 0.6) ** 2)) * (np.abs(X) < lc)
    fc *= (1.0 + 0.08 * roll)[..., None]
    col[r0:r1, c0:c1] = fc
    return col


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
    """Bilinear texture lookup at ``uv`` (..., 2) (the :class:`RigMesh` convention) of an
    (H, W, C) float32 texture, in Rust (:func:`sample_reference` is the same in numpy)."""
    from .. import _core

    tex = np.ascontiguousarray(texture, dtype=np.float32)
    if tex.ndim != 3:
        return sample_reference(tex, uv)
    flat = np.ascontiguousarray(np.asarray(uv, dtype=np.float64).reshape(-1, 2))
    return _core.rig_sample_texture(tex, flat).reshape(np.shape(uv)[:-1] + (tex.shape[2],))


def sample_reference(texture: F32, uv: NDArray[np.float64]) -> F32:
    """:func:`sample` in numpy."""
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
