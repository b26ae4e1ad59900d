"""Synthesis by equations 6-9 (§4.2) on analytic cases, baselines, errors, threads."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from synth_cases import ELLIPSOID, SHIFTS, library, pattern, segments

import facesynth
from facesynth import _core
from facesynth.synthesis import blend_weight, frame_weights, synthesize, synthesize_maps, viseme_timeline


# --- equation 6 -------------------------------------------------------------------------
def test_blend_weight_anchor_values():
    tj, ts, tk = 0.13, 0.21, 0.47
    assert blend_weight(tj, tj, ts, tk) == 0.0
    assert blend_weight(ts, tj, ts, tk) == 0.5
    assert blend_weight(tk, tj, ts, tk) == 1.0
    # The two linear pieces of equation 6, checked by their own slopes.
    t = np.array([0.15, 0.3])
    np.testing.assert_allclose(blend_weight(t, tj, ts, tk), [(0.15 - tj) / (2 * (ts - tj)), 0.5 + (0.3 - ts) / (2 * (tk - ts))])


def test_blend_weight_monotone_and_continuous():
    tj, ts, tk = 0.0, 0.05, 0.4  # very unequal halves: the slope changes at t_k^s
    t = np.linspace(tj, tk, 20001)
    w = blend_weight(t, tj, ts, tk)
    assert np.all(np.diff(w) >= 0)
    step = t[1] - t[0]
    assert np.max(np.abs(np.diff(w))) <= step / (2 * (ts - tj)) + 1e-12  # Lipschitz: no jump


@pytest.mark.parametrize("bad", [(0.2, 0.1, 0.4), (0.1, 0.1, 0.4), (0.1, 0.4, 0.4), (0.0, np.nan, 1.0)])
def test_blend_weight_refuses_bad_times(bad):
    with pytest.raises(ValueError, match="t_j < t_k_start < t_k"):
        blend_weight(0.2, *bad)


def test_timeline_continuous_across_viseme_boundaries():
    seg = segments([(0, 0.2), (1, 0.08), (10, 0.3), (4, 0.05), (0, 0.25)])
    tl = viseme_timeline(seg, fps=2000)
    w = frame_weights(tl).astype(np.float64)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-6)
    # The steepest piece of eq. 6 here is the short viseme 4 half (0.025 s): slope 20 per s.
    assert np.max(np.abs(np.diff(w, axis=0))) <= 20.0 / 2000 + 1e-5
    # At each centre the frame is that viseme alone.
    for c, v in zip(tl.centres, tl.visemes):
        f = int(round(c * 2000))
        assert abs(tl.times[f] - c) < 1e-9
        assert w[f, v] == pytest.approx(1.0, abs=1e-6)
    # W(t_k^s) = 0.5 at every inner boundary.
    for s in tl.starts[1:]:
        f = int(round(s * 2000))
        assert tl.alpha[f] == pytest.approx(0.5, abs=1e-9)
    assert len(tl.times) == round(25 * 0.88 * 80)


def test_timeline_frame_count_and_hold():
    seg = segments([(1, 0.2), (10, 0.2)])
    tl = viseme_timeline(seg, fps=25)
    assert len(tl.times) == 10 and tl.times[-1] == pytest.approx(0.36)
    w = frame_weights(tl)
    assert np.all(w[tl.times <= 0.1, 1] == 1.0)  # before the first centre: held
    assert np.all(w[tl.times >= 0.3, 10] == 1.0)  # after the last: held


def test_neutral_lead_in_and_out():
    seg = segments([(1, 0.2), (10, 0.2)])
    tl = viseme_timeline(seg, fps=100, lead="neutral", lead_time=0.1)
    w = frame_weights(tl)
    assert list(tl.visemes) == [0, 1, 10, 0]
    assert w[0, 0] == pytest.approx(0.5)  # t = 0 is the boundary of the lead-in
    assert w[0, 1] == pytest.approx(0.5)
    assert w[-1, 0] > 0.4  # approaching the lead-out boundary at 0.4 s
    assert len(tl.times) == 40


# --- equations 7-9: warp composition ------------------------------------------------------
def _reference(shift):
    """cv2.warpAffine of V_0 translated by ``shift``: the independent reference."""
    D0, T0 = pattern()
    M = np.array([[1, 0, shift[0]], [0, 1, shift[1]]], np.float64)
    h, w = D0.shape
    D = cv2.warpAffine(D0, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    T = cv2.warpAffine(T0, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return D, T


def _two(j, k, alpha):
    w = np.zeros((1, 17), np.float32)
    w[0, j] += 1 - alpha
    w[0, k] += alpha
    return w


INTERIOR = (slice(8, -8), slice(8, -8))


@pytest.mark.parametrize("alpha", [0.0, 0.2, 0.5, 0.77, 1.0])
@pytest.mark.parametrize("pair", [(1, 10), (10, 4), (0, 1)])
def test_frame_is_the_interpolated_translation(pair, alpha):
    lib = library()
    j, k = pair
    sj, sk = np.array(SHIFTS[j]), np.array(SHIFTS[k])
    out = synthesize_maps(lib, _two(j, k, alpha))
    D_ref, T_ref = _reference((1 - alpha) * sj + alpha * sk)
    # Two bilinear interpolations of sinusoids of >= 17 px period vs one: < 2% of amplitude.
    assert np.max(np.abs(out["D"][0] - D_ref)[INTERIOR]) < 0.06  # amplitude 3 mm
    t_err = np.max(np.abs(out["T"][0] - T_ref)[INTERIOR])
    assert t_err < 0.006  # amplitude 0.2
    # F^t = F_j - alpha (F_j - F_k) = -((1 - alpha) s_j + alpha s_k), exactly.
    np.testing.assert_allclose(out["F"][0], np.broadcast_to(-((1 - alpha) * sj + alpha * sk), out["F"][0].shape), atol=1e-5)
    if alpha > 0.1 and alpha < 0.9:
        fade = synthesize_maps(lib, _two(j, k, alpha), warp="none")
        # The cross-dissolve without flow is far from the moved image (it is a double image).
        assert np.max(np.abs(fade["T"][0] - T_ref)[INTERIOR]) > max(5 * t_err, 0.02)


def test_forward_warp_option_matches_too():
    lib = library()
    out = synthesize_maps(lib, _two(1, 10, 0.35), warp="forward")
    D_ref, T_ref = _reference(0.65 * np.array(SHIFTS[1]) + 0.35 * np.array(SHIFTS[10]))
    assert np.max(np.abs(out["T"][0] - T_ref)[INTERIOR]) < 0.02


def test_one_viseme_weight_is_exactly_that_viseme():
    lib = library()
    for i in (0, 1, 10, 4):
        w = np.zeros((1, 17), np.float32)
        w[0, i] = 1
        out = synthesize_maps(lib, w)
        assert np.array_equal(out["D"][0], lib.displacement[i])
        assert np.array_equal(out["T"][0], lib.texture[i])
        assert np.array_equal(out["W"][0], lib.confidence[i])


def test_nan_aware_displacement():
    lib = library()
    lib.displacement[1, 20:30, 20:30] = np.nan  # a hole in V_j
    lib._packed = None
    out = synthesize_maps(lib, _two(1, 10, 0.5))
    D = out["D"][0]
    assert np.isfinite(D[25, 25])  # V_k has data there: it is used alone
    alone = synthesize_maps(lib, _two(1, 10, 0.0))["D"][0]
    assert np.isnan(alone[25, 25]) and np.isnan(alone).sum() == 100
    assert out["W"][0][np.isnan(D)].size == 0 or np.all(out["W"][0][np.isnan(D)] == 0)


# --- synthesize(): the whole path with given segments ---------------------------------------
SEQ = [(0, 0.16), (1, 0.08), (10, 0.24), (4, 0.08), (0, 0.24)]  # centres on 25 fps frames


@pytest.fixture(scope="module")
def lib():
    return library()


def _run(lib, tmp_path, method, **kw):
    audio = np.zeros(int(0.8 * 16000), np.float32)
    return synthesize(lib, audio, rate=16000, segments=segments(SEQ), method=method, out=tmp_path / method, **kw)


@pytest.mark.parametrize("half", [True, False])
def test_synthesize_writes_a_video_exact_at_centres(lib, tmp_path, half):
    timings = {}
    v = _run(lib, tmp_path, "paper", half=half, timings=timings)
    assert set(timings) == {"align", "synthesis", "write", "total"} and timings["total"] >= timings["synthesis"] > 0
    assert len(v) == 20 and v.fps == 25
    assert v.audio is not None and v.audio[0].shape[0] == 12800
    assert v.segments["visemes"][1]["viseme"] == 1
    assert v.provenance[-1]["stage"] == "synth"
    tl = viseme_timeline(segments(SEQ))
    for c, vis in zip(tl.centres, tl.visemes):
        f = int(round(c * 25))
        D, W, T = v.frame(f)[:3]
        assert np.array_equal(D, lib.displacement[vis]), f
        # float16 texture (the default) is the library's rounded to nearest.
        assert np.array_equal(T, lib.texture[vis].astype(np.float16).astype(np.float32) if half else lib.texture[vis]), f
    again = facesynth.Video3D.load(v.path)
    assert len(again) == 20 and again.time(5) == pytest.approx(0.2)


def test_nearest_baseline_is_one_viseme_per_frame(lib, tmp_path):
    v = _run(lib, tmp_path, "nearest")
    tl = viseme_timeline(segments(SEQ))
    for f in range(len(v)):
        expect = tl.visemes[tl.j[f]] if tl.alpha[f] < 0.5 else tl.visemes[tl.k[f]]
        assert np.array_equal(v.displacement(f), lib.displacement[expect]), f


def test_crossfade_baseline_is_the_plain_blend(lib, tmp_path):
    v = _run(lib, tmp_path, "crossfade", half=False)
    tl = viseme_timeline(segments(SEQ))
    for f in range(len(v)):
        a = tl.alpha[f]
        vj, vk = tl.visemes[tl.j[f]], tl.visemes[tl.k[f]]
        expect = (1 - a) * lib.texture[vj].astype(np.float64) + a * lib.texture[vk]
        np.testing.assert_allclose(v.texture(f), expect, atol=2e-6)


def test_dominance_weights_coarticulate_over_more_than_two():
    tl = viseme_timeline(segments([(0, 0.2), (1, 0.06), (10, 0.06), (4, 0.06), (0, 0.2)]), fps=1000)
    w = frame_weights(tl, "dominance")
    np.testing.assert_allclose(w.sum(axis=1), 1, atol=1e-6)
    assert np.max((w > 1e-3).sum(axis=1)) >= 3
    assert np.max(np.abs(np.diff(w, axis=0))) < 0.015  # continuous: small steps at 1 ms
    f = int(round(tl.centres[2] * 1000))
    assert np.argmax(w[f]) == 10


def test_paper_beats_crossfade_on_intermediate_frames(lib):
    tl = viseme_timeline(segments(SEQ), fps=25)
    errs = {}
    for method, warp in (("paper", "backward"), ("crossfade", "none")):
        maps = synthesize_maps(lib, frame_weights(tl, method), warp=warp)
        e = []
        for f in range(len(tl.times)):
            a = tl.alpha[f]
            s = (1 - a) * np.array(SHIFTS[tl.visemes[tl.j[f]]]) + a * np.array(SHIFTS[tl.visemes[tl.k[f]]])
            e.append(np.abs(maps["T"][f] - _reference(s)[1])[INTERIOR].max())
        errs[method] = max(e)
    assert errs["paper"] < 0.006 < errs["crossfade"]


# --- errors ------------------------------------------------------------------------------
def test_bad_input_errors(lib, tmp_path):
    D, T = pattern()
    with pytest.raises(ValueError, match="no visemes"):
        viseme_timeline([])
    with pytest.raises(ValueError, match="empty"):
        viseme_timeline([{"viseme": 1, "start": 0.2, "end": 0.2}])
    with pytest.raises(ValueError, match="method"):
        frame_weights(viseme_timeline(segments(SEQ)), "cubic")
    with pytest.raises(ValueError, match="neutral viseme 0"):
        facesynth.VisemeLibrary.from_visemes({1: (D, np.ones_like(D), T, np.zeros(D.shape + (2,)))}, ellipsoid=lib.ellipsoid)
    with pytest.raises(ValueError, match="shape"):
        facesynth.VisemeLibrary.from_visemes(
            {0: (D, np.ones_like(D), T, None), 1: (D[:-1], np.ones_like(D[:-1]), T[:-1], np.zeros(D[:-1].shape + (2,)))},
            ellipsoid=lib.ellipsoid,
        )
    with pytest.raises(ValueError, match="weights"):
        synthesize_maps(lib, np.ones((2, 17), np.float32))
    with pytest.raises(ValueError, match="weights"):
        synthesize_maps(lib, np.ones((2, 5), np.float32))
    with pytest.raises(ValueError, match="rate"):
        synthesize(lib, np.zeros(100), segments=segments(SEQ), out=tmp_path / "x")
    with pytest.raises(ValueError, match="warp"):
        synthesize(lib, np.zeros(100), rate=16000, segments=segments(SEQ), warp="sideways", out=tmp_path / "y")


def test_kernel_checks_shapes():
    maps = np.zeros((17, 8, 8, 5), np.float32)
    with pytest.raises(ValueError, match="flows"):
        _core.synthesize_frames(maps, np.zeros((17, 8, 7, 2), np.float32), np.eye(17, dtype=np.float32)[:1])
    with pytest.raises(ValueError, match="out"):
        _core.synthesize_frames(maps, np.zeros((17, 8, 8, 2), np.float32), np.eye(17, dtype=np.float32)[:1],
                                out=np.zeros((1, 8, 8, 5), np.float32))  # fmt: skip


def test_threads_bitwise(lib):
    tl = viseme_timeline(segments(SEQ), fps=25)
    results = []
    try:
        for n in (1, 2):
            facesynth.set_num_threads(n)
            for method, warp in (("paper", "backward"), ("dominance", "backward"), ("paper", "forward")):
                results.append((n, method, warp, synthesize_maps(lib, frame_weights(tl, method), warp=warp)))
    finally:
        facesynth.set_num_threads(0)
    half = len(results) // 2
    for (_, m, w, a), (_, _, _, b) in zip(results[:half], results[half:]):
        for key in a:
            assert np.array_equal(a[key], b[key], equal_nan=True), (m, w, key)


def test_out_buffers_are_written():
    lib = library()
    maps, flows = lib.packed()
    w = _two(1, 10, 0.3)
    out = np.empty((1,) + maps.shape[1:], np.float32)
    of = np.empty((1,) + flows.shape[1:], np.float32)
    a, b = _core.synthesize_frames(maps, flows, w, out=out, out_flow=of)
    assert a is out and b is of
    ref, _ = _core.synthesize_frames(maps, flows, w)
    assert np.array_equal(out, ref)


# --- the command line, with the rig's speech -------------------------------------------------
def test_cli_synth_with_rig_speech(tmp_path, capsys):
    rig = pytest.importorskip("facesynth.rig")
    from facesynth.audio import write_wav
    from facesynth.cli import main

    utt = rig.speak("hello mama")
    wav = tmp_path / "hello.wav"
    write_wav(wav, utt.samples, utt.rate)
    folder = library().save(tmp_path / "library")
    out = tmp_path / "out"
    assert main(["synth", str(folder), str(wav), str(out), "--text", "hello mama", "--no-progress"]) == 0
    assert "frames" in capsys.readouterr().out
    v = facesynth.Video3D.load(out)
    duration = len(utt.samples) / utt.rate
    assert abs(len(v) - 25 * v.segments["visemes"][-1]["end"]) <= 1
    assert abs(len(v) / 25 - duration) < 0.1
    # The aligned visemes (with the m of "mama") drive the frames, as equations 6-9 say.
    assert 1 in [s["viseme"] for s in v.segments["visemes"]]
    expect = synthesize_maps(library(), frame_weights(viseme_timeline(v.segments), "paper"))
    for f in range(0, len(v), 5):
        # The CLI stores the texture as float16 (rounded to nearest), D as float32, and makes
        # such frames from the library rounded to float16 (W, T and the fields; D float32).
        # The storage is lossy already: a library rounded first differs from the float32
        # kernel's frame rounded to float16 by at most one float16 step, and D only by the
        # fields' rounding (2^-11 relative, well under 1e-3 px), which moves each sample by
        # that much: at most 1e-3 mm here.
        stored, want = v.texture(f), expect["T"][f].astype(np.float16).astype(np.float32)
        assert np.array_equal(np.isnan(stored), np.isnan(want)), f
        step = np.spacing(np.abs(want).astype(np.float16)).astype(np.float32)
        assert np.all(np.abs(stored - want)[~np.isnan(want)] <= step[~np.isnan(want)]), f
        depth = v.displacement(f)
        assert np.array_equal(np.isnan(depth), np.isnan(expect["D"][f])), f
        assert np.nanmax(np.abs(depth - expect["D"][f])) <= 1e-3, f
    assert main(["synth", str(folder), str(wav), str(tmp_path / "f32"), "--text", "hello mama", "--no-progress", "--float32"]) == 0
    v32 = facesynth.Video3D.load(tmp_path / "f32")
    assert np.array_equal(v32.texture(5), expect["T"][5], equal_nan=True)
    assert v32.provenance[-1]["settings"]["occlusion_mm"] == 5.0  # the default rule
    assert main(["synth", str(folder), str(wav), str(tmp_path / "lit"), "--text", "hello mama", "--no-progress", "--literal"]) == 0
    assert facesynth.Video3D.load(tmp_path / "lit").provenance[-1]["settings"]["occlusion_mm"] is None
    assert main(["synth", str(folder), str(tmp_path / "none.wav"), str(tmp_path / "o2")]) == 2


def _step_library(depth_inside=70.0):
    """Two visemes: lips at 100 mm left of column 20, the mouth's inside to the right; V_1 is
    V_0 moved 1.5 px to the right (F_10 = -1.5)."""
    h, w = 16, 40
    visemes = {}
    for i, s in ((0, 0.0), (1, 1.5)):
        x = np.arange(w, dtype=np.float32)[None, :].repeat(h, 0)
        D = np.where(x - s < 20, 100.0, depth_inside).astype(np.float32)
        T = np.repeat(((x - s) / w)[..., None], 3, axis=-1).astype(np.float32)
        F = np.zeros((h, w, 2), np.float32)
        F[..., 0] = -s
        visemes[i] = (D, np.ones((h, w), np.float32), T, F)
    return facesynth.VisemeLibrary.from_visemes(visemes, ellipsoid=ELLIPSOID)


def test_edge_rule_makes_no_surface_between_lips_and_inside():
    lib = _step_library()
    w = np.zeros((1, 17), np.float32)
    w[0, 0], w[0, 1] = 0.5, 0.5
    plain = synthesize_maps(lib, w, edge=None, occlusion=None)["D"][0]
    edged = synthesize_maps(lib, w, occlusion=None)["D"][0]  # edge 5 mm by default
    between = lambda d: (d > 71) & (d < 99)  # noqa: E731
    assert between(plain).any()  # bilinear across the step: a surface that is not there
    # With the edge rule each moved viseme is 100 or 70 mm; only their blend (85) remains.
    assert np.all(np.isclose(edged, 100) | np.isclose(edged, 70) | np.isclose(edged, 85))
    occl = synthesize_maps(lib, w)["D"][0]  # occlusion 5 mm by default
    assert np.all(np.isclose(occl, 100) | np.isclose(occl, 70))
    # Unmoved, the visemes disagree at the step; weighed alike, the front surface (the lips)
    # shows there, not their blend.
    fade = synthesize_maps(lib, w, warp="none", occlusion=None)["D"][0]
    layered = synthesize_maps(lib, w, warp="none")["D"][0]
    assert np.isclose(fade, 85).any() and np.all(layered[np.isclose(fade, 85)] == 100)
    # Away from the step all three agree with equation 9's plain blend.
    assert np.allclose(plain[:, :15], edged[:, :15]) and np.allclose(plain[:, 25:], occl[:, 25:])


def test_crossfade_baseline_blends_everywhere(tmp_path):
    """The cross-dissolve baseline is the plain blend without flow (no occlusion rule)."""
    lib = _step_library()
    seg = [{"viseme": 0, "start": 0.0, "end": 0.2}, {"viseme": 1, "start": 0.2, "end": 0.4}]
    v = synthesize(lib, np.zeros(6400, np.float32), rate=16000, segments=seg, method="crossfade", out=tmp_path / "x",
                   half=False)  # fmt: skip
    expect = synthesize_maps(lib, frame_weights(viseme_timeline(seg), "crossfade"), warp="none", occlusion=None)
    for f in range(len(v)):
        assert np.array_equal(v.displacement(f), expect["D"][f], equal_nan=True)
    assert np.isclose(expect["D"], 85).any()


def test_buffers_give_the_same_frames(lib):
    tl = viseme_timeline(segments([(0, 0.1), (1, 0.12), (10, 0.1)]), fps=25)
    w = frame_weights(tl)
    fresh = synthesize_maps(lib, w)
    bufs = (np.empty((len(w) + 2,) + lib.shape + (5,), np.float32), np.empty((len(w) + 2,) + lib.shape + (2,), np.float32))
    reused = synthesize_maps(lib, w, buffers=bufs)
    for k in ("D", "W", "T", "F"):
        assert np.array_equal(fresh[k], reused[k], equal_nan=True)
    with pytest.raises(ValueError, match="buffers"):
        synthesize_maps(lib, w, buffers=(bufs[0][:1], bufs[1][:1]))
