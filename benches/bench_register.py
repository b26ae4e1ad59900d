"""Sequence registration accuracy and cost on maps BUILT from rig captures (issue 5).

Simulates captures of the virtual rig (or reuses them from --cache), builds them into 3D
videos, registers each with the default of ``facesynth.register_sequence`` and its alternatives
(smoothed over time, no gate, no weighting, stability weighting) and prints a markdown table against the rig's
true poses (``facesynth.pose_errors``): rotation median and 95th percentile and translation
median in frame 0's gauge (the error of T_0,t against P_0^-1 P_t, which carries frame 0's own
map error in every frame) and in the best gauge (the absolute trajectory error, ATE), the
median relative pose error between consecutive frames (RPE, gauge-free), and CPU time on one
thread with its ratio to the default's.

    python benches/bench_register.py --quick            # 2 captures of 20 frames
    python benches/bench_register.py --seeds 0 1 2 3 4 --frames 40 --cache /tmp/regbench
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

import facesynth


def capture(root: Path, seed: int, frames: int, shape: tuple[int, int]) -> tuple[facesynth.Video3D, np.ndarray]:
    from facesynth.build import build_video
    from facesynth.rig.simulate import simulate

    folder = root / f"s{seed}_f{frames}_{shape[0]}"
    if not (folder / "video" / "meta.json").exists():
        folder.mkdir(parents=True, exist_ok=True)
        simulate(folder / "cap", seed=seed, frames=frames, map_shape=shape, mesh_resolution=0.5, progress=False,
                 overwrite=True)
        build_video(folder / "cap", folder / "video", shape=shape, progress=False)
    return facesynth.Video3D.load(folder / "video"), np.load(folder / "cap" / "truth" / "poses.npy")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="seeds 1 2, 20 frames")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--shape", type=int, default=256, help="map rows and columns (default 256)")
    ap.add_argument("--cache", type=Path, help="folder keeping the simulated captures between runs")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.frames = [1, 2], 20
    facesynth.set_num_threads(1)
    root = args.cache or Path(tempfile.mkdtemp(prefix="bench_register_"))
    print("| capture | method | frame-0 gauge rot med / p95 deg | tra med mm | ATE rot med / p95 deg | ATE tra med mm "
          "| RPE rot med deg | RPE tra med mm | CPU s (1 thread) | CPU ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    variants: list[tuple[str, dict[str, Any]]] = [("default (confidence, gate 8)", {}), ("+ smooth_window=9", {"smooth_window": 9}), ("no gate", {"gate": None}),
                ("none", {"weighting": None, "gate": None}), ("stability", {"weighting": "stability", "gate": None})]
    for seed in args.seeds:
        video, P = capture(root, seed, args.frames, (args.shape, args.shape))
        maps = [video.displacement(i) for i in range(len(video))]
        conf = [video.confidence(i) for i in range(len(video))]
        truth = np.linalg.inv(P[0]) @ P
        base = None
        for name, options in variants:
            t0 = time.process_time()
            poses, _ = facesynth.register_sequence(maps, ellipsoid=video.ellipsoid, confidence=conf, **options)
            cpu = time.process_time() - t0
            base = base or cpu
            f = facesynth.pose_errors(poses, truth, gauge="first").summary()
            b = facesynth.pose_errors(poses, truth, gauge="best").summary()
            print(f"| seed {seed}, {len(maps)} frames | {name} | {f['rotation_median_deg']:.4f} / {f['rotation_p95_deg']:.4f} "
                  f"| {f['translation_median_mm']:.4f} | {b['rotation_median_deg']:.4f} / {b['rotation_p95_deg']:.4f} "
                  f"| {b['translation_median_mm']:.4f} | {b['rpe_rotation_median_deg']:.4f} | {b['rpe_translation_median_mm']:.4f} "
                  f"| {cpu:.2f} | {cpu / base:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
