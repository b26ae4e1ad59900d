"""Temporal processing benchmark: facesynth's ICP, smoothing and hole filling side by side with
what a user would otherwise pick (Open3D, OpenCV, scipy, scikit-image). Plain script:

    PYTHONPATH=python python benches/bench_temporal.py [--quick]

Prints a markdown table with, for every method, its CPU time (``time.process_time``: all
threads summed; facesynth run on 1 thread, so this is its single-thread time) and its wall
time with 2 threads (facesynth ``set_num_threads(2)``, OpenCV ``setNumThreads(2)``, Open3D
and scipy as they come), each with the ratio theirs / ours (> 1: facesynth is faster). On a
shared machine the wall column is inflated by the load; the CPU column much less.

Both columns are the best of several runs. ``process_time`` counts the kernel's time too,
and a call that returns a fresh 50 MB array pays for its first-touch page faults (the kernel
zeroes every page, and on this VM the host may have to back it first): that cost is
usually 3-5 ms but was seen at 180 ms in single runs, which made a lone sample of the
smoothing's "CPU" read 4-5 times its wall time. The "into a reused out=" row shows the
smoothing without that cost. (facesynth touches a fresh output's pages from both threads, in
2 MiB chunks, before the kernel runs, as any call does; the faults are paid in every call.)
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

import temporal_truth as tt  # noqa: E402

import facesynth  # noqa: E402


def best_of(fn, repeat):
    """Best wall and CPU times (s) of ``repeat`` runs, and the last result."""
    wall, cpu = [], []
    out = None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        result = fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        out = result  # frees the previous result outside the timing, as a single call would
    return (min(wall), min(cpu)), out


def timed(fn, repeat):
    """(cpu on 1 thread, wall on 2 threads) of ``fn``: facesynth's and OpenCV's pools set."""
    import cv2

    facesynth.set_num_threads(1)
    cv2.setNumThreads(1)
    (_, cpu), out = best_of(fn, repeat)
    facesynth.set_num_threads(2)
    cv2.setNumThreads(2)
    (wall, _), _ = best_of(fn, repeat)
    return (cpu, wall), out


def row(table, task, ours_name, ours_t, rivals):
    table.append((task, ours_name, ours_t, None))
    for name, t in rivals:
        table.append((task, name, t, (t[0] / ours_t[0], t[1] / ours_t[1])))


def bench_icp(table, quick):
    # The size is 100k points: a (432, 544) map gives about 111k in the default mask;
    # --quick adds a small row before it.
    for shape in ([(200, 256)] if quick else []) + [(432, 544)]:
        bench_icp_at(table, shape)


def bench_icp_at(table, shape):
    import cv2
    import open3d as o3d

    reg = o3d.pipelines.registration
    e, D0, D1, M, mask = tt.benchmark_pair(shape)
    n_points = int((mask & np.isfinite(D1)).sum())
    iters = 30
    task = f"ICP, {n_points // 1000}k points, {iters} iterations"
    t_pl, r = timed(lambda: facesynth.icp(D0, D1, ellipsoid=e, mask=mask, max_iterations=iters, tolerance=0.0), 3)
    assert r.iterations == iters
    # The setup's share: one iteration costs the whole setup (smoothing, normals, packing the
    # tables and the moving points) plus one lookup pass and one update.
    t_one, _ = timed(lambda: facesynth.icp(D0, D1, ellipsoid=e, mask=mask, max_iterations=1, tolerance=0.0), 5)
    t_pp, _ = timed(
        lambda: facesynth.icp(D0, D1, ellipsoid=e, mask=mask, max_iterations=iters, tolerance=0.0, method="point_to_point"), 3
    )
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tt.points(D1, e, mask)))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tt.points(D0, e)))
    crit = reg.ICPConvergenceCriteria(relative_fitness=0.0, relative_rmse=0.0, max_iteration=iters)
    t_normals, _ = timed(lambda: dst.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=8.0, max_nn=30)), 2)
    t_o3d_pl, _ = timed(
        lambda: reg.registration_icp(src, dst, 5.0, np.eye(4), reg.TransformationEstimationPointToPlane(), crit), 2
    )
    t_o3d_pp, _ = timed(
        lambda: reg.registration_icp(src, dst, 5.0, np.eye(4), reg.TransformationEstimationPointToPoint(), crit), 2
    )
    s32 = tt.points(D1, e, mask).astype(np.float32)
    d32 = tt.points(D0, e).astype(np.float32)
    _, s_n = cv2.ppf_match_3d.computeNormalsPC3d(s32, 12, False, (0.0, 0.0, 0.0))
    _, d_n = cv2.ppf_match_3d.computeNormalsPC3d(d32, 12, False, (0.0, 0.0, 0.0))
    cv_icp = cv2.ppf_match_3d_ICP(iters, 0.0, 2.5, 1)
    t_cv, _ = timed(lambda: cv_icp.registerModelToScene(s_n, d_n), 1)
    truth = np.linalg.inv(M)
    print(f"ICP accuracy at {n_points} points, {iters} iterations: facesynth point_to_plane "
          f"{tt.rotation_error_deg(r.transform, truth):.4f} deg {tt.translation_error(r.transform, truth):.4f} mm", file=sys.stderr)
    row(
        table,
        task,
        "facesynth point_to_plane (normals included)",
        t_pl,
        [
            ("Open3D point_to_plane (normals excluded)", t_o3d_pl),
            ("Open3D point_to_plane + estimate_normals", (t_o3d_pl[0] + t_normals[0], t_o3d_pl[1] + t_normals[1])),
            ("OpenCV ppf_match_3d_ICP (point-to-plane)", t_cv),
        ],
    )
    row(table, task, "facesynth point_to_point", t_pp, [("Open3D point_to_point", t_o3d_pp)])
    per_iteration = ((t_pl[0] - t_one[0]) / (iters - 1), (t_pl[1] - t_one[1]) / (iters - 1))
    table.append((task, "facesynth point_to_plane, 1 iteration (setup + 1)", t_one, None))
    table.append((task, f"facesynth point_to_plane, each further iteration (from the 1 and {iters} rows)", per_iteration, None))


def bench_smooth(table, quick):
    """The issue's size, (50, 512, 512), always (once with --quick, after a small warm-up
    size); and the memory floor: copying the same bytes (the stack read once, the output
    written once) into a fresh array, as the smoothing must at least do."""
    sizes = [((10, 256, 256), 3), ((50, 512, 512), 3)] if quick else [((50, 512, 512), 5)]
    for shape, repeat in sizes:
        _smooth_rows(table, shape, repeat)


def _smooth_rows(table, shape, repeat):
    import cv2
    from scipy import ndimage

    rng = np.random.default_rng(1)
    stack = (100 + rng.normal(0, 0.5, shape)).astype(np.float32)
    holed = stack.copy()
    holed[rng.random(shape) < 0.05] = np.nan
    sigma = (1.0, 1.5, 1.5)
    task = f"smooth {shape} float32, sigma {sigma}"
    facesynth.smooth(holed[:2], sigma=sigma)  # first-call costs (pool, pages) out of the timing
    t_nan, _ = timed(lambda: facesynth.smooth(holed, sigma=sigma), repeat)
    t_clean, _ = timed(lambda: facesynth.smooth(stack, sigma=sigma), repeat)
    reused = np.empty_like(holed)
    t_reused, _ = timed(lambda: facesynth.smooth(holed, sigma=sigma, out=reused), repeat)
    t_scipy, _ = timed(lambda: ndimage.gaussian_filter(stack, sigma, truncate=4.0), min(repeat, 2))
    t_copy, _ = timed(lambda: stack.copy(), max(repeat, 3))

    def kernel(s):
        r = int(4.0 * s + 0.5)
        x = np.arange(-r, r + 1)
        k = np.exp(-0.5 * x * x / (s * s))
        return (k / k.sum()).astype(np.float32)

    kt, ky, kx = (kernel(s) for s in sigma)

    def opencv():
        out = np.empty_like(stack)
        for i in range(shape[0]):
            out[i] = cv2.sepFilter2D(stack[i], -1, kx, ky, borderType=cv2.BORDER_REFLECT)
        flat = out.reshape(shape[0], -1)
        return cv2.sepFilter2D(flat, -1, np.ones(1, np.float32), kt, borderType=cv2.BORDER_REFLECT).reshape(shape)

    t_cv, _ = timed(opencv, max(repeat, 2))
    row(
        table,
        task,
        "facesynth.smooth, NaN-aware (5% NaN)",
        t_nan,
        [
            ("scipy.ndimage.gaussian_filter (no NaN)", t_scipy),
            ("OpenCV sepFilter2D + temporal pass (no NaN)", t_cv),
            ("memory floor: copy of the stack (same bytes)", t_copy),
            ("facesynth.smooth, NaN-aware, into a reused out= (no page faults)", t_reused),
        ],
    )
    row(table, task, "facesynth.smooth, input without NaN", t_clean, [("scipy.ndimage.gaussian_filter", t_scipy), ("OpenCV separable", t_cv)])


def bench_fill(table, quick):
    import cv2
    from skimage.restoration import inpaint_biharmonic

    shape = (256, 320) if quick else (512, 640)
    D = tt.cast(np.eye(4), shape)
    h, w = shape
    y, x = np.mgrid[0:h, 0:w]
    holes = np.zeros(shape, bool)
    rng = np.random.default_rng(2)
    for _ in range(12):
        cy, cx, r = rng.uniform(0.15 * h, 0.85 * h), rng.uniform(0.15 * w, 0.85 * w), rng.uniform(0.01, 0.03) * w
        holes |= (y - cy) ** 2 + (x - cx) ** 2 < r * r
    holed = D.copy()
    holed[holes] = np.nan
    task = f"fill {int(holes.sum())} hole pixels in a {shape} map"
    t_ours, ours = timed(lambda: facesynth.fill_holes(holed), 3)
    lo = float(np.nanmin(holed))
    src = np.nan_to_num(holed - lo, nan=0.0).astype(np.float32)
    m8 = holes.astype(np.uint8)
    t_telea, telea = timed(lambda: cv2.inpaint(src, m8, 5, cv2.INPAINT_TELEA) + lo, 3)
    t_ns, ns = timed(lambda: cv2.inpaint(src, m8, 5, cv2.INPAINT_NS) + lo, 3)
    t_bh, bh = timed(lambda: inpaint_biharmonic(src.astype(np.float64), holes) + lo, 1)
    row(
        table,
        task,
        "facesynth.fill_holes (MLS)",
        t_ours,
        [("cv2.inpaint TELEA", t_telea), ("cv2.inpaint NS", t_ns), ("skimage inpaint_biharmonic", t_bh)],
    )
    rmse = {
        name: float(np.sqrt(np.mean((out - D)[holes] ** 2)))
        for name, out in (("facesynth", ours), ("TELEA", telea), ("NS", ns), ("biharmonic", bh))
    }
    return rmse


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="smaller sizes")
    args = parser.parse_args()
    table = []
    bench_icp(table, args.quick)
    bench_smooth(table, args.quick)
    rmse = bench_fill(table, args.quick)
    print(f"load average at the end: {' '.join(f'{x:.1f}' for x in os.getloadavg())} "
          f"(CPU: facesynth on 1 thread; wall: 2 threads)\n")
    print("| task | method | CPU ms | ratio | wall ms (2 threads) | ratio |")
    print("|---|---|---:|---:|---:|---:|")
    for task, name, t, ratio in table:
        r0, r1 = ("", "") if ratio is None else (f"{ratio[0]:.1f}x", f"{ratio[1]:.1f}x")
        print(f"| {task} | {name} | {1000 * t[0]:.1f} | {r0} | {1000 * t[1]:.1f} | {r1} |")
    print("hole-filling RMSE vs truth (mm): " + ", ".join(f"{k} {v:.4f}" for k, v in rmse.items()))


if __name__ == "__main__":
    main()
