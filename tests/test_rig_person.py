"""The rig's people: proportions, mesh vs truth maps, exact true flow, distinct people, errors.

References are independent of the project's kernels: trimesh ray casting on the rig's mesh,
the model's own forward warp, and Ellipsoid.project.
"""

import math

import numpy as np
import pytest

import facesynth
from facesynth.rig import VISEME_POSES, FrameState, Person, truth_maps
from facesynth.rig.person import EYEBALL, SKIN
from facesynth.rig.shape import HeadShape
from facesynth.rig.truth import true_flow

SHAPE = (120, 150)


@pytest.fixture(scope="module")
def person():
    p = Person.random(4)
    # a flat albedo keeps the module fast; texture has its own test below
    p._texture = np.full((2048, 2048, 3), 0.5, np.float32)
    return p


@pytest.fixture(scope="module")
def ellipsoid():
    # deliberately not the model's reference ellipsoid
    return facesynth.Ellipsoid([2.0, -18.0, 6.0], np.eye(3), [82.0, 112.0, 98.0], extent=(-80, 80, -70, 55))


def state(v, blink=0.0):
    return FrameState(VISEME_POSES[v], blink)


def test_proportions_on_mesh(person):
    m = person.mesh(FrameState())
    skin = m.vertices[m.layer == SKIN]
    lm = person.shape.lm
    band = skin[np.abs(skin[:, 1] - lm.eye_centre[1] - 30) < 10]
    width = band[:, 0].max() - band[:, 0].min()
    assert 125 < width < 185
    eyes = m.vertices[m.layer == EYEBALL]
    left, right = eyes[eyes[:, 0] > 0].mean(0), eyes[eyes[:, 0] < 0].mean(0)
    ipd = abs(left[0] - right[0])
    assert 52 < ipd < 74
    # nose: tip protrusion ahead of the subnasale along z, measured on the midline
    mid = skin[np.abs(skin[:, 0]) < 1.0]
    nose = mid[(mid[:, 1] > lm.subnasale[1] - 10) & (mid[:, 1] < lm.nasion[1]) & (mid[:, 2] > 40)]
    tip = nose[np.argmax(nose[:, 2])]
    below = mid[(mid[:, 1] < tip[1] - 4) & (mid[:, 1] > tip[1] - 20) & (mid[:, 2] > 40)]
    protrusion = tip[2] - below[:, 2].min()
    assert 10 < protrusion < 32
    # mouth width: the lip corners (ends of the cut) posed in 3D
    lon_c = person.Lc / person.mouth_kx
    corners = person.skin_points(
        np.array([person.mouth_lon - lon_c, person.mouth_lon + lon_c]), np.full(2, person.mouth_lat), 0, FrameState()
    )
    assert 38 < np.linalg.norm(corners[0] - corners[1]) < 64
    # head height: crown to chin
    assert 200 < skin[:, 1].max() - (lm.menton_y) < 265


def test_mesh_layout(person):
    m = person.mesh(state(10))
    assert m.vertices.dtype == np.float64 and m.faces.dtype == np.int32
    assert m.uv.dtype == np.float32 and m.material.dtype == np.float32 and m.layer.dtype == np.uint8
    assert 80_000 < len(m.faces) < 130_000
    assert m.faces.max() < len(m.vertices) and np.isfinite(m.vertices).all()
    assert (m.uv >= 0).all() and (m.uv <= 1).all()
    # outward winding on the face: normals of frontal skin faces point to +z
    tri = m.vertices[m.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centre = tri.mean(1)
    front = (m.layer[m.faces[:, 0]] == SKIN) & (centre[:, 2] > 60) & (np.abs(centre[:, 0]) < 30)
    assert np.mean(n[front, 2] > 0) > 0.97
    small = person.mesh(FrameState(), resolution=0.2)
    assert len(small.faces) < 0.35 * len(m.faces)


@pytest.mark.parametrize("viseme", [0, 10, 13])
def test_mesh_agrees_with_truth(person, ellipsoid, viseme):
    import trimesh

    st = state(viseme, blink=0.5 if viseme == 10 else 0.0)
    t = truth_maps(person, st, ellipsoid, SHAPE)
    m = person.mesh(st, resolution=2.0)
    mesh = trimesh.Trimesh(m.vertices, m.faces, process=False)
    rays = ellipsoid.rays(SHAPE).reshape(-1, 3).astype(np.float64)
    D = t.displacement.ravel().astype(np.float64)
    L = t.layer
    same = np.ones(SHAPE, bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= np.roll(np.roll(L, dy, 0), dx, 1) == L
    rng = np.random.default_rng(0)
    face = np.nonzero(same.ravel() & np.isfinite(D))[0]
    pick = rng.choice(face, size=min(2500, face.size), replace=False)
    c = ellipsoid.centre
    far = 400.0
    origins = c + far * rays[pick]
    loc, idx_ray, _ = mesh.ray.intersects_location(origins, -rays[pick], multiple_hits=False)
    hit = np.full(len(pick), np.nan)
    hit[idx_ray] = far - np.linalg.norm(loc - origins[idx_ray], axis=1)
    err = np.abs(hit - D[pick])
    assert np.isfinite(err).mean() > 0.99
    err = err[np.isfinite(err)]
    assert np.median(err) < 0.02
    assert np.percentile(err, 95) < 0.12


def test_true_flow_matches_moved_vertices(person, ellipsoid):
    sp, sq = state(0), FrameState(VISEME_POSES[10], 0.0, (0.08, -0.04))
    flow = true_flow(person, sp, sq, ellipsoid, SHAPE)
    assert flow.shape == SHAPE + (2,) and flow.dtype == np.float32
    mp = person.mesh(sp)
    mq = person.mesh(sq)
    skin = np.isin(mp.layer, [SKIN, EYEBALL])
    pp = ellipsoid.project(mp.vertices[skin], SHAPE)
    pq = ellipsoid.project(mq.vertices[skin], SHAPE)
    tp = truth_maps(person, sp, ellipsoid, SHAPE)
    H, W = SHAPE
    inside = (pp[:, 0] > 1) & (pp[:, 0] < W - 2) & (pp[:, 1] > 1) & (pp[:, 1] < H - 2)
    col, row = pp[inside, 0], pp[inside, 1]
    ci, ri = np.round(col).astype(int), np.round(row).astype(int)
    visible = np.abs(tp.displacement[ri, ci] - pp[inside, 2]) < 0.3
    c0, r0 = np.floor(col).astype(int), np.floor(row).astype(int)
    fx, fy = (col - c0)[:, None], (row - r0)[:, None]
    F = (
        flow[r0, c0] * (1 - fx) * (1 - fy)
        + flow[r0, c0 + 1] * fx * (1 - fy)
        + flow[r0 + 1, c0] * (1 - fx) * fy
        + flow[r0 + 1, c0 + 1] * fx * fy
    )
    expected = pq[inside, :2] - pp[inside, :2]
    ok = visible & np.isfinite(F).all(1)
    moved = np.linalg.norm(expected, axis=1) > 0.5
    assert (ok & moved).sum() > 200  # the jaw and lips really move
    err = np.linalg.norm(F[ok] - expected[ok], axis=1)
    assert np.median(err) < 0.02
    assert np.percentile(err, 95) < 0.1


def test_flow_is_nan_where_hidden(person, ellipsoid):
    flow = true_flow(person, state(10), state(1), ellipsoid, SHAPE)
    t = truth_maps(person, state(10), ellipsoid, SHAPE)
    inner = (t.layer == 5)  # the cavity carries no flow
    assert inner.any() and np.isnan(flow[inner]).all()
    teeth = (t.layer == 3)  # lower teeth seen open in p are behind closed lips in q
    assert teeth.any() and np.isnan(flow[teeth]).all()


def test_truth_maps_layout(person, ellipsoid):
    t = truth_maps(person, state(11), ellipsoid, SHAPE)
    assert t.displacement.dtype == np.float32 and t.texture.shape == SHAPE + (3,)
    assert set(np.unique(t.confidence)) <= {0.0, 1.0}
    assert np.array_equal(np.isfinite(t.displacement), t.confidence == 1)
    assert 60 < np.nanmedian(t.displacement) < 140


def test_people_are_distinct():
    people = [Person.random(s) for s in range(51)]
    names = sorted(people[0].params.to_dict())
    P = np.array([[p.params.to_dict()[k] for k in names] for p in people])
    P = (P - P.mean(0)) / P.std(0)
    tone = np.array([p.skin["tone"] + p.skin["lip"] for p in people]) * 20
    desc = np.hstack([P, tone])
    dist = np.linalg.norm(desc[:, None] - desc[None], axis=-1)
    np.fill_diagonal(dist, np.inf)
    assert dist.min() > 1.0
    # the shapes differ on the face itself, not just in their parameters
    lon, lat = np.meshgrid(np.linspace(-0.7, 0.7, 15), np.linspace(-0.9, 0.5, 15))
    R = np.array([HeadShape(p.params).radius(lon, lat).ravel() for p in people])
    rms = np.sqrt(((R[:, None] - R[None]) ** 2).mean(-1))
    np.fill_diagonal(rms, np.inf)
    assert rms.min() > 0.8
    assert {p.sex for p in people} == {"female", "male"}
    assert Person.random(7).to_dict() == Person.random(7).to_dict()
    assert Person.from_dict(people[3].to_dict()).to_dict() == people[3].to_dict()


@pytest.mark.parametrize("seed", ["3", -1, 2.5, True, None])
def test_bad_seed(seed):
    with pytest.raises(ValueError, match="seed"):
        Person.random(seed)


def test_bad_arguments(person, ellipsoid):
    with pytest.raises(ValueError, match="resolution"):
        person.mesh(FrameState(), resolution=0)
    with pytest.raises(ValueError, match="resolution"):
        person.mesh(FrameState(), resolution=100)
    with pytest.raises(ValueError, match="shape"):
        truth_maps(person, FrameState(), ellipsoid, (1, 1))
    with pytest.raises(ValueError, match="state"):
        truth_maps(person, "aa", ellipsoid, SHAPE)
    with pytest.raises(ValueError, match="blink"):
        FrameState(blink=2.0)


def test_texture_detail():
    p = Person.random(11)
    tex = p.texture
    assert tex.shape == (2048, 2048, 3) and tex.dtype == np.float32
    assert tex.min() >= 0 and tex.max() <= 1
    # detail at all scales on the cheek: fine (pores) and coarse variation both present
    from facesynth.rig.person import Person as P

    uv = P.skin_uv(np.array([0.35]), np.array([-0.25]))[0]
    r, c = int(uv[1] * 2048), int(uv[0] * 2048)
    patch = tex[r - 40 : r + 40, c - 40 : c + 40].mean(-1)
    fine = np.abs(np.diff(patch, axis=1)).mean() / patch.mean()
    assert fine > 0.01
    # lips are redder than the cheek
    lip_uv = P.skin_uv(np.array([0.0]), np.array([p.mouth_lat + 4.0 / p.mouth_ky]))[0]
    lip = tex[int(lip_uv[1] * 2048), int(lip_uv[0] * 2048)]
    cheek = tex[r, c]
    assert lip[0] / lip[1] > cheek[0] / cheek[1]
    assert math.isfinite(float(tex.sum()))


def test_truth_depends_on_the_state_only(person, ellipsoid):
    a = truth_maps(person, state(12), ellipsoid, SHAPE)
    truth_maps(person, state(10), ellipsoid, SHAPE)
    b = truth_maps(person, state(12), ellipsoid, SHAPE)
    assert np.array_equal(a.displacement, b.displacement, equal_nan=True)
    assert np.array_equal(a.layer, b.layer) and np.array_equal(a.texture, b.texture)


def test_truth_from_threads_matches_serial(person, ellipsoid):
    from concurrent.futures import ThreadPoolExecutor

    flat = person._texture
    person._texture = np.random.default_rng(0).random((2048, 2048, 3), dtype=np.float32)
    try:
        shape = (64, 80)  # a fresh cache, built while the threads race
        states = [state(v) for v in (0, 10, 12, 13)]
        with ThreadPoolExecutor(2) as pool:
            threaded = list(pool.map(lambda s: truth_maps(person, s, ellipsoid, shape), states))
        for s, t in zip(states, threaded):
            serial = truth_maps(person, s, ellipsoid, shape)
            assert np.array_equal(serial.texture, t.texture)
            assert np.array_equal(serial.displacement, t.displacement, equal_nan=True)
    finally:
        person._texture = flat
        person.__dict__.get("_truth_caches", {}).clear()


def test_rust_skin_warp_and_solve_match_the_python_model(person):
    from facesynth import _core
    from facesynth.rig import truth as truth_module

    rng = np.random.default_rng(7)
    n = 4000
    lon, lat = rng.uniform(-1.4, 1.4, n), rng.uniform(-1.0, 0.8, n)
    sheet = rng.integers(0, 2, n).astype(np.uint8)
    for pose in (VISEME_POSES[0], VISEME_POSES[1], VISEME_POSES[9], VISEME_POSES[14]):
        for blink in (0.0, 0.7):
            s = FrameState(pose, blink)
            py = person.skin_points(lon, lat, sheet, s)
            rs = _core.rig_skin_points(person.packed_skin(), person.table[2], truth_module.skin_state(s), np.stack([lon, lat], 1), sheet)
            assert np.abs(py - rs).max() < 1e-9
    # The solve: the numpy reference and the kernel land on the same material points.
    s = FrameState(VISEME_POSES[9], 0.4)
    idx = rng.choice(n, 500, replace=False)
    target = person.skin_points(lon[idx], lat[idx], 1, s)
    c = np.array([0.0, -20.0, 0.0])
    d = target - c
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    e1 = np.cross(np.array([0.0, 1.0, 0.0]), d)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(d, e1)
    m0 = np.stack([lon[idx], lat[idx]], 1) + rng.normal(0, 0.01, (500, 2))
    t_py, m_py, ok_py = truth_module._solve_skin_reference(person, s, c, d, e1, e2, m0, 1)
    t_rs, m_rs, ok_rs = truth_module._solve_skin(person, s, c, d, e1, e2, m0, 1)
    assert ok_rs.mean() > 0.9 and np.array_equal(ok_py, ok_rs)
    assert np.abs(t_py - t_rs)[ok_rs].max() < 1e-6 and np.abs(m_py - m_rs)[ok_rs].max() < 1e-8


def test_coarse_to_fine_truth_matches_the_cold_solve_and_the_mesh(person, ellipsoid, monkeypatch):
    # The truth's lattice solve (every 4th ray cold, the rest warm from their neighbours)
    # against every ray solved cold from its neutral hit: the same surface to the solve's
    # tolerance almost everywhere. Where the two land on different roots (an open mouth or
    # a closing lid folds the skin over a ray), trimesh's ray cast on the fine mesh decides:
    # the lattice must agree with it at least as often as the cold solve.
    import trimesh

    from facesynth.rig import truth as truth_module

    shape = (160, 200)
    cold = lambda person, state, c, d, e1, e2, m0, sheet, pixels, width: truth_module._solve_skin(  # noqa: E731
        person, state, c, d, e1, e2, m0, sheet
    )
    rays = ellipsoid.rays(shape).astype(np.float64)
    wins = {"lattice": 0, "cold": 0}
    for v, blink in ((0, 0.0), (9, 0.4), (12, 0.0), (14, 0.9)):
        s = state(v, blink)
        fast = truth_maps(person, s, ellipsoid, shape)
        with monkeypatch.context() as mp:
            mp.setattr(truth_module, "_solve_skin_grid", cold)
            slow = truth_maps(person, s, ellipsoid, shape)
        assert np.array_equal(np.isfinite(fast.displacement), np.isfinite(slow.displacement))
        assert (fast.layer != slow.layer).mean() < 5e-4
        both = np.isfinite(fast.displacement)
        diff = np.abs(fast.displacement - slow.displacement)
        differ = both & (diff > 1e-3)
        assert differ.mean() < 5e-4
        skin = both & ~differ & (fast.layer == SKIN) & (slow.layer == SKIN)
        assert np.abs(fast.material - slow.material)[skin].max() < 1e-4
        if differ.any():
            m = person.mesh(s, resolution=2.0)
            mesh = trimesh.Trimesh(m.vertices, m.faces, process=False)
            d = rays[differ]
            origins = ellipsoid.centre + 400.0 * d
            loc, idx, _ = mesh.ray.intersects_location(origins, -d, multiple_hits=False)
            hit = np.full(len(d), np.nan)
            hit[idx] = 400.0 - np.linalg.norm(loc - origins[idx], axis=1)
            f_err = np.abs(fast.displacement[differ] - hit)
            s_err = np.abs(slow.displacement[differ] - hit)
            wins["lattice"] += int((f_err < s_err).sum())
            wins["cold"] += int((s_err < f_err).sum())
    assert wins["lattice"] >= wins["cold"], wins


def test_rust_texture_lookup_is_the_numpy_one():
    from facesynth.rig.texture import sample, sample_reference

    rng = np.random.default_rng(3)
    tex = rng.random((64, 48, 3), dtype=np.float32)
    uv = np.concatenate([rng.uniform(-0.1, 1.1, (5000, 2)), [[0.0, 0.0], [1.0, 1.0], [0.5, 0.999999]]])
    assert sample(tex, uv).tobytes() == sample_reference(tex, uv).tobytes()
    assert sample(tex, uv.reshape(-1, 1, 2)).shape == (len(uv), 1, 3)
