"""Flow and warping benchmark: facesynth against OpenCV, in one run, as ratios.

    python benches/bench_flow.py            # 512x512: time and EPE, warps
    python benches/bench_flow.py --full 2   # plus neutral vs all 17 visemes for 2 people (256x256)

Pairs come from the virtual rig (true maps and true flow from the person model). EPE is
the mean endpoint error in pixels over the face (where the true flow is defined) and over
the mouth region. OpenCV's methods get grey textures as the input each wants (8-bit for
Farneback, DIS and DeepFlow; [0, 1] float for DualTVL1, which scales by 255).
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

import facesynth as fs
from facesynth.rig import VISEME_POSES, FrameState
from facesynth.rig.person import cached_person
from facesynth.rig.truth import true_flow, truth_maps

ELLIPSOID = fs.Ellipsoid([2.0, -18.0, 6.0], np.eye(3), [82.0, 112.0, 98.0], extent=(-80, 80, -70, 55))
ACCURATE = dict(refine=True, fraction=0.5)


def rig_pair(seed, vp, vq, shape):
    person = cached_person(seed)
    sp, sq = FrameState(VISEME_POSES[vp]), FrameState(VISEME_POSES[vq])
    a, b = truth_maps(person, sp, ELLIPSOID, shape), truth_maps(person, sq, ELLIPSOID, shape)
    flow = true_flow(person, sp, sq, ELLIPSOID, shape)
    x = np.asarray(ELLIPSOID.centre) + a.displacement[..., None].astype(np.float64) * ELLIPSOID.rays(shape)
    d = x - np.asarray(person.shape.lm.stomion)
    known = np.isfinite(flow[..., 0])
    mouth = (np.abs(d[..., 0]) < 35) & (d[..., 1] > -25) & (d[..., 1] < 18) & known
    return dict(Dp=a.displacement, Tp=a.texture, Dq=b.displacement, Tq=b.texture, flow=flow, face=known, mouth=mouth)


def grey8(t):
    g = 0.2126 * t[..., 0] + 0.7152 * t[..., 1] + 0.0722 * t[..., 2]
    return np.clip(np.nan_to_num(g) ** (1 / 2.2) * 255 + 0.5, 0, 255).astype(np.uint8)


def methods(with_tvl1=True):
    def hybrid(**kw):
        return lambda s: fs.hybrid_flow(s["Dp"], s["Tp"], s["Dq"], s["Tq"], **kw)

    m = {
        "hybrid (defaults)": hybrid(),
        "hybrid refine, frac 0.5": hybrid(**ACCURATE),
        "hybrid no consistency": hybrid(consistency=False),
        "shape only (refined)": hybrid(shape_weight=1.0, **ACCURATE),
        "colour only (refined)": hybrid(shape_weight=0.0, **ACCURATE),
        "colour only (defaults)": hybrid(shape_weight=0.0),
    }
    dis_fast = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
    dis_medium = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    deep = cv2.optflow.createOptFlow_DeepFlow()
    m["cv2 Farneback"] = lambda s: cv2.calcOpticalFlowFarneback(
        grey8(s["Tp"]), grey8(s["Tq"]), None, 0.5, 5, 15, 5, 7, 1.5, 0
    )
    m["cv2 DIS fast"] = lambda s: dis_fast.calc(grey8(s["Tp"]), grey8(s["Tq"]), None)
    m["cv2 DIS medium"] = lambda s: dis_medium.calc(grey8(s["Tp"]), grey8(s["Tq"]), None)
    m["cv2 DeepFlow"] = lambda s: deep.calc(grey8(s["Tp"]), grey8(s["Tq"]), None)
    if with_tvl1:
        tvl1 = cv2.optflow.createOptFlow_DualTVL1()
        m["cv2 DualTVL1"] = lambda s: tvl1.calc(
            grey8(s["Tp"]).astype(np.float32) / 255, grey8(s["Tq"]).astype(np.float32) / 255, None
        )
    return m


def epe(f, truth, region):
    return float(np.sqrt(((f - truth) ** 2).sum(-1))[region].mean())


def mouth_psnr(s, f):
    warped = fs.forward_warp(s["Tp"], np.ascontiguousarray(f, dtype=np.float32), cval=0.0)
    se = ((warped - s["Tq"]) ** 2).mean(-1)[s["mouth"]].mean()
    return float(10 * np.log10(1.0 / max(se, 1e-12)))


def best_time(fn, repeat):
    times = []
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def speed_and_accuracy(size, repeat):
    print(f"== flow at {size}x{size}, rig person 0, neutral vs viseme 10 (aa), {fs.get_num_threads()} threads")
    s = rig_pair(0, 0, 10, (size, size))
    rows = []
    for name, fn in methods().items():
        t, f = best_time(lambda: fn(s), repeat if "TVL1" not in name else 1)
        rows.append((name, t, epe(f, s["flow"], s["face"]), epe(f, s["flow"], s["mouth"]), mouth_psnr(s, f)))
    base = rows[0][1]
    print(f"{'method':26s} {'time ms':>9s} {'x hybrid':>9s} {'EPE face':>9s} {'EPE mouth':>10s} {'PSNR mouth':>11s}")
    for name, t, ef, em, ps in rows:
        print(f"{name:26s} {t * 1e3:9.1f} {t / base:9.2f} {ef:9.3f} {em:10.3f} {ps:11.2f}")


def warps(size, repeat):
    print(f"\n== warps at {size}x{size}")
    rng = np.random.default_rng(0)
    img = rng.random((size, size, 4), dtype=np.float32)
    flow = (rng.standard_normal((size, size, 2)) * 3).astype(np.float32)
    y, x = np.mgrid[0:size, 0:size].astype(np.float32)
    mx, my = x + flow[..., 0], y + flow[..., 1]
    t_cv, _ = best_time(lambda: cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT), repeat)
    # Each call includes building the maps from the flow, as a user of cv2 would have to.
    t_cv_maps, _ = best_time(
        lambda: cv2.remap(img, x + flow[..., 0], y + flow[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
        repeat,
    )
    t_fs, _ = best_time(lambda: fs.backward_warp(img, flow), repeat)
    t_fw, _ = best_time(lambda: fs.forward_warp(img, flow), repeat)
    d = (100 + rng.random((size, size))).astype(np.float32)
    d[rng.random((size, size)) < 0.05] = np.nan
    t_fsd, _ = best_time(lambda: fs.backward_warp(d, flow, cval=np.nan), repeat)
    print(f"{'operation':52s} {'time ms':>9s} {'x cv2.remap':>12s}")
    for name, t in [
        ("cv2.remap 4-channel (maps given)", t_cv),
        ("cv2.remap 4-channel (maps = grid + flow per call)", t_cv_maps),
        ("facesynth.backward_warp 4-channel", t_fs),
        ("facesynth.backward_warp D with 5% NaN", t_fsd),
        ("facesynth.forward_warp 4-channel (splat + fill)", t_fw),
    ]:
        print(f"{name:52s} {t * 1e3:9.2f} {t / t_cv:12.2f}")


def full(people, size):
    print(f"\n== neutral vs each of the 17 visemes, {people} people, {size}x{size}: mean over pairs")
    acc: dict[str, list[tuple[float, float, float]]] = {}
    ms = methods(with_tvl1=False)
    for seed in range(people):
        for v in range(17):
            s = rig_pair(seed, 0, v, (size, size))
            for name, fn in ms.items():
                f = fn(s)
                acc.setdefault(name, []).append((epe(f, s["flow"], s["face"]), epe(f, s["flow"], s["mouth"]), mouth_psnr(s, f)))
    print(f"{'method':26s} {'EPE face':>9s} {'EPE mouth':>10s} {'PSNR mouth':>11s}")
    best = min(np.mean([r[1] for r in acc[k]]) for k in acc if k.startswith("cv2"))
    for name, rs in acc.items():
        face, mouth, ps = np.array(rs).mean(0)
        print(f"{name:26s} {face:9.3f} {mouth:10.3f} {ps:11.2f}   mouth EPE / best cv2 = {mouth / best:.2f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--full", type=int, default=0, metavar="PEOPLE", help="also all 17 visemes for this many people")
    args = ap.parse_args()
    speed_and_accuracy(args.size, args.repeat)
    warps(args.size, max(args.repeat, 5))
    if args.full:
        full(args.full, 256)


if __name__ == "__main__":
    main()
