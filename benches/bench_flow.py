"""Flow and warping benchmark: facesynth against OpenCV, in one run, as ratios.

    python benches/bench_flow.py            # 512x512: time and EPE of every method (DualTVL1 too), warps
    python benches/bench_flow.py --quick    # 256x256, one repeat, no DualTVL1
    python benches/bench_flow.py --full 3   # plus neutral vs each of the 16 other visemes, 3 people (256x256)

Pairs come from the virtual rig (true maps and true flow from the person model). EPE is
the mean endpoint error in pixels over the face (where the true flow is defined) and over
the mouth region; PSNR is that of p forward-warped by the flow against q, in the mouth.
Times: `cpu 1t` is the CPU time of one call with one thread (`time.process_time()`, for
OpenCV with `cv2.setNumThreads(1)`), robust to a loaded machine; `wall` is the best wall
time with the default thread count. The OpenCV peers (tests/opencv_flows.py) get the
grey input each wants.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import cv2
import numpy as np

import facesynth as fs
from facesynth.rig import VISEME_POSES, FrameState
from facesynth.rig.person import cached_person
from facesynth.rig.truth import true_flow, truth_maps

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
from opencv_flows import opencv_methods  # noqa: E402

ELLIPSOID = fs.Ellipsoid([2.0, -18.0, 6.0], np.eye(3), [82.0, 112.0, 98.0], extent=(-80, 80, -70, 55))


def rig_pair(seed, vq, shape):
    """Neutral against viseme vq of rig person `seed`, with the true flow and the regions."""
    person = cached_person(seed)
    sp, sq = FrameState(), FrameState(VISEME_POSES[vq])
    a, b = truth_maps(person, sp, ELLIPSOID, shape), truth_maps(person, sq, ELLIPSOID, shape)
    flow = true_flow(person, sp, sq, ELLIPSOID, shape)
    x = np.asarray(ELLIPSOID.centre) + a.displacement[..., None].astype(np.float64) * ELLIPSOID.rays(shape)
    d = x - np.asarray(person.shape.lm.stomion)
    known = np.isfinite(flow[..., 0])
    mouth = (np.abs(d[..., 0]) < 35) & (d[..., 1] > -25) & (d[..., 1] < 18) & known
    return dict(Dp=a.displacement, Tp=a.texture, Dq=b.displacement, Tq=b.texture, flow=flow, face=known, mouth=mouth)


HYBRID = {
    "hybrid (defaults)": {},
    # The defaults before the speed work: 8 warping iterations, refined at full resolution.
    "hybrid refine_iterations=8, refine_from=0": dict(refine_iterations=8, refine_from=0),
    "hybrid refine_iterations=8": dict(refine_iterations=8),
    "hybrid paper (no refine, 5 %)": dict(refine=False),
    "shape only": dict(shape_weight=1.0),
    "colour only": dict(shape_weight=0.0),
}


def methods(with_tvl1=True):
    m = {name: (lambda kw: lambda s: fs.hybrid_flow(s["Dp"], s["Tp"], s["Dq"], s["Tq"], **kw))(kw) for name, kw in HYBRID.items()}
    for name, fn in opencv_methods(with_tvl1).items():
        m["cv2 " + name] = (lambda fn: lambda s: fn(s["Tp"], s["Tq"]))(fn)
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


def cpu_one_thread(fn):
    fs.set_num_threads(1)
    cv2.setNumThreads(1)
    try:
        t = time.process_time()
        fn()
        return time.process_time() - t
    finally:
        fs.set_num_threads(0)
        cv2.setNumThreads(-1)


def speed_and_accuracy(size, repeat, with_tvl1):
    print(f"== flow at {size}x{size}, rig person 0, neutral vs viseme 10 (aa); wall with {fs.get_num_threads()} threads")
    s = rig_pair(0, 10, (size, size))
    rows = []
    for name, fn in methods(with_tvl1).items():
        cpu = cpu_one_thread(lambda: fn(s))
        t, f = best_time(lambda: fn(s), 1 if "tvl1" in name else repeat)
        rows.append((name, cpu, t, epe(f, s["flow"], s["face"]), epe(f, s["flow"], s["mouth"]), mouth_psnr(s, f)))
    base_t = rows[0][1]
    best_mouth = min(r[4] for r in rows if r[0].startswith("cv2"))
    print("| method | cpu 1t ms | x hybrid | wall ms | EPE face | EPE mouth | mouth / best cv2 | PSNR mouth dB |")
    print("|---|---|---|---|---|---|---|---|")
    for name, cpu, t, ef, em, ps in rows:
        print(f"| {name} | {cpu * 1e3:.0f} | {cpu / base_t:.2f} | {t * 1e3:.0f} | {ef:.3f} | {em:.3f} | {em / best_mouth:.2f} | {ps:.2f} |")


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
    print("| operation | time ms | x cv2.remap |")
    print("|---|---|---|")
    for name, t in [
        ("cv2.remap 4-channel (maps given)", t_cv),
        ("cv2.remap 4-channel (maps = grid + flow per call)", t_cv_maps),
        ("facesynth.backward_warp 4-channel", t_fs),
        ("facesynth.backward_warp D with 5% NaN", t_fsd),
        ("facesynth.forward_warp 4-channel (splat + fill)", t_fw),
    ]:
        print(f"| {name} | {t * 1e3:.2f} | {t / t_cv:.2f} |")


def full(people, size):
    print(f"\n== neutral vs each of the 16 other visemes, {people} people, {size}x{size}: mean over pairs")
    acc: dict[str, list[tuple[float, float, float]]] = {}
    ms = methods(with_tvl1=False)
    for seed in range(people):
        for v in range(1, 17):
            s = rig_pair(seed, v, (size, size))
            for name, fn in ms.items():
                f = fn(s)
                acc.setdefault(name, []).append((epe(f, s["flow"], s["face"]), epe(f, s["flow"], s["mouth"]), mouth_psnr(s, f)))
    best = min(np.mean([r[1] for r in acc[k]]) for k in acc if k.startswith("cv2"))
    print("| method | EPE face | EPE mouth | mouth / best cv2 | PSNR mouth dB |")
    print("|---|---|---|---|---|")
    for name, rs in acc.items():
        face, mouth, ps = np.array(rs).mean(0)
        print(f"| {name} | {face:.3f} | {mouth:.3f} | {mouth / best:.2f} | {ps:.2f} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="256x256, one repeat, no DualTVL1")
    ap.add_argument("--full", type=int, default=0, metavar="PEOPLE", help="also all visemes for this many people")
    args = ap.parse_args()
    size, repeat = (256, 1) if args.quick else (args.size, args.repeat)
    speed_and_accuracy(size, repeat, with_tvl1=not args.quick)
    warps(size, max(repeat, 5))
    if args.full:
        full(args.full, 256)


if __name__ == "__main__":
    main()
