"""Held-out synthesis against the virtual rig's truth (issue: "What must be shown").

One person of the rig says the paper's sentence; a library made from that capture's truth
(the true maps and phone timeline: :func:`facesynth.evaluate.truth_library`, so the test
isolates synthesis) synthesises a Harvard sentence that the rig also captured, and each
method is scored against that sentence's truth. Small: 96 x 96 maps, tiny cameras. A second
person and sentence (seed 11, another Harvard sentence) checks that the default's win over the
cross-dissolve is not a property of one pair.
"""

import numpy as np
import pytest

import facesynth
from facesynth.evaluate import evaluate_heldout, mouth_regions, score_frames, truth_library
from facesynth.rig import PAPER_SENTENCE, simulate

SEED = 3
SHAPE = (96, 96)
HELD_OUT = "The birch canoe slid on the smooth planks."
SECOND = (11, "Glue the sheet to the dark blue background.")
LITERAL = "paper, literal eqs. 6-9"
METHODS = {
    "paper": {"method": "paper"},  # the default: regions without correspondence not blended (5 mm)
    LITERAL: {"method": "paper", "occlusion": None},
    "paper, no edge rule": {"method": "paper", "edge": None, "occlusion": None},
    "crossfade": {"method": "crossfade"},
    "nearest": {"method": "nearest"},
}


def _capture(folder, text, seed=SEED):
    simulate(folder, seed=seed, text=text, map_shape=SHAPE, size=(32, 40), mesh_resolution=0.3, progress=False)
    return folder


@pytest.fixture(scope="session")
def rig(tmp_path_factory):
    root = tmp_path_factory.mktemp("heldout")
    train = _capture(root / "train", PAPER_SENTENCE)
    test = _capture(root / "test", HELD_OUT)
    return train, test, truth_library(train)


@pytest.fixture(scope="session")
def report(rig):
    train, test, lib = rig
    r = evaluate_heldout(lib, test, methods=METHODS, segments="align")
    print("\n" + r.table())
    return r


@pytest.fixture(scope="session")
def second_report(tmp_path_factory):
    seed, text = SECOND
    root = tmp_path_factory.mktemp("heldout2")
    train = _capture(root / "train", PAPER_SENTENCE, seed)
    test = _capture(root / "test", text, seed)
    methods = {k: METHODS[k] for k in ("paper", LITERAL, "crossfade", "nearest")}
    r = evaluate_heldout(truth_library(train), test, methods=methods, segments="align")
    print(f"\nseed {seed}, {text!r}:\n" + r.table())
    return r


def test_the_library_has_every_viseme_of_the_paper_sentence(rig):
    assert rig[2].missing == []


def test_regions_lie_on_the_mouth(rig):
    reg = mouth_regions(rig[1])
    rows, cols = np.nonzero(reg.lip)
    # Lips: in the lower half of the map, centred left-right, inside the mouth region.
    assert rows.mean() > SHAPE[0] / 2 and abs(cols.mean() - (SHAPE[1] - 1) / 2) < 3
    assert (reg.lip <= reg.mouth).all() and reg.mouth.sum() > 2 * reg.lip.sum()


def test_the_truth_scores_perfectly_against_itself(rig):
    _, test, _ = rig
    truth = facesynth.Video3D.load(test / "truth")
    D = np.stack([truth.displacement(i) for i in range(len(truth))])
    T = np.stack([truth.texture(i) for i in range(len(truth))])
    s = score_frames(D, T, truth.times, ellipsoid=truth.ellipsoid, truth=test, colour=False)
    assert s.lve == 0 and s.lip_mean == 0 and s.best_shift == 0
    assert s.psnr > 100 and abs(s.sharpness - 1) < 1e-9 and abs(s.sharpness_log - 1) < 1e-9


def test_a_moved_surface_scores_its_offset(rig):
    """The resampling path: the truth moved 3 mm forward, in another frame."""
    _, test, _ = rig
    truth = facesynth.Video3D.load(test / "truth")
    frames = range(0, len(truth), 8)
    D = np.stack([truth.displacement(i) for i in frames])
    T = np.stack([truth.texture(i) for i in frames])
    shift = np.eye(4)
    shift[2, 3] = 3.0  # map frame -> reference: 3 mm along +z (out of the face)
    s = score_frames(D, T, truth.times[list(frames)], ellipsoid=truth.ellipsoid, truth=test, to_reference=shift)
    # The lips face +z, so nearest-surface distances are close to 3 mm; centring removes them.
    assert 2.0 < s.lip_mean < 3.2 and 2.5 < s.lve < 4.5
    assert s.lve_centred < 1.5


def test_the_alignment_is_on_time(report):
    for s in report.scores.values():
        assert s.best_shift == 0, s


def _beats_crossfade(report):
    paper, fade = report["paper"], report["crossfade"]
    assert paper.lve < 0.95 * fade.lve
    assert paper.sharpness > 1.05 * fade.sharpness
    assert paper.sharpness_log > 1.05 * fade.sharpness_log
    assert paper.lve_squared < fade.lve_squared and paper.lve_centred < fade.lve_centred
    assert paper.lip_mean < fade.lip_mean


def test_paper_beats_crossfade_in_lip_error_and_sharpness(report):
    """The issue's claim: the paper's method as ``facesynth synth`` runs it (eqs. 6-9, regions
    without correspondence not blended) beats the cross-dissolve in the largest lip error and
    in sharpness (both ratios), by more than noise (5 %); also in every other lip error."""
    _beats_crossfade(report)
    assert report["paper"].lve < 0.8 * report["crossfade"].lve
    assert 0.8 < report["paper"].sharpness < 1.2


def test_paper_beats_crossfade_for_a_second_person_and_sentence(second_report):
    _beats_crossfade(second_report)


@pytest.mark.xfail(strict=True, reason=(
    "not met on this rig (measured, see facesynth.synthesis notes): the largest lip error of the "
    "literal eq. 9 is set by averaging the lips' depth with the mouth's inside (no flow aligns what "
    "the other viseme hides), and eq. 6's linear W(t) follows the rig's fast transitions no better "
    "than a step; the pixel-scale sharpness also charges the warps' sub-pixel resampling"))
def test_literal_equations_beat_crossfade_in_lip_error_and_sharpness(report):
    """The issue's claim for the literal equations 6-9 (``occlusion=None``): they tie."""
    paper, fade = report[LITERAL], report["crossfade"]
    assert paper.lve < 0.95 * fade.lve
    assert paper.sharpness > 1.05 * fade.sharpness


def test_blending_is_smoother_than_nearest(report):
    # The blends trade the largest error for colour: both beat nearest in mouth PSNR. (The
    # default, which shows one viseme where they do not correspond, does not: see the notes.)
    assert report[LITERAL].psnr > report["nearest"].psnr
    assert report["crossfade"].psnr > report["nearest"].psnr


def test_without_the_edge_rule_the_paper_is_worse(report):
    # Flying surfaces between the lips and the teeth where a bilinear sample spans the step.
    raw, paper = report["paper, no edge rule"], report[LITERAL]
    assert raw.lve > paper.lve and raw.sharpness < paper.sharpness


def _interpolated_truth_scores(test, lib, pairs, alphas):
    """Eqs. 7-9 and the cross-dissolve against a truth that IS the interpolation: the rig at
    (1 - a) s_j + a s_k between the states of library frames j and k. Returns per method the
    mean lip error (mm), the largest (mm) and the Laplacian-of-Gaussian energy ratio."""
    from facesynth.evaluate import LOG_SIGMA, _dilate, _laplacian_energy, _lip_distances
    from facesynth.rig.articulation import MouthState
    from facesynth.rig.person import FrameState
    from facesynth.rig.simulate import CaptureTruth
    from facesynth.synthesis import synthesize_maps

    ct = CaptureTruth(test)
    e, shape = ct.video.ellipsoid, ct.video.shape
    reg = mouth_regions(test)
    wide = _dilate(reg.mouth, 4)
    rays = e.rays(shape).astype(np.float64)
    out = {m: {"mean": [], "max": [], "log": []} for m in ("paper", "crossfade")}
    truth_log = []
    for j, k in pairs:
        sj, sk = (ct.states[int(lib.sources[v]["frame"])] for v in (j, k))
        for a in alphas:
            mouth = MouthState.from_array((1 - a) * sj.mouth.to_array() + a * sk.mouth.to_array())
            tm = ct.person.truth(FrameState(mouth, sj.blink, sj.gaze), e, shape)
            Q = e.centre + tm.displacement[..., None].astype(np.float64) * rays
            q_ok = np.isfinite(Q).all(-1) & wide
            truth_log.append(_laplacian_energy(tm.texture[None], reg.mouth, LOG_SIGMA))
            w = np.zeros((1, 17), np.float32)
            w[0, j], w[0, k] = 1 - a, a
            for m, warp in (("paper", "backward"), ("crossfade", "none")):
                maps = synthesize_maps(lib, w, warp=warp, occlusion=None)
                S = e.centre + maps["D"][0][..., None].astype(np.float64) * rays
                s_ok = np.isfinite(S).all(-1) & wide
                d = _lip_distances(S[s_ok], reg.lip[s_ok], Q[q_ok], reg.lip[q_ok], centred=False)
                out[m]["mean"].append(np.nanmean(d))
                out[m]["max"].append(np.nanmax(d))
                out[m]["log"].append(_laplacian_energy(maps["T"][:1], reg.mouth, LOG_SIGMA))
    return {m: {"mean": float(np.mean(v["mean"])), "max": float(np.mean(v["max"])),
                "log": float(np.sum(v["log"]) / np.sum(truth_log))} for m, v in out.items()}  # fmt: skip


@pytest.fixture(scope="session")
def self_library(rig):
    """The held-out capture's own viseme frames with the rig's true flow: what is left to
    get wrong is the interpolation itself."""
    return truth_library(rig[1], flows="true")


PAIRS = [(1, 10), (10, 0), (1, 13), (3, 11), (8, 12), (16, 8), (7, 0), (5, 11)]


def test_with_the_true_flow_eqs_7_to_9_put_the_lips_where_they_are(rig, self_library):
    """Where the truth follows the interpolation and the flow is right, the paper's warps (the
    literal eqs. 7-9, occlusion=None) beat
    the cross-dissolve on the lips' surface (mean lip error) and on the sharpness of their
    features; the same with the flows negated (a sign error in eqs. 7-8) loses to it. The
    largest lip error is no better than the cross-dissolve's even so: it sits where one
    viseme shows the lips and the other the inside of the mouth (nothing to align)."""
    test = rig[1]
    good = _interpolated_truth_scores(test, self_library, PAIRS, (0.25, 0.5, 0.75))
    print("\ninterpolated truth, true flow:", good)
    assert good["paper"]["mean"] < 0.85 * good["crossfade"]["mean"]
    assert good["paper"]["log"] > good["crossfade"]["log"]
    assert good["paper"]["max"] > 0.8 * good["crossfade"]["max"]
    lib = self_library
    wrong = facesynth.VisemeLibrary(lib.displacement, lib.confidence, lib.texture, -lib.flow,
                                    ellipsoid=lib.ellipsoid, sources=lib.sources)  # fmt: skip
    bad = _interpolated_truth_scores(test, wrong, PAIRS, (0.25, 0.5, 0.75))
    print("flows negated:", bad)
    assert bad["paper"]["mean"] > good["crossfade"]["mean"]


def test_pixel_sharpness_charges_resampling_and_the_log_sharpness_ghosts(rig):
    """Calibration of the two sharpness ratios on the held-out truth: a sub-pixel bilinear
    shift (no ghost, no lost feature) scores low on ``sharpness`` but near 1 on
    ``sharpness_log``; a 50/50 double image 3 px apart scores lower than the shift on
    ``sharpness_log``, higher than it on ``sharpness``."""
    import cv2

    _, test, _ = rig
    truth = facesynth.Video3D.load(test / "truth")
    frames = list(range(0, len(truth), 6))
    D = np.stack([truth.displacement(i) for i in frames])
    T = np.stack([truth.texture(i) for i in frames])
    h, w = T.shape[1:3]
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    shifted = np.stack([cv2.remap(t, gx + 0.5, gy + 0.5, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) for t in T])
    ghost = 0.5 * T + 0.5 * np.roll(T, 3, axis=1)

    def score(tex):
        return score_frames(D, tex, truth.times[frames], ellipsoid=truth.ellipsoid, truth=test, colour=False)

    s, g = score(shifted), score(ghost)
    print(f"\nshift (0.5, 0.5) px: sharpness {s.sharpness:.3f}, LoG {s.sharpness_log:.3f}; "
          f"ghost 3 px: {g.sharpness:.3f}, LoG {g.sharpness_log:.3f}")
    assert s.sharpness < 0.4 and s.sharpness_log > 0.7
    assert g.sharpness > s.sharpness and g.sharpness_log < 0.5 * s.sharpness_log


def test_the_default_is_the_same_for_any_thread_count(rig):
    """On the rig's library, where the occlusion rule does act (lips against the inside)."""
    from facesynth.synthesis import synthesize_maps

    lib = rig[2]
    w = np.zeros((12, 17), np.float32)
    for n, ((j, k), a) in enumerate([(p, a) for p in ((1, 10), (10, 0), (16, 8), (12, 1)) for a in (0.25, 0.5, 0.75)]):
        w[n, j], w[n, k] = 1 - a, a
    out = {}
    try:
        for threads in (1, 2):
            facesynth.set_num_threads(threads)
            out[threads] = {warp: synthesize_maps(lib, w, warp=warp) for warp in ("backward", "forward", "none")}
    finally:
        facesynth.set_num_threads(0)
    for warp in out[1]:
        for key in out[1][warp]:
            assert np.array_equal(out[1][warp][key], out[2][warp][key], equal_nan=True), (warp, key)
    literal = synthesize_maps(lib, w, occlusion=None)["D"]
    assert not np.array_equal(out[1]["backward"]["D"], literal, equal_nan=True)  # the rule acted
