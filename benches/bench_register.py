"""Sequence registration accuracy and cost on maps BUILT from rig captures (issue 5).

Simulates captures of the virtual rig (or reuses them from --cache), builds them into 3D
videos, registers each with every weighting of ``facesynth.register_sequence`` and prints
a markdown table: median and 95th-percentile rotation error and median translation error
against the rig's true poses, and CPU time on one thread.

    python benches/bench_register.py --quick            # 2 captures of 20 frames
    python benches/bench_register.py --seeds 0 1 2 3 4 --frames 40 --cache /tmp/regbench
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import temporal_truth as tt  # noqa: E402

import facesynth  # noqa: E402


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
    print("| capture | weighting | rotation median deg | rotation p95 deg | translation median mm | CPU s (1 thread) | CPU ratio |")
    print("|---|---|---|---|---|---|---|")
    for seed in args.seeds:
        video, P = capture(root, seed, args.frames, (args.shape, args.shape))
        maps = [video.displacement(i) for i in range(len(video))]
        conf = [video.confidence(i) for i in range(len(video))]
        truth = [np.linalg.inv(P[0]) @ P[i] for i in range(len(maps))]
        base = None
        for weighting in ("confidence", None, "stability"):
            t0 = time.process_time()
            poses, _ = facesynth.register_sequence(maps, ellipsoid=video.ellipsoid, weighting=weighting,  # type: ignore[arg-type]
                                                   confidence=conf)
            cpu = time.process_time() - t0
            base = base or cpu
            rot = [tt.rotation_error_deg(T, G) for T, G in zip(poses[1:], truth[1:])]
            tra = [tt.translation_error(T, G) for T, G in zip(poses[1:], truth[1:])]
            print(f"| seed {seed}, {len(maps)} frames | {weighting} | {np.median(rot):.4f} | {np.percentile(rot, 95):.4f} "
                  f"| {np.median(tra):.4f} | {cpu:.2f} | {cpu / base:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
