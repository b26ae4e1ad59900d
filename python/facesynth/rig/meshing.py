"""Tessellation of a posed :class:`~facesynth.rig.person.Person` into a :class:`RigMesh`.

The skin is a grid over the material angles, denser on the face and densest across the lip
seam and the lid fissures; the grid has a row exactly on each cut and columns exactly at its
ends, and the cut's row is doubled between them (an upper and a lower copy) so the lips and
lids can part. The inner layers are small parametric grids. Every vertex is a material point
moved by the same functions the truth uses.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .person import (
    CAVITY,
    EYEBALL,
    LOWER_TEETH,
    SKIN,
    TONGUE,
    UPPER_TEETH,
    FrameState,
    Person,
    RigMesh,
)
from .shape import LAT_MAX, LAT_MIN

F64 = NDArray[np.float64]


def _nodes(lo: float, hi: float, spacing: F64, grid: F64, count: int) -> F64:
    """``count`` nodes from lo to hi with local spacing proportional to ``spacing(grid)``."""
    dens = 1.0 / spacing
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * np.diff(grid))])
    return np.interp(np.linspace(0.0, cum[-1], count), cum, grid)


def _snap(nodes: F64, values: list[float]) -> tuple[F64, list[int]]:
    nodes = nodes.copy()
    idx = []
    for v in values:
        i = int(np.argmin(np.abs(nodes - v)))
        nodes[i] = v
        idx.append(i)
    if np.any(np.diff(nodes) <= 0):
        raise ValueError("resolution: too coarse to place the lip and lid cuts (use >= 0.05)")
    return nodes, idx


class _Topology:
    def __init__(self, person: Person, resolution: float) -> None:
        p = person
        scale = math.sqrt(resolution)
        n_lon = max(int(round(300 * scale)), 24)
        n_lat = max(int(round(150 * scale)), 16)
        # longitude: fine on the face (|lon| < 60 deg), coarse at the back
        g = np.linspace(-math.pi, math.pi, 4001)
        sp_lon = 1.0 + 3.5 * (1.0 - np.exp(-((g / math.radians(55)) ** 4)))
        lon = _nodes(-math.pi, math.pi, sp_lon, g, n_lon)
        # latitude: fine over the face, finest across the lip seam and the eye fissures
        gl = np.linspace(LAT_MIN, LAT_MAX, 6001)
        v_m = (gl - p.mouth_lat) * p.mouth_ky
        lat_e = p.eye_frames[1][1]
        v_e = (gl - lat_e) * p.eye_frames[1][3]
        face = (gl > math.radians(-70)) & (gl < math.radians(45))
        sp_lat = np.where(face, 1.0, 2.6)
        sp_lat = np.minimum(sp_lat, 0.45 + 0.55 * (1 - np.exp(-((v_e / 9.0) ** 2))))
        sp_lat = np.minimum(sp_lat, 0.12 + 0.88 * (1 - np.exp(-((v_m / 12.0) ** 2))))
        lat = _nodes(LAT_MIN, LAT_MAX, sp_lat, gl, n_lat)
        # exact rows and columns for the cuts
        lon_c = p.Lc / p.mouth_kx
        eyes = []
        for side in (1, -1):
            lon0, _, kx, _ = p.eye_frames[side]
            eyes += [lon0 - p.Le / kx, lon0 + p.Le / kx]
        lon, col = _snap(lon, [p.mouth_lon - lon_c, p.mouth_lon + lon_c, *eyes])
        lat, row = _snap(lat, [p.mouth_lat, lat_e])
        nl, nt = lon.size, lat.size
        LON, LAT = np.meshgrid(lon, lat)
        mat = np.stack([LON.ravel(), LAT.ravel()], -1)
        ii, jj = np.meshgrid(np.arange(nl - 1), np.arange(nt - 1))
        a = (jj * nl + ii).ravel()
        quads = np.stack([a, a + 1, a + nl + 1, a + nl], -1)
        cell_row = jj.ravel()
        cell_col = ii.ravel()
        sheet = np.where(person.sheet_valid(mat[:, 0], mat[:, 1], np.zeros(len(mat))), 0, 1)
        extra = []
        for r, (c0, c1) in ((row[0], (col[0], col[1])), (row[1], (col[2], col[3])), (row[1], (col[5], col[4]))):
            lo_c, hi_c = min(c0, c1), max(c0, c1)
            inner = np.arange(lo_c + 1, hi_c)
            orig = r * nl + inner
            new = len(mat) + sum(len(e) for e in extra) + np.arange(len(inner))
            extra.append(orig)
            remap = dict(zip(orig.tolist(), new.tolist()))
            below = np.nonzero((cell_row == r - 1) & (cell_col >= lo_c) & (cell_col < hi_c))[0]
            sub = quads[below]
            for k in range(4):
                col_k = sub[:, k]
                hit = np.isin(col_k, orig)
                col_k[hit] = [remap[x] for x in col_k[hit].tolist()]
            quads[below] = sub
            sheet[orig] = 0
        dup = np.concatenate(extra) if extra else np.zeros(0, np.intp)
        mat = np.concatenate([mat, mat[dup]])
        sheet = np.concatenate([sheet, np.ones(len(dup), dtype=sheet.dtype)])
        faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
        # a cap at the crown
        top = (nt - 1) * nl + np.arange(nl - 1)
        pole = len(mat)
        faces = np.concatenate([faces, np.stack([top, np.full_like(top, pole), top + 1], -1)[:, [0, 2, 1]]])
        self.material = mat
        self.sheet = sheet
        self.faces = faces.astype(np.int32)
        self.top_row = (nt - 1) * nl + np.arange(nl)
        self.uv = np.concatenate(
            [person.skin_uv(mat[:, 0], mat[:, 1]), [[0.5, 0.5 * 0.0 + 0.0]]]
        ).astype(np.float32)
        self.n_lon = nl
        self.n_lat = nt
        self.layers = self._layers(person, resolution)

    @staticmethod
    def _layers(person: Person, resolution: float) -> list[tuple[int, F64, F64, NDArray[np.int32]]]:
        s = math.sqrt(resolution)
        out = []

        def grid(a0: float, a1: float, b0: float, b1: float, na: int, nb: int) -> tuple[F64, F64, NDArray[np.int32]]:
            na, nb = max(int(na * s), 4), max(int(nb * s), 3)
            A, B = np.meshgrid(np.linspace(a0, a1, na), np.linspace(b0, b1, nb))
            ii, jj = np.meshgrid(np.arange(na - 1), np.arange(nb - 1))
            q = (jj * na + ii).ravel()
            f = np.concatenate([np.stack([q, q + 1, q + na + 1], -1), np.stack([q, q + na + 1, q + na], -1)])
            return A.ravel(), B.ravel(), f.astype(np.int32)

        for side in (0, 1):
            a, b, f = grid(-1.75, 1.75, -1.4, 1.4, 44, 36)
            out.append((EYEBALL, a + 10.0 * side, b, f))
        a, b, f = grid(-1.3, 1.3, 0.0, 16.0, 70, 14)
        out.append((UPPER_TEETH, a, b, f))
        a, b, f = grid(-1.3, 1.3, -16.0, 0.0, 70, 14)
        out.append((LOWER_TEETH, a, b, f))
        a, b, f = grid(-1.7, 1.7, -0.4, 1.5, 40, 22)
        out.append((TONGUE, a, b, f))
        box = person.mouth_geometry["box"]
        a, b, f = grid(box[0] - 0.05, box[1] + 0.05, box[2] - 0.05, box[3] + 0.05, 30, 22)
        out.append((CAVITY, a, b, f))
        return out


_TOPOLOGY: dict[tuple[int, float], _Topology] = {}


def topology(person: Person, resolution: float) -> _Topology:
    key = (id(person), float(resolution))
    topo = _TOPOLOGY.get(key)
    if topo is None or getattr(topo, "_person", None) is not person:
        if len(_TOPOLOGY) > 16:
            _TOPOLOGY.clear()
        topo = _Topology(person, resolution)
        topo._person = person  # type: ignore[attr-defined]
        _TOPOLOGY[key] = topo
    return topo


def build_mesh(person: Person, state: FrameState, resolution: float) -> RigMesh:
    try:
        res = float(resolution)
    except (TypeError, ValueError):
        raise ValueError(f"resolution: expected a number, got {resolution!r}") from None
    if not (math.isfinite(res) and 0.05 <= res <= 4.0):
        raise ValueError(f"resolution: expected a scale between 0.05 and 4 (1 = ~100k triangles), got {resolution!r}")
    topo = topology(person, res)
    mat = topo.material
    skin = person.skin_points(mat[:, 0], mat[:, 1], topo.sheet, state)
    pole = skin[topo.top_row].mean(0, keepdims=True)
    pole_dir = np.array([[0.0, 1.0, 0.0]])
    pole = pole_dir * float(np.linalg.norm(pole))
    verts = [skin, pole]
    faces = [topo.faces]
    uvs = [topo.uv]
    mats = [np.concatenate([mat, [[0.0, math.pi / 2]]])]
    layers = [np.full(len(skin) + 1, SKIN, np.uint8)]
    offset = len(skin) + 1
    for layer, a, b, f in topo.layers:
        pts = person.layer_points(layer, a, b, state)
        verts.append(pts)
        faces.append(f + offset)
        uvs.append(person.layer_uv(layer, a, b).astype(np.float32))
        mats.append(np.stack([a, b], -1))
        layers.append(np.full(len(pts), layer, np.uint8))
        offset += len(pts)
    return RigMesh(
        vertices=np.concatenate(verts),
        faces=np.concatenate(faces).astype(np.int32),
        uv=np.concatenate(uvs).astype(np.float32),
        material=np.concatenate(mats).astype(np.float32),
        layer=np.concatenate(layers),
    )
