"""The hybrid shape + colour flow (paper §3.3) against flows whose truth is known by
construction: frames made with cv2.remap from a chosen field, never by facesynth's kernels."""

import cv2
import numpy as np
import pytest
from opencv_flows import opencv_methods
from scipy.ndimage import gaussian_filter

import facesynth as fs


def grid(h, w):
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return x, y


def rich(shape, seed):
    """Texture with detail at several scales (pores to blotches)."""
    rng = np.random.default_rng(seed)
    img = sum(gaussian_filter(rng.standard_normal(shape), s) * s for s in (1.0, 2.5, 6.0))
    return (0.5 + 0.15 * img / np.std(img)).astype(np.float32)


PAD = 24


def remap(img, back):
    """q(y) = p(y + back(y)), OpenCV bilinear: the independent frame generator. ``img`` has
    a margin of PAD pixels all round, so every pixel of q sees real content; the result is
    cropped to the flow's grid (p is ``img`` cropped likewise)."""
    x, y = grid(*back.shape[:2])
    mx, my = x + back[..., 0] + PAD, y + back[..., 1] + PAD
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def crop(img):
    return np.ascontiguousarray(img[PAD:-PAD, PAD:-PAD])


def invert(back, iterations=60):
    """The forward flow F of a smooth backward field B: F(x) = B^-1, by the fixed point
    F(x) = -B(x + F(x))."""
    x, y = grid(*back.shape[:2])
    f = np.zeros_like(back)
    for _ in range(iterations):
        f = -cv2.remap(back, x + f[..., 0], y + f[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return f


def epe(flow, truth, region):
    return float(np.sqrt(((flow - truth) ** 2).sum(-1))[region].mean())


def inner(h, w, margin):
    m = np.zeros((h, w), bool)
    m[margin:-margin, margin:-margin] = True
    return m


def shape_map(shape, seed):
    """A displacement map in mm: a dome with detail."""
    h, w = shape
    x, y = grid(h, w)
    dome = 120.0 - 0.002 * ((x - w / 2) ** 2 + (y - h / 2) ** 2)
    return (dome + 3.0 * (rich(shape, seed) - 0.5)).astype(np.float32)


@pytest.mark.parametrize("shift", [(3.0, -2.0), (2.37, -1.61), (-11.6, 7.3)])
def test_translation_recovered(shift):
    h, w = 96, 112
    t = rich((h + 2 * PAD, w + 2 * PAD), 0)
    d = shape_map((h + 2 * PAD, w + 2 * PAD), 1)
    back = np.empty((h, w, 2), np.float32)
    back[..., 0], back[..., 1] = -shift[0], -shift[1]
    tq, dq = remap(t, back), remap(d, back)
    flow = fs.hybrid_flow(crop(d), crop(t), dq, tq)
    region = inner(h, w, 16)
    truth = np.empty_like(flow)
    truth[..., 0], truth[..., 1] = shift
    assert flow.dtype == np.float32 and flow.shape == (h, w, 2) and np.isfinite(flow).all()
    assert epe(flow, truth, region) < 0.05


def test_large_maps_refined_at_reduced_resolution_and_upsampled():
    # 384 x 384 has more than 2**17 pixels: by default the work starts at 192 x 192 and the
    # field is upsampled, the same for any thread count. That costs precision on a texture
    # with pixel-scale detail (measured 0.079 px, against 0.024 refined at full resolution).
    h = w = 384
    shift = (5.3, -3.7)
    t = rich((h + 2 * PAD, w + 2 * PAD), 3)
    d = shape_map((h + 2 * PAD, w + 2 * PAD), 4)
    back = np.empty((h, w, 2), np.float32)
    back[..., 0], back[..., 1] = -shift[0], -shift[1]
    tq, dq = remap(t, back), remap(d, back)
    try:
        fs.set_num_threads(1)
        one = fs.hybrid_flow(crop(d), crop(t), dq, tq)
        fs.set_num_threads(2)
        two = fs.hybrid_flow(crop(d), crop(t), dq, tq)
    finally:
        fs.set_num_threads(0)
    assert np.array_equal(one, two)
    truth = np.empty_like(one)
    truth[..., 0], truth[..., 1] = shift
    region = inner(h, w, 24)
    full = fs.hybrid_flow(crop(d), crop(t), dq, tq, refine_from=0)
    assert epe(one, truth, region) < 0.1
    assert epe(full, truth, region) < 0.05


def smooth_back_field(h, w, amp, seed):
    rng = np.random.default_rng(seed)
    f = np.stack([gaussian_filter(rng.standard_normal((h, w)), 14) for _ in range(2)], -1)
    return (amp * f / np.abs(f).max()).astype(np.float32)


@pytest.fixture(scope="module")
def deformed():
    h, w = 128, 128
    big = (h + 2 * PAD, w + 2 * PAD)
    t = np.dstack([rich(big, s) for s in (2, 3, 4)])
    d = shape_map(big, 5)
    back = smooth_back_field(h, w, 6.0, 6)
    return crop(d), crop(t), remap(d, back), remap(t, back), invert(back), inner(h, w, 8)


@pytest.mark.parametrize("refine", [False, True])
def test_smooth_deformation_recovered(deformed, refine):
    d, t, dq, tq, truth, region = deformed
    flow = fs.hybrid_flow(d, t, dq, tq, refine=refine)
    assert np.abs(truth).max() > 4.0
    assert epe(flow, truth, region) < (0.22 if refine else 0.3)


def test_flat_texture_aligns_through_shape_and_flat_shape_through_colour(deformed):
    d, t, dq, tq, truth, region = deformed
    flat_t = np.full_like(t, 0.4)
    flat_d = np.full_like(d, 100.0)
    zero = epe(np.zeros_like(truth), truth, region)
    # Texture carries nothing: the shape term alone aligns (and colour alone cannot).
    by_shape = fs.hybrid_flow(d, flat_t, dq, flat_t)
    colour_only = fs.hybrid_flow(d, flat_t, dq, flat_t, shape_weight=0.0)
    assert epe(by_shape, truth, region) < 0.5 < zero * 0.25
    assert epe(colour_only, truth, region) == pytest.approx(zero, rel=1e-6)
    # The reverse: a flat shape, textured colour.
    by_colour = fs.hybrid_flow(flat_d, t, flat_d, tq)
    shape_only = fs.hybrid_flow(flat_d, t, flat_d, tq, shape_weight=1.0)
    assert epe(by_colour, truth, region) < 0.5
    assert epe(shape_only, truth, region) == pytest.approx(zero, rel=1e-6)


def test_nan_in_displacement_maps_tolerated(deformed):
    d, t, dq, tq, truth, region = deformed
    d, dq = d.copy(), dq.copy()
    d[:, :10] = np.nan
    dq[40:50, 60:75] = np.nan
    flow = fs.hybrid_flow(d, t, dq, tq)
    assert np.isfinite(flow).all()
    assert epe(flow, truth, region) < 0.35


def test_grey_and_single_channel_textures_accepted(deformed):
    d, t, dq, tq, truth, region = deformed
    g = lambda c: (0.2126 * c[..., 0] + 0.7152 * c[..., 1] + 0.0722 * c[..., 2]).astype(np.float32)
    # Without the chroma terms an RGB texture counts by its luminance alone.
    a = fs.hybrid_flow(d, t, dq, tq, refine_chroma=0.0)
    b = fs.hybrid_flow(d, g(t), dq, g(tq))
    np.testing.assert_allclose(a, b, atol=1e-3)


def eq345(image, window, x, y):
    """Equations 3-5 evaluated directly over the window of pixel (x, y)."""
    gy, gx = np.gradient(image.astype(np.float64))
    g = np.hypot(gx, gy)
    x0, y0 = x - window // 2, y - window // 2
    win = g[y0 : y0 + window, x0 : x0 + window]
    c = (window - 1) / 2
    v, u = np.mgrid[0:window, 0:window] - c
    xbar = (u * win).sum() / window
    ybar = (v * win).sum() / window
    a, b = u * win - xbar, v * win - ybar
    m20, m02, m11 = (a * a).sum(), (b * b).sum(), (a * b).sum()
    r = np.sqrt((m20 - m02) ** 2 + 4 * m11**2)
    eta = (m20 + m02 + r) / (m20 + m02 - r)
    return win.sum() / eta


def test_matching_quality_is_equations_3_to_5():
    img = rich((48, 48), 7)
    raw = np.array([eq345(img, 10, x, y) for y, x in [(20, 20), (11, 30), (36, 14), (25, 37)]])
    w = fs.matching_quality(img, window=10)
    got = np.array([w[y, x] for y, x in [(20, 20), (11, 30), (36, 14), (25, 37)]])
    # Normalised by the mean over positive windows: compare ratios.
    np.testing.assert_allclose(got / got[0], raw / raw[0], rtol=1e-4)
    assert w[w > 0].mean() == pytest.approx(1.0, rel=1e-5)
    # Windows that leave the image score 0; so do those touching NaN.
    assert w[:5].max() == 0 and w[:, -5:].max() == 0
    d = img.copy()
    d[24, 24] = np.nan
    wd = fs.matching_quality(d, window=10)
    assert wd[20:30, 20:30].max() == 0 and wd[10, 10] > 0
    # A texture is reduced to Rec. 709 luminance.
    rgb = np.dstack([img, img * 0.5, img * 0.25]).astype(np.float32)
    lum = (0.2126 * rgb[..., 0] + 0.7152 * rgb[..., 1] + 0.0722 * rgb[..., 2]).astype(np.float32)
    np.testing.assert_allclose(fs.matching_quality(rgb), fs.matching_quality(lum), rtol=1e-4, atol=1e-6)


def test_matching_quality_prefers_corners_to_edges():
    x, y = grid(40, 40)
    edge = (x > 20).astype(np.float32)
    corner = ((x > 20) & (y > 20)).astype(np.float32)
    we = fs.matching_quality(np.hstack([edge, corner]).astype(np.float32), window=10)
    assert we[21, 61] > 2 * we[10, 21]


def test_same_result_for_any_thread_count(deformed):
    d, t, dq, tq, _, _ = deformed
    try:
        fs.set_num_threads(1)
        one = [fs.hybrid_flow(d, t, dq, tq, refine=r) for r in (False, True)] + [fs.matching_quality(d)]
        fs.set_num_threads(2)
        two = [fs.hybrid_flow(d, t, dq, tq, refine=r) for r in (False, True)] + [fs.matching_quality(d)]
    finally:
        fs.set_num_threads(0)
    for a, b in zip(one, two):
        assert np.array_equal(a, b)


def test_bad_input():
    d = shape_map((40, 40), 0)
    t = rich((40, 40), 1)
    with pytest.raises(ValueError, match="D_q"):
        fs.hybrid_flow(d, t, d[:, :30], t)
    with pytest.raises(ValueError, match="T_q"):
        fs.hybrid_flow(d, t, d, t[:30])
    with pytest.raises(ValueError, match="window"):
        fs.hybrid_flow(d, t, d, t, window=41)
    with pytest.raises(ValueError, match="window"):
        fs.matching_quality(d, window=60)
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="fraction"):
            fs.hybrid_flow(d, t, d, t, fraction=bad)
    with pytest.raises(ValueError, match="shape_weight"):
        fs.hybrid_flow(d, t, d, t, shape_weight=1.5)
    nan = np.full_like(d, np.nan)
    with pytest.raises(ValueError, match="D_p.*NaN"):
        fs.hybrid_flow(nan, t, d, t)
    with pytest.raises(ValueError, match="T_q.*NaN"):
        fs.hybrid_flow(d, t, d, np.full_like(t, np.nan))
    with pytest.raises(ValueError, match="image"):
        fs.matching_quality(nan)
    with pytest.raises(TypeError, match="D_p"):
        fs.hybrid_flow(d.astype(np.float64), t, d, t)
    with pytest.raises(TypeError, match="T_p"):
        fs.hybrid_flow(d, (t * 255).astype(np.uint8), d, t)
    with pytest.raises(ValueError, match="D_p"):
        fs.hybrid_flow(d[None], t, d, t)


# --- on the virtual rig: true maps and true flows from the person model ---------------------

RIG_SHAPE = (256, 256)
RIG_VISEMES = (5, 10, 13)  # a small opening, the widest and a rounded one
# The paper's configuration: matching at every level, no variational refinement.
PAPER = dict(refine=False)
# The peers on grey textures: Farneback, DIS fast and medium, DeepFlow. DualTVL1 is left to
# benches/bench_flow.py: slow, and far behind on the rig (5.5 px in the mouth here).
PEER_METHODS = opencv_methods(with_tvl1=False)
PEERS = tuple(PEER_METHODS)


def rig_pair(person, state_p, state_q):
    from facesynth.rig import truth_maps
    from facesynth.rig.truth import true_flow

    e = fs.Ellipsoid([2.0, -18.0, 6.0], np.eye(3), [82.0, 112.0, 98.0], extent=(-80, 80, -70, 55))
    a, b = truth_maps(person, state_p, e, RIG_SHAPE), truth_maps(person, state_q, e, RIG_SHAPE)
    flow = true_flow(person, state_p, state_q, e, RIG_SHAPE)
    # The mouth region: pixels of p whose surface point lies within the mouth's box about the
    # model's stomion (35 mm either side, 25 mm below, 18 mm above).
    x = np.asarray(e.centre) + a.displacement[..., None].astype(np.float64) * e.rays(RIG_SHAPE)
    d = x - np.asarray(person.shape.lm.stomion)
    known = np.isfinite(flow[..., 0])
    mouth = (np.abs(d[..., 0]) < 35) & (d[..., 1] > -25) & (d[..., 1] < 18) & known
    return dict(Dp=a.displacement, Tp=a.texture, Dq=b.displacement, Tq=b.texture, flow=flow, face=known, mouth=mouth)


@pytest.fixture(scope="module")
def rig_results():
    rig = pytest.importorskip("facesynth.rig")
    from facesynth.rig.articulation import MouthState

    person = rig.Person.random(0)
    pairs = [rig_pair(person, rig.FrameState(), rig.FrameState(rig.VISEME_POSES[v])) for v in RIG_VISEMES]
    # Consecutive frames (40 ms apart) in a transition from viseme 4 (t d) to 9 (aa).
    a, b = rig.VISEME_POSES[4].to_array(), rig.VISEME_POSES[9].to_array()
    step = [rig.FrameState(MouthState.from_array(a + (b - a) * s)) for s in (0.4, 0.6)]
    pairs.append(rig_pair(person, *step))
    rows: dict[str, list[tuple[float, float, float]]] = {}
    for s in pairs:
        flows = {
            "hybrid": fs.hybrid_flow(s["Dp"], s["Tp"], s["Dq"], s["Tq"]),
            "hybrid_paper": fs.hybrid_flow(s["Dp"], s["Tp"], s["Dq"], s["Tq"], **PAPER),
            "shape_only": fs.hybrid_flow(s["Dp"], s["Tp"], s["Dq"], s["Tq"], shape_weight=1.0),
            "colour_only": fs.hybrid_flow(s["Dp"], s["Tp"], s["Dq"], s["Tq"], shape_weight=0.0),
            **{name: fn(s["Tp"], s["Tq"]) for name, fn in PEER_METHODS.items()},
        }
        for name, f in flows.items():
            warped = fs.forward_warp(s["Tp"], f, cval=0.0)
            se = ((warped - s["Tq"]) ** 2).mean(-1)[s["mouth"]]
            psnr = float(10 * np.log10(1.0 / max(se.mean(), 1e-12)))
            rows.setdefault(name, []).append((epe(f, s["flow"], s["face"]), epe(f, s["flow"], s["mouth"]), psnr))
    table = {k: np.array(v).mean(0) for k, v in rows.items()}
    print("\nrig (person 0, neutral vs visemes %s + consecutive frames), mean over pairs:" % (RIG_VISEMES,))
    for k, (face, mouth, psnr) in table.items():
        print(f"  {k:15s} EPE face {face:6.3f}  mouth {mouth:6.3f}  mouth PSNR {psnr:5.2f} dB")
    return table


def test_rig_hybrid_mouth_epe_at_most_0_7_of_best_opencv(rig_results):
    # Issue 6's target. Measured: hybrid 0.49 px in the mouth against DIS medium 1.09 and
    # DeepFlow 1.36 (0.45x; 0.44 px with refine_iterations=8, the default before).
    best = min(rig_results[k][1] for k in PEERS)
    assert rig_results["hybrid"][1] <= 0.7 * best
    assert rig_results["hybrid"][0] <= 0.7 * min(rig_results[k][0] for k in PEERS)


def test_rig_variants_ordered(rig_results):
    # The refinement is what makes the difference: the paper's configuration is far behind.
    assert rig_results["hybrid"][1] < 0.5 * rig_results["hybrid_paper"][1]
    # Shape alone is much weaker than colour on the rig, and fusing must not lose to either.
    assert rig_results["hybrid"][1] < rig_results["shape_only"][1]
    assert rig_results["hybrid"][1] <= 1.05 * rig_results["colour_only"][1]


def test_rig_warp_reproduces_q_in_the_mouth(rig_results):
    best_psnr = max(rig_results[k][2] for k in PEERS)
    assert rig_results["hybrid"][2] > best_psnr
